"""NavCLIP: the frame encoder f and the text encoder g of TIAW (paper Sec. 3.4, Eqs. 2-4).

The paper scores a hindsight pair with a pretrained CLIP; no CLIP weights can be downloaded here,
so this is a small dual encoder trained in-project, contrastively, on the dataset's own frames:

* frame <-> landmark phrase: frames rendered along the train split's ground-truth paths, each
  paired with a landmark phrase ("armchair", "orange armchair") that is truly in view (from the
  semantic and instance pixels); InfoNCE with in-batch negatives, where a phrase that is also
  visible in another frame of the batch is not a negative of that frame (multi-positive);
* trajectory <-> instruction: the mean frame embedding of a path against the embedding of one of
  its instructions (the S_coarse of Eq. 2), InfoNCE over the paths of the batch.

One text encoder serves both short landmark phrases and whole instructions. The flax modules sit
behind a pure functional API in the style of `phinav_jax.policy.cma`: a frozen (hashable, static
for `jax.jit`) config, `init(config, key, obs_shape) -> params` and pure apply functions;
`embed_frames` and `embed_text` return L2-normalised embeddings for any leading axes, so their
cosine similarities are dot products (`phinav_jax.scoring.tiaw` normalises again; harmless).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from pathlib import Path
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax

from phinav_jax.data.dataset import SplitData, group_paths
from phinav_jax.data.r2r_format import DatasetError, episodes_file, gt_file, per_action_locations
from phinav_jax.data.vocab import Vocab
from phinav_jax.scenes.catalogue import CATEGORIES, COLOURS, SEMANTIC_CLASSES, SEMANTIC_ID
from phinav_jax.serialization import (
    config_from_json,
    config_to_json,
    load_model,
    save_model,
)
from phinav_jax.sim.env import TURN_LEFT, TURN_RIGHT, EnvConfig, NavEnv
from phinav_jax.optim import log_row, warmup_cosine_adamw

PAD = 0  # token id of padding (`phinav_jax.data.vocab.Vocab.PAD`)
PARAMS_FILE = "navclip.msgpack"
CONFIG_FILE = "navclip_config.json"
COLOUR_WORDS: tuple[str, ...] = tuple(COLOURS)  # colour index -> word
PHRASE_LEN = 4  # tokens of a landmark phrase ("washing machine": 2, with a colour word: 3)

Params = Any  # a pytree of arrays, `init`'s result


class NavCLIPFileError(ValueError):
    """A saved NavCLIP model is malformed or does not match its config's architecture."""


@dataclasses.dataclass(frozen=True)
class NavCLIPConfig:
    """Sizes of the dual encoder. Frozen and hashable, so it can be a static argument of `jit`.

    The frame encoder is a CNN (3x3 kernels, SAME padding) pooled by mean and max over its cells,
    so its parameters do not depend on the image size.
    """

    vocab_size: int
    embed_dim: int = 64  # D, the joint embedding space
    word_dim: int = 64
    channels: tuple[int, ...] = (16, 32, 64)
    strides: tuple[int, ...] = (2, 2, 2)
    kernel_size: int = 3
    frame_hidden: int = 128  # the MLP after the CNN's pooling
    text_hidden: int = 128  # the per-token MLP and the MLP after pooling
    init_temperature: float = 0.07  # CLIP's initial softmax temperature
    max_logit_scale: float = 100.0  # CLIP's clamp of 1 / temperature

    def __post_init__(self):
        if self.vocab_size < 2:
            raise ValueError(f"NavCLIPConfig.vocab_size must be >= 2, got {self.vocab_size}")
        if len(self.channels) != len(self.strides) or not self.channels:
            raise ValueError(f"NavCLIPConfig.channels {self.channels} and strides {self.strides} "
                             "must be non-empty and of the same length")

    @classmethod
    def tiny(cls, vocab_size: int) -> NavCLIPConfig:
        """A preset small enough for CPU tests."""
        return cls(vocab_size=vocab_size, embed_dim=16, word_dim=16, channels=(8, 16, 16),
                   frame_hidden=32, text_hidden=32)

    def to_json(self) -> dict[str, Any]:
        return config_to_json(self)

    @classmethod
    def from_json(cls, d: Any) -> NavCLIPConfig:
        """Inverse of `to_json`; raises NavCLIPFileError naming an unknown, missing or bad field."""
        return config_from_json(cls, d, NavCLIPFileError)


# MODULES


def conv_kernel_init(
    key: jax.Array, shape: tuple[int, ...], dtype: Any = jnp.float32
) -> jax.Array:
    """`lecun_normal` drawn as a 2-D matrix and reshaped (compiles faster on CPU; see cma.py)."""
    flat = nn.initializers.lecun_normal()(key, (math.prod(shape[:-1]), shape[-1]), dtype)
    return flat.reshape(shape)


class FrameEncoder(nn.Module):
    """f: an RGB frame to an (unnormalised) embedding."""

    config: NavCLIPConfig

    @nn.compact
    def __call__(self, rgb: jax.Array) -> jax.Array:  # [B, H, W, 3] uint8 -> [B, D]
        c = self.config
        x = rgb.astype(jnp.float32) / 255.0 - 0.5  # [B, H, W, 3]
        k = (c.kernel_size, c.kernel_size)
        for ch, s in zip(c.channels, c.strides):
            x = nn.relu(nn.Conv(ch, k, (s, s), "SAME", kernel_init=conv_kernel_init)(x))
        # Mean pooling says what the view is made of (room colours), max pooling whether some
        # object is anywhere in it.
        pooled = jnp.concatenate([x.mean(axis=(1, 2)), x.max(axis=(1, 2))], -1)  # [B, 2C]
        h = nn.gelu(nn.Dense(c.frame_hidden)(nn.LayerNorm()(pooled)))  # [B, frame_hidden]
        return nn.Dense(c.embed_dim)(h)  # [B, D]


