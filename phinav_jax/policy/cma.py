"""The Cross-Modal Attention (CMA) agent of VLN-CE (Krantz et al. 2020, "Beyond the Nav-Graph"),
with its progress monitor (CMA-PM), in flax linen behind a pure functional API.

Everything here is for ONE step of ONE episode (no batch axis): callers `jax.vmap` over episodes
and `jax.lax.scan` over time. Unlike VLN-CE, the RGB and depth encoders are small CNNs trained
from scratch rather than pretrained ResNets; their spatial maps are kept for attention.

Precision: `CMAConfig.dtype = "bfloat16"` computes the convolutions, the dense layers and the GRUs
in bfloat16 (flax's `dtype=`) with float32 parameters (`param_dtype`), the attention softmax, the
recurrent states and the heads' outputs in float32; the instruction LSTM (once per episode) stays
float32. The default "float32" is the float32 network.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
from flax import struct

NUM_ACTIONS = 4  # STOP, FORWARD, TURN_LEFT, TURN_RIGHT, as in `phinav_jax.sim.env`
START_ACTION = NUM_ACTIONS  # the previous-action index at an episode's first step
PAD = 0  # token id of padding (`phinav_jax.data.vocab.Vocab.PAD`)
MAX_DEPTH = 10.0  # metres; depth is divided by this
# `CMAConfig.dtype` -> flax's `dtype=`: None for float32 (flax's default, the inputs' and
# parameters' dtype, so float64 under jax_enable_x64 stays float64, as the gradient checks need)
COMPUTE_DTYPES = {"float32": None, "bfloat16": jnp.bfloat16}

Params = Any  # a pytree of arrays, `init`'s result


@dataclasses.dataclass(frozen=True)
class CMAConfig:
    """Sizes of the CMA policy; defaults follow VLN-CE's `cma_policy.py` where it has them.

    Frozen and hashable, so it can be a static argument of `jax.jit`.
    """

    vocab_size: int = 2504  # R2R's vocabulary in VLN-CE
    embed_dim: int = 50
    instruction_hidden: int = 128  # per LSTM direction; the features are twice this
    rgb_channels: tuple[int, ...] = (32, 64, 64)
    depth_channels: tuple[int, ...] = (16, 32, 32)
    kernel_sizes: tuple[int, ...] = (8, 4, 3)
    strides: tuple[int, ...] = (4, 2, 1)
    rgb_dim: int = 256  # RGB_ENCODER.output_size: GRU-1 input and attended-RGB value size
    depth_dim: int = 128  # DEPTH_ENCODER.output_size, the same for depth
    action_embed_dim: int = 32
    hidden_size: int = 512  # both GRUs; attention keys and queries are half of it
    use_progress_monitor: bool = False  # read by the trainer only; the head is always computed
    dtype: str = "float32"  # compute dtype of convs, dense layers, GRUs: float32 | bfloat16

    def __post_init__(self) -> None:
        if self.dtype not in COMPUTE_DTYPES:
            raise ValueError(f"policy.dtype={self.dtype!r}: expected one of "
                             f"{', '.join(COMPUTE_DTYPES)}")

    @property
    def instruction_dim(self) -> int:
        return 2 * self.instruction_hidden

    @property
    def compute_dtype(self) -> jnp.dtype | None:
        return COMPUTE_DTYPES[self.dtype]

    @classmethod
    def tiny(cls, vocab_size: int = 50) -> CMAConfig:
        """A preset small enough for CPU tests."""
        return cls(
            vocab_size=vocab_size,
            embed_dim=16,
            instruction_hidden=16,
            rgb_channels=(8, 16, 16),
            depth_channels=(4, 8, 8),
            rgb_dim=32,
            depth_dim=16,
            action_embed_dim=8,
            hidden_size=32,
        )


@struct.dataclass
class Carry:
    """Recurrent state of one episode between steps."""

    h1: jax.Array  # [hidden_size] f32, GRU 1 (state encoder)
    h2: jax.Array  # [hidden_size] f32, GRU 2
    prev_action: jax.Array  # [] int32, the action executed last; START_ACTION at reset


@struct.dataclass
class Instruction:
    """An encoded instruction, computed once per episode by `encode_instruction`."""

    features: jax.Array  # [L, 2 * instruction_hidden] f32, zero at padding
    mask: jax.Array  # [L] bool, True at real tokens
    keys: jax.Array  # [L, hidden_size // 2] the attention's text keys (compute dtype)


@struct.dataclass
class Observation:
    """Everything of a step that reads the frame only (`observe`): the input of the recurrent
    half of a step (`think`). d = hidden_size // 2; arrays in the compute dtype."""

    rgb_in: jax.Array  # [rgb_dim] GRU 1's RGB input (the RGB map's mean cell, projected)
    depth_in: jax.Array  # [depth_dim] GRU 1's depth input (the flat depth map, projected)
    rgb_keys: jax.Array  # [N_rgb, d] the RGB cells' attention keys
    rgb_values: jax.Array  # [N_rgb, rgb_dim] and values
    depth_keys: jax.Array  # [N_depth, d] the depth cells' attention keys
    depth_values: jax.Array  # [N_depth, depth_dim] and values


