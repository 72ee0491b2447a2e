"""The two protocols of Stage 2 (paper Secs. 3.3-3.4): a hindsight `Speaker` (a batch of executed
trajectories, each with one expert example (tau*, I*) sampled from the training set, in; one
instruction I_H each, out) and a `Scorer` (the pairs in; Eq. 7's weight lambda of each out).

Each declares what it needs of Stage 2 as a frozen value (`SpeakerNeeds`, `ScorerNeeds`), so the
stage renders pixels, parses landmarks or holds the device only for those that ask. A plain
callable `speaker(requests, rng)` is a speaker that needs nothing (`speaker_needs`).

A speaker returns None (or raises) where it fails; `speak` turns failures, timeouts and empty
texts into None and counts them, so that the trainer gives those episodes lambda = 0.
`FixedLambda` is the scorer of a constant lambda (`phinav.lambda_mode = "fixed"`); the TIAW
scorers (navclip on the device, transformers' CLIP on the host) are training/hindsight.py's.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence
from typing import Protocol, runtime_checkable

import numpy as np

from phinav_jax.scenes.house import House


@dataclasses.dataclass(frozen=True)
class Request:
    """One trajectory to describe."""

    house: House
    pose: np.ndarray  # [n, 3] f32 (x, y, yaw) of the valid steps
    actions: np.ndarray  # [n] i32 executed actions
    example: str | None  # the expert example's instruction I* (None: zero-shot)
    example_pose: np.ndarray | None = None  # [m, 3] (x, y, yaw) along the example's path tau*
    # Pixels, only for a speaker whose `SpeakerNeeds.frames` is True (lvlm, learned): the
    # executed path's observations [n, H, W, 3] u8 (mono) or [n, 4, H, W, 3] u8 (pano, views at
    # 0/90/180/270 deg); the expert example's along tau* only for one whose
    # `SpeakerNeeds.example_frames` is True too (lvlm; None in zero-shot mode; the learned
    # speaker reads the example's tokens, not its frames).
    frames: np.ndarray | None = None
    example_frames: np.ndarray | None = None
    # The steps `frames` are of ([k] increasing indices into pose/actions), for a speaker with
    # `SpeakerNeeds.frame_steps` (learned): only the steps its `frame_steps(n)` names are
    # rendered and copied. None: `frames` holds every step.
    frame_steps: np.ndarray | None = None
    instruction: str | None = None  # the episode's own instruction (the C1 control's text)


@dataclasses.dataclass(frozen=True)
class SpeakerNeeds:
    """What a speaker needs of Stage 2 besides the poses and actions of `Request`."""

    frames: bool = False  # the executed path's pixels (`Request.frames`)
    example_frames: bool = False  # also the expert example's along tau* (in context)
    frame_steps: bool = False  # it reads only the steps `speaker.frame_steps(n)` names
    on_device: bool = False  # its generation runs device programs (holds the device till done)


@runtime_checkable
class Speaker(Protocol):
    """`speaker(requests, rng) -> one text (or None where it failed) per request`."""

    needs: SpeakerNeeds

    def __call__(self, requests: Sequence[Request],
                 rng: np.random.Generator) -> list[str | None]: ...


Backend = Callable[[Sequence[Request], np.random.Generator], list[str | None]]


def speaker_needs(speaker: Speaker | Backend) -> SpeakerNeeds:
    """The speaker's declared `needs`; a plain callable (no `needs`) needs nothing."""
    needs = getattr(speaker, "needs", None)
    if needs is None:
        return SpeakerNeeds()
    if not isinstance(needs, SpeakerNeeds):
        raise TypeError(f"speaker {type(speaker).__name__}: `needs` must be a SpeakerNeeds, got "
                        f"{type(needs).__name__}")
    return needs


@dataclasses.dataclass(frozen=True)
class ScorerNeeds:
    """What a scorer needs of Stage 2 besides the texts, their tokens and the paths' poses."""

    frames: bool = False  # every valid step's pixels on the host (`Pairs.frames`)
    landmarks: bool = False  # I_H's landmark phrases (`Pairs.landmarks`, spaCy)


@dataclasses.dataclass(frozen=True)
class Pairs:
    """B hindsight pairs (an executed path and its I_H) to score."""

    episodes: np.ndarray  # [B] i32 train episode of each path (its scene)
    pose: np.ndarray  # [B, T, 3] f32 the executed paths
    mask: np.ndarray  # [B, T] bool valid steps (step 0 always)
    texts: list[str]  # B I_H ("" where the speaker failed)
    tokens: np.ndarray  # [B, L] i32 I_H in the run's vocabulary
    landmarks: list[tuple[str, ...]] | None = None  # ScorerNeeds.landmarks: each I_H's phrases
    frames: np.ndarray | None = None  # ScorerNeeds.frames: [B, T', (4,) H, W, 3] u8, T' <= T


@dataclasses.dataclass(frozen=True)
class Scored:
    """A scorer's answer for B pairs."""

    lam: np.ndarray  # [B] f32 Eq. 7's weight of each pair: finite and >= 0
    records: list[dict]  # B dicts: what hindsight.jsonl records of each pair besides its lambda
    stats: dict  # counts and means of the batch (Stage 2's stats)


@runtime_checkable
class Scorer(Protocol):
    """`scorer(pairs) -> Scored`: lambda of each hindsight pair."""

    needs: ScorerNeeds

    def __call__(self, pairs: Pairs) -> Scored: ...


@dataclasses.dataclass(frozen=True)
class FixedLambda:
    """The scorer of one constant lambda for every pair (`phinav.lambda_mode = "fixed"`)."""

    value: float
    needs: ScorerNeeds = ScorerNeeds()

    def __call__(self, pairs: Pairs) -> Scored:
        n = len(pairs.texts)
        return Scored(lam=np.full(n, self.value, np.float32), records=[{} for _ in range(n)],
                      stats={})


@dataclasses.dataclass
class SpeakStats:
    requests: int = 0
    failures: int = 0  # raised, timed out or returned empty text
    seconds: float = 0.0


def speak(backend: Speaker | Backend, requests: Sequence[Request], rng: np.random.Generator,
          stats: SpeakStats, timeout_s: float | None = None) -> list[str | None]:
    """The backend's texts, with every failure as None (counted in `stats`)."""
    t0 = time.time()
    try:
        out = list(backend(requests, rng))
        if len(out) != len(requests):
            raise ValueError(f"speaker returned {len(out)} texts for {len(requests)} requests")
    except Exception:  # noqa: BLE001 - a failing speaker costs the hindsight pass, not the run
        out = [None] * len(requests)
    took = time.time() - t0
    if timeout_s is not None and took > timeout_s:
        out = [None] * len(requests)
    out = [t if isinstance(t, str) and t.strip() else None for t in out]
    stats.requests += len(requests)
    stats.failures += sum(t is None for t in out)
    stats.seconds += took
    return out