class TextEncoder(nn.Module):
    """g: token ids to an (unnormalised) embedding; PAD tokens are ignored exactly."""

    config: NavCLIPConfig

    @nn.compact
    def __call__(self, tokens: jax.Array) -> jax.Array:  # [B, L] int32 -> [B, D]
        c = self.config
        mask = tokens != PAD  # [B, L]
        m = mask[..., None].astype(jnp.float32)  # [B, L, 1]
        # N(0, 1) word vectors as in cma.py: distinct from the start.
        x = nn.Embed(c.vocab_size, c.word_dim, embedding_init=nn.initializers.normal(1.0))(
            tokens)  # [B, L, word_dim]
        h = x + nn.Dense(c.word_dim)(nn.gelu(nn.Dense(c.text_hidden)(x)))  # [B, L, word_dim]
        mean = jnp.sum(h * m, axis=1) / jnp.maximum(jnp.sum(m, axis=1), 1.0)  # [B, word_dim]
        # Attention pooling: lets an instruction's embedding lean on its few telling words.
        score = nn.Dense(1)(h)[..., 0]  # [B, L]
        weight = jax.nn.softmax(jnp.where(mask, score, -1e9), axis=-1) * mask  # [B, L]
        attended = jnp.einsum("bl,bld->bd", weight, h)  # [B, word_dim]
        pooled = jnp.concatenate([mean, attended], -1)  # [B, 2 * word_dim]
        return nn.Dense(c.embed_dim)(nn.gelu(nn.Dense(c.text_hidden)(pooled)))  # [B, D]


class NavCLIP(nn.Module):
    """The dual encoder; use the pure functions below rather than this module directly."""

    config: NavCLIPConfig

    def setup(self) -> None:
        self.frame_encoder = FrameEncoder(self.config)
        self.text_encoder = TextEncoder(self.config)
        self.logit_scale = self.param(
            "logit_scale", nn.initializers.constant(math.log(1.0 / self.config.init_temperature)),
            ())

    def embed_frames(self, rgb: jax.Array) -> jax.Array:  # [B, H, W, 3] -> [B, D]
        return _unit(self.frame_encoder(rgb))

    def embed_text(self, tokens: jax.Array) -> jax.Array:  # [B, L] -> [B, D]
        return _unit(self.text_encoder(tokens))

    def __call__(self, rgb: jax.Array, tokens: jax.Array) -> tuple[jax.Array, jax.Array]:
        return self.embed_frames(rgb), self.embed_text(tokens)


def _unit(x: jax.Array) -> jax.Array:
    return x / jnp.maximum(jnp.linalg.norm(x, axis=-1, keepdims=True), 1e-12)


# PURE API


def init(config: NavCLIPConfig, key: jax.Array, obs_shape: tuple[int, int] = (32, 32)) -> Params:
    """Initial parameters (flax's "params" collection).

    Args:
      config: the network sizes.
      key: PRNG key.
      obs_shape: (H, W) of the frames; the parameters are the same for any size.
    """
    return _init(config, tuple(obs_shape), key)


@functools.partial(jax.jit, static_argnums=(0, 1))
def _init(config: NavCLIPConfig, obs_shape: tuple[int, int], key: jax.Array) -> Params:
    rgb = jnp.zeros((1, *obs_shape, 3), jnp.uint8)
    tokens = jnp.ones((1, PHRASE_LEN), jnp.int32)
    return NavCLIP(config).init(key, rgb, tokens)["params"]


def embed_frames(params: Params, config: NavCLIPConfig, rgb: jax.Array) -> jax.Array:
    """f(v): uint8 RGB frames [..., H, W, 3] -> unit-norm embeddings [..., D]."""
    rgb = jnp.asarray(rgb)
    lead = rgb.shape[:-3]
    flat = rgb.reshape((-1, *rgb.shape[-3:]))  # [B, H, W, 3]
    out = NavCLIP(config).apply({"params": params}, flat, method=NavCLIP.embed_frames)
    return out.reshape((*lead, config.embed_dim))


def embed_text(params: Params, config: NavCLIPConfig, tokens: jax.Array) -> jax.Array:
    """g(text): int32 token ids [..., L] (PAD = 0 ignored) -> unit-norm embeddings [..., D].

    The same encoder for landmark phrases and whole instructions; trailing (or any) PAD tokens
    change nothing. An all-PAD row gives one fixed embedding.
    """
    tokens = jnp.asarray(tokens, jnp.int32)
    lead = tokens.shape[:-1]
    flat = tokens.reshape((-1, tokens.shape[-1]))  # [B, L]
    out = NavCLIP(config).apply({"params": params}, flat, method=NavCLIP.embed_text)
    return out.reshape((*lead, config.embed_dim))


def logit_scale(params: Params, config: NavCLIPConfig) -> jax.Array:
    """The learned inverse temperature exp(logit_scale), clamped at `max_logit_scale`; []."""
    return jnp.exp(jnp.minimum(params["logit_scale"], math.log(config.max_logit_scale)))


def num_params(params: Params) -> int:
    """The number of scalars in `params`."""
    return sum(int(x.size) for x in jax.tree_util.tree_leaves(params))


_embed_frames_jit = jax.jit(embed_frames, static_argnums=1)
_embed_text_jit = jax.jit(embed_text, static_argnums=1)


def embed_frames_np(params: Params, config: NavCLIPConfig, rgb: np.ndarray,
                    chunk: int = 512) -> np.ndarray:
    """`embed_frames` of many frames [F, H, W, 3], in fixed-size chunks (one compile); [F, D]."""
    return _chunked(lambda x: _embed_frames_jit(params, config, x), np.asarray(rgb), chunk)


def embed_text_np(params: Params, config: NavCLIPConfig, tokens: np.ndarray,
                  chunk: int = 512) -> np.ndarray:
    """`embed_text` of many texts [N, L], in fixed-size chunks; [N, D]."""
    return _chunked(lambda x: _embed_text_jit(params, config, x), np.asarray(tokens), chunk)


def padded_size(n: int, chunk: int) -> int:
    """The padded batch size for n items: `chunk`, or the power of two >= n below it (so a few
    compiled shapes serve every size)."""
    return chunk if n >= chunk else min(chunk, 1 << max(n - 1, 0).bit_length())


def _chunked(fn, x: np.ndarray, chunk: int) -> np.ndarray:
    n = len(x)
    size = padded_size(n, chunk)
    outs = []
    for s in range(0, n, size):
        part = x[s: s + size]
        if len(part) < size:  # pad to the bucket so few programs serve all sizes
            part = np.concatenate([part, np.repeat(part[:1], size - len(part), 0)])
        outs.append(np.asarray(fn(part))[: min(size, n - s)])
    return np.concatenate(outs) if outs else np.zeros((0,), np.float32)


# SAVE / LOAD


def save(directory: str | Path, params: Params, config: NavCLIPConfig) -> None:
    """Writes `navclip.msgpack` (the params) and `navclip_config.json` into `directory`, each
    atomically."""
    save_model(directory, PARAMS_FILE, CONFIG_FILE, params, config)