# MODULES


def _conv_kernel_init(
    key: jax.Array, shape: tuple[int, ...], dtype: Any = jnp.float32
) -> jax.Array:
    """flax's default `lecun_normal`, drawn as a 2-D [k*k*C_in, C_out] matrix and reshaped.

    The same values as drawing the 4-D kernel directly; XLA on CPU compiles this several times
    faster.
    """
    flat = nn.initializers.lecun_normal()(key, (math.prod(shape[:-1]), shape[-1]), dtype)
    return flat.reshape(shape)


class ConvEncoder(nn.Module):
    """Conv + ReLU layers with SAME padding, so any image size gives a (small) spatial map."""

    channels: tuple[int, ...]
    kernel_sizes: tuple[int, ...]
    strides: tuple[int, ...]
    dtype: Any = None  # compute dtype (None: flax's default; parameters stay float32)

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:  # [H, W, C] -> [h', w', channels[-1]]
        for c, k, s in zip(self.channels, self.kernel_sizes, self.strides):
            x = nn.relu(nn.Conv(c, (k, k), (s, s), "SAME", kernel_init=_conv_kernel_init,
                                dtype=self.dtype)(x))
        return x


def _wide(x: jax.Array) -> jax.Array:
    """`x` in float32 where it was computed in a narrower float (bfloat16); else as it is."""
    return x.astype(jnp.float32) if jnp.finfo(x.dtype).bits < 32 else x


def _attend(q: jax.Array, k: jax.Array, v: jax.Array, mask: jax.Array | None = None) -> jax.Array:
    """Scaled dot-product attention of one query.

    Args:
      q: [D] query.
      k: [N, D] keys.
      v: [N, E] values.
      mask: [N] bool, True where a key may be attended; None for all.

    Returns:
      [E] the attention-weighted values. With every key masked, the mean of `v`.
    """
    logits = _wide(k @ q) / math.sqrt(q.shape[-1])  # [N]
    if mask is not None:
        logits = jnp.where(mask, logits, -1e9)
    return jax.nn.softmax(logits).astype(v.dtype) @ v


