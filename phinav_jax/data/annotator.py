"""The stand-in human annotator: R2R-style (about 30 words) and RxR-style (about 110 words) text.

Annotator personas put the facts of a `PathDescription` into imperative English with synonyms,
varied clause order, omissions and a few imperfections at the documented rates below. It reads
only path facts, never a model, and is kept apart from every speaker.
"""

from __future__ import annotations

import dataclasses
from collections import Counter

import numpy as np

from phinav_jax.data import phrases as ph
from phinav_jax.data.path_facts import Landmark, PathDescription

# IMPERFECTIONS, per chance to make them (counted in `Annotation.notes`).
LR_SLIP_RATE = 0.02  # per turn direction: "left" said for "right" or the other way round
ORDINAL_SLIP_RATE = 0.15  # per door count: "the second door" off by one
TURN_SKIP_RATE = 0.02  # per turning segment (not the last, entering no room): left out
# Loose object words ("chair" for "armchair"), omitted colours, skipped straight segments and
# landmarks left out are per persona (Persona.loose_rate, colour_rate, skip_rate, drop_landmark).
# Distances are estimates: the true length times exp(N(0, 0.15)), rounded.

# LENGTH: each instruction draws a word budget (mean, sd, min, max) scaled by the persona, then
# leaves out its least important details until it fits.
TARGET_WORDS = {"r2r": (30.0, 8.0, 14, 62), "rxr": (130.0, 28.0, 60, 240)}
STYLES = ("r2r", "rxr")


@dataclasses.dataclass(frozen=True)
class Persona:
    """How one kind of annotator writes."""

    name: str
    budget: float  # scales the word budget
    landmarks: float  # how long landmark details survive trimming (1 = neutral)
    distances: float  # how long distances survive trimming
    colour_rate: float  # chance to say an object's colour
    loose_rate: float  # chance to use a looser object word where there is one
    skip_rate: float  # chance to leave out a segment that begins with no turn
    drop_landmark: float  # chance to leave out each landmark whatever the length
    casual: float  # chance of casual verbs and turns ("hang a left")
    filler: float  # chance of openers and sequencers ("Okay, so", "Then")
    narrative: float  # chance that a sentence is put as "you will ..."
    digits: float  # chance to write numbers as digits
    unit: str  # meters | steps | feet | mixed
    join: float  # chance to join two clauses into one sentence


PERSONAS: dict[str, Persona] = {
    p.name: p
    for p in (
        Persona("terse", 0.72, 0.8, 0.5, 0.45, 0.15, 0.15, 0.3, 0.05, 0.0, 0.0, 0.3, "meters", 0.7),
        Persona("directional", 1.0, 0.6, 1.7, 0.5, 0.1, 0.05, 0.3, 0.1, 0.15, 0.0, 0.4, "mixed",
                0.5),
        Persona("landmark", 1.05, 1.7, 0.4, 0.85, 0.1, 0.08, 0.05, 0.1, 0.15, 0.05, 0.2, "meters",
                0.6),
        Persona("chatty", 1.25, 1.1, 0.8, 0.6, 0.25, 0.08, 0.15, 0.6, 0.7, 0.25, 0.1, "steps",
                0.75),
        Persona("precise", 1.12, 1.2, 1.4, 0.95, 0.03, 0.03, 0.03, 0.0, 0.1, 0.05, 0.6, "meters",
                0.45),
        Persona("narrative", 1.1, 1.1, 0.9, 0.7, 0.15, 0.05, 0.1, 0.2, 0.3, 0.5, 0.2, "mixed", 0.6),
    )
}
ANNOTATOR_STYLES: tuple[str, ...] = tuple(PERSONAS)


@dataclasses.dataclass(frozen=True)
class Annotation:
    """One instruction and what went into it."""

    text: str
    persona: str
    style: str  # r2r | rxr
    notes: dict[str, int]  # counts: turns, lr_slip, ordinals, ordinal_slip, loose_name, ...
    # The landmarks the text names: (object index, category when first named), in that order.
    named: tuple[tuple[int, str], ...] = ()


def word_count(text: str) -> int:
    """Words as R2R counts them: whitespace-separated."""
    return len(text.split())


def annotate(
    desc: PathDescription,
    rng: np.random.Generator,
    style: str = "r2r",
    num: int = 3,
    styles: tuple[str, ...] | list[str] | None = None,
) -> list[str]:
    """Writes `num` instructions for one path, each by a different annotator persona.

    Args:
      desc: the facts of the path (`describe_path`).
      rng: the only source of randomness; the same state gives the same text.
      style: "r2r" (about 30 words) or "rxr" (fine-grained, about 110 words).
      num: how many instructions.
      styles: persona names to draw from (default: all of ANNOTATOR_STYLES); personas repeat
        only when num exceeds their number.

    Returns:
      `num` distinct instructions where possible.
    """
    return [a.text for a in annotate_detailed(desc, rng, style, num, styles)]


