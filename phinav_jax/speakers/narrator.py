"""The `narrator` hindsight speaker: privileged, it reads the simulator's truth along the executed
path (rooms, turns, landmarks in view: `data.path_facts`) and puts it into words.

Modes, matching the LVLM speaker's (paper Sec. 3.3 and Table 4):
  in_context  imitates the sampled expert example's style and granularity: of the annotator's
              personas, the text whose length is closest to the example's is kept;
  zero_shot   no example: a style unlike the training set's (the other of r2r / rxr);
  template    one fixed template, the same sentence frames for every path.
`hallucination_rate` swaps each landmark mention for a category never seen on the path and
`omission_rate` leaves landmarks out, to make speakers of known faithfulness for TIAW's tests.
Each mention is swapped independently, so at a rate of 0.5 a path that names one or two
landmarks often keeps its faithful text; `min_hallucinations` (the fewest mentions swapped when
the rate is above 0) makes every corrupted text hold a hallucination, as the landmark-swap hard
negatives of `scoring.navclip.swap_landmarks` do.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
import multiprocessing
from collections.abc import Callable

import numpy as np

from phinav_jax.data import annotator
from phinav_jax.data.path_facts import Landmark, PathDescription, describe_path
from phinav_jax.data.vocab import tokenize
from phinav_jax.scenes.catalogue import CATEGORIES
from phinav_jax.scenes.house import House

MODES = ("in_context", "zero_shot", "template")


@dataclasses.dataclass(frozen=True)
class NarratorConfig:
    mode: str = "in_context"
    style: str = "r2r"  # the training set's instruction style
    hallucination_rate: float = 0.0
    omission_rate: float = 0.0
    min_hallucinations: int = 0  # with hallucination_rate > 0: the fewest mentions swapped

    def __post_init__(self):
        if self.mode not in MODES:
            raise ValueError(f"unknown speaker mode {self.mode!r}; expected one of {MODES}")
        if self.min_hallucinations < 0:
            raise ValueError("NarratorConfig.min_hallucinations must be >= 0, got "
                             f"{self.min_hallucinations}")
        for name in ("hallucination_rate", "omission_rate"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"NarratorConfig.{name} must be in [0, 1], got {v}")


def _map_landmarks(desc: PathDescription,
                  fn: Callable[[Landmark], Landmark]) -> PathDescription:
    """`desc` with `fn` applied to every landmark mention, called in `all_landmarks` order."""
    start = tuple(fn(lm) for lm in desc.start_landmarks)
    segments = tuple(dataclasses.replace(s, landmarks=tuple(fn(lm) for lm in s.landmarks),
                                         anchor=None if s.anchor is None else fn(s.anchor))
                     for s in desc.segments)
    st = desc.stop
    stop_lm = None if st.landmark is None else fn(st.landmark)
    stop = dataclasses.replace(st, landmark=stop_lm, landmarks=tuple(fn(lm) for lm in st.landmarks))
    return dataclasses.replace(desc, start_landmarks=start, segments=segments, stop=stop)


def corrupt(desc: PathDescription, rng: np.random.Generator, hallucination_rate: float,
            omission_rate: float, min_hallucinations: int = 0) -> PathDescription:
    """The description with landmarks left out (omission) or swapped for categories that appear
    nowhere along the path (hallucination), each landmark independently; then, while fewer than
    `min_hallucinations` mentions are swapped (and the rate is above 0), swaps mentions chosen
    uniformly among those still true. The draws of the independent pass come first, so a text
    that already holds enough swaps is the one `min_hallucinations=0` gives."""
    seen = {lm.category for lm in desc.all_landmarks()}
    unseen = [c for c in CATEGORIES if c.name not in seen]

    def replace(lm: Landmark) -> Landmark:
        cat = unseen[int(rng.integers(len(unseen)))]
        return dataclasses.replace(lm, category=cat.name,
                                   colour=cat.colours[int(rng.integers(len(cat.colours)))])

    def swap(lm: Landmark | None) -> Landmark | None:
        if lm is None or not unseen or rng.random() >= hallucination_rate:
            return lm
        return replace(lm)

    def keep(lms: tuple[Landmark, ...]) -> tuple[Landmark, ...]:
        return tuple(swap(lm) for lm in lms if rng.random() >= omission_rate)

    def anchor(lm: Landmark | None) -> Landmark | None:
        return None if lm is not None and rng.random() < omission_rate else swap(lm)

    segments = tuple(dataclasses.replace(s, landmarks=keep(s.landmarks), anchor=anchor(s.anchor))
                     for s in desc.segments)
    stop_lm = anchor(desc.stop.landmark)
    stop = dataclasses.replace(desc.stop, landmark=stop_lm,
                               relation=desc.stop.relation if stop_lm is not None else None,
                               landmarks=keep(desc.stop.landmarks))
    out = dataclasses.replace(desc, start_landmarks=keep(desc.start_landmarks),
                              segments=segments, stop=stop)
    if hallucination_rate <= 0.0 or not unseen:
        return out
    true = [lm.category in seen for lm in out.all_landmarks()]  # the mentions still faithful
    need = min(min_hallucinations - (len(true) - sum(true)), sum(true))
    if need <= 0:
        return out
    picked = set(rng.choice(np.flatnonzero(true), size=need, replace=False).tolist())
    order = iter(range(len(true)))
    return _map_landmarks(out, lambda lm: replace(lm) if next(order) in picked else lm)


def template_text(desc: PathDescription) -> str:
    """The fixed template: one sentence frame per part of the path."""
    out = [f"Start in the {desc.start_room}."]
    for seg in desc.segments:
        move = f"walk {seg.length:.0f} meters" if seg.length >= 0.5 else "wait"
        turn = "Go straight and" if seg.turn == "none" else f"Turn {seg.turn} and"
        room = f" into the {seg.room_entered}" if seg.room_entered else ""
        mark = f" past the {seg.landmarks[0].category}" if seg.landmarks else ""
        out.append(f"{turn} {move}{room}{mark}.")
    stop = desc.stop
    near = (f" {stop.relation} the {stop.landmark.category}" if stop.landmark is not None
            and stop.relation else "")
    out.append(f"Stop in the {stop.room}{near}.")
    return " ".join(out)


def narrate(desc: PathDescription, rng: np.random.Generator, config: NarratorConfig,
            example: str | None = None) -> str:
    """One instruction for a described path; `example` is the expert example's instruction
    (needed by `in_context`).

    The corruption draws from a generator of its own, seeded by one draw of `rng` whatever the
    rates: the same `rng` state gives the same wording at every hallucination rate, so texts at
    rates 0 and 0.5 differ only in the landmarks swapped."""
    own = np.random.default_rng(int(rng.integers(2**63)))
    desc = corrupt(desc, own, config.hallucination_rate, config.omission_rate,
                   config.min_hallucinations)
    if config.mode == "template":
        return template_text(desc)
    if config.mode == "zero_shot":
        other = "rxr" if config.style == "r2r" else "r2r"
        return annotator.annotate(desc, rng, style=other, num=1)[0]
    if example is None:
        raise ValueError("the in_context narrator needs the expert example's instruction")
    target = len(tokenize(example))
    candidates = annotator.annotate(desc, rng, style=config.style,
                                    num=len(annotator.ANNOTATOR_STYLES))
    return min(candidates, key=lambda t: abs(len(tokenize(t)) - target))


def narrate_trajectory(house: House, pose: np.ndarray, actions: np.ndarray, n: int,
                       rng: np.random.Generator, config: NarratorConfig,
                       example: str | None = None) -> str:
    """`narrate` of an executed trajectory: `pose` [T, 3] (x, y, yaw) and `actions` [T] of which
    the first `n` steps are valid (a Stage 1 `Trajectory` row)."""
    n = max(int(n), 1)
    desc = describe_path(house, pose[:n, :2], pose[:n, 2], np.asarray(actions[:n]))
    return narrate(desc, rng, config, example)


def _narrate_job(config: NarratorConfig, job: tuple) -> str:
    """One request's text in a fresh generator (`job`: house, pose, actions, seed, example)."""
    house, pose, actions, seed, example = job
    return narrate_trajectory(house, pose, actions, len(pose), np.random.default_rng(seed),
                              config, example)