class CrossModalAttention(nn.Module):
    """State -> text, then attended text -> RGB cells and -> depth cells (VLN-CE's `_attn`).

    Only the queries depend on the recurrent state: the text's keys are computed once per
    episode (`text_keys`, from `CMA.encode_instruction`) and the cells' keys and values once
    per frame (`cell_keys_values`, from `CMA.observe`), so a training replay computes them for
    all B x T frames in one batched call outside its recurrent scan (at L = 200 tokens the text
    keys alone were a third of an update's matrix-product FLOPs when computed at every step)."""

    hidden_size: int
    rgb_dim: int
    depth_dim: int
    dtype: Any = None

    def setup(self) -> None:
        d = self.hidden_size // 2
        self.state_q = nn.Dense(d, dtype=self.dtype)
        self.text_k = nn.Dense(d, dtype=self.dtype)
        self.text_q = nn.Dense(d, dtype=self.dtype)
        self.rgb_kv = nn.Dense(d + self.rgb_dim, dtype=self.dtype)
        self.depth_kv = nn.Dense(d + self.depth_dim, dtype=self.dtype)

    def text_keys(self, features: jax.Array) -> jax.Array:  # [L, 2 * hid] -> [L, d]
        return self.text_k(features)

    def cell_keys_values(self, rgb_map: jax.Array, depth_map: jax.Array):
        """Keys [N, d] and values [N, rgb_dim | depth_dim] of the flat RGB cells `rgb_map`
        [N_rgb, C_rgb] and depth cells `depth_map` [N_depth, C_depth]: (rk, rv, dk, dv)."""
        d = self.hidden_size // 2
        rgb_kv = self.rgb_kv(rgb_map)  # [N_rgb, d + rgb_dim]
        depth_kv = self.depth_kv(depth_map)  # [N_depth, d + depth_dim]
        return rgb_kv[:, :d], rgb_kv[:, d:], depth_kv[:, :d], depth_kv[:, d:]

    def __call__(
        self, h1: jax.Array, text: Instruction, frame: Observation
    ) -> tuple[jax.Array, jax.Array, jax.Array]:
        """Attend from GRU 1's state `h1` [hidden_size].

        Returns:
          Attended text [2 * instruction_hidden], RGB [rgb_dim] and depth [depth_dim].
        """
        state_q = self.state_q(h1)  # [d]
        attended_text = _attend(state_q, text.keys, text.features, text.mask)  # [2 * hid]
        text_q = self.text_q(attended_text)  # [d]
        attended_rgb = _attend(text_q, frame.rgb_keys, frame.rgb_values)  # [rgb_dim]
        attended_depth = _attend(text_q, frame.depth_keys, frame.depth_values)  # [depth_dim]
        return attended_text, attended_rgb, attended_depth


