"""The `narrator` hindsight speaker: privileged, it reads the simulator's truth along the executed
path (rooms, turns, landmarks in view: `data.path_facts`) and puts it into words.

Modes, matching the LVLM speaker's (paper Sec. 3.3 and Table 4):
  in_context  imitates the sampled expert example's style and granularity: of the annotator's
              personas, the text whose length is closest to the example's is kept;
  zero_shot   no example: a style unlike the training set's (the other of r2r / rxr);
  template    one fixed template, the same sentence frames for every path.
`hallucination_rate` swaps each landmark mention for a category never seen on the path and
`omission_rate` leaves landmarks out, to make speakers of known faithfulness for TIAW's tests.
Each mention is swapped independently, and a text names only some of the path's landmarks, so
at a rate of 0.5 a third of the texts on `small` come out word for word faithful;
`min_hallucinations` (with a rate above 0) rewords such a text, one more landmark it names
swapped each time, until it names that many hallucinated landmarks (or names no faithful one).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable

import numpy as np

from phinav_jax.data import annotator
from phinav_jax.data.path_facts import Landmark, PathDescription, describe_path
from phinav_jax.data.vocab import tokenize
from phinav_jax.processes import spawn_pool
from phinav_jax.scenes.catalogue import CATEGORIES
from phinav_jax.scenes.house import House

MODES = ("in_context", "zero_shot", "template")


@dataclasses.dataclass(frozen=True)
class NarratorConfig:
    mode: str = "in_context"
    style: str = "r2r"  # the training set's instruction style
    hallucination_rate: float = 0.0
    omission_rate: float = 0.0
    min_hallucinations: int = 0  # with hallucination_rate > 0: the fewest the text names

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


def corrupt(desc: PathDescription, rng: np.random.Generator, hallucination_rate: float,
            omission_rate: float) -> PathDescription:
    """The description with landmarks left out (omission) or swapped for categories that appear
    nowhere along the path (hallucination), each landmark independently."""
    seen = {lm.category for lm in desc.all_landmarks()}
    unseen = [c for c in CATEGORIES if c.name not in seen]

    def swap(lm: Landmark | None) -> Landmark | None:
        if lm is None or not unseen or rng.random() >= hallucination_rate:
            return lm
        return _recolour(lm, unseen, rng)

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
    return dataclasses.replace(desc, start_landmarks=keep(desc.start_landmarks),
                               segments=segments, stop=stop)


def _recolour(lm: Landmark, unseen: list, rng: np.random.Generator) -> Landmark:
    """`lm` as a category drawn from `unseen`, in one of its colours."""
    cat = unseen[int(rng.integers(len(unseen)))]
    return dataclasses.replace(lm, category=cat.name,
                               colour=cat.colours[int(rng.integers(len(cat.colours)))])


def swap_object(desc: PathDescription, index: int, unseen: list,
                rng: np.random.Generator) -> PathDescription:
    """`desc` with every mention of object `index` swapped for one category drawn from
    `unseen`."""
    first = next(lm for lm in desc.all_landmarks() if lm.object_index == index)
    new = _recolour(first, unseen, rng)

    def f(lm: Landmark | None) -> Landmark | None:
        if lm is None or lm.object_index != index:
            return lm
        return dataclasses.replace(lm, category=new.category, colour=new.colour)

    segments = tuple(dataclasses.replace(s, landmarks=tuple(map(f, s.landmarks)),
                                         anchor=f(s.anchor)) for s in desc.segments)
    stop = dataclasses.replace(desc.stop, landmark=f(desc.stop.landmark),
                               landmarks=tuple(map(f, desc.stop.landmarks)))
    return dataclasses.replace(desc, start_landmarks=tuple(map(f, desc.start_landmarks)),
                               segments=segments, stop=stop)


def template_text(desc: PathDescription) -> str:
    """The fixed template: one sentence frame per part of the path."""
    return _template(desc)[0]


def _template(desc: PathDescription) -> tuple[str, tuple[tuple[int, str], ...]]:
    """`template_text` and the landmarks it names: (object index, category), first first."""
    out, named = [f"Start in the {desc.start_room}."], []
    for seg in desc.segments:
        move = f"walk {seg.length:.0f} meters" if seg.length >= 0.5 else "wait"
        turn = "Go straight and" if seg.turn == "none" else f"Turn {seg.turn} and"
        room = f" into the {seg.room_entered}" if seg.room_entered else ""
        mark = ""
        if seg.landmarks:
            mark = f" past the {seg.landmarks[0].category}"
            named.append(seg.landmarks[0])
        out.append(f"{turn} {move}{room}{mark}.")
    stop = desc.stop
    near = ""
    if stop.landmark is not None and stop.relation:
        near = f" {stop.relation} the {stop.landmark.category}"
        named.append(stop.landmark)
    out.append(f"Stop in the {stop.room}{near}.")
    return " ".join(out), tuple(dict.fromkeys((lm.object_index, lm.category) for lm in named))


def _word(desc: PathDescription, rng: np.random.Generator, config: NarratorConfig,
          example: str | None) -> tuple[str, tuple[tuple[int, str], ...]]:
    """The text of `narrate` for an already corrupted `desc`, and the landmarks it names."""
    if config.mode == "template":
        return _template(desc)
    if config.mode == "zero_shot":
        other = "rxr" if config.style == "r2r" else "r2r"
        ann = annotator.annotate_detailed(desc, rng, style=other, num=1)[0]
        return ann.text, ann.named
    if example is None:
        raise ValueError("the in_context narrator needs the expert example's instruction")
    target = len(tokenize(example))
    candidates = annotator.annotate_detailed(desc, rng, style=config.style,
                                             num=len(annotator.ANNOTATOR_STYLES))
    best = min(candidates, key=lambda a: abs(len(tokenize(a.text)) - target))
    return best.text, best.named


def narrate(desc: PathDescription, rng: np.random.Generator, config: NarratorConfig,
            example: str | None = None) -> str:
    """One instruction for a described path; `example` is the expert example's instruction
    (needed by `in_context`).

    The corruption draws from a generator of its own, seeded by one draw of `rng` whatever the
    rates: the same `rng` state gives the same wording at every hallucination rate, so texts at
    rates 0 and 0.5 differ only in the landmarks swapped. With `config.min_hallucinations` > 0
    (and a rate above 0) a text naming fewer hallucinated landmarks than that is written again
    from the same state with one more of the faithful landmarks it names swapped (every
    mention of that object), until it names enough or names no faithful landmark."""
    own = np.random.default_rng(int(rng.integers(2**63)))
    seen = {lm.category for lm in desc.all_landmarks()}
    desc = corrupt(desc, own, config.hallucination_rate, config.omission_rate)
    if config.min_hallucinations <= 0 or config.hallucination_rate <= 0.0:
        return _word(desc, rng, config, example)[0]
    # Reworded from the same state each time, so only the swapped names change the text.
    unseen = [c for c in CATEGORIES if c.name not in seen]
    state = rng.bit_generator.state
    while True:
        text, named = _word(desc, rng, config, example)
        faithful = [i for i, c in named if c in seen]
        if len(named) - len(faithful) >= config.min_hallucinations or not faithful or not unseen:
            return text
        rng.bit_generator.state = state
        desc = swap_object(desc, faithful[int(own.integers(len(faithful)))], unseen, own)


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
        return list(spawn_pool(workers).map(functools.partial(_narrate_job, config), jobs,
                                       chunksize=chunk))

    return backend