def load(directory: str | Path) -> tuple[Params, NavCLIPConfig]:
    """Inverse of `save`.

    Raises:
      FileNotFoundError: naming the missing file.
      NavCLIPFileError (a ValueError): naming the file that is malformed, or the parameter that
        does not match the config's architecture.
    """
    return load_model(directory, PARAMS_FILE, CONFIG_FILE, NavCLIPConfig, init,
                      NavCLIPFileError, "NavCLIP",
                      "`navclip.save` (python -m experiments.train_navclip)")


# TRAINING DATA


@dataclasses.dataclass(frozen=True)
class Phrases:
    """The landmark phrases that the dataset vocabulary can spell (P of them).

    The first `num_categories` are the bare category names ("armchair"), in catalogue order;
    the rest are colour + category ("orange armchair") for every colour of each category's
    palette.
    """

    texts: tuple[str, ...]  # [P]
    tokens: np.ndarray  # [P, PHRASE_LEN] i32
    semantic_id: np.ndarray  # [P] i32, catalogue.SEMANTIC_ID of the category
    colour: np.ndarray  # [P] i32, index into COLOUR_WORDS, -1 for a bare category
    num_categories: int
    skipped: tuple[str, ...]  # phrases left out: a word is not in the vocabulary

    def __len__(self) -> int:
        return len(self.texts)


def landmark_phrases(vocab: Vocab) -> Phrases:
    """The category and colour-category phrases of the catalogue whose words are all in `vocab`."""
    cats, coloured, skipped = [], [], []
    for cat in CATEGORIES:
        entries = [(cat.name, -1)] + [(f"{c} {cat.name}", COLOUR_WORDS.index(c))
                                      for c in cat.colours]
        for text, colour in entries:
            ids = vocab.encode(text, PHRASE_LEN)
            if Vocab.UNK in ids:
                skipped.append(text)
            else:
                (cats if colour < 0 else coloured).append((text, ids, SEMANTIC_ID[cat.name],
                                                           colour))
    rows = cats + coloured
    if not cats:
        raise ValueError(f"no landmark category name is in the vocabulary ({vocab!r})")
    return Phrases(
        texts=tuple(r[0] for r in rows),
        tokens=np.array([r[1] for r in rows], np.int32),
        semantic_id=np.array([r[2] for r in rows], np.int32),
        colour=np.array([r[3] for r in rows], np.int32),
        num_categories=len(cats),
        skipped=tuple(skipped),
    )


@dataclasses.dataclass
class FramePhraseData:
    """Frames along a split's ground-truth paths (F frames, K paths, N episodes) and what is in
    view in each; `path_start[k]: path_start[k] + path_len[k]` are path k's frames, in order."""

    split: str
    phrases: Phrases
    min_pixels: int
    rgb: np.ndarray  # [F, H, W, 3] u8
    semantic: np.ndarray  # [F, H, W] u8, catalogue.SEMANTIC_CLASSES id
    instance: np.ndarray  # [F, H, W] i16, object index in the frame's house, -1 for none
    visible: np.ndarray  # [F, P] bool, phrase p is truly in view in frame f
    pose: np.ndarray  # [F, 3] f32 (x, y, yaw)
    frame_scene: np.ndarray  # [F] i32, index into the split's houses (-1: an extra house)
    frame_path: np.ndarray  # [F] i32
    path_start: np.ndarray  # [K] i32
    path_len: np.ndarray  # [K] i32
    episode_path: np.ndarray  # [N] i32, the path of each episode (instruction)
    instruction_tokens: np.ndarray  # [N, L] i32, trimmed to the longest instruction

    @property
    def num_frames(self) -> int:
        return len(self.rgb)

    @property
    def num_paths(self) -> int:
        return len(self.path_start)


def path_poses(split: SplitData, i: int) -> np.ndarray:
    """The (x, y, yaw) after every ground-truth action of episode i: [n, 3] f32.

    The positions are the ground truth's `locations`, one per action
    (`r2r_format.per_action_locations`); the headings are the start yaw turned by
    +-`EnvConfig().turn_deg` (the builder's expert env) per TURN_LEFT / TURN_RIGHT, which is how
    the env moves (FORWARD and STOP keep the heading).
    """
    ep = split.episodes[i]
    gt = split.gt.get(str(ep["episode_id"]))
    where = f"{gt_file(split.data_dir, split.split)}: episode {ep['episode_id']}: "
    if gt is None:
        raise DatasetError(f"{where}missing from the ground truth")
    loc = np.asarray(per_action_locations(gt, where), np.float64).reshape(-1, 3)  # [n + 1, 3]
    actions = np.asarray(gt["actions"], np.int64)
    return _poses(loc, actions, float(split.start_yaw[i]), EnvConfig().turn_deg)


def _poses(loc: np.ndarray, actions: np.ndarray, start_yaw: float,
           turn_deg: float) -> np.ndarray:
    turn = math.radians(turn_deg)
    delta = np.where(actions == TURN_LEFT, turn, np.where(actions == TURN_RIGHT, -turn, 0.0))
    yaw = start_yaw + np.concatenate([[0.0], np.cumsum(delta)])  # [n]
    yaw = np.arctan2(np.sin(yaw), np.cos(yaw))
    return np.concatenate([loc[:, :2], yaw[:, None]], 1).astype(np.float32)  # [n, 3]


@functools.partial(jax.jit, static_argnums=(0,))
def _render(env: NavEnv, scenes, scene_idx: jax.Array, poses: jax.Array) -> dict[str, jax.Array]:
    """Observations of poses [B, 3] in scenes[scene_idx] [B] (scenes: leaves [S, ...])."""
    def one(s, p):
        return env.render_pose(jax.tree.map(lambda x: x[s], scenes), p)

    obs = jax.vmap(one)(scene_idx, poses)
    return {k: obs[k] for k in ("rgb", "semantic", "instance")}


def render_frames(env: NavEnv, split: SplitData, scene_idx: np.ndarray, poses: np.ndarray,
                  chunk: int = 256) -> dict[str, np.ndarray]:
    """rgb [F, H, W, 3] u8, semantic [F, H, W] u8 and instance [F, H, W] i16 of poses [F, 3] in
    the split's scenes `scene_idx` [F], rendered in fixed-size chunks (one compile per chunk)."""
    return render_scene_frames(env, split.scenes, scene_idx, poses, chunk)