_POOLS: dict[int, concurrent.futures.ProcessPoolExecutor] = {}


def _pool(workers: int) -> concurrent.futures.ProcessPoolExecutor:
    """A process pool of `workers` (spawned, not forked: the parent runs JAX), made once."""
    if workers not in _POOLS:
        _POOLS[workers] = concurrent.futures.ProcessPoolExecutor(
            workers, mp_context=multiprocessing.get_context("spawn"))
    return _POOLS[workers]


def narrator_backend(config: NarratorConfig, workers: int = 0) -> Callable:
    """The narrator as a `speakers.base.Backend`. Each request draws its text from a generator
    of its own, seeded by one draw of the call's `rng` per request, so that `workers` > 1 (that
    many processes, the requests split between them: the narrator is pure Python, held back by
    the GIL in threads) gives the same texts as `workers` = 0 (in this process)."""
    if workers < 0:
        raise ValueError(f"phinav.speaker_workers must be >= 0, got {workers}")

    def backend(requests, rng):
        seeds = rng.integers(2**63, size=len(requests))
        jobs = [(r.house, r.pose, r.actions, int(s),
                 r.example if config.mode == "in_context" else None)
                for r, s in zip(requests, seeds)]
        if workers <= 1 or len(jobs) < 2:
            return [_narrate_job(config, j) for j in jobs]
        chunk = -(-len(jobs) // workers)
        return list(_pool(workers).map(functools.partial(_narrate_job, config), jobs,
                                       chunksize=chunk))

    return backend
