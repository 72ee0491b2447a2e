"""The `learned` hindsight speaker: a Speaker-Follower style encoder-decoder (Fried et al. 2018)
trained in-project on the train split's expert (path, instruction) pairs.

The paper's speaker is a zero-shot LVLM (Sec. 3.3); no LVLM weights can be downloaded here, so this
is the task-specific alternative that the paper argues against, trained from scratch:

* encoder: every `frame_stride`-th step of the path (and the last), at most `max_frames` of them
  (evenly spaced when there are more); each step is a small CNN's features of its RGB frame (the
  four views' concatenated for `pano`) concatenated with an embedding of the actions executed from
  that step up to the next kept one (an embedding bag: the per-action counts times an embedding
  table, so the turns of the skipped steps are not lost), then a bidirectional LSTM;
* decoder: an LSTM with (Luong) attention over the encoder states and input feeding;
* expert-in-context conditioning: a learned embedding of the target instruction's length bucket
  (`SpeakerConfig.length_edges`) goes into the decoder's initial state. Training uses the true
  instruction's bucket and, with probability `no_example_prob`, the "no example" bucket. At
  inference `in_context` uses the bucket of the sampled expert example's length (so the text
  imitates its granularity) and `zero_shot` the "no example" bucket; `template` does not exist for
  this backend.

Decoding follows the paper's sampling settings (App. "Configuration of the HSA"): repetition
penalty 1.1 (as in HF transformers: positive logits of already generated tokens divided by it,
negative ones multiplied), then temperature 0.75, top-k 50 and nucleus top-p 0.9, in HF's order;
the LSTM state is the scan's carry (the analogue of the KV cache). PAD and BOS are never generated.

The flax module sits behind a pure functional API in the style of `phinav_jax.scoring.navclip`:
a frozen (hashable, static for `jax.jit`) `SpeakerConfig`, `init`, `loss`, `sample`; `save` /
`load` of a speaker folder; `learned_backend` as a `speakers.base.Backend`.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import json
import math
import os
import shutil
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import flax.linen as nn
import flax.serialization
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from phinav_jax.buckets import padded_size
from phinav_jax.data.dataset import SplitData, group_paths
from phinav_jax.data.poses import path_poses
from phinav_jax.data.r2r_format import DatasetError, atomic_write_bytes, episodes_file
from phinav_jax.data.vocab import Vocab, tokenize
from phinav_jax.scoring.navclip.model import conv_kernel_init
from phinav_jax.serialization import config_from_json, config_to_json, restore_params
from phinav_jax.sim.env import NUM_ACTIONS, NavEnv
from phinav_jax.sim.frames import render_frames
from phinav_jax.speakers.base import Request
from phinav_jax.optim import log_row, warmup_cosine_adamw

PAD, UNK, BOS, EOS = Vocab.PAD, Vocab.UNK, Vocab.BOS, Vocab.EOS
PARAMS_FILE = "speaker.msgpack"
CONFIG_FILE = "speaker_config.json"
VOCAB_FILE = "speaker_vocab.json"
MODES = ("in_context", "zero_shot", "template")
VIEWS = ("mono", "pano")
NUM_VIEWS = {"mono": 1, "pano": 4}
# The paper's decoding settings (App. "Configuration of the Hindsight Speaker Agent").
SAMPLING = {"temperature": 0.75, "top_p": 0.9, "top_k": 50, "repetition_penalty": 1.1}

Params = Any  # a pytree of arrays, `init`'s result


class SpeakerFileError(ValueError):
    """A saved speaker is malformed, does not match its config, or was trained on another
    vocabulary."""


@dataclasses.dataclass(frozen=True)
class SpeakerConfig:
    """Sizes of the speaker. Frozen and hashable, so it can be a static argument of `jit`.

    The CNN (SAME padding, mean and max pooling) has the same parameters for any image size;
    `image_shape` is the (H, W) it was trained on, which the backend checks its frames against.
    """

    vocab_size: int
    max_len: int = 64  # decoded tokens, the EOS included
    max_frames: int = 32  # encoder steps after subsampling
    frame_stride: int = 2  # keep every n-th step of a path (and its last)
    image_shape: tuple[int, ...] = (32, 32)
    views: str = "mono"  # "mono" frames [H, W, 3] or "pano" [4, H, W, 3] per step
    channels: tuple[int, ...] = (16, 32, 64)
    strides: tuple[int, ...] = (2, 2, 2)
    kernel_size: int = 3
    frame_dim: int = 128  # a step's visual feature
    action_dim: int = 16  # a step's action embedding
    word_dim: int = 64
    encoder_hidden: int = 128  # per LSTM direction; the encoder states are twice this
    decoder_hidden: int = 256
    attention_dim: int = 128
    bucket_dim: int = 16
    # Length buckets of the instruction (words): < e0, [e0, e1), ..., >= e_last; then "no example".
    length_edges: tuple[int, ...] = (20, 25, 30, 35, 40)
    no_example_prob: float = 0.2  # training: the "no example" bucket instead of the true one
    dropout: float = 0.1

    def __post_init__(self):
        def fail(msg: str):
            raise ValueError(f"SpeakerConfig.{msg}")

        if self.vocab_size < len(Vocab.SPECIALS) + 1:
            fail(f"vocab_size must be >= {len(Vocab.SPECIALS) + 1}, got {self.vocab_size}")
        if self.max_len < 2:
            fail(f"max_len must be >= 2, got {self.max_len}")
        for name in ("max_frames", "frame_stride", "kernel_size", "frame_dim", "action_dim",
                     "word_dim", "encoder_hidden", "decoder_hidden", "attention_dim",
                     "bucket_dim"):
            if getattr(self, name) < 1:
                fail(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.views not in VIEWS:
            fail(f"views must be one of {VIEWS}, got {self.views!r}")
        if len(self.image_shape) != 2 or min(self.image_shape) < 1:
            fail(f"image_shape must be (H, W) with H, W >= 1, got {self.image_shape}")
        if len(self.channels) != len(self.strides) or not self.channels:
            fail(f"channels {self.channels} and strides {self.strides} must be non-empty and of "
                 "the same length")
        if min(self.channels) < 1 or min(self.strides) < 1:
            fail(f"channels {self.channels} and strides {self.strides} must be >= 1")
        edges = self.length_edges
        if any(e < 1 for e in edges) or any(b <= a for a, b in itertools.pairwise(edges)):
            fail(f"length_edges must be positive and strictly increasing, got {edges}")
        if not 0.0 <= self.no_example_prob <= 1.0:
            fail(f"no_example_prob must be in [0, 1], got {self.no_example_prob}")
        if not 0.0 <= self.dropout < 1.0:
            fail(f"dropout must be in [0, 1), got {self.dropout}")

    @property
    def num_buckets(self) -> int:
        """The length buckets and the "no example" bucket (the last)."""
        return len(self.length_edges) + 2

    @property
    def no_example_bucket(self) -> int:
        return len(self.length_edges) + 1

    @property
    def num_views(self) -> int:
        return NUM_VIEWS[self.views]

    @classmethod
    def preset(cls, size: str, vocab_size: int, **overrides: Any) -> SpeakerConfig:
        """The sizes of `experiments.configs.common`'s presets: "tiny" (tests), "small" (the
        default, for data/small on a CPU) and "r2r"; `overrides` replace single fields."""
        sizes: dict[str, dict[str, Any]] = {
            "tiny": {"max_len": 24, "max_frames": 8, "image_shape": (16, 16),
                     "channels": (8, 16), "strides": (2, 2), "frame_dim": 32, "action_dim": 8,
                     "word_dim": 16, "encoder_hidden": 32, "decoder_hidden": 64,
                     "attention_dim": 32, "bucket_dim": 8},
            "small": {},
            "r2r": {"max_len": 100, "max_frames": 48, "image_shape": (64, 64),
                    "channels": (32, 64, 64), "frame_dim": 256, "action_dim": 32,
                    "word_dim": 256, "encoder_hidden": 256, "decoder_hidden": 512,
                    "attention_dim": 256, "bucket_dim": 32},
        }
        if size not in sizes:
            raise ValueError(f"unknown speaker size {size!r}; expected one of {sorted(sizes)}")
        return cls(vocab_size=vocab_size, **{**sizes[size], **overrides})

    def to_json(self) -> dict[str, Any]:
        return config_to_json(self)

    @classmethod
    def from_json(cls, d: Any) -> SpeakerConfig:
        """Inverse of `to_json`; raises SpeakerFileError naming an unknown, missing or bad field."""
        return config_from_json(cls, d, SpeakerFileError)


def length_bucket(num_words: int | np.ndarray, config: SpeakerConfig) -> np.ndarray:
    """The length bucket (0 .. len(length_edges)) of instructions of `num_words` words."""
    return np.searchsorted(np.asarray(config.length_edges), num_words, side="right").astype(
        np.int32)


# STEPS


def select_steps(n: int, config: SpeakerConfig) -> np.ndarray:
    """The steps of an n-step path that the encoder sees: every `frame_stride`-th and the last,
    evenly thinned to `max_frames` when there are more; [T] i64, increasing, T >= 1."""
    n = max(int(n), 1)
    keep = np.unique(np.r_[np.arange(0, n, config.frame_stride), n - 1])
    if len(keep) > config.max_frames:
        keep = keep[np.unique(np.round(np.linspace(0, len(keep) - 1, config.max_frames))
                              .astype(np.int64))]
    return keep


def action_counts(actions: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """How often each action was executed from kept step j up to (not including) kept step j + 1
    (to the end for the last): [T, NUM_ACTIONS] f32. Invalid action ids are not counted."""
    actions = np.asarray(actions, np.int64).reshape(-1)
    bounds = np.r_[keep, max(len(actions), int(keep[-1]) + 1)]
    out = np.zeros((len(keep), NUM_ACTIONS), np.float32)
    for j in range(len(keep)):
        window = actions[bounds[j]: bounds[j + 1]]
        window = window[(window >= 0) & (window < NUM_ACTIONS)]
        out[j] = np.bincount(window, minlength=NUM_ACTIONS)
    return out


def prepare_steps(frames: np.ndarray, actions: np.ndarray,
                  config: SpeakerConfig) -> tuple[np.ndarray, np.ndarray]:
    """A path's frames [n, (4,) H, W, 3] and actions [n] -> the encoder's inputs: the kept frames
    [T, (4,) H, W, 3] u8 and their action counts [T, NUM_ACTIONS] f32."""
    keep = select_steps(len(frames), config)
    return np.asarray(frames)[keep], action_counts(actions, keep)


def pad_steps(items: Sequence[tuple[np.ndarray, np.ndarray]],
              steps: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`prepare_steps` results of several paths padded to `steps`: frames [B, steps, ...] u8,
    actions [B, steps, NUM_ACTIONS] f32, step_mask [B, steps] bool (a prefix of each row)."""
    b = len(items)
    frame_shape = items[0][0].shape[1:]
    frames = np.zeros((b, steps, *frame_shape), np.uint8)
    acts = np.zeros((b, steps, NUM_ACTIONS), np.float32)
    mask = np.zeros((b, steps), bool)
    for i, (f, a) in enumerate(items):
        t = min(len(f), steps)
        frames[i, :t], acts[i, :t], mask[i, :t] = f[:t], a[:t], True
    return frames, acts, mask