def render_scene_frames(env: NavEnv, scenes, scene_idx: np.ndarray, poses: np.ndarray,
                        chunk: int = 256) -> dict[str, np.ndarray]:
    """`render_frames` over any stacked scenes (leaves [S, ...])."""
    n = len(poses)
    size = padded_size(n, chunk)
    outs = []
    for s in range(0, n, size):
        idx = np.arange(s, min(s + size, n))
        pad = np.concatenate([idx, np.repeat(idx[:1], size - len(idx))])
        obs = _render(env, scenes, scene_idx[pad], poses[pad])
        outs.append({k: np.asarray(v)[: len(idx)] for k, v in obs.items()})
    out = {k: np.concatenate([o[k] for o in outs]) for k in outs[0]}
    out["semantic"] = out["semantic"].astype(np.uint8)
    out["instance"] = out["instance"].astype(np.int16)
    return out


def visible_phrases(phrases: Phrases, semantic: np.ndarray, instance: np.ndarray,
                    frame_scene: np.ndarray, houses, min_pixels: int) -> np.ndarray:
    """Which phrases are in view: [F, P] bool.

    A bare category is visible when its class covers at least `min_pixels` pixels of the frame
    (all its instances together); "colour category" when one object of that category and colour
    covers at least `min_pixels` pixels by itself.

    Args:
      phrases: from `landmark_phrases`.
      semantic: [F, H, W] class ids.
      instance: [F, H, W] object indices (-1 for none).
      frame_scene: [F] index into `houses` of each frame's house.
      houses: the split's houses (`SplitData.houses`), for the objects' categories and colours.
      min_pixels: the pixel threshold.
    """
    f = len(semantic)
    n_cls = len(SEMANTIC_CLASSES)
    sem = semantic.reshape(f, -1).astype(np.int64)  # [F, HW]
    cls_counts = _row_counts(sem, n_cls)  # [F, n_cls]
    visible = np.zeros((f, len(phrases)), bool)
    cat = np.arange(len(phrases)) < phrases.num_categories  # [P]
    visible[:, cat] = cls_counts[:, phrases.semantic_id[cat]] >= min_pixels
    inst = instance.reshape(f, -1).astype(np.int64)  # [F, HW]
    for s, house in enumerate(houses):
        rows = np.nonzero(frame_scene == s)[0]
        if rows.size == 0 or not house.objects:
            continue
        n_obj = max(o.index for o in house.objects) + 1
        counts = _row_counts(inst[rows] + 1, n_obj + 1)  # [R, O + 1], column 0: no object
        match = np.zeros((n_obj, len(phrases)), bool)  # object o is phrase p
        for o in house.objects:
            colour = COLOUR_WORDS.index(o.colour) if o.colour in COLOUR_WORDS else -2
            match[o.index] = (~cat & (phrases.semantic_id == SEMANTIC_ID[o.category])
                              & (phrases.colour == colour))
        seen = counts[:, 1:] >= min_pixels  # [R, O]
        visible[rows] |= (seen.astype(np.int64) @ match.astype(np.int64)) > 0
    return visible


def _row_counts(x: np.ndarray, n: int) -> np.ndarray:
    """Per-row counts of the values 0..n-1 of x [R, M]: [R, n]."""
    offset = np.arange(len(x))[:, None] * n  # [R, 1]
    return np.bincount((x + offset).ravel(), minlength=len(x) * n).reshape(len(x), n)


def frame_phrase_data(split: SplitData, env: NavEnv, vocab: Vocab | None = None, every: int = 2,
                      min_pixels: int = 12, chunk: int = 256) -> FramePhraseData:
    """Renders every `every`-th pose (and the last) of each ground-truth path of `split` and
    finds the landmark phrases in view.

    Episodes that share a `trajectory_id` share one path, rendered once; each of their
    instructions is paired with it.

    Args:
      split: a loaded split.
      env: a mono-camera env with `EnvConfig(semantic=True)`; its camera sets the frame size.
      vocab: the vocabulary the phrases are encoded with (the train split's); the split's own if
        None. It must be the split's (the instructions are already encoded with it).
      every: keep every `every`-th frame of a path.
      min_pixels: pixels a landmark must cover to count as visible.
      chunk: frames rendered at once.
    """
    if not env.config.semantic or env.config.views != "mono":
        raise ValueError("frame_phrase_data needs a mono-camera env with EnvConfig(semantic=True),"
                         f" got semantic={env.config.semantic}, views={env.config.views!r}")
    if every < 1 or min_pixels < 1:
        raise ValueError(f"every and min_pixels must be >= 1, got {every} and {min_pixels}")
    vocab = split.vocab if vocab is None else vocab
    if vocab != split.vocab:
        raise DatasetError(f"{episodes_file(split.data_dir, split.split)}: field "
                           "'instruction_vocab' differs from the vocabulary of the phrases")
    phrases = landmark_phrases(vocab)
    episode_path, first_episode = group_paths(split)  # [N], [K]
    poses, scene_of, frame_path, starts, lens = [], [], [], [], []
    total = 0
    for k, i in enumerate(first_episode):
        pose = path_poses(split, i)  # [n, 3]
        keep = np.unique(np.r_[np.arange(0, len(pose), every), len(pose) - 1])
        poses.append(pose[keep])
        scene_of.append(np.full(len(keep), split.scene_index[i], np.int32))
        frame_path.append(np.full(len(keep), k, np.int32))
        starts.append(total)
        lens.append(len(keep))
        total += len(keep)
    pose = np.concatenate(poses)  # [F, 3]
    frame_scene = np.concatenate(scene_of)  # [F]
    obs = render_frames(env, split, frame_scene, pose, chunk)
    visible = visible_phrases(phrases, obs["semantic"], obs["instance"], frame_scene,
                              split.houses, min_pixels)
    length = max(int(np.max(np.sum(split.instruction_tokens != PAD, 1), initial=1)), 1)
    return FramePhraseData(
        split=split.split, phrases=phrases, min_pixels=min_pixels, rgb=obs["rgb"],
        semantic=obs["semantic"], instance=obs["instance"], visible=visible, pose=pose,
        frame_scene=frame_scene, frame_path=np.concatenate(frame_path),
        path_start=np.asarray(starts, np.int32), path_len=np.asarray(lens, np.int32),
        episode_path=episode_path,
        instruction_tokens=np.ascontiguousarray(split.instruction_tokens[:, :length]),
    )