class CMA(nn.Module):
    """The CMA network; use the pure functions below rather than this module directly."""

    config: CMAConfig

    def setup(self) -> None:
        c = self.config
        dt = c.compute_dtype
        # N(0, 1) as torch's nn.Embedding (VLN-CE without GloVe); flax's default std of
        # 1/sqrt(embed_dim) leaves the text features too alike to learn from quickly.
        self.embedding = nn.Embed(
            c.vocab_size, c.embed_dim, embedding_init=nn.initializers.normal(1.0)
        )
        self.instruction_lstm = nn.Bidirectional(
            nn.RNN(nn.OptimizedLSTMCell(c.instruction_hidden)),
            nn.RNN(nn.OptimizedLSTMCell(c.instruction_hidden), reverse=True, keep_order=True),
        )
        self.rgb_cnn = ConvEncoder(c.rgb_channels, c.kernel_sizes, c.strides, dt)
        self.depth_cnn = ConvEncoder(c.depth_channels, c.kernel_sizes, c.strides, dt)
        self.rgb_linear = nn.Dense(c.rgb_dim, dtype=dt)
        self.depth_linear = nn.Dense(c.depth_dim, dtype=dt)
        self.prev_action_embedding = nn.Embed(NUM_ACTIONS + 1, c.action_embed_dim)
        self.gru1 = nn.GRUCell(c.hidden_size, dtype=dt)
        self.attention = CrossModalAttention(c.hidden_size, c.rgb_dim, c.depth_dim, dt)
        self.compress = nn.Dense(c.hidden_size, dtype=dt)
        self.gru2 = nn.GRUCell(c.hidden_size, dtype=dt)
        self.action_head = nn.Dense(NUM_ACTIONS, dtype=dt)
        self.progress_head = nn.Dense(1, dtype=dt)

    def encode_instruction(self, tokens: jax.Array) -> Instruction:  # tokens [L] int32
        mask = tokens != PAD  # [L]
        x = self.embedding(tokens) * mask[:, None]  # [L, embed_dim]
        # The RNN wants a batch axis; `seq_lengths` makes the backward LSTM start at the last
        # real token, so trailing PAD changes nothing.
        length = jnp.sum(mask, dtype=jnp.int32)
        features = self.instruction_lstm(x[None], seq_lengths=length[None])[0]  # [L, 2 * hid]
        features = features * mask[:, None]
        return Instruction(features=features, mask=mask,
                           keys=self.attention.text_keys(features))

    def observe(self, obs: dict[str, jax.Array]) -> Observation:
        """The half of a step that reads only the frame (the CNNs, GRU 1's visual inputs, the
        cells' attention keys and values), so a caller may apply it to every frame of an
        episode at once, outside the recurrent scan."""
        rgb = obs["rgb"].astype(jnp.float32) / 255.0  # [H, W, 3]
        depth = jnp.clip(obs["depth"] / MAX_DEPTH, 0.0, 1.0)[..., None]  # [H, W, 1]
        rgb_map = self.rgb_cnn(rgb)  # [h', w', C_rgb]
        depth_map = self.depth_cnn(depth)  # [h', w', C_depth]
        rgb_cells = rgb_map.reshape(-1, rgb_map.shape[-1])  # [N_rgb, C_rgb]
        depth_cells = depth_map.reshape(-1, depth_map.shape[-1])  # [N_depth, C_depth]
        rk, rv, dk, dv = self.attention.cell_keys_values(rgb_cells, depth_cells)
        return Observation(
            rgb_in=nn.relu(self.rgb_linear(rgb_cells.mean(axis=0))),  # [rgb_dim]
            depth_in=nn.relu(self.depth_linear(depth_cells.reshape(-1))),  # [depth_dim]
            rgb_keys=rk, rgb_values=rv, depth_keys=dk, depth_values=dv)

    def think(
        self, features: Observation, instruction: Instruction, carry: Carry
    ) -> tuple[jax.Array, Carry, dict[str, jax.Array]]:
        """The recurrent half of a step, on `observe`'s features."""
        prev_action = self.prev_action_embedding(carry.prev_action)  # [action_embed_dim]

        # STATE ENCODER (GRU 1)
        gru1_in = jnp.concatenate([features.rgb_in, features.depth_in, prev_action])
        h1, _ = self.gru1(carry.h1, gru1_in)
        h1 = h1.astype(carry.h1.dtype)  # the carry's dtype

        # CROSS-MODAL ATTENTION
        text, rgb_att, depth_att = self.attention(h1, instruction, features)

        # GRU 2 AND HEADS
        x = jnp.concatenate([h1, text, rgb_att, depth_att, prev_action])
        h2, _ = self.gru2(carry.h2, nn.relu(self.compress(x)))
        h2 = h2.astype(carry.h2.dtype)
        logits = _wide(self.action_head(h2))  # [NUM_ACTIONS]
        progress = jnp.tanh(_wide(self.progress_head(h2)))[0]  # []
        return logits, carry.replace(h1=h1, h2=h2), {"progress": progress}

    def step(
        self, obs: dict[str, jax.Array], instruction: Instruction, carry: Carry
    ) -> tuple[jax.Array, Carry, dict[str, jax.Array]]:
        return self.think(self.observe(obs), instruction, carry)

    def __call__(
        self, obs: dict[str, jax.Array], tokens: jax.Array, carry: Carry
    ) -> tuple[jax.Array, Carry, dict[str, jax.Array]]:
        return self.step(obs, self.encode_instruction(tokens), carry)


# PURE API


def init(config: CMAConfig, key: jax.Array, obs_shape: tuple[int, int] = (64, 64)) -> Params:
    """Initial parameters for images of `obs_shape` (H, W); the depth dense layer depends on it.

    Args:
      config: the network sizes.
      key: PRNG key.
      obs_shape: (H, W) of the RGB and depth images the policy will see.

    Returns:
      The parameter pytree (flax's "params" collection).
    """
    return _init(config, tuple(obs_shape), key)


@functools.partial(jax.jit, static_argnums=(0, 1))
def _init(config: CMAConfig, obs_shape: tuple[int, int], key: jax.Array) -> Params:
    # Jitted once per (config, shape): one XLA program compiles faster than dispatching every
    # initializer eagerly, and a second call with the same sizes reuses it.
    obs = {
        "rgb": jnp.zeros((*obs_shape, 3), jnp.uint8),
        "depth": jnp.zeros(obs_shape, jnp.float32),
    }
    tokens = jnp.ones((4,), jnp.int32)
    return CMA(config).init(key, obs, tokens, initial_carry(config))["params"]