# MODULES


class FrameCNN(nn.Module):
    """Conv + ReLU layers, then mean and max pooling over the cells: [N, H, W, 3] u8 -> [N, 2C]."""

    config: SpeakerConfig

    @nn.compact
    def __call__(self, rgb: jax.Array) -> jax.Array:
        c = self.config
        x = rgb.astype(jnp.float32) / 255.0 - 0.5  # [N, H, W, 3]
        k = (c.kernel_size, c.kernel_size)
        for ch, s in zip(c.channels, c.strides):
            x = nn.relu(nn.Conv(ch, k, (s, s), "SAME", kernel_init=conv_kernel_init)(x))
        return jnp.concatenate([x.mean(axis=(1, 2)), x.max(axis=(1, 2))], -1)  # [N, 2C]


@struct.dataclass
class Memory:
    """The encoded path, computed once per batch by `Speaker.encode`."""

    states: jax.Array  # [B, T, 2 * encoder_hidden] f32, zero at padding
    keys: jax.Array  # [B, T, attention_dim] f32
    mask: jax.Array  # [B, T] bool


class Speaker(nn.Module):
    """The encoder-decoder; use the pure functions below rather than this module directly."""

    config: SpeakerConfig

    def setup(self) -> None:
        c = self.config
        self.cnn = FrameCNN(c)
        self.frame_norm = nn.LayerNorm()
        self.frame_proj = nn.Dense(c.frame_dim)
        # An embedding table read as a bag: counts [.., NUM_ACTIONS] @ table.
        self.action_table = self.param("action_table", nn.initializers.normal(1.0),
                                       (NUM_ACTIONS, c.action_dim))
        self.encoder = nn.Bidirectional(
            nn.RNN(nn.OptimizedLSTMCell(c.encoder_hidden)),
            nn.RNN(nn.OptimizedLSTMCell(c.encoder_hidden), reverse=True, keep_order=True),
        )
        self.key_proj = nn.Dense(c.attention_dim)
        self.bucket_embed = nn.Embed(c.num_buckets, c.bucket_dim,
                                     embedding_init=nn.initializers.normal(1.0))
        self.init_h = nn.Dense(c.decoder_hidden)
        self.init_c = nn.Dense(c.decoder_hidden)
        self.word_embed = nn.Embed(c.vocab_size, c.word_dim)
        self.cell = nn.OptimizedLSTMCell(c.decoder_hidden)
        self.query_proj = nn.Dense(c.attention_dim)
        self.combine = nn.Dense(c.decoder_hidden)
        self.out = nn.Dense(c.vocab_size)
        self.drop = nn.Dropout(c.dropout)

    def encode(self, frames: jax.Array, actions: jax.Array, step_mask: jax.Array,
               bucket: jax.Array, deterministic: bool = True):
        """frames [B, T, (V,) H, W, 3] u8, actions [B, T, NUM_ACTIONS] counts, step_mask [B, T]
        (a prefix), bucket [B] -> (Memory, the decoder's initial carry)."""
        c = self.config
        b, t = step_mask.shape
        flat = frames.reshape((-1, *frames.shape[-3:]))  # [B*T*V, H, W, 3]
        pooled = self.cnn(flat).reshape(b, t, -1)  # [B, T, V * 2C], the views side by side
        x = nn.gelu(self.frame_proj(self.frame_norm(pooled)))  # [B, T, frame_dim]
        a = actions.astype(jnp.float32) @ self.action_table  # [B, T, action_dim]
        x = self.drop(jnp.concatenate([x, a], -1), deterministic=deterministic)
        m = step_mask[..., None].astype(jnp.float32)  # [B, T, 1]
        lengths = jnp.maximum(jnp.sum(step_mask, 1, dtype=jnp.int32), 1)  # [B]
        states = self.encoder(x * m, seq_lengths=lengths) * m  # [B, T, 2E]
        keys = self.key_proj(states)  # [B, T, A]
        mean = jnp.sum(states, 1) / jnp.maximum(jnp.sum(m, 1), 1.0)  # [B, 2E]
        s = jnp.concatenate([mean, self.bucket_embed(bucket)], -1)  # the expert-in-context cue
        h0, c0 = jnp.tanh(self.init_h(s)), jnp.tanh(self.init_c(s))  # [B, decoder_hidden]
        feed = jnp.zeros((b, c.decoder_hidden), jnp.float32)  # the previous attentional state
        return Memory(states=states, keys=keys, mask=step_mask), (c0, h0, feed)

    def decode_step(self, memory: Memory, carry, token: jax.Array, deterministic: bool = True):
        """One decoder step: the previous token [B] -> (logits [B, vocab_size], carry)."""
        c_prev, h_prev, feed = carry
        e = self.word_embed(token)  # [B, word_dim]
        x = self.drop(jnp.concatenate([e, feed], -1), deterministic=deterministic)
        (c_new, h), _ = self.cell((c_prev, h_prev), x)  # [B, decoder_hidden]
        q = self.query_proj(h)  # [B, A]
        score = jnp.einsum("bta,ba->bt", memory.keys, q) / math.sqrt(q.shape[-1])  # [B, T]
        weight = jax.nn.softmax(jnp.where(memory.mask, score, -1e9), axis=-1)  # [B, T]
        ctx = jnp.einsum("bt,btd->bd", weight, memory.states)  # [B, 2E]
        feed = jnp.tanh(self.combine(jnp.concatenate([h, ctx], -1)))  # [B, decoder_hidden]
        logits = self.out(self.drop(feed, deterministic=deterministic))  # [B, vocab_size]
        return logits, (c_new, h, feed)

    def __call__(self, frames, actions, step_mask, bucket, token):
        memory, carry = self.encode(frames, actions, step_mask, bucket)
        return self.decode_step(memory, carry, token)[0]


