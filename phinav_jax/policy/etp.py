"""The cross-modal graph policy of an ETPNav-style agent (An et al. 2024, "ETPNav: Evolving
Topological Planning for Vision-Language Navigation in Continuous Environments", TPAMI,
Sec. 3.2 "cross-modal planning"), in flax linen behind a pure functional API.

At a decision step the agent's topological map (`phinav_jax.policy.topo_map`) holds visited
nodes and ghost nodes. Each node becomes a token: a visited node carries the panorama feature
of the decision at which it was visited, a ghost the panorama column (of its latest
observation) that looks towards it, plus learned embeddings of its (visited, current) flags
and of its geometry relative to the agent. A transformer over these tokens (self-attention
among valid nodes, cross-attention to the encoded instruction) and a learned STOP token scores
STOP and every ghost; the agent then walks to the chosen ghost along the map's shortest path.

Differences from ETPNav, for a small model trained from scratch: the instruction encoder is a
small transformer over learned word and position embeddings rather than a pretrained BERT; the
panorama encoder is one small RGB-D CNN per view (`cma.ConvEncoder`) rather than pretrained
CLIP/ResNet features with a panorama transformer; the graph transformer uses plain masked
self-attention (no graph-distance attention bias; the distance from the current node enters
each token instead), and STOP is its own learned token.

Everything here is for ONE decision of ONE episode (no batch axis): callers `jax.vmap` over
episodes. The per-decision panorama features are a `Memory` of arrays over the D decisions of
an episode (static D), which the map's `source` field indexes.

Panorama column order (`angular`, A = 4 * w' columns where w' is the CNN feature map's width):
the views in the env's order (front, left, back, right: headings 0, 90, 180, 270 deg
counter-clockwise from the agent's yaw) and, within a view, its feature columns from the
RIGHT image edge to the LEFT one, so headings increase monotonically counter-clockwise from
just above -45 deg to just below 315 deg. Column j of view v covers image columns
[c s, (c + 1) s) with c = w' - 1 - (j mod w'), s = W / w', and its heading relative to the
agent's yaw is v * 90 deg + atan(1 - (2c + 1) / w'): the pinhole angle of the strip's centre
(hfov 90 deg, so focal_px = W / 2); see `column_headings`.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from phinav_jax.policy import topo_map
from phinav_jax.policy.cma import ConvEncoder
from phinav_jax.policy.topo_map import TopoMap

PAD = 0  # token id of padding (`phinav_jax.data.vocab.Vocab.PAD`)
MAX_DEPTH = 10.0  # metres; depth is divided by this
NUM_VIEWS = 4  # the env's panorama: front, left, back, right
STOP = 0  # index of STOP in `logits`; node i is entry i + 1
MASKED = -1e9  # the logit of entries that cannot be chosen (finite, so softmax/CE stay finite)

Params = Any  # a pytree of arrays, `init`'s result


@dataclasses.dataclass(frozen=True)
class ETPConfig:
    """Sizes of the ETP policy. Frozen and hashable, so it can be a static argument of `jax.jit`.

    ETPNav itself uses BERT-sized layers (768 wide, 12 heads, 9 text layers, 4 graph layers)
    initialised from pretraining; the defaults here are scaled down for training from scratch.
    """

    vocab_size: int = 2504  # R2R's vocabulary in VLN-CE
    embed_dim: int = 128  # word embeddings, projected to `hidden`
    hidden: int = 256  # d_model of both transformers and of the node and panorama features
    heads: int = 4
    mlp_ratio: int = 4  # the feed-forward layers are mlp_ratio * hidden wide
    text_layers: int = 2
    graph_layers: int = 2
    max_instruction_len: int = 200  # learned positions; VLN-CE's instruction length
    rgb_channels: tuple[int, ...] = (32, 64, 64)
    depth_channels: tuple[int, ...] = (16, 32, 32)
    kernel_sizes: tuple[int, ...] = (8, 4, 3)
    strides: tuple[int, ...] = (4, 2, 1)
    max_nodes: int = 64  # slots of the topological map the policy reads

    def __post_init__(self) -> None:
        for name in ("vocab_size", "embed_dim", "hidden", "heads", "mlp_ratio",
                     "max_instruction_len", "max_nodes"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"ETPConfig.{name} must be a positive int, got {value!r}")
        for name in ("text_layers", "graph_layers"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 0:
                raise ValueError(f"ETPConfig.{name} must be a non-negative int, got {value!r}")
        if self.hidden % self.heads:
            raise ValueError(
                f"ETPConfig.hidden={self.hidden} must be divisible by heads={self.heads}"
            )
        n = len(self.strides)
        for name in ("rgb_channels", "depth_channels", "kernel_sizes"):
            if len(getattr(self, name)) != n:
                raise ValueError(
                    f"ETPConfig.{name}={getattr(self, name)} must have one entry per conv "
                    f"layer, as strides={self.strides}"
                )

    @property
    def total_stride(self) -> int:
        """How many image columns one feature-map column covers."""
        return math.prod(self.strides)

    @classmethod
    def tiny(cls, vocab_size: int = 50) -> ETPConfig:
        """A preset small enough for CPU tests (16x16 frames give A = 16 panorama columns)."""
        return cls(
            vocab_size=vocab_size,
            embed_dim=16,
            hidden=32,
            heads=2,
            mlp_ratio=2,
            text_layers=1,
            graph_layers=2,
            max_instruction_len=32,
            rgb_channels=(8, 16),
            depth_channels=(4, 8),
            kernel_sizes=(3, 3),
            strides=(2, 2),
            max_nodes=12,
        )


@struct.dataclass
class Instruction:
    """An encoded instruction, computed once per episode by `encode_instruction`."""

    feats: jax.Array  # [L, hidden] f32, zero at padding
    mask: jax.Array  # [L] bool, True at real tokens


@struct.dataclass
class Memory:
    """The encoded panoramas of an episode's D decisions (static D), which the map's `source`
    field indexes: a visited node reads `pano[source]`, a ghost a column of `angular[source]`.
    Rows of decisions not taken yet are ignored (no map node refers to them)."""

    pano: jax.Array  # [D, hidden] f32, each decision's `encode_panorama` pano
    angular: jax.Array  # [D, A, hidden] f32, each decision's angular column features
    yaw: jax.Array  # [D] f32, the agent's yaw at each decision

    @classmethod
    def empty(cls, config: ETPConfig, max_decisions: int, columns: int) -> Memory:
        """Zeros for `max_decisions` decisions of `columns` (A) panorama columns."""
        d, h = max_decisions, config.hidden
        return cls(pano=jnp.zeros((d, h), jnp.float32),
                   angular=jnp.zeros((d, columns, h), jnp.float32),
                   yaw=jnp.zeros((d,), jnp.float32))

    def write(self, d: jax.Array, pano: jax.Array, angular: jax.Array,
              yaw: jax.Array) -> Memory:
        """Row `d` set to one decision's pano [hidden], angular [A, hidden] and yaw []."""
        return Memory(pano=self.pano.at[d].set(pano), angular=self.angular.at[d].set(angular),
                      yaw=self.yaw.at[d].set(yaw))


