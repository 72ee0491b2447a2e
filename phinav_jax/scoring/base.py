"""The `Scorer` protocol of Stage 2 (paper Sec. 3.4): B hindsight pairs (an executed path and
its I_H) in, Eq. 7's weight lambda of each out. A scorer declares what it needs of Stage 2
(`ScorerNeeds`: the paths' frames on the host, I_H's landmark phrases), so the stage renders or
parses only for those that ask. `FixedLambda` is the scorer of one constant lambda
(`phinav.lambda_mode = "fixed"`); the TIAW scorers of Eqs. 2-5 are scoring/scorers.py's.
"""

from __future__ import annotations

import dataclasses
from typing import Protocol, runtime_checkable

import numpy as np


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