def annotate_detailed(
    desc: PathDescription,
    rng: np.random.Generator,
    style: str = "r2r",
    num: int = 3,
    styles: tuple[str, ...] | list[str] | None = None,
) -> list[Annotation]:
    """Like `annotate`, with the persona and the counts of imperfections of each instruction."""
    if style not in STYLES:
        raise ValueError(f"style must be one of {STYLES}, got {style!r}")
    names = tuple(ANNOTATOR_STYLES if styles is None else styles)
    unknown = [n for n in names if n not in PERSONAS]
    if not names or unknown:
        raise ValueError(f"unknown or no personas {unknown}; choose from {ANNOTATOR_STYLES}")
    order: list[str] = []
    while len(order) < num:
        order += [names[int(k)] for k in rng.permutation(len(names))]
    out: list[Annotation] = []
    for name in order[:num]:
        for _ in range(6):
            ann = _write(desc, PERSONAS[name], style, int(rng.integers(2**62)))
            if all(ann.text != o.text for o in out):
                break
        out.append(ann)
    return out


# PLANNING: which details to say, then trimming to the word budget.


def _details(desc: PathDescription, p: Persona, style: str, r: np.random.Generator):
    """(priority, key) of every optional detail; the lowest priorities are left out first.

    Roughly what a human keeps when short of words: the stop's landmark, then the rooms, then
    landmarks and the start room, then exits, door counts and distances, then plain "walk on"s.
    """
    rxr = style == "rxr"
    lm_w, dist_w = p.landmarks, p.distances
    items: list[tuple[float, tuple]] = []

    def add(key: tuple, base: float) -> None:
        items.append((base + float(r.normal(0.0, 0.35)), key))

    add(("start_room",), 4.0 if rxr else 3.4)
    for k, _ in enumerate(desc.start_landmarks):
        add(("start_lm", k), (1.3 - 0.25 * k) * lm_w + (1.2 if rxr else 0.0))
    for i, seg in enumerate(desc.segments):
        last = i == len(desc.segments) - 1
        if seg.turn == "none" and not last:  # an entry or the first leg; turns stay (see _write)
            add(("seg", i), 4.8 if seg.room_entered or seg.exits_room else 2.0)
        if seg.turn.startswith("slight"):  # "walk into the office" without its slight turn
            add(("turn", i), 3.0 if rxr else 2.0)
        add(("room", i), 4.4 if seg.room_entered else 2.5)
        if seg.exits_room:
            add(("exit", i), 3.5 if rxr else 2.6)
            if rxr:
                add(("door", i), 2.2)
        add(("walk", i), 3.0 if rxr else 1.4)
        for k, _ in enumerate(seg.landmarks):
            add(("lm", i, k), (2.4 - 0.4 * k) * lm_w + (0.8 if rxr else 0.0))
        if seg.anchor is not None:
            add(("anchor", i), 1.8 * lm_w)
        if seg.length >= 0.8:
            add(("dist", i), 1.4 * dist_w + (1.5 if rxr else 0.0))
        if seg.door_ordinal is not None:
            add(("ord", i), 2.4)
    add(("stop_lm",), 6.0)
    add(("stop_room",), 4.6 if desc.stop.landmark is None else 2.6)
    for k, _ in enumerate(desc.stop.landmarks):
        add(("stop_extra", k), (0.9 - 0.2 * k) * lm_w + (1.2 if rxr else 0.0))
    add(("fill",), 1.2 * p.filler + (1.5 if rxr else 0.0))
    return items


def _write(desc: PathDescription, p: Persona, style: str, seed: int) -> Annotation:
    r = np.random.default_rng([seed, 1])
    mean, sd, lo, hi = TARGET_WORDS[style]
    n_seg = len(desc.segments)
    scale = p.budget * (1.0 + (0.1 if style == "r2r" else 0.08) * (n_seg - 3))
    floor = 6 + 5 * n_seg if style == "r2r" else 20 + 20 * n_seg  # room for every turn
    target = float(np.clip(r.normal(mean, sd) * scale, max(lo, min(floor, hi)), hi))
    items = _details(desc, p, style, r)
    # Random omissions, whatever the length.
    keep = []
    for prio, key in items:
        if key[0] in ("lm", "start_lm") and r.random() < p.drop_landmark:
            continue
        if key[0] == "seg" and r.random() < p.skip_rate:
            continue
        keep.append((prio, key))
    # Turning legs are kept, but for a rare skip of one that enters no room and is not the last.
    fixed = {("seg", n_seg - 1)}
    for i, s in enumerate(desc.segments[:-1]):
        if s.turn != "none" and (s.room_entered is not None or r.random() >= TURN_SKIP_RATE):
            fixed.add(("seg", i))
    keep.sort(key=lambda x: x[0])
    keys = [k for _, k in keep]

    def realise(m: int) -> Writer:
        return _realise(desc, p, style, fixed | set(keys[m:]), seed)

    # Always leave room for a few details beyond the bare turns and doorways.
    target = max(target, word_count(realise(len(keys)).text) + (8 if style == "r2r" else 20))
    ctx = realise(0)
    if word_count(ctx.text) > target:
        a, b = 0, len(keys)  # find the fewest drops that fit
        while a < b:
            m = (a + b) // 2
            if word_count(realise(m).text) <= target:
                b = m
            else:
                a = m + 1
        ctx = realise(a)
    return Annotation(ctx.text, p.name, style, dict(sorted(ctx.notes.items())),
                      tuple(ctx.named.items()))