def column_headings(columns_per_view: int) -> np.ndarray:
    """[4 * columns_per_view] f32 headings (rad, relative to the agent's yaw) of the `angular`
    panorama columns, in their order (see the module docstring): increasing, in (-pi/4, 7pi/4).
    """
    w = columns_per_view
    c = w - 1 - np.arange(w)  # right image edge first
    within = np.arctan(1.0 - (2.0 * c + 1.0) / w)  # [w] left of the view's heading
    views = np.arange(NUM_VIEWS)[:, None] * (np.pi / 2)
    return (views + within[None]).reshape(-1).astype(np.float32)


def _wrap(a: jax.Array) -> jax.Array:
    """Angles into (-pi, pi]."""
    return jnp.arctan2(jnp.sin(a), jnp.cos(a))


# MODULES


class Attention(nn.Module):
    """Multi-head scaled dot-product attention of queries `x` on keys/values `ctx`."""

    dim: int
    heads: int

    @nn.compact
    def __call__(self, x: jax.Array, ctx: jax.Array, mask: jax.Array) -> jax.Array:
        """x [Q, dim], ctx [K, dim], mask [K] bool (True: may be attended) -> [Q, dim].

        A query with every key masked gets the mean of the values (finite).
        """
        h, dh = self.heads, self.dim // self.heads
        q = nn.Dense(self.dim, name="q")(x).reshape(*x.shape[:-1], h, dh)  # [Q, h, dh]
        k = nn.Dense(self.dim, name="k")(ctx).reshape(*ctx.shape[:-1], h, dh)  # [K, h, dh]
        v = nn.Dense(self.dim, name="v")(ctx).reshape(*ctx.shape[:-1], h, dh)
        scores = jnp.einsum("qhd,khd->hqk", q, k) / math.sqrt(dh)  # [h, Q, K]
        scores = jnp.where(mask[None, None, :], scores, MASKED)
        out = jnp.einsum("hqk,khd->qhd", jax.nn.softmax(scores, axis=-1), v)
        return nn.Dense(self.dim, name="out")(out.reshape(*x.shape[:-1], self.dim))