# PURE API


def init(config: SpeakerConfig, key: jax.Array,
         obs_shape: tuple[int, int] | None = None) -> Params:
    """Initial parameters (flax's "params" collection).

    Args:
      config: the network sizes.
      key: PRNG key.
      obs_shape: (H, W) of the frames (`config.image_shape` if None); the parameters are the same
        for any size.
    """
    return _init(config, tuple(obs_shape or config.image_shape), key)


@functools.partial(jax.jit, static_argnums=(0, 1))
def _init(config: SpeakerConfig, obs_shape: tuple[int, int], key: jax.Array) -> Params:
    views = () if config.views == "mono" else (config.num_views,)
    frames = jnp.zeros((1, 1, *views, *obs_shape, 3), jnp.uint8)
    return Speaker(config).init(key, frames, jnp.zeros((1, 1, NUM_ACTIONS)), jnp.ones((1, 1), bool),
                                jnp.zeros((1,), jnp.int32), jnp.full((1,), BOS))["params"]


def num_params(params: Params) -> int:
    """The number of scalars in `params`."""
    return sum(int(x.size) for x in jax.tree_util.tree_leaves(params))


def _check_frames(config: SpeakerConfig, frames) -> None:
    want = 5 if config.views == "mono" else 6
    if frames.ndim != want or frames.shape[-1] != 3:
        raise ValueError(f"frames must be [B, T, {'' if want == 5 else '4, '}H, W, 3] for views="
                         f"{config.views!r}, got shape {tuple(frames.shape)}")


