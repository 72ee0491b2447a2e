"""The hindsight `Speaker` protocol of Stage 2 (paper Sec. 3.3): a batch of executed trajectories,
each with one expert example (tau*, I*) sampled from the training set, in; one instruction I_H
each, out. Its scorer counterpart is scoring/base.py's `Scorer`.

A speaker declares what it needs of Stage 2 as a frozen value (`SpeakerNeeds`), so the stage
renders pixels or holds the device only for those that ask. A plain callable
`speaker(requests, rng)` is a speaker that needs nothing (`speaker_needs`).

A speaker returns None (or raises) where it fails; `speak` turns failures, timeouts and empty
texts into None and counts them, so that the trainer gives those episodes lambda = 0.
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
