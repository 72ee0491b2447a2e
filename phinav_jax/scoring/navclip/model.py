"""NavCLIP's dual encoder: the frame encoder f and the text encoder g of TIAW (paper Sec. 3.4,
Eqs. 2-4), its config and its pure functional API.

The flax modules sit behind a pure API in the style of `phinav_jax.policy.cma`: a frozen
(hashable, static for `jax.jit`) config, `init(config, key, obs_shape) -> params` and pure apply
functions; `embed_frames` and `embed_text` return L2-normalised embeddings for any leading axes,
so their cosine similarities are dot products (`phinav_jax.scoring.tiaw` normalises again;
harmless).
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

from phinav_jax.buckets import padded_size
from phinav_jax.serialization import config_from_json, config_to_json

PAD = 0  # token id of padding (`phinav_jax.data.vocab.Vocab.PAD`)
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
        return unit(self.frame_encoder(rgb))

    def embed_text(self, tokens: jax.Array) -> jax.Array:  # [B, L] -> [B, D]
        return unit(self.text_encoder(tokens))

    def __call__(self, rgb: jax.Array, tokens: jax.Array) -> tuple[jax.Array, jax.Array]:
        return self.embed_frames(rgb), self.embed_text(tokens)


def unit(x: jax.Array) -> jax.Array:
    """x scaled to unit L2 norm along its last axis (a zero row stays zero); [..., D]."""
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