@functools.partial(jax.jit, static_argnums=(1,))
def loss(params: Params, config: SpeakerConfig, batch: dict[str, jax.Array],
         key: jax.Array | None = None) -> tuple[jax.Array, dict[str, jax.Array]]:
    """Teacher-forced token cross-entropy, averaged over the real (non-PAD) target tokens.

    Args:
      params: from `init`.
      config: the sizes.
      batch: frames [B, T, (4,) H, W, 3] u8, actions [B, T, NUM_ACTIONS] f32 (`action_counts`),
        step_mask [B, T] bool (a prefix), bucket [B] i32 and tokens [B, L] i32 (the target: the
        instruction's ids, then EOS, then PAD; `make_batch`).
      key: PRNG key of dropout; None (or `config.dropout == 0`): no dropout.

    Returns:
      The scalar loss and metrics: `loss`, `token_acc` (teacher-forced argmax accuracy) and
      `perplexity`.
    """
    _check_frames(config, batch["frames"])
    model = Speaker(config)
    deterministic = key is None or config.dropout == 0.0
    enc_key, dec_key = jax.random.split(key) if not deterministic else (None, None)
    variables = {"params": params}
    memory, carry = model.apply(
        variables, batch["frames"], batch["actions"], batch["step_mask"], batch["bucket"],
        deterministic, method=Speaker.encode, rngs={} if deterministic else {"dropout": enc_key})
    targets = batch["tokens"].astype(jnp.int32)  # [B, L]
    b, length = targets.shape
    inputs = jnp.concatenate([jnp.full((b, 1), BOS, jnp.int32), targets[:, :-1]], 1)  # [B, L]
    step_keys = (jax.random.split(dec_key, length) if not deterministic
                 else jnp.zeros((length,), jnp.uint32))

    def body(carry, xs):
        token, k = xs
        rngs = {} if deterministic else {"dropout": k}
        logits, carry = model.apply(variables, memory, carry, token, deterministic,
                                    method=Speaker.decode_step, rngs=rngs)
        return carry, logits

    _, logits = jax.lax.scan(body, carry, (inputs.T, step_keys))  # [L, B, V]
    logits = jnp.swapaxes(logits, 0, 1)  # [B, L, V]
    mask = (targets != PAD).astype(jnp.float32)  # [B, L]
    nll = optax.softmax_cross_entropy_with_integer_labels(logits, targets)  # [B, L]
    count = jnp.maximum(mask.sum(), 1.0)
    total = jnp.sum(nll * mask) / count
    acc = jnp.sum((jnp.argmax(logits, -1) == targets) * mask) / count
    return total, {"loss": total, "token_acc": acc, "perplexity": jnp.exp(total)}


# DECODING


def apply_repetition_penalty(logits: jax.Array, seen: jax.Array, penalty) -> jax.Array:
    """HF's `RepetitionPenaltyLogitsProcessor`: the logit of every token already generated
    (`seen` [..., V] bool) is divided by `penalty` where it is positive and multiplied by it where
    it is negative; others are unchanged."""
    penalised = jnp.where(logits < 0, logits * penalty, logits / penalty)
    return jnp.where(seen, penalised, logits)


def warp_logits(logits: jax.Array, temperature, top_k, top_p) -> jax.Array:
    """HF's sampling warpers in their order: temperature, top-k, top-p; removed tokens -inf.

    top-k keeps the tokens whose logit is >= the k-th largest (ties kept; `top_k <= 0`: off);
    top-p (nucleus) removes, in ascending order of probability, the tokens whose cumulative
    probability (of themselves and all less likely ones) is <= 1 - top_p, always keeping the most
    likely one (`top_p >= 1`: off).
    """
    logits = logits / temperature
    v = logits.shape[-1]
    kth = jnp.take(-jnp.sort(-logits, axis=-1), jnp.clip(top_k, 1, v) - 1, axis=-1)  # [...]
    logits = jnp.where((top_k > 0) & (logits < kth[..., None]), -jnp.inf, logits)
    order = jnp.argsort(logits, axis=-1)  # ascending
    sorted_logits = jnp.take_along_axis(logits, order, -1)
    cum = jnp.cumsum(jax.nn.softmax(sorted_logits, axis=-1), axis=-1)
    remove_sorted = (cum <= 1.0 - top_p) & (jnp.arange(v) < v - 1)  # the most likely stays
    remove = jnp.take_along_axis(remove_sorted, jnp.argsort(order, axis=-1), -1)
    return jnp.where((top_p < 1.0) & remove, -jnp.inf, logits)


