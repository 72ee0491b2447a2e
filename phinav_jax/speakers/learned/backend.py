"""The learned speaker as a `speakers.base.Backend` (`LearnedSpeaker`, `learned_backend`): the
frames of the executed path and, in context, the expert example instruction's tokens in; one text
per request out."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax
import numpy as np

from phinav_jax.data.vocab import Vocab, tokenize
from phinav_jax.buckets import padded_size
from phinav_jax.speakers.base import Request, SpeakerNeeds
from phinav_jax.speakers.learned.config import (MODES, SAMPLING, Params, SpeakerConfig,
                                                SpeakerFileError, length_bucket)
from phinav_jax.speakers.learned.data import (action_counts, encode_example, pad_steps,
                                              prepare_steps, select_steps)
from phinav_jax.speakers.learned.decoding import decode, sample
from phinav_jax.speakers.learned.io import CONFIG_FILE, VOCAB_FILE, check_vocab, load

# THE BACKEND


class LearnedSpeaker:
    """The learned speaker as a `speakers.base.Backend`: one text per Request.

    Requests are described in chunks of `batch_size`, each padded to a power-of-two batch and a
    multiple of 8 encoder steps (capped at `max_frames`), so few programs are compiled.
    """

    # frames of the steps `frame_steps` names; its generation is a JAX program, so Stage 2 holds
    # the device till it is done
    needs = SpeakerNeeds(frames=True, frame_steps=True, on_device=True)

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

    def example(self, request: Request) -> np.ndarray:
        """in_context: the example instruction's tokens as the encoder reads them
        ([example_len] i32, PAD after them); zero_shot (or no example): all PAD, whatever the
        request's example."""
        text = None if self.mode == "zero_shot" else request.example
        return encode_example(self.vocab, text, self.config)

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
            examples = [self.example(r) for r in chunk]
            steps = min(c.max_frames, 8 * math.ceil(max(len(f) for f, _ in items) / 8))
            size = padded_size(len(chunk), self.batch_size)
            items += [items[0]] * (size - len(chunk))  # padding rows, dropped below
            buckets += [buckets[0]] * (size - len(chunk))
            examples += [examples[0]] * (size - len(chunk))
            frames, actions, mask = pad_steps(items, steps)
            key = jax.random.key(int(rng.integers(0, 2**31 - 1)))
            tokens = sample(self.params, c, frames, actions, mask, np.asarray(buckets, np.int32),
                            np.stack(examples).reshape(size, c.example_len),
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
      mode: "in_context" (read each Request's expert example: its tokens and length bucket) or
        "zero_shot" (no example); "template" raises ValueError.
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