def extra_house_data(vocab: Vocab, house_config, num_houses: int, frames_per_house: int,
                     camera, seed: int = 0, min_pixels: int = 12, grid_resolution: float = 0.1,
                     agent_radius: float = 0.18, chunk: int = 256) -> FramePhraseData:
    """Frames in `num_houses` extra procedural houses, for pretraining the frame<->phrase part.

    A dataset's train split has few houses (10 in `small`), and a frame encoder trained on their
    frames alone learns those houses more than the categories (val_seen frame->landmark top-1
    0.77 against val_unseen 0.38). These houses come from the same generator with their own seed
    stream (`SeedSequence([seed, 0xE47A])`, apart from the dataset builder's `[seed, 0x5EED]`),
    so no val_unseen house is among them. Each frame stands at a random navigable cell; half of
    them face a random object of the house (yaw jittered by up to 30 deg), half a random heading.
    They carry no path and no instruction: `merge_frames` adds them to the frame<->phrase pool.
    """
    from phinav_jax.scenes.generator import generate_house
    from phinav_jax.scenes.mjcf import GeomBudget
    from phinav_jax.sim import batch

    if num_houses < 1 or frames_per_house < 1:
        raise ValueError(f"num_houses and frames_per_house must be >= 1, got {num_houses} and "
                         f"{frames_per_house}")
    seeds = np.random.SeedSequence([seed, 0xE47A]).generate_state(num_houses)
    houses = [generate_house(f"extra_{k:04d}", int(s), house_config) for k, s in enumerate(seeds)]
    budget = GeomBudget.fitting(houses)
    grid_shape = tuple(int(v) for v in np.max([h.grid.navigable.shape for h in houses], axis=0))
    scenes = batch.stack([batch.scene_from_house(h, budget, grid_shape) for h in houses])
    env = NavEnv(budget, EnvConfig(camera=camera, semantic=True, grid_resolution=grid_resolution),
                 agent_radius=agent_radius)
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0xE47B]))
    poses, scene_of = [], []
    for k, h in enumerate(houses):
        cells = np.argwhere(h.grid.navigable)  # [C, 2] (row, col)
        xy = h.grid.cell_to_world(cells[rng.integers(len(cells), size=frames_per_house)])
        yaw = rng.uniform(-np.pi, np.pi, frames_per_house)
        if h.objects:
            obj = np.array([h.objects[i].position[:2]
                            for i in rng.integers(len(h.objects), size=frames_per_house)])
            to_obj = np.arctan2(obj[:, 1] - xy[:, 1], obj[:, 0] - xy[:, 0])
            aim = rng.random(frames_per_house) < 0.5
            yaw = np.where(aim, to_obj + rng.uniform(-0.5, 0.5, frames_per_house), yaw)
        poses.append(np.concatenate([xy, yaw[:, None]], 1))
        scene_of.append(np.full(frames_per_house, k, np.int32))
    pose = np.concatenate(poses).astype(np.float32)  # [F, 3]
    frame_scene = np.concatenate(scene_of)  # [F]
    obs = render_scene_frames(env, scenes, frame_scene, pose, chunk)
    phrases = landmark_phrases(vocab)
    visible = visible_phrases(phrases, obs["semantic"], obs["instance"], frame_scene, houses,
                              min_pixels)
    empty = np.zeros(0, np.int32)
    return FramePhraseData(
        split="extra_houses", phrases=phrases, min_pixels=min_pixels, rgb=obs["rgb"],
        semantic=obs["semantic"], instance=obs["instance"], visible=visible, pose=pose,
        frame_scene=frame_scene, frame_path=np.full(len(pose), -1, np.int32),
        path_start=empty, path_len=empty, episode_path=empty,
        instruction_tokens=np.zeros((0, 1), np.int32))


def merge_frames(data: FramePhraseData, extra: FramePhraseData) -> FramePhraseData:
    """`data` with `extra`'s frames appended to its frame<->phrase pool (paths unchanged: they
    index the first frames). The phrases must be the same (one vocabulary)."""
    if data.phrases.texts != extra.phrases.texts:
        raise ValueError("merge_frames: the two frame sets were built with different phrases")
    if data.rgb.shape[1:] != extra.rgb.shape[1:]:
        raise ValueError(f"merge_frames: frame shapes differ: {data.rgb.shape[1:]} and "
                         f"{extra.rgb.shape[1:]}")
    cat = lambda a, b: np.concatenate([a, b])  # noqa: E731
    return dataclasses.replace(
        data, rgb=cat(data.rgb, extra.rgb), semantic=cat(data.semantic, extra.semantic),
        instance=cat(data.instance, extra.instance), visible=cat(data.visible, extra.visible),
        pose=cat(data.pose, extra.pose),
        frame_scene=cat(data.frame_scene, np.full(extra.num_frames, -1, np.int32)),
        frame_path=cat(data.frame_path, np.full(extra.num_frames, -1, np.int32)))