def process_logits(logits: jax.Array, seen: jax.Array, temperature=0.75, top_k=50, top_p=0.9,
                   repetition_penalty=1.1) -> jax.Array:
    """The logits that `sample` draws from: PAD and BOS removed, then
    `apply_repetition_penalty` and `warp_logits`. logits [..., V], seen [..., V] bool."""
    logits = logits.at[..., jnp.array([PAD, BOS])].set(-jnp.inf)
    return warp_logits(apply_repetition_penalty(logits, seen, repetition_penalty),
                       temperature, top_k, top_p)


def sample(params: Params, config: SpeakerConfig, frames, actions, step_mask, bucket,
           key: jax.Array, temperature: float = 0.75, top_p: float = 0.9, top_k: int = 50,
           repetition_penalty: float = 1.1, greedy: bool = False) -> jax.Array:
    """Instructions for a batch of paths: tokens [B, max_len] i32, each row its words, then EOS,
    then PAD (a row that never emits EOS has max_len words).

    Args:
      params, config: the speaker.
      frames: [B, T, (4,) H, W, 3] u8; actions [B, T, NUM_ACTIONS]; step_mask [B, T] bool (a
        prefix; see `prepare_steps` and `pad_steps`).
      bucket: [B] i32, the length bucket to imitate (`length_bucket`) or
        `config.no_example_bucket`.
      key: PRNG key (unused when greedy).
      temperature, top_p, top_k, repetition_penalty: the paper's sampling settings by default
        (traced: changing them does not recompile).
      greedy: the argmax of the repetition-penalised logits (temperature, top-k and top-p do not
        change it), as HF's greedy search with a repetition penalty.
    """
    for name, value, ok in (("temperature", temperature, lambda x: x > 0),
                            ("top_p", top_p, lambda x: 0 < x <= 1),
                            ("repetition_penalty", repetition_penalty, lambda x: x > 0)):
        if isinstance(value, (int, float)) and not ok(value):
            raise ValueError(f"sample: {name}={value} is out of range")
    frames = jnp.asarray(frames)
    _check_frames(config, frames)
    return _sample(params, config, bool(greedy), frames, jnp.asarray(actions, jnp.float32),
                   jnp.asarray(step_mask, bool), jnp.asarray(bucket, jnp.int32), key,
                   jnp.float32(temperature), jnp.float32(top_p), jnp.int32(top_k),
                   jnp.float32(repetition_penalty))


@functools.partial(jax.jit, static_argnums=(1, 2))
def _sample(params, config: SpeakerConfig, greedy: bool, frames, actions, step_mask, bucket,
            key, temperature, top_p, top_k, repetition_penalty) -> jax.Array:
    model = Speaker(config)
    variables = {"params": params}
    memory, carry = model.apply(variables, frames, actions, step_mask, bucket, True,
                                method=Speaker.encode)
    b = step_mask.shape[0]
    v = config.vocab_size

    def body(state, k):
        token, carry, seen, done = state
        logits, carry = model.apply(variables, memory, carry, token, True,
                                    method=Speaker.decode_step)
        if greedy:
            logits = logits.at[:, jnp.array([PAD, BOS])].set(-jnp.inf)
            nxt = jnp.argmax(apply_repetition_penalty(logits, seen, repetition_penalty), -1)
        else:
            warped = process_logits(logits, seen, temperature, top_k, top_p, repetition_penalty)
            nxt = jax.random.categorical(k, warped, axis=-1)
        nxt = jnp.where(done, PAD, nxt).astype(jnp.int32)  # masked after EOS
        seen = seen | (jax.nn.one_hot(nxt, v, dtype=bool) & ~done[:, None])
        done = done | (nxt == EOS)
        return (nxt, carry, seen, done), nxt

    state = (jnp.full((b,), BOS, jnp.int32), carry, jnp.zeros((b, v), bool),
             jnp.zeros((b,), bool))
    _, tokens = jax.lax.scan(body, state, jax.random.split(key, config.max_len))
    return tokens.T  # [B, max_len]


def decode(vocab: Vocab, tokens: np.ndarray) -> list[str]:
    """`sample`'s rows as texts (up to the EOS)."""
    return [vocab.decode(row) for row in np.asarray(tokens)]


# SAVE / LOAD


def save(directory: str | Path, params: Params, config: SpeakerConfig, vocab: Vocab) -> None:
    """Writes the speaker (`speaker.msgpack`, `speaker_config.json`, `speaker_vocab.json`) into a
    temporary folder beside `directory`, then renames it to `directory`, so that a reader sees the
    old or the new speaker, never a mix. Other files already in `directory` are kept."""
    if len(vocab) != config.vocab_size:
        raise ValueError(f"save: the vocabulary has {len(vocab)} words, config.vocab_size is "
                         f"{config.vocab_size}")
    directory = Path(directory)
    files = {
        PARAMS_FILE: flax.serialization.to_bytes(jax.tree.map(np.asarray, params)),
        CONFIG_FILE: (json.dumps(config.to_json(), indent=1, sort_keys=True) + "\n").encode(),
        VOCAB_FILE: (json.dumps(vocab.to_json()) + "\n").encode(),
    }
    if directory.exists() and not directory.is_dir():
        raise NotADirectoryError(f"{directory}: exists and is not a folder")
    directory.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{directory.name}.tmp-", dir=directory.parent))
    try:
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o777 & ~umask)
        for name, data in files.items():
            atomic_write_bytes(tmp / name, data)
        if not directory.exists():
            os.rename(tmp, directory)
            return
        old = Path(tempfile.mkdtemp(prefix=f".{directory.name}.old-", dir=directory.parent))
        os.rmdir(old)  # a free name for the old folder
        os.rename(directory, old)
        os.rename(tmp, directory)
        for entry in old.iterdir():  # keep what else was there (metrics.json, ...)
            if entry.name not in files:
                os.rename(entry, directory / entry.name)
        shutil.rmtree(old)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise SpeakerFileError(f"{path}: not valid JSON ({e})") from e