# REALISATION


class Writer:
    """One realisation: its clauses, the names it chose, what it already mentioned, its notes.

    Clauses are (kind, text): "main" an imperative clause ("turn left"), "tail" a phrase that
    follows the last main (" past the sofa"), "lead" a phrase that opens the next main's sentence
    ("at the plant,"), "sent" a finished sentence. `enabled` holds the planned detail keys.
    """

    def __init__(self, desc: PathDescription, persona: Persona, style: str, enabled: set,
                 seed: int):
        self.desc, self.p, self.style, self.enabled, self.seed = desc, persona, style, enabled, seed
        self.notes: Counter = Counter()
        self.clauses: list[tuple[str, str]] = []
        self.names: dict[int, str] = {}
        self.named: dict[int, str] = {}  # object index -> its category when first named
        self.text = ""  # the assembled instruction (`_realise`)
        self.room_names: dict[str, str] = {}
        self.mentioned: set[int] = set()
        self.last_exit = False  # the last main left a room ("walk out of the bedroom")
        self.last_room: str | None = None  # the last room type named
        self.role = ""  # of the last main clause
        self.recent: dict[str, str] = {}
        self.last_turn = ""  # the turn of the last turning main
        stop = desc.stop.landmark if self.on("stop_lm") else None
        self.stop_object = None if stop is None else stop.object_index

    def fresh(self, r: np.random.Generator, key: str, options: tuple[str, ...]) -> str:
        """Like `pick`, but not the option picked last time under `key` ("step into" twice)."""
        last = self.recent.get(key)
        choice = ph.pick(r, tuple(o for o in options if o != last) or options)
        self.recent[key] = choice
        return choice

    def rng(self, *key: int) -> np.random.Generator:
        return np.random.default_rng([self.seed, *key])

    def on(self, *key) -> bool:
        return tuple(key) in self.enabled

    def add(self, kind: str, text: str, role: str = "") -> None:
        """Appends a clause; a main's role (turn, enter, exit, move, stop) picks its tails."""
        self.clauses.append((kind, text))
        if kind != "tail":
            self.last_exit = False
        if kind == "main":
            self.role = role

    def obj(self, lm: Landmark, r: np.random.Generator) -> str:
        """The noun phrase of a landmark (no article), kept for the whole instruction."""
        if lm.object_index not in self.names:
            loose = ph.LOOSE_NAMES.get(lm.category)
            if loose and r.random() < self.p.loose_rate:
                name = ph.pick(r, loose)
                self.notes["loose_name"] += 1
            else:
                name = ph.pick(r, ph.OBJECT_NAMES[lm.category], bias=2.0)
            if r.random() < self.p.colour_rate:
                name = f"{lm.colour} {name}"
            self.names[lm.object_index] = name
            self.named[lm.object_index] = lm.category
        self.mentioned.add(lm.object_index)
        self.notes["landmarks"] += 1
        return self.names[lm.object_index]

    def room(self, room_type: str, r: np.random.Generator) -> str:
        if room_type not in self.room_names or r.random() < 0.15:
            self.room_names[room_type] = ph.pick(r, ph.ROOM_NAMES[room_type], bias=2.5)
        self.last_room = room_type
        self.notes["rooms"] += 1
        return self.room_names[room_type]

    def direction(self, d: str, r: np.random.Generator) -> str:
        self.notes["turns"] += 1
        if r.random() < LR_SLIP_RATE:
            self.notes["lr_slip"] += 1
            return "right" if d == "left" else "left"
        return d

    def ordinal(self, k: int, r: np.random.Generator) -> int:
        self.notes["ordinals"] += 1
        if r.random() < ORDINAL_SLIP_RATE:
            self.notes["ordinal_slip"] += 1
            return k + 1 if k == 1 or r.random() < 0.5 else k - 1
        return k

    def verb(self, r: np.random.Generator) -> str:
        if r.random() < self.p.casual:
            return ph.pick(r, ph.CASUAL_VERBS)
        return ph.pick(r, ph.MOVE_VERBS, bias=1.5)

    def turn(self, turn: str, r: np.random.Generator) -> str:
        casual = r.random() < self.p.casual
        if turn == "around":
            return ph.pick(r, ph.TURN_AROUND_CASUAL if casual else ph.TURN_AROUND, bias=2.0)
        d = self.direction(turn.split()[-1], r)
        if turn.startswith("slight"):
            forms = ph.TURN_SLIGHT
        else:
            forms = ph.TURN_CASUAL if casual else ph.TURN_SHARP
        return ph.pick(r, forms, bias=1.5).format(d=d)

    def distance(self, metres: float, r: np.random.Generator) -> str:
        self.notes["distances"] += 1
        return ph.distance(metres, r, self.p.unit, self.p.digits, self.p.name == "precise")

    def usable(self, lm: Landmark | None) -> bool:
        """Not mentioned yet, and not the stop's landmark (kept for the stop)."""
        return lm is not None and lm.object_index not in self.mentioned and (
            lm.object_index != self.stop_object)

    def segment_landmarks(self, i: int, limit: int) -> list[Landmark]:
        """The planned, unused landmarks of segment i: passed ones, beside ones, then ahead."""
        seg = self.desc.segments[i]
        lms = [lm for k, lm in enumerate(seg.landmarks) if self.on("lm", i, k) and
               self.usable(lm) and (lm.passed or lm.side != "behind")][:limit]
        return sorted(lms, key=lambda lm: 0 if lm.passed else (2 if lm.side == "ahead" else 1))


