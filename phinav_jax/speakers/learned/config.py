"""The learned speaker's sizes (`SpeakerConfig`, static under `jit`), its modes, views and the
paper's sampling settings, and the instruction length buckets of its expert-in-context cue."""

from __future__ import annotations

import dataclasses
import itertools
from typing import Any

import numpy as np

from phinav_jax.data.vocab import Vocab
from phinav_jax.serialization import config_from_json, config_to_json

PAD, UNK, BOS, EOS = Vocab.PAD, Vocab.UNK, Vocab.BOS, Vocab.EOS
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
    no_example_prob: float = 0.2  # training: no example (and its bucket) instead of one
    # Tokens of the expert example instruction I* read in context (its own encoder, attended to
    # by the decoder); 0: only its length bucket, as the speakers saved before this field.
    example_len: int = 48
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
        if self.example_len < 0:
            fail(f"example_len must be >= 0, got {self.example_len}")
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
                     "attention_dim": 32, "bucket_dim": 8, "example_len": 12},
            "small": {},
            "r2r": {"max_len": 100, "max_frames": 48, "image_shape": (64, 64),
                    "channels": (32, 64, 64), "frame_dim": 256, "action_dim": 32,
                    "word_dim": 256, "encoder_hidden": 256, "decoder_hidden": 512,
                    "attention_dim": 256, "bucket_dim": 32, "example_len": 80},
        }
        if size not in sizes:
            raise ValueError(f"unknown speaker size {size!r}; expected one of {sorted(sizes)}")
        return cls(vocab_size=vocab_size, **{**sizes[size], **overrides})

    def to_json(self) -> dict[str, Any]:
        return config_to_json(self)

    @classmethod
    def from_json(cls, d: Any) -> SpeakerConfig:
        """Inverse of `to_json`; raises SpeakerFileError naming an unknown, missing or bad field.
        A config without `example_len` (saved before the example encoder) reads it as 0."""
        if isinstance(d, dict) and "example_len" not in d:
            d = {**d, "example_len": 0}  # the on-disk format of speakers trained before it
        return config_from_json(cls, d, SpeakerFileError)


def length_bucket(num_words: int | np.ndarray, config: SpeakerConfig) -> np.ndarray:
    """The length bucket (0 .. len(length_edges)) of instructions of `num_words` words."""
    return np.searchsorted(np.asarray(config.length_edges), num_words, side="right").astype(
        np.int32)