def load(directory: str | Path) -> tuple[Params, SpeakerConfig, Vocab]:
    """Inverse of `save`: (params, config, vocab).

    Raises:
      FileNotFoundError: naming the missing folder or file.
      SpeakerFileError (a ValueError): naming the file and the field that is malformed, the
        parameter that does not match the config, or a vocabulary of another size.
    """
    directory = Path(directory)
    if not directory.is_dir():
        raise FileNotFoundError(f"{directory}: speaker folder not found; train one with "
                                "`python -m experiments.train_speaker --out=...`")
    paths = {name: directory / name for name in (CONFIG_FILE, VOCAB_FILE, PARAMS_FILE)}
    for path in paths.values():
        if not path.is_file():
            raise FileNotFoundError(f"{path}: not found; is {directory} a folder written by "
                                    "`learned.save` (python -m experiments.train_speaker)?")
    config_path, vocab_path, params_path = (paths[n] for n in (CONFIG_FILE, VOCAB_FILE,
                                                                PARAMS_FILE))
    try:
        config = SpeakerConfig.from_json(_read_json(config_path))
    except SpeakerFileError as e:
        msg = str(e)
        raise SpeakerFileError(msg if msg.startswith(str(config_path))
                               else f"{config_path}: {msg}") from e
    try:
        vocab = Vocab.from_json(_read_json(vocab_path))
    except SpeakerFileError:
        raise
    except ValueError as e:
        raise SpeakerFileError(f"{vocab_path}: {e}") from e
    if len(vocab) != config.vocab_size:
        raise SpeakerFileError(f"{vocab_path}: {len(vocab)} words, but field 'vocab_size' of "
                               f"{config_path} is {config.vocab_size}")
    template = jax.eval_shape(lambda: init(config, jax.random.key(0)))
    params = restore_params(params_path, template, config_path, SpeakerFileError)
    return params, config, vocab


def check_vocab(speaker_vocab: Vocab, vocab: Vocab, where: str | Path) -> None:
    """Raises SpeakerFileError unless the speaker's vocabulary is `vocab` (ids must agree)."""
    if speaker_vocab == vocab:
        return
    a, b = speaker_vocab.itos, vocab.itos
    i = next((i for i, (x, y) in enumerate(zip(a, b)) if x != y), min(len(a), len(b)))
    first = (f"id {i} is {a[i] if i < len(a) else '(none)'!r} in the speaker's, "
             f"{b[i] if i < len(b) else '(none)'!r} in the given one")
    raise SpeakerFileError(f"{where}: the speaker's vocabulary ({len(a)} words) differs from the "
                           f"given one ({len(b)} words): {first}; train the speaker on this "
                           "dataset (python -m experiments.train_speaker)")


# THE BACKEND


class LearnedSpeaker:
    """The learned speaker as a `speakers.base.Backend`: one text per Request.

    Requests are described in chunks of `batch_size`, each padded to a power-of-two batch and a
    multiple of 8 encoder steps (capped at `max_frames`), so few programs are compiled.
    """

    needs_frames = True
    runs_on_device = True  # its generation is a JAX program: Stage 2 holds the device till done

    def __init__(self, params: Params, config: SpeakerConfig, vocab: Vocab,
                 mode: str = "in_context", batch_size: int = 32, greedy: bool = False,
                 sampling: dict | None = None, where: str = "learned speaker"):
        check_mode(mode)
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        if len(vocab) != config.vocab_size:
            raise SpeakerFileError(f"{where}: vocabulary of {len(vocab)} words for "
                                   f"vocab_size {config.vocab_size}")
        self.params, self.config, self.vocab = params, config, vocab
        self.mode, self.batch_size, self.greedy = mode, int(batch_size), bool(greedy)
        self.sampling = {**SAMPLING, **(sampling or {})}
        unknown = sorted(set(self.sampling) - set(SAMPLING))
        if unknown:
            raise ValueError(f"unknown sampling option {unknown[0]!r}; expected {sorted(SAMPLING)}")
        self.where = where

    def bucket(self, request: Request) -> int:
        """in_context: the example's length bucket (the "no example" one without an example);
        zero_shot: the "no example" bucket."""
        if self.mode == "zero_shot" or request.example is None:
            return self.config.no_example_bucket
        return int(length_bucket(len(tokenize(request.example)), self.config))

    def frame_steps(self, n: int) -> np.ndarray:
        """The steps of an n-step path whose frames the encoder reads (`select_steps`): a
        caller may render only these and pass them with `Request.frame_steps`."""
        return select_steps(n, self.config)

    def _steps(self, i: int, r: Request) -> tuple[np.ndarray, np.ndarray]:
        c = self.config
        if r.frames is None:
            raise ValueError(f"request {i}: the learned speaker needs the frames of the path "
                             "(Request.frames)")
        frames = np.asarray(r.frames)
        shape = (*((c.num_views,) if c.views == "pano" else ()), *c.image_shape, 3)
        if frames.ndim != len(shape) + 1 or frames.shape[1:] != shape or len(frames) < 1:
            raise ValueError(f"request {i}: frames of shape {frames.shape}, expected "
                             f"[n >= 1, {', '.join(map(str, shape))}] (views={c.views!r}, "
                             f"image_shape={c.image_shape} as trained)")
        actions = np.asarray(r.actions).reshape(-1)
        if frames.dtype != np.uint8:
            frames = np.clip(frames, 0, 255).astype(np.uint8)
        if r.frame_steps is None:
            if len(actions) != len(frames):
                raise ValueError(f"request {i}: {len(actions)} actions for {len(frames)} "
                                 "frames")
            return prepare_steps(frames, actions, c)
        keep = self.frame_steps(len(actions))
        if not np.array_equal(np.asarray(r.frame_steps), keep):
            raise ValueError(f"request {i}: frame_steps {np.asarray(r.frame_steps).tolist()} "
                             f"are not the steps the speaker reads of a {len(actions)}-step "
                             f"path ({keep.tolist()}; LearnedSpeaker.frame_steps)")
        if len(frames) != len(keep):
            raise ValueError(f"request {i}: {len(frames)} frames for {len(keep)} frame_steps")
        return frames, action_counts(actions, keep)

    def __call__(self, requests: Sequence[Request], rng: np.random.Generator) -> list[str | None]:
        c = self.config
        out: list[str | None] = []
        for s in range(0, len(requests), self.batch_size):
            chunk = list(requests[s: s + self.batch_size])
            items = [self._steps(s + i, r) for i, r in enumerate(chunk)]
            buckets = [self.bucket(r) for r in chunk]
            steps = min(c.max_frames, 8 * math.ceil(max(len(f) for f, _ in items) / 8))
            size = padded_size(len(chunk), self.batch_size)
            items += [items[0]] * (size - len(chunk))  # padding rows, dropped below
            buckets += [buckets[0]] * (size - len(chunk))
            frames, actions, mask = pad_steps(items, steps)
            key = jax.random.key(int(rng.integers(0, 2**31 - 1)))
            tokens = sample(self.params, c, frames, actions, mask, np.asarray(buckets, np.int32),
                            key, greedy=self.greedy, **self.sampling)
            out += decode(self.vocab, np.asarray(tokens)[: len(chunk)])
        return out