def _realise(desc: PathDescription, p: Persona, style: str, enabled: set, seed: int) -> Writer:
    """The writer of one realisation, its `text` assembled."""
    ctx = Writer(desc, p, style, enabled, seed)
    (ph.r2r_clauses if style == "r2r" else ph.rxr_clauses)(ctx)
    ctx.notes["skipped_segments"] = sum(
        ("seg", i) not in enabled for i in range(len(desc.segments)))
    ctx.text = _assemble(ctx)
    return ctx


def _assemble(ctx: Writer) -> str:
    """Joins the clauses into capitalised sentences ending in periods."""
    p, r = ctx.p, ctx.rng(3)
    sentences: list[str] = []
    cur: list[str] = []  # the current sentence's pieces
    mains = 0
    lead: str | None = None
    fill = ctx.on("fill")
    rxr = ctx.style == "rxr"

    def flush() -> None:
        nonlocal cur, mains
        if cur:
            sentences.append("".join(cur))
        cur, mains = [], 0

    def narrate(text: str) -> str:
        if r.random() >= p.narrative:
            return text
        you = ph.pick(r, ("you will ", "you'll ", "you're going to "))
        for seq in ("okay, now ", "now ", "then "):  # "now you'll turn left"
            if text.startswith(seq):
                return seq + you + text[len(seq):]
        return you + text

    def begin(text: str) -> str:
        first = not sentences
        text = narrate(text)
        if fill and r.random() < p.filler * (0.5 if rxr else 0.35):
            if first:
                openers = ph.OPENERS_CHATTY if p.casual > 0.3 else ("First,", "To start,")
                opener = ph.pick(r, openers)
                text = opener + " " + text
            elif not rxr:  # RxR's own sequencers come with its clauses
                text = ph.pick(r, ("then", "next,", "after that,", "now")) + " " + text
        return text

    for kind, text in ctx.clauses:
        if kind == "sent":
            flush()
            if lead:
                lead = None
            sentences.append(text)
        elif kind == "lead":
            flush()
            lead = text
        elif kind == "tail":
            if cur:
                cur.append(text)
        else:
            n_words = sum(len(c.split()) for c in cur)
            if lead is not None:
                flush()
                cur, mains = [lead + " " + narrate(text)], 1
                lead = None
            elif cur and mains < (3 if rxr else 2) and n_words < (16 if rxr else 13) and (
                    r.random() < p.join):
                if text.startswith(("now ", "then ", "okay, now ")):  # "and now turn left"
                    joiner, text = " and ", text.removeprefix("okay, ")
                else:
                    joiner = ph.pick(r, (" and ", ", then ", " and then ", ", and "), bias=2.0)
                cur.append(joiner + text)
                mains += 1
            else:
                flush()
                cur, mains = [begin(text)], 1
    flush()
    out = []
    for s in sentences:
        s = s.strip()
        s = s[0].upper() + s[1:]
        out.append(s if s[-1] in ".!?" else s + ".")
    return " ".join(out)