# LOSS AND TRAINING


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Batch sizes and optimiser of `fit` (hashable: a static argument of `train_step`)."""

    steps: int = 1000
    batch_size: int = 128  # frames, each paired with one phrase in view
    paths_per_batch: int = 32  # trajectory-instruction pairs
    frames_per_path: int = 8  # frames sampled from each path for its mean embedding
    lr: float = 3e-3
    warmup: int = 100
    weight_decay: float = 1e-4
    sentence_weight: float = 1.0  # of the trajectory-instruction loss
    # Landmark-swap hard negatives of the trajectory->instruction loss: each instruction of the
    # batch also appears with its category mentions swapped, each with this probability (at
    # least one), for categories never in view on its path; 0 turns them off.
    hard_negative_rate: float = 0.0
    # Weight of the calibration hinge (`calibration_loss`): categories in view above
    # CALIBRATION_MARGINS[0] cosine, the others below CALIBRATION_MARGINS[1]; 0 turns it off.
    calibration_weight: float = 0.0
    # Weight of the pairwise sigmoid loss on the trajectory-instruction cosine
    # (`sentence_sigmoid_loss`: true pairs above SIGMOID_CENTER, others below); 0 turns it off.
    sigmoid_weight: float = 0.0

    def __post_init__(self):
        if not 0.0 <= self.hard_negative_rate <= 1.0:
            raise ValueError("TrainConfig.hard_negative_rate must be in [0, 1], got "
                             f"{self.hard_negative_rate}")
        if self.calibration_weight < 0:
            raise ValueError("TrainConfig.calibration_weight must be >= 0, got "
                             f"{self.calibration_weight}")
        if self.sigmoid_weight < 0:
            raise ValueError("TrainConfig.sigmoid_weight must be >= 0, got "
                             f"{self.sigmoid_weight}")


CALIBRATION_MARGINS = (0.5, 0.0)  # (in view: cosine at least, not in view: cosine at most)


def calibration_loss(frames: jax.Array, categories: jax.Array, visible: jax.Array) -> jax.Array:
    """A hinge on the absolute frame-category cosine; [] f32.

    The InfoNCE terms only rank texts against each other; TIAW reads absolute cosines and clips
    them at 0 (A+ of Eqs. 3-4), so a category that is not in view should score <= 0 and one that
    is in view well above it. The mean hinge over the pairs in view plus the mean over the pairs
    not in view (each kind weighted alike, as most categories are out of view).

    Args:
      frames: [B, D] unit frame embeddings; categories: [C, D] unit embeddings of the bare
        category names; visible: [B, C] bool, category c in view in frame b.
    """
    hi, lo = CALIBRATION_MARGINS
    cos = frames @ categories.T  # [B, C]
    pos = visible.astype(cos.dtype)
    below = jnp.sum(jax.nn.relu(hi - cos) * pos) / jnp.maximum(pos.sum(), 1.0)
    above = jnp.sum(jax.nn.relu(cos - lo) * (1 - pos)) / jnp.maximum((1 - pos).sum(), 1.0)
    return below + above


SIGMOID_SCALE, SIGMOID_CENTER = 10.0, 0.3  # logit = scale * (cosine - center)


def sentence_sigmoid_loss(cos: jax.Array, hard_cos: jax.Array | None = None,
                          hard_valid: jax.Array | None = None) -> jax.Array:
    """A pairwise sigmoid loss on trajectory-instruction cosines (the sigmoid loss of SigLIP,
    Zhai et al. 2023, with a fixed scale and bias); [] f32.

    InfoNCE is unchanged by adding a constant to a row's logits, so it leaves each path's cosine
    level free: a faithful instruction of one path may score below a hallucinated one of
    another, and S_coarse (Eq. 2), read as an absolute number across episodes, varies from path
    to path more than with faithfulness. Here every pair is a binary decision against one
    threshold shared by all paths: true pairs above SIGMOID_CENTER, another path's instruction
    and the landmark-swapped copy below. The mean over the true pairs, plus the mean over the
    other paths' instructions, plus the mean over the valid hard negatives (each kind weighted
    alike).

    Args:
      cos: [K, K] cosine of path i's mean frame embedding and instruction j (pair i = (i, i)).
      hard_cos: [K] cosine of path i and its landmark-swapped instruction, or None.
      hard_valid: [K] bool, the swapped copy differs from the instruction.
    """
    k = cos.shape[0]
    z = SIGMOID_SCALE * (cos - SIGMOID_CENTER)  # [K, K]
    eye = jnp.eye(k, dtype=cos.dtype)
    total = (jnp.sum(jax.nn.softplus(-z) * eye) / k
             + jnp.sum(jax.nn.softplus(z) * (1 - eye)) / max(k * (k - 1), 1))
    if hard_cos is not None:
        v = hard_valid.astype(cos.dtype)
        zh = SIGMOID_SCALE * (hard_cos - SIGMOID_CENTER)  # [K]
        total = total + jnp.sum(jax.nn.softplus(zh) * v) / jnp.maximum(v.sum(), 1.0)
    return total


def multi_positive_mask(visible: jax.Array, phrase_id: jax.Array) -> jax.Array:
    """pos[i, j]: the phrase paired with frame j is in view in frame i; [B, B] bool.

    Args:
      visible: [B, P] bool, the phrases in view in each frame of the batch.
      phrase_id: [B] i32, the phrase paired with each frame (one in view there).
    """
    return jnp.take(visible, phrase_id, axis=1)


def contrastive_loss(logits: jax.Array, pos: jax.Array,
                     extra: jax.Array | None = None) -> jax.Array:
    """Symmetric InfoNCE of paired rows and columns (pair i = row i, column i) with extra
    positives left out of the negatives; [] f32.

    Args:
      logits: [B, B] similarities times the logit scale, row i a frame, column j a text.
      pos: [B, B] bool, text j is also true of frame i; the diagonal is taken as True.
      extra: [B, E] logits of more wrong texts for each row (hard negatives; -1e9 where absent),
        which join the rows' softmax only.

    Row i's loss is -log softmax over {column i}, the columns that are not positives of row i
    and row i of `extra`; column j's the same over {row j} and the rows that text j is not true
    of.
    """
    b = logits.shape[0]
    eye = jnp.eye(b, dtype=bool)
    keep = eye | ~pos  # [B, B] the pair itself and the true negatives
    masked = jnp.where(keep, logits, -1e9)
    diag = jnp.diagonal(logits)  # [B]
    row_logits = masked if extra is None else jnp.concatenate([masked, extra], 1)
    rows = jax.nn.logsumexp(row_logits, axis=1) - diag  # [B] frame -> text
    cols = jax.nn.logsumexp(masked, axis=0) - diag  # [B] text -> frame
    return 0.5 * (rows.mean() + cols.mean())


@functools.partial(jax.jit, static_argnums=(1, 3, 4, 5))
def loss(params: Params, config: NavCLIPConfig, batch: dict[str, jax.Array],
         sentence_weight: float = 1.0, calibration_weight: float = 0.0,
         sigmoid_weight: float = 0.0) -> tuple[jax.Array, dict[str, jax.Array]]:
    """The training loss of a batch from `sample_batch`: frame<->phrase + sentence_weight *
    trajectory<->instruction InfoNCE (+ calibration_weight * `calibration_loss` where the batch
    holds `category_tokens`, + sigmoid_weight * `sentence_sigmoid_loss`).

    The three weights are static (a new program per value, as `train_step` compiles per
    TrainConfig anyway), so a term whose weight is 0 is not in the program at all.

    Returns:
      The scalar loss and metrics: `phrase_loss`, `sentence_loss`, `phrase_acc` (in-batch
      frame->phrase top-1 among the batch's phrases counting any phrase in view), `scale`;
      `calibration_loss` and `sigmoid_loss` where those terms are on.
    """
    scale = logit_scale(params, config)
    frames = embed_frames(params, config, batch["frames"])  # [B, D]
    texts = embed_text(params, config, batch["phrase_tokens"])  # [B, D]
    pos = multi_positive_mask(batch["visible"], batch["phrase_id"])  # [B, B]
    logits = scale * frames @ texts.T  # [B, B]
    phrase_loss = contrastive_loss(logits, pos)
    phrase_acc = jnp.mean(jnp.take_along_axis(pos, jnp.argmax(logits, 1)[:, None], 1))

    traj = embed_frames(params, config, batch["path_frames"])  # [K, T, D]
    m = batch["path_mask"].astype(jnp.float32)[..., None]  # [K, T, 1]
    mean = _unit(jnp.sum(traj * m, 1) / jnp.maximum(jnp.sum(m, 1), 1.0))  # [K, D] (Eq. 2)
    sent = embed_text(params, config, batch["instruction_tokens"])  # [K, D]
    k = mean.shape[0]
    neg = neg_logits = None
    if "negative_tokens" in batch:  # landmark-swapped copies: extra wrong columns of each row
        neg = embed_text(params, config, batch["negative_tokens"])  # [K, D]
        neg_logits = jnp.where(batch["negative_valid"][None, :], scale * mean @ neg.T, -1e9)
    sentence_loss = contrastive_loss(scale * mean @ sent.T, jnp.eye(k, dtype=bool), neg_logits)
    total = phrase_loss + sentence_weight * sentence_loss
    metrics = {"phrase_loss": phrase_loss, "sentence_loss": sentence_loss,
               "phrase_acc": phrase_acc, "scale": scale}
    if sigmoid_weight > 0:  # (the weights are static: with it off, the program is the plain one)
        hard_cos = None if neg is None else jnp.sum(mean * neg, axis=1)  # [K] own swapped copy
        metrics["sigmoid_loss"] = sentence_sigmoid_loss(
            mean @ sent.T, hard_cos, batch.get("negative_valid"))
        total = total + sigmoid_weight * metrics["sigmoid_loss"]
    if "category_tokens" in batch:  # the calibration hinge (TrainConfig.calibration_weight)
        cats = embed_text(params, config, batch["category_tokens"])  # [C, D]
        c = cats.shape[0]
        metrics["calibration_loss"] = calibration_loss(frames, cats, batch["visible"][:, :c])
        total = total + calibration_weight * metrics["calibration_loss"]
    return total, {"loss": total, **metrics}


def optimizer(tc: TrainConfig) -> optax.GradientTransformation:
    """`phinav_jax.optim.warmup_cosine_adamw` with `tc`'s rate, warm-up, steps and decay."""
    return warmup_cosine_adamw(tc.lr, tc.warmup, tc.steps, tc.weight_decay)


@functools.partial(jax.jit, static_argnums=(3, 4))
def train_step(params: Params, opt_state: optax.OptState, batch: dict[str, jax.Array],
               config: NavCLIPConfig, tc: TrainConfig):
    """One optimiser step: (params, opt_state, metrics). Compiled once per (config, tc, shapes)."""
    (_, metrics), grads = jax.value_and_grad(loss, has_aux=True)(
        params, config, batch, tc.sentence_weight, tc.calibration_weight, tc.sigmoid_weight)
    updates, opt_state = optimizer(tc).update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state, metrics


def sample_batch(data: FramePhraseData, rng: np.random.Generator,
                 tc: TrainConfig) -> dict[str, np.ndarray]:
    """A training batch (numpy):

    frames [B, H, W, 3] u8 (frames with some phrase in view), phrase_tokens [B, PHRASE_LEN],
    phrase_id [B] (one phrase in view in each, uniformly), visible [B, P]; path_frames
    [K, T, H, W, 3] u8 and path_mask [K, T] (T frames of each of K distinct paths, in order),
    instruction_tokens [K, L] (one instruction of each path).
    """
    candidates = np.nonzero(data.visible.any(1))[0]
    if candidates.size == 0:
        raise ValueError(f"{data.split}: no frame has a landmark phrase in view")
    idx = rng.choice(candidates, tc.batch_size, replace=candidates.size < tc.batch_size)
    vis = data.visible[idx]  # [B, P]
    phrase_id = np.argmax(rng.random(vis.shape) * vis, axis=1).astype(np.int32)  # [B]
    k = tc.paths_per_batch
    paths = rng.choice(data.num_paths, k, replace=data.num_paths < k)
    t = tc.frames_per_path
    frame_idx = np.zeros((k, t), np.int64)
    mask = np.zeros((k, t), bool)
    instr = np.zeros(k, np.int64)
    for r, p in enumerate(paths):
        n = int(data.path_len[p])
        pick = np.sort(rng.choice(n, t, replace=False)) if n >= t else np.arange(n)
        frame_idx[r, : len(pick)] = data.path_start[p] + pick
        frame_idx[r, len(pick):] = data.path_start[p]
        mask[r, : len(pick)] = True
        instr[r] = rng.choice(np.nonzero(data.episode_path == p)[0])
    batch = {
        "frames": data.rgb[idx],
        "phrase_tokens": data.phrases.tokens[phrase_id],
        "phrase_id": phrase_id,
        "visible": vis,
        "path_frames": data.rgb[frame_idx],
        "path_mask": mask,
        "instruction_tokens": data.instruction_tokens[instr],
    }
    if tc.hard_negative_rate > 0:
        neg = np.zeros_like(batch["instruction_tokens"])
        valid = np.zeros(k, bool)
        for r, p in enumerate(paths):
            frames = slice(int(data.path_start[p]), int(data.path_start[p] + data.path_len[p]))
            seen = data.visible[frames, : data.phrases.num_categories].any(0)  # [C]
            neg[r], valid[r] = swap_landmarks(batch["instruction_tokens"][r], data.phrases,
                                              seen, rng, tc.hard_negative_rate)
        batch["negative_tokens"], batch["negative_valid"] = neg, valid
    if tc.calibration_weight > 0:
        batch["category_tokens"] = data.phrases.tokens[: data.phrases.num_categories]
    return batch


def category_mentions(tokens: np.ndarray, phrases: Phrases) -> list[tuple[int, int, int]]:
    """The category names in a token row, longest match first: (start, length, category) with
    category an index into the first `phrases.num_categories` phrases."""
    names = [tuple(int(t) for t in row if t != PAD)
             for row in phrases.tokens[: phrases.num_categories]]
    row = [int(t) for t in tokens if t != PAD]
    out, i = [], 0
    while i < len(row):
        best = max((c for c, n in enumerate(names) if tuple(row[i: i + len(n)]) == n),
                   key=lambda c: len(names[c]), default=None)
        if best is None:
            i += 1
        else:
            out.append((i, len(names[best]), best))
            i += len(names[best])
    return out


def swap_landmarks(tokens: np.ndarray, phrases: Phrases, seen: np.ndarray,
                   rng: np.random.Generator, rate: float) -> tuple[np.ndarray, bool]:
    """A hard negative of an instruction [L]: each category mention swapped, with probability
    `rate` (at least one), for a category not in `seen` [C] bool (those in view on its path),
    as the narrator's `hallucination_rate` does to text. Returns (tokens [L], changed)."""
    mentions = category_mentions(tokens, phrases)
    unseen = np.nonzero(~np.asarray(seen, bool))[0]
    if not mentions or unseen.size == 0:
        return np.asarray(tokens).copy(), False
    swap = rng.random(len(mentions)) < rate
    swap[rng.integers(len(mentions))] = True
    row = [int(t) for t in tokens if t != PAD]
    out, last = [], 0
    for (start, n, _), on in zip(mentions, swap):
        if on:
            new = rng.choice(unseen)
            out += row[last:start] + [int(t) for t in phrases.tokens[new] if t != PAD]
            last = start + n
    out += row[last:]
    res = np.full(len(tokens), PAD, np.asarray(tokens).dtype)
    res[: min(len(out), len(tokens))] = out[: len(tokens)]
    return res, True


def fit(data: FramePhraseData, config: NavCLIPConfig, tc: TrainConfig = TrainConfig(),
        seed: int = 0, params: Params | None = None, log=print,
        log_every: int = 100) -> tuple[Params, list[dict[str, float]]]:
    """Trains from `init` (or `params`) for `tc.steps` steps on `data`.

    Returns:
      The params and the metrics of every `log_every`-th step (and the last).
    """
    if params is None:
        params = init(config, jax.random.key(seed), data.rgb.shape[1:3])
    opt_state = optimizer(tc).init(params)
    rng = np.random.default_rng(seed)
    history = []
    for step in range(tc.steps):
        params, opt_state, metrics = train_step(params, opt_state, sample_batch(data, rng, tc),
                                                config, tc)
        if step % log_every == 0 or step == tc.steps - 1:
            log_row(history, step, metrics, log)
    return params, history


# RETRIEVAL METRICS


def retrieval_metrics(params: Params, config: NavCLIPConfig, data: FramePhraseData,
                      num_candidates: int | None = None, seed: int = 0) -> dict[str, float]:
    """Retrieval on a (held-out) split, with the chance level of each number.

    frame -> landmark: each frame with some category in view ranks the category phrases;
    `frame_landmark_top1` is the fraction whose best is in view; `..._chance` is a random
    ranking's (the mean fraction of categories in view), `..._prior` the best constant answer's
    (the frequency of the category most often in view, measured on this split itself).
    `frame_phrase_top1` is the same over every phrase, colour-category ones included.

    trajectory <-> instruction: the paths are split at random into groups of `num_candidates`
    (all in one group if None); in each group every instruction ranks the group's paths by the
    cosine of its embedding and the path's mean frame embedding (`instr_to_traj_r1`), and every
    path ranks the group's instructions (`traj_to_instr_r1`: the best is one of its own).
    """
    ph = data.phrases
    frames = embed_frames_np(params, config, data.rgb)  # [F, D]
    texts = embed_text_np(params, config, ph.tokens)  # [P, D]
    out: dict[str, float] = {"frames": float(data.num_frames), "paths": float(data.num_paths),
                             "instructions": float(len(data.episode_path)),
                             "categories": float(ph.num_categories), "phrases": float(len(ph))}
    c = ph.num_categories
    vis_cat = data.visible[:, :c]  # [F, C]
    rows = vis_cat.any(1)
    sim = frames[rows] @ texts[:c].T  # [F', C]
    best = np.argmax(sim, 1)
    out["frame_landmark_frames"] = float(rows.sum())
    out["frame_landmark_top1"] = float(np.mean(vis_cat[rows][np.arange(len(best)), best]))
    out["frame_landmark_chance"] = float(np.mean(vis_cat[rows].sum(1) / c))
    out["frame_landmark_prior"] = float(vis_cat[rows].mean(0).max())
    rows_all = data.visible.any(1)
    sim_all = frames[rows_all] @ texts.T  # [F'', P]
    best_all = np.argmax(sim_all, 1)
    out["frame_phrase_top1"] = float(np.mean(data.visible[rows_all][np.arange(len(best_all)),
                                                                     best_all]))
    out["frame_phrase_chance"] = float(np.mean(data.visible[rows_all].sum(1) / len(ph)))
    out["frame_phrase_prior"] = float(data.visible[rows_all].mean(0).max())

    path_emb = np.stack([frames[s: s + n].mean(0) for s, n in zip(data.path_start,
                                                                  data.path_len)])
    path_emb /= np.maximum(np.linalg.norm(path_emb, axis=1, keepdims=True), 1e-12)  # [K, D]
    instr_emb = embed_text_np(params, config, data.instruction_tokens)  # [N, D]
    k = data.num_paths
    size = k if not num_candidates else min(int(num_candidates), k)
    order = np.random.default_rng(seed).permutation(k)
    groups = [order[s: s + size] for s in range(0, k, size)]
    if len(groups) > 1 and len(groups[-1]) < size:  # no group smaller than asked for
        groups[-2] = np.concatenate([groups[-2], groups[-1]])
        groups = groups[:-1]
    i2t, i2t_chance, t2i, t2i_chance = [], [], [], []
    for g in groups:
        eps = np.nonzero(np.isin(data.episode_path, g))[0]
        s = instr_emb[eps] @ path_emb[g].T  # [n_eps, |g|]
        i2t += list(g[np.argmax(s, 1)] == data.episode_path[eps])
        i2t_chance += [1.0 / len(g)] * len(eps)
        own = data.episode_path[eps][None, :] == g[:, None]  # [|g|, n_eps]
        t2i += list(own[np.arange(len(g)), np.argmax(s.T, 1)])
        t2i_chance += list(own.sum(1) / len(eps))
    out["candidates"] = float(np.mean([len(g) for g in groups]))
    out["instr_to_traj_r1"] = float(np.mean(i2t))
    out["instr_to_traj_chance"] = float(np.mean(i2t_chance))
    out["traj_to_instr_r1"] = float(np.mean(t2i))
    out["traj_to_instr_chance"] = float(np.mean(t2i_chance))
    return out