def check_mode(mode: str) -> None:
    if mode == "template":
        raise ValueError("the learned speaker has no 'template' mode: it writes free text from "
                         "the frames (use mode 'in_context' or 'zero_shot', or the narrator "
                         "speaker for templates)")
    if mode not in MODES:
        raise ValueError(f"unknown speaker mode {mode!r}; expected one of {MODES}")


def learned_backend(directory: str | Path, mode: str = "in_context", views: str = "mono",
                    batch_size: int = 32, vocab: Vocab | None = None, greedy: bool = False,
                    **sampling: Any) -> LearnedSpeaker:
    """The speaker saved in `directory` (`save`) as a Backend.

    Args:
      directory: a folder written by `save` (python -m experiments.train_speaker --out=...).
      mode: "in_context" (imitate the length of each Request's expert example) or "zero_shot"
        (the "no example" bucket); "template" raises ValueError.
      views: the frames the Requests will carry ("mono" or "pano"); must be what it was trained on.
      batch_size: Requests decoded at once.
      vocab: the dataset's vocabulary; if given it must be the speaker's (SpeakerFileError).
      greedy: argmax decoding instead of the paper's sampling.
      **sampling: temperature / top_p / top_k / repetition_penalty overrides.
    """
    check_mode(mode)
    params, config, speaker_vocab = load(directory)
    if views != config.views:
        raise SpeakerFileError(f"{Path(directory) / CONFIG_FILE}: field 'views' is "
                               f"{config.views!r}, the requests will carry {views!r} frames")
    if vocab is not None:
        check_vocab(speaker_vocab, vocab, Path(directory) / VOCAB_FILE)
    return LearnedSpeaker(params, config, speaker_vocab, mode, batch_size, greedy, sampling,
                          where=str(directory))


# TRAINING DATA


@dataclasses.dataclass
class SpeakerData:
    """A split's ground-truth paths (K, padded to T encoder steps) and instructions (N)."""

    split: str
    frames: np.ndarray  # [K, T, (4,) H, W, 3] u8, zero at padding
    actions: np.ndarray  # [K, T, NUM_ACTIONS] f32 action counts
    step_mask: np.ndarray  # [K, T] bool
    episode_path: np.ndarray  # [N] i32, the path of each episode
    tokens: np.ndarray  # [N, max_len] i32, the instruction's ids, EOS, PAD
    num_words: np.ndarray  # [N] i32, the instruction's tokens (before any cut)
    texts: list[str]  # [N] the instructions

    @property
    def num_paths(self) -> int:
        return len(self.frames)

    def references(self) -> list[list[str]]:
        """The instructions of each path: [K] lists."""
        refs: list[list[str]] = [[] for _ in range(self.num_paths)]
        for p, t in zip(self.episode_path, self.texts):
            refs[int(p)].append(t)
        return refs


def target_tokens(ids: np.ndarray, max_len: int) -> np.ndarray:
    """A row of instruction ids (PAD-padded) -> the decoder's target: the ids cut to max_len - 1,
    EOS, PAD; [max_len] i32."""
    ids = np.asarray(ids)[np.asarray(ids) != PAD][: max_len - 1]
    out = np.zeros(max_len, np.int32)
    out[: len(ids)] = ids
    out[len(ids)] = EOS
    return out