class Block(nn.Module):
    """A pre-LayerNorm transformer layer: self-attention, optional cross-attention, MLP."""

    dim: int
    heads: int
    mlp_dim: int
    cross: bool

    @nn.compact
    def __call__(
        self,
        x: jax.Array,  # [Q, dim]
        mask: jax.Array,  # [Q] bool, the tokens that may be attended
        text: jax.Array | None = None,  # [L, dim], for cross-attention
        text_mask: jax.Array | None = None,  # [L] bool
    ) -> jax.Array:
        y = nn.LayerNorm(name="ln_self")(x)
        x = x + Attention(self.dim, self.heads, name="self_attn")(y, y, mask)
        if self.cross:
            y = nn.LayerNorm(name="ln_cross")(x)
            x = x + Attention(self.dim, self.heads, name="cross_attn")(y, text, text_mask)
        y = nn.LayerNorm(name="ln_mlp")(x)
        y = nn.Dense(self.dim, name="mlp_out")(nn.gelu(nn.Dense(self.mlp_dim, name="mlp_in")(y)))
        return x + y


class ETP(nn.Module):
    """The ETP network; use the pure functions below rather than this module directly."""

    config: ETPConfig

    def setup(self) -> None:
        c = self.config
        d, mlp = c.hidden, c.mlp_ratio * c.hidden
        # TEXT
        self.word_embedding = nn.Embed(
            c.vocab_size, c.embed_dim, embedding_init=nn.initializers.normal(1.0)
        )
        self.text_in = nn.Dense(d)
        self.text_position = nn.Embed(
            c.max_instruction_len, d, embedding_init=nn.initializers.normal(0.1)
        )
        self.text_blocks = [
            Block(d, c.heads, mlp, cross=False, name=f"text_{i}") for i in range(c.text_layers)
        ]
        self.text_norm = nn.LayerNorm()
        # PANORAMA
        self.rgb_cnn = ConvEncoder(c.rgb_channels, c.kernel_sizes, c.strides)
        self.depth_cnn = ConvEncoder(c.depth_channels, c.kernel_sizes, c.strides)
        self.column_proj = nn.Dense(d)
        # NODES
        self.visited_embedding = nn.Embed(2, d)
        self.current_embedding = nn.Embed(2, d)
        self.geometry_in = nn.Dense(d)
        self.geometry_out = nn.Dense(d)
        self.node_norm = nn.LayerNorm()
        self.stop_token = self.param("stop_token", nn.initializers.normal(1.0), (d,))
        self.graph_blocks = [
            Block(d, c.heads, mlp, cross=True, name=f"graph_{i}") for i in range(c.graph_layers)
        ]
        self.head_norm = nn.LayerNorm()
        self.head = nn.Dense(1)

    def encode_instruction(self, tokens: jax.Array) -> Instruction:  # tokens [L] i32
        c = self.config
        if tokens.ndim != 1 or tokens.shape[0] > c.max_instruction_len:
            raise ValueError(
                f"tokens must have shape [L] with L <= ETPConfig.max_instruction_len="
                f"{c.max_instruction_len}, got shape {tokens.shape}"
            )
        mask = tokens != PAD  # [L]
        x = self.text_in(self.word_embedding(tokens))  # [L, d]
        x = x + self.text_position(jnp.arange(tokens.shape[0]))
        for block in self.text_blocks:
            x = block(x, mask)
        return Instruction(feats=self.text_norm(x) * mask[:, None], mask=mask)

    def encode_panorama(self, rgb: jax.Array, depth: jax.Array) -> tuple[jax.Array, jax.Array]:
        """rgb [..., 4, H, W, 3] u8, depth [..., 4, H, W] -> pano [..., d], angular [..., A, d]."""
        if rgb.ndim < 4 or rgb.shape[-4] != NUM_VIEWS or rgb.shape[-1] != 3:
            raise ValueError(f"rgb must have shape [..., 4, H, W, 3], got {rgb.shape}")
        if depth.shape != rgb.shape[:-1]:
            raise ValueError(f"depth must have shape {rgb.shape[:-1]}, got {depth.shape}")
        h, w = rgb.shape[-3:-1]
        if w % self.config.total_stride:
            raise ValueError(
                f"the image width W={w} must be divisible by the total conv stride "
                f"{self.config.total_stride} (ETPConfig.strides={self.config.strides})"
            )
        batch = rgb.shape[:-4]
        x_rgb = rgb.reshape(-1, h, w, 3).astype(jnp.float32) / 255.0  # [B*4, H, W, 3]
        x_depth = jnp.clip(depth.reshape(-1, h, w, 1) / MAX_DEPTH, 0.0, 1.0)
        fmap = jnp.concatenate([self.rgb_cnn(x_rgb), self.depth_cnn(x_depth)], -1)
        cols = fmap.mean(axis=1)[:, ::-1]  # [B*4, w', C], right image edge first
        cols = cols.reshape(*batch, -1, cols.shape[-1])  # [..., A, C], views in env order
        angular = self.column_proj(cols)  # [..., A, d]
        return angular.mean(axis=-2), angular

    def node_features(
        self,
        memory: Memory,  # D decisions
        m: TopoMap,
        agent_pose: jax.Array,  # [3]
        graph_dist: jax.Array,  # [N]
    ) -> jax.Array:  # [N, d]
        n = m.max_nodes
        src = jnp.clip(m.source, 0, memory.pano.shape[0] - 1)  # [N]
        # A ghost looks up the column of its source panorama nearest its bearing.
        headings = jnp.asarray(column_headings(memory.angular.shape[-2] // NUM_VIEWS))  # [A]
        rel = m.angle - memory.yaw[src]  # [N]
        col = jnp.argmin(jnp.abs(_wrap(rel[:, None] - headings[None])), axis=-1)  # [N]
        visual = jnp.where(m.visited[:, None], memory.pano[src],
                           memory.angular[src, col])  # [N, d]

        dxy = m.pos - agent_pose[:2]  # [N, 2]
        dist = jnp.sqrt(jnp.sum(dxy**2, axis=-1))  # [N]
        bearing = jnp.arctan2(dxy[:, 1], dxy[:, 0]) - agent_pose[2]
        reachable = jnp.isfinite(graph_dist)
        gd = jnp.where(reachable, graph_dist, 0.0)
        geometry = jnp.stack(
            [jnp.log1p(dist), jnp.sin(bearing), jnp.cos(bearing), jnp.log1p(gd),
             reachable.astype(jnp.float32)],
            axis=-1,
        )  # [N, 5]
        geometry = self.geometry_out(nn.gelu(self.geometry_in(geometry)))  # [N, d]

        is_current = jnp.arange(n) == m.current
        x = (
            visual
            + self.visited_embedding(m.visited.astype(jnp.int32))
            + self.current_embedding(is_current.astype(jnp.int32))
            + geometry
        )
        return jnp.where(m.valid[:, None], self.node_norm(x), 0.0)

    def logits(
        self,
        instruction: Instruction,
        memory: Memory,
        m: TopoMap,
        agent_pose: jax.Array,
        graph_dist: jax.Array,
    ) -> jax.Array:  # [N + 1]
        if m.pos.shape != (self.config.max_nodes, 2):
            raise ValueError(
                f"map.pos must have shape [max_nodes={self.config.max_nodes}, 2] (one "
                f"unbatched map), got {m.pos.shape}"
            )
        nodes = self.node_features(memory, m, agent_pose, graph_dist)
        x = jnp.concatenate([self.stop_token[None], nodes], axis=0)  # [N + 1, d]
        mask = jnp.concatenate([jnp.ones((1,), bool), m.valid])  # [N + 1]
        for block in self.graph_blocks:
            x = block(x, mask, instruction.feats, instruction.mask)
        scores = self.head(self.head_norm(x))[:, 0]  # [N + 1]
        return jnp.where(choosable(m), scores, MASKED)

    def __call__(
        self,
        tokens: jax.Array,
        rgb: jax.Array,
        depth: jax.Array,
        decision_yaw: jax.Array,
        m: TopoMap,
        agent_pose: jax.Array,
    ) -> jax.Array:
        instruction = self.encode_instruction(tokens)
        pano, angular = self.encode_panorama(rgb, depth)  # [D, d], [D, A, d]
        memory = Memory(pano=pano, angular=angular, yaw=decision_yaw)
        return self.logits(instruction, memory, m, agent_pose, current_graph_dist(m))


# PURE API


def choosable(m: TopoMap) -> jax.Array:
    """[N + 1] bool, the entries of `logits` that may be chosen: STOP and the ghost nodes."""
    return jnp.concatenate([jnp.ones(m.valid.shape[:-1] + (1,), bool), topo_map.ghost_mask(m)], -1)


def current_graph_dist(m: TopoMap, dist: jax.Array | None = None) -> jax.Array:
    """[N] f32 shortest-path length from the current node to each node (+inf: unreachable,
    or every node while there is no current node); `dist` [N, N]: `topo_map.shortest_paths`'
    distances of `m` where the caller has them already."""
    if dist is None:
        dist, _ = topo_map.shortest_paths(m)
    return jnp.where(m.current >= 0, dist[jnp.maximum(m.current, 0)], jnp.inf)


def init(
    config: ETPConfig,
    key: jax.Array,
    obs_shape: tuple[int, int] = (64, 64),
    max_decisions: int = 8,
) -> Params:
    """Initial parameters for panoramas of `obs_shape` (H, W) per view.

    No parameter depends on `obs_shape` or `max_decisions` (D); they only set the example
    inputs, and W must be divisible by the config's total conv stride.

    Returns:
      The parameter pytree (flax's "params" collection).
    """
    h, w = (int(s) for s in obs_shape)
    if w % config.total_stride:
        raise ValueError(
            f"obs_shape width W={w} must be divisible by the total conv stride "
            f"{config.total_stride} (ETPConfig.strides={config.strides})"
        )
    if not isinstance(max_decisions, int) or max_decisions < 1:
        raise ValueError(f"max_decisions must be a positive int, got {max_decisions!r}")
    return _init(config, (h, w), max_decisions, key)


@functools.partial(jax.jit, static_argnums=(0, 1, 2))
def _init(
    config: ETPConfig, obs_shape: tuple[int, int], max_decisions: int, key: jax.Array
) -> Params:
    # Jitted once per sizes: one XLA program compiles faster than eager initialisers.
    d = max_decisions
    rgb = jnp.zeros((d, NUM_VIEWS, *obs_shape, 3), jnp.uint8)
    depth = jnp.zeros((d, NUM_VIEWS, *obs_shape), jnp.float32)
    m = topo_map.empty(config.max_nodes)
    tokens = jnp.ones((4,), jnp.int32)
    variables = ETP(config).init(key, tokens, rgb, depth, jnp.zeros((d,)), m, jnp.zeros((3,)))
    return variables["params"]


def encode_instruction(params: Params, config: ETPConfig, tokens: jax.Array) -> Instruction:
    """Encode an instruction once per episode.

    Args:
      params: from `init`.
      config: the config `params` were made with.
      tokens: [L] int32 token ids (PAD = 0 anywhere is ignored; L <= max_instruction_len).

    Returns:
      Per-token features [L, hidden] (zero at PAD) and the mask of real tokens [L].
    """
    return ETP(config).apply({"params": params}, tokens, method=ETP.encode_instruction)


def encode_panorama(
    params: Params, config: ETPConfig, rgb: jax.Array, depth: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """Encode one decision's panorama (leading axes allowed, e.g. [D, 4, H, W, 3]).

    Args:
      params: from `init`.
      config: the config `params` were made with.
      rgb: [4, H, W, 3] uint8, the env's views (front, left, back, right).
      depth: [4, H, W] f32 metres.

    Returns:
      pano: [hidden] f32, the mean of the columns.
      angular: [A, hidden] f32 column features around the circle, A = 4 * W / total_stride,
        in the order of `column_headings` (see the module docstring).
    """
    return ETP(config).apply({"params": params}, rgb, depth, method=ETP.encode_panorama)


def node_features(
    params: Params,
    config: ETPConfig,
    memory: Memory,
    m: TopoMap,
    agent_pose: jax.Array,
    graph_dist: jax.Array,
) -> jax.Array:
    """The node tokens [N, hidden] the graph transformer reads (zero at free slots).

    Visited node: `memory.pano[source]`; ghost: `memory.angular[source, j]` with j the column
    whose heading (`column_headings` + memory.yaw[source]) is nearest the ghost's `angle`; plus
    learned embeddings of the visited and is-current flags and of the geometry (distance and
    sin/cos of the bearing relative to the agent's pose, graph distance from the current node
    and whether it is reachable). Sources outside [0, D) are clipped. Arguments as in `logits`.
    """
    return ETP(config).apply(
        {"params": params}, memory, m, agent_pose, graph_dist, method=ETP.node_features
    )


def logits(
    params: Params,
    config: ETPConfig,
    instruction: Instruction,
    memory: Memory,
    m: TopoMap,
    agent_pose: jax.Array,
    graph_dist: jax.Array,
) -> jax.Array:
    """Scores of STOP and of each node slot at one decision.

    Args:
      params: from `init`.
      config: the config `params` were made with.
      instruction: from `encode_instruction`.
      memory: the encoded panoramas and yaws of the episode's D decisions (`Memory`; rows
        never referenced by the map's `source` are ignored).
      m: the map (`config.max_nodes` slots, unbatched).
      agent_pose: [3] f32 (x, y, yaw) now.
      graph_dist: [N] f32 shortest-path length from the current node (`current_graph_dist`).

    Returns:
      [N + 1] f32: entry 0 = STOP, entry i + 1 = node slot i; entries that are not STOP or a
      ghost (`choosable`) are MASKED (-1e9).
    """
    return ETP(config).apply(
        {"params": params}, instruction, memory, m, agent_pose, graph_dist, method=ETP.logits
    )


def apply(
    params: Params,
    config: ETPConfig,
    tokens: jax.Array,
    rgb: jax.Array,
    depth: jax.Array,
    decision_yaw: jax.Array,
    m: TopoMap,
    agent_pose: jax.Array,
) -> jax.Array:
    """The whole policy from tokens and observations, for one-off calls and training.

    Args:
      tokens: [L] int32.
      rgb: [D, 4, H, W, 3] uint8, the panorama of every decision so far (D static; rows never
        referenced by the map are ignored).
      depth: [D, 4, H, W] f32 metres.
      decision_yaw: [D] f32.
      m, agent_pose: as in `logits`; the graph distances come from `current_graph_dist(m)`.

    Returns:
      [N + 1] f32 logits, as `logits`.
    """
    return ETP(config).apply({"params": params}, tokens, rgb, depth, decision_yaw, m, agent_pose)


def num_params(params: Params) -> int:
    """The number of scalars in `params`."""
    return sum(int(x.size) for x in jax.tree_util.tree_leaves(params))