def initial_carry(config: CMAConfig) -> Carry:
    """The carry at an episode's start: zero GRU states and the "start" previous action."""
    return Carry(
        h1=jnp.zeros((config.hidden_size,), jnp.float32),
        h2=jnp.zeros((config.hidden_size,), jnp.float32),
        prev_action=jnp.asarray(START_ACTION, jnp.int32),
    )


def reset_carry(carry: Carry, done: jax.Array) -> Carry:
    """Reset the carry where `done`, for auto-reset rollouts.

    Works unbatched (`done` []) and on a batch of carries (`done` [B], fields [B, ...]).

    Args:
      carry: the carry after a step.
      done: bool, True where the episode ended and the next step starts a new one.

    Returns:
      The carry with zero GRU states and prev_action = START_ACTION where `done`.
    """
    done = jnp.asarray(done, bool)
    keep = 1.0 - done[..., None].astype(jnp.float32)  # [..., 1]
    return carry.replace(
        h1=carry.h1 * keep,
        h2=carry.h2 * keep,
        prev_action=jnp.where(done, START_ACTION, carry.prev_action).astype(jnp.int32),
    )


def encode_instruction(params: Params, config: CMAConfig, tokens: jax.Array) -> Instruction:
    """Encode an instruction once per episode.

    Args:
      params: from `init`.
      config: the config `params` were made with.
      tokens: [L] int32 token ids, real tokens first then PAD (0) to the end.

    Returns:
      The per-token bidirectional-LSTM features, the mask of real tokens and the attention's
      text keys.
    """
    return CMA(config).apply({"params": params}, tokens, method=CMA.encode_instruction)


def step(
    params: Params,
    config: CMAConfig,
    obs: dict[str, jax.Array],
    instruction: Instruction,
    carry: Carry,
) -> tuple[jax.Array, Carry, dict[str, jax.Array]]:
    """One step of the policy.

    The returned carry keeps the input's `prev_action`: step does not know which action will be
    executed (sampled, argmax or the expert's), so the caller sets it,
    `carry = carry.replace(prev_action=a)`, before the next step.

    Args:
      params: from `init`.
      config: the config `params` were made with.
      obs: {"rgb": [H, W, 3] uint8, "depth": [H, W] f32 metres}; other keys are ignored.
      instruction: from `encode_instruction`.
      carry: from `initial_carry` or the previous step.

    Returns:
      logits: [NUM_ACTIONS] f32 over (STOP, FORWARD, TURN_LEFT, TURN_RIGHT).
      carry: the new GRU states, `prev_action` unchanged.
      aux: {"progress": [] f32 in [-1, 1]}, the progress monitor's estimate.
    """
    return CMA(config).apply({"params": params}, obs, instruction, carry, method=CMA.step)


def observe(params: Params, config: CMAConfig, obs: dict[str, jax.Array]) -> Observation:
    """The CNN half of `step`: `step(p, c, obs, i, k) == think(p, c, observe(p, c, obs), i, k)`.

    Args:
      params: from `init`.
      config: the config `params` were made with.
      obs: {"rgb": [H, W, 3] uint8, "depth": [H, W] f32 metres}; other keys are ignored.

    Returns:
      GRU 1's RGB and depth inputs and the cells' attention keys and values (`Observation`).
    """
    return CMA(config).apply({"params": params}, obs, method=CMA.observe)


def think(
    params: Params,
    config: CMAConfig,
    features: Observation,
    instruction: Instruction,
    carry: Carry,
) -> tuple[jax.Array, Carry, dict[str, jax.Array]]:
    """The recurrent half of `step` on `observe`'s features; returns as `step` does."""
    return CMA(config).apply({"params": params}, features, instruction, carry, method=CMA.think)


def apply(
    params: Params,
    config: CMAConfig,
    obs: dict[str, jax.Array],
    tokens: jax.Array,
    carry: Carry,
) -> tuple[jax.Array, Carry]:
    """`encode_instruction` then `step`, for one-off calls.

    Returns:
      logits [NUM_ACTIONS] and the new carry (see `step`).
    """
    logits, carry, _ = step(params, config, obs, encode_instruction(params, config, tokens), carry)
    return logits, carry


def num_params(params: Params) -> int:
    """The number of scalars in `params`."""
    return sum(int(x.size) for x in jax.tree_util.tree_leaves(params))