def speaker_data(split: SplitData, env: NavEnv, config: SpeakerConfig, vocab: Vocab | None = None,
                 chunk: int = 256) -> SpeakerData:
    """Renders the kept steps (`select_steps`) of each ground-truth path of `split`, once per
    path, and pairs each of its instructions with it.

    Args:
      split: a loaded split.
      env: an env with `EnvConfig(semantic=True)` (what `sim.frames.render_frames` reads), of the
        config's views and image size.
      config: the speaker's sizes.
      vocab: the speaker's vocabulary (the train split's); the split's must be the same.
      chunk: frames rendered at once.
    """
    cam = env.config.camera
    if env.config.views != config.views or (cam.height, cam.width) != tuple(config.image_shape):
        raise ValueError(f"speaker_data: the env renders {env.config.views} {cam.height}x"
                         f"{cam.width} frames, the speaker takes {config.views} "
                         f"{config.image_shape[0]}x{config.image_shape[1]}")
    if not env.config.semantic:
        raise ValueError("speaker_data needs an env with EnvConfig(semantic=True)")
    vocab = split.vocab if vocab is None else vocab
    if vocab != split.vocab:
        raise DatasetError(f"{episodes_file(split.data_dir, split.split)}: field "
                           "'instruction_vocab' differs from the speaker's vocabulary")
    episode_path, first = group_paths(split)
    poses, scene_of, counts, lens = [], [], [], []
    for i in first:
        pose = path_poses(split, i)  # [n + 1, 3]; checks the ground truth
        actions = np.asarray(split.gt[str(split.episodes[i]["episode_id"])]["actions"], np.int64)
        pose = pose[: max(len(actions), 1)]  # the pose each action starts from
        keep = select_steps(len(pose), config)
        poses.append(pose[keep])
        scene_of.append(np.full(len(keep), split.scene_index[i], np.int32))
        counts.append(action_counts(actions, keep))
        lens.append(len(keep))
    rgb = render_frames(env, split.scenes, np.concatenate(scene_of), np.concatenate(poses),
                        chunk)["rgb"]
    t = max(lens)
    k = len(first)
    frames = np.zeros((k, t, *rgb.shape[1:]), np.uint8)
    acts = np.zeros((k, t, NUM_ACTIONS), np.float32)
    mask = np.zeros((k, t), bool)
    start = 0
    for p, n in enumerate(lens):
        frames[p, :n], acts[p, :n], mask[p, :n] = rgb[start: start + n], counts[p], True
        start += n
    ids = split.instruction_tokens
    return SpeakerData(
        split=split.split, frames=frames, actions=acts, step_mask=mask,
        episode_path=episode_path,
        tokens=np.stack([target_tokens(row, config.max_len) for row in ids]),
        num_words=np.sum(ids != PAD, 1).astype(np.int32),
        texts=[ep["instruction"]["instruction_text"] for ep in split.episodes],
    )


def make_batch(data: SpeakerData, rng: np.random.Generator, batch_size: int,
               config: SpeakerConfig) -> dict[str, np.ndarray]:
    """A training batch of `batch_size` instructions drawn uniformly, each with its path; the
    bucket is the instruction's length bucket, or with probability `config.no_example_prob` the
    "no example" bucket."""
    idx = rng.integers(len(data.episode_path), size=batch_size)
    path = data.episode_path[idx]
    bucket = length_bucket(data.num_words[idx], config)
    bucket = np.where(rng.random(batch_size) < config.no_example_prob, config.no_example_bucket,
                      bucket).astype(np.int32)
    return {"frames": data.frames[path], "actions": data.actions[path],
            "step_mask": data.step_mask[path], "bucket": bucket, "tokens": data.tokens[idx]}


# TRAINING


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Optimiser of `fit` (hashable: a static argument of `train_step`)."""

    steps: int = 300
    batch_size: int = 32
    lr: float = 2e-3
    warmup: int = 30
    weight_decay: float = 1e-4


def optimizer(tc: TrainConfig) -> optax.GradientTransformation:
    """`phinav_jax.optim.warmup_cosine_adamw` with `tc`'s rate, warm-up, steps and decay."""
    return warmup_cosine_adamw(tc.lr, tc.warmup, tc.steps, tc.weight_decay)


@functools.partial(jax.jit, static_argnums=(3, 4))
def train_step(params: Params, opt_state: optax.OptState, batch: dict[str, jax.Array],
               config: SpeakerConfig, tc: TrainConfig, key: jax.Array):
    """One optimiser step: (params, opt_state, metrics)."""
    (_, metrics), grads = jax.value_and_grad(loss, has_aux=True)(params, config, batch, key)
    updates, opt_state = optimizer(tc).update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state, metrics


def fit(data: SpeakerData, config: SpeakerConfig, tc: TrainConfig = TrainConfig(), seed: int = 0,
        params: Params | None = None, log=print,
        log_every: int = 100) -> tuple[Params, list[dict[str, float]]]:
    """Trains from `init` (or `params`) for `tc.steps` steps on `data`.

    Returns:
      The params and the metrics of every `log_every`-th step (and the last).
    """
    if params is None:
        params = init(config, jax.random.key(seed), data.frames.shape[-3:-1])
    opt_state = optimizer(tc).init(params)
    rng = np.random.default_rng(seed)
    key = jax.random.key(seed + 1)
    history = []
    for step in range(tc.steps):
        key, sub = jax.random.split(key)
        params, opt_state, metrics = train_step(params, opt_state,
                                                make_batch(data, rng, tc.batch_size, config),
                                                config, tc, sub)
        if step % log_every == 0 or step == tc.steps - 1:
            log_row(history, step, metrics, log)
    return params, history


def generate(params: Params, config: SpeakerConfig, data: SpeakerData, bucket: np.ndarray,
             key: jax.Array, greedy: bool = False, batch_size: int = 64,
             **sampling: Any) -> np.ndarray:
    """`sample` of every path of `data` with buckets [K], in fixed-size batches; [K, max_len]."""
    k = data.num_paths
    size = padded_size(k, batch_size)
    opts = {**SAMPLING, **sampling}
    out = []
    for i, s in enumerate(range(0, k, size)):
        idx = np.arange(s, min(s + size, k))
        pad = np.concatenate([idx, np.repeat(idx[:1], size - len(idx))])
        tokens = sample(params, config, data.frames[pad], data.actions[pad],
                        data.step_mask[pad], np.asarray(bucket, np.int32)[pad],
                        jax.random.fold_in(key, i), greedy=greedy, **opts)
        out.append(np.asarray(tokens)[: len(idx)])
    return np.concatenate(out)
