"""The `describer` hindsight speaker: a non-oracle stand-in for the paper's LVLM speaker (Sec. 3.3).

It reads the executed path's facts (`data.path_facts.describe_path`) but words them with a phrase
bank of its own (`PHRASES` below, not the dataset annotator's templates or personas), so its
texts are not in the references' own distribution by construction, and it makes the mistakes a
real speaker makes, each instruction with probability `error_rate` one of `ERROR_KINDS`:

  wrong_turn      a left said for a right (or the other way round, slight turns likewise);
  wrong_room      a room entered, or the stop's room, named as another room type;
  skip_segment    one leg of the path left out;
  merge_segments  two consecutive legs worded as one (the second's turn lost, lengths summed);
  wrong_stop      the stop placed by a landmark seen elsewhere on the path, not at the stop;
  absent_object   a landmark named as a category found nowhere along the path.

Every text comes with the errors it carries (`Described.errors`), so analyses can report error
rates. Vocabulary: only words of the dataset's vocabulary are written. A phrase of the bank whose
fixed words are not all in it is never chosen, and a room, object, number or unit whose words
are not in it is left out of its clause (a clause left with no phrase at all is dropped).

Modes: `in_context` reads the expert example instruction I*: its length in tokens picks how much
detail the text gives (the level whose text is closest), its sentence count how the clauses are
grouped into sentences, and the words it uses are preferred wherever the bank offers them;
whether it gives distances decides whether the text does. `zero_shot` uses none of it: one
fixed detail level, a sentence per clause, the bank's phrases drawn uniformly.
"""

from __future__ import annotations

import dataclasses
import re
from collections import Counter
from collections.abc import Sequence

import numpy as np

from phinav_jax.data.path_facts import PathDescription, describe_path
from phinav_jax.data.vocab import Vocab, tokenize
from phinav_jax.scenes.catalogue import CATEGORIES, ROOM_TYPES
from phinav_jax.speakers.base import Request, SpeakerNeeds

MODES = ("in_context", "zero_shot")
ERROR_KINDS = ("wrong_turn", "wrong_room", "skip_segment", "merge_segments", "wrong_stop",
               "absent_object")
LEVELS = 4  # detail levels: 0 turns, rooms and the stop; 1 + a landmark per leg; 2 + the start
# and distances; 3 + the side a landmark is on
ZERO_SHOT_LEVEL = 2
STOP_RELATIONS = ("next to", "in front of", "beside")  # a wrong stop's relation
MIRROR = {"left": "right", "right": "left", "slight left": "slight right",
          "slight right": "slight left"}

# THE PHRASE BANK: the describer's own wording. "{d}" a direction, "{room}" a room, "{obj}" an
# object, "{n}" a number, "{rel}" the stop's relation, "{side}" left / right / ahead.
PHRASES: dict[str, tuple[str, ...]] = {
    "start": ("you begin in the {room}", "you are in the {room}", "starting from the {room}",
              "leave the {room}"),
    "sharp": ("turn {d}", "make a {d} turn", "go {d}", "take the {d}", "turn to the {d}"),
    "slight": ("turn slightly {d}", "angle {d}", "go a little to the {d}", "bear {d}"),
    "around": ("turn around", "turn back", "face the other way"),
    "straight": ("go straight", "continue straight", "keep going forward", "walk forward"),
    "move": ("walk", "go", "move", "continue", "keep walking"),
    "distance": ("{n} meters", "about {n} meters", "roughly {n} meters", "{n} steps"),
    "enter": ("into the {room}", "until you reach the {room}", "to the {room}",
              "and enter the {room}"),
    "pass": ("past the {obj}", "passing the {obj}", "by the {obj}", "beyond the {obj}"),
    "pass_side": ("with the {obj} on your {side}", "keeping the {obj} on your {side}",
                  "past the {obj} on your {side}"),
    "stop_at": ("stop {rel} the {obj}", "wait {rel} the {obj}", "halt {rel} the {obj}",
                "come to a stop {rel} the {obj}"),
    "stop_in": ("stop in the {room}", "wait in the {room}", "halt in the {room}",
                "stop once you are in the {room}"),
    "in_room": ("in the {room}", "inside the {room}"),
    "join": ("then", "and then", "and", "after that"),
}
NUMBER_WORDS = ("zero", "one", "two", "three", "four", "five", "six", "seven", "eight", "nine",
                "ten", "eleven", "twelve", "thirteen", "fourteen", "fifteen")
SLOTS = ("turn", "move", "distance", "enter", "pass", "stop", "in_room")  # a clause's draws


@dataclasses.dataclass(frozen=True)
class DescriberConfig:
    mode: str = "in_context"
    error_rate: float = 0.0  # the probability that an instruction carries an error
    kinds: tuple[str, ...] = ERROR_KINDS  # the errors it may carry (uniform among applicable)

    def __post_init__(self):
        if self.mode not in MODES:
            raise ValueError(f"unknown describer mode {self.mode!r}; expected one of {MODES} "
                             "(the describer has no template mode)")
        if not 0.0 <= self.error_rate <= 1.0:
            raise ValueError(f"DescriberConfig.error_rate must be in [0, 1], got "
                             f"{self.error_rate}")
        bad = sorted(set(self.kinds) - set(ERROR_KINDS))
        if bad or not self.kinds:
            raise ValueError(f"DescriberConfig.kinds: unknown or no error kind {bad}; expected "
                             f"some of {ERROR_KINDS}")


@dataclasses.dataclass(frozen=True)
class Leg:
    """One clause's facts: a segment of the path as the text will word it."""

    turn: str  # path_facts.TURNS
    room: str | None  # room type entered, None: not worded
    landmark: str | None  # category passed
    side: str | None  # the landmark's side, worded at level 3
    metres: float | None  # worded when given
    source: tuple[int, ...]  # the path's segments it words


@dataclasses.dataclass(frozen=True)
class Halt:
    room: str
    relation: str | None
    landmark: str | None


@dataclasses.dataclass(frozen=True)
class Plan:
    """What the text says, clause by clause, before wording."""

    start: str | None  # the start room, worded at level >= 2
    legs: tuple[Leg, ...]
    halt: Halt


@dataclasses.dataclass(frozen=True)
class ErrorRecord:
    kind: str  # one of ERROR_KINDS
    was: str  # the true fact ("left", "kitchen", "segment 2", ...)
    now: str  # what the text says instead


@dataclasses.dataclass(frozen=True)
class Described:
    text: str
    clauses: tuple[str, ...]  # the text's clauses in order, before grouping into sentences
    errors: tuple[ErrorRecord, ...]  # empty: a faithful text


@dataclasses.dataclass(frozen=True)
class Style:
    """How the text is written: from the example (in_context) or fixed (zero_shot)."""

    level: int | None  # None: the level whose text is closest to `target` tokens
    target: int  # tokens
    sentences: int | None  # None: one per clause
    distances: bool
    prefer: frozenset[str]  # words to prefer where the bank offers them


def example_style(example: str | None, mode: str) -> Style:
    """The style the text imitates: the example's length, sentence count, word choice and
    whether it gives distances (in_context); a fixed one (zero_shot, or no example)."""
    if mode == "zero_shot" or not example:
        return Style(ZERO_SHOT_LEVEL, 0, None, True, frozenset())
    tokens = tokenize(example)
    sentences = len([s for s in re.split(r"[.!?;]+", example) if tokenize(s)])
    numeric = {*NUMBER_WORDS[1:], "meters", "metres", "feet", "steps"}
    distances = any(t.isdigit() or t in numeric for t in tokens)
    return Style(None, len(tokens), max(sentences, 1), distances, frozenset(tokens))


class PhraseBank:
    """`PHRASES` restricted to a vocabulary: a phrase is usable when its fixed words are all in
    it; a room, object, number or unit name when its words are."""

    def __init__(self, vocab: Vocab):
        self.vocab = vocab
        self.tables = {k: tuple(p for p in v if self.ok(re.sub(r"\{\w+\}", " ", p)))
                       for k, v in PHRASES.items()}

    def ok(self, text: str | None) -> bool:
        return text is not None and all(t in self.vocab for t in tokenize(text))

    def number(self, n: int) -> str | None:
        for word in ((NUMBER_WORDS[n] if n < len(NUMBER_WORDS) else None), str(n)):
            if self.ok(word):
                return word
        return None

    def rooms(self) -> list[str]:
        return [r.name for r in ROOM_TYPES if self.ok(r.name)]

    def objects(self) -> list[str]:
        return [c.name for c in CATEGORIES if self.ok(c.name)]


def plan(desc: PathDescription, bank: PhraseBank, level: int, distances: bool) -> Plan:
    """The clauses the text words at detail `level`, only the names the vocabulary has."""
    legs = []
    for i, seg in enumerate(desc.segments):
        lm = next((x for x in (*seg.landmarks, seg.anchor) if x is not None
                   and bank.ok(x.category)), None) if level >= 1 else None
        legs.append(Leg(turn=seg.turn,
                        room=seg.room_entered if bank.ok(seg.room_entered) else None,
                        landmark=None if lm is None else lm.category,
                        side=lm.side if lm is not None and level >= 3 and lm.side != "behind"
                        else None,
                        metres=seg.length if level >= 2 and distances and seg.length >= 0.5
                        else None,
                        source=(i,)))
    stop = desc.stop
    usable = stop.landmark is not None and stop.relation and bank.ok(stop.landmark.category)
    halt = Halt(room=stop.room, relation=stop.relation if usable else None,
                landmark=stop.landmark.category if usable else None)
    start = desc.start_room if level >= 2 and bank.ok(desc.start_room) else None
    return Plan(start, tuple(legs), halt)


# ERRORS


def _candidates(p: Plan, desc: PathDescription, bank: PhraseBank, kind: str) -> list:
    """The places in plan `p` where error `kind` can be made visibly (empty: not applicable)."""
    t = bank.tables
    seen = {lm.category for lm in desc.all_landmarks()}
    halt_named = bool(p.halt.landmark and p.halt.relation and bank.ok(p.halt.relation)
                      and t["stop_at"])
    if kind == "wrong_turn":
        return [i for i, leg in enumerate(p.legs) if leg.turn in MIRROR
                and bank.ok(MIRROR[leg.turn].split()[-1])
                and t["sharp" if leg.turn in ("left", "right") else "slight"]]
    if kind == "wrong_room":
        rooms = [("leg", i, leg.room) for i, leg in enumerate(p.legs) if leg.room and t["enter"]]
        halt_room = bank.ok(p.halt.room) and (t["in_room"] if halt_named else t["stop_in"])
        cands = [*rooms, ("halt", -1, p.halt.room)] if halt_room else rooms
        return cands if len(bank.rooms()) > 1 else []
    if kind in ("skip_segment", "merge_segments"):
        return list(range(len(p.legs) - (kind == "merge_segments"))) if len(p.legs) > 1 else []
    if kind == "wrong_stop":
        if not (t["stop_at"] and any(bank.ok(r) for r in STOP_RELATIONS)):
            return []
        near = {lm.category for lm in desc.stop.landmarks}
        if desc.stop.landmark is not None:
            near.add(desc.stop.landmark.category)
        return sorted({lm.category for s in desc.segments for lm in s.landmarks
                       if lm.category not in near and bank.ok(lm.category)})
    if kind == "absent_object":
        named = [("leg", i, leg.landmark) for i, leg in enumerate(p.legs)
                 if leg.landmark and t["pass_side" if leg.side in ("left", "right") else "pass"]]
        if halt_named:
            named.append(("halt", -1, p.halt.landmark))
        return named if any(o not in seen for o in bank.objects()) else []
    raise ValueError(f"unknown error kind {kind!r}")


def inject(p: Plan, desc: PathDescription, bank: PhraseBank, kind: str,
           rng: np.random.Generator) -> tuple[Plan, ErrorRecord]:
    """Plan `p` with one error of `kind` (it must be applicable: `_candidates`)."""
    cands = _candidates(p, desc, bank, kind)
    c = cands[int(rng.integers(len(cands)))]
    legs = list(p.legs)
    if kind == "wrong_turn":
        legs[c] = dataclasses.replace(legs[c], turn=MIRROR[legs[c].turn])
        return dataclasses.replace(p, legs=tuple(legs)), ErrorRecord(kind, p.legs[c].turn,
                                                                     legs[c].turn)
    if kind == "wrong_room":
        where, i, room = c
        other = [r for r in bank.rooms() if r != room]
        new = other[int(rng.integers(len(other)))]
        if where == "halt":
            return dataclasses.replace(p, halt=dataclasses.replace(p.halt, room=new)), \
                ErrorRecord(kind, room, new)
        legs[i] = dataclasses.replace(legs[i], room=new)
        return dataclasses.replace(p, legs=tuple(legs)), ErrorRecord(kind, room, new)
    if kind == "skip_segment":
        del legs[c]
        return dataclasses.replace(p, legs=tuple(legs)), ErrorRecord(kind, f"segment {c}",
                                                                     "left out")
    if kind == "merge_segments":
        a, b = legs[c], legs[c + 1]
        metres = None if a.metres is None and b.metres is None else (a.metres or 0.0) + (
            b.metres or 0.0)
        legs[c: c + 2] = [Leg(a.turn, b.room or a.room, a.landmark or b.landmark,
                              a.side if a.landmark else b.side, metres, a.source + b.source)]
        return dataclasses.replace(p, legs=tuple(legs)), ErrorRecord(
            kind, f"segments {c} and {c + 1}", f"segment {c}")
    if kind == "wrong_stop":
        relations = [r for r in STOP_RELATIONS if bank.ok(r)]
        rel = relations[int(rng.integers(len(relations)))]
        was = (f"{p.halt.relation} the {p.halt.landmark}" if p.halt.landmark
               else f"in the {p.halt.room}")
        halt = dataclasses.replace(p.halt, relation=rel, landmark=c)
        return dataclasses.replace(p, halt=halt), ErrorRecord(kind, was, f"{rel} the {c}")
    where, i, obj = c
    seen = {lm.category for lm in desc.all_landmarks()}
    absent = [o for o in bank.objects() if o not in seen]
    new = absent[int(rng.integers(len(absent)))]
    if where == "halt":
        return dataclasses.replace(p, halt=dataclasses.replace(p.halt, landmark=new)), \
            ErrorRecord(kind, obj, new)
    legs[i] = dataclasses.replace(legs[i], landmark=new)
    return dataclasses.replace(p, legs=tuple(legs)), ErrorRecord(kind, obj, new)


def applicable(p: Plan, desc: PathDescription, bank: PhraseBank,
               kinds: Sequence[str]) -> list[str]:
    """The kinds of error plan `p` can visibly carry."""
    return [k for k in kinds if _candidates(p, desc, bank, k)]


# WORDING


def _choose(bank: PhraseBank, table: str, u: float, style: Style) -> str | None:
    """The phrase of `table` at uniform draw `u`, among those made of the example's words when
    there are any (in_context)."""
    options = bank.tables[table]
    liked = [o for o in options
             if set(tokenize(re.sub(r"\{\w+\}", " ", o))) <= style.prefer] if style.prefer else []
    pool = liked or options
    return pool[min(int(u * len(pool)), len(pool) - 1)] if pool else None


def _draws(seed: int, *key: int) -> dict[str, float]:
    """One uniform draw per slot of a clause (`SLOTS`), all drawn whatever the clause words, so
    that what one slot says never shifts another's choice."""
    return dict(zip(SLOTS, np.random.default_rng([seed, *key]).random(len(SLOTS))))


def _leg_clause(bank: PhraseBank, leg: Leg, u: dict[str, float], style: Style) -> str:
    """One leg in words; `u` the clause's draws (`_draws`)."""
    parts = []
    if leg.turn in ("left", "right"):
        turn = _choose(bank, "sharp", u["turn"], style)
    elif leg.turn in ("slight left", "slight right"):
        turn = _choose(bank, "slight", u["turn"], style)
    elif leg.turn == "around":
        turn = _choose(bank, "around", u["turn"], style)
    else:
        turn = _choose(bank, "straight", u["turn"], style)
    d = leg.turn.split()[-1]
    if turn is not None and (leg.turn not in MIRROR or bank.ok(d)):
        parts.append(turn.format(d=d))
    move = _choose(bank, "move", u["move"], style)
    dist = _choose(bank, "distance", u["distance"], style) if leg.metres is not None else None
    n = bank.number(max(1, round(leg.metres))) if dist is not None else None
    if move is not None and dist is not None and n is not None:
        if parts and bank.ok("and"):
            parts.append("and")
        parts += [move, dist.format(n=n)]
    enter = _choose(bank, "enter", u["enter"], style) if leg.room else None
    if enter is not None:
        parts.append(enter.format(room=leg.room))
    if leg.landmark is not None:
        table = "pass_side" if leg.side in ("left", "right") else "pass"
        phrase = _choose(bank, table, u["pass"], style)
        if phrase is not None and (table == "pass" or bank.ok(leg.side)):
            parts.append(phrase.format(obj=leg.landmark, side=leg.side))
    return " ".join(parts)


def _halt_clause(bank: PhraseBank, halt: Halt, u: dict[str, float], style: Style) -> str:
    if halt.landmark is not None and halt.relation and bank.ok(halt.relation):
        phrase = _choose(bank, "stop_at", u["stop"], style)
        inside = _choose(bank, "in_room", u["in_room"], style) if bank.ok(halt.room) else None
        if phrase is not None:
            text = phrase.format(rel=halt.relation, obj=halt.landmark)
            return f"{text} {inside.format(room=halt.room)}" if inside else text
    phrase = _choose(bank, "stop_in", u["stop"], style) if bank.ok(halt.room) else None
    return "" if phrase is None else phrase.format(room=halt.room)


def word(p: Plan, bank: PhraseBank, style: Style, seed: int) -> tuple[str, tuple[str, ...]]:
    """Plan `p` in words: (text, clauses). Each clause draws from a generator of its own, keyed
    by the first path segment it words, so an error changes only the words it concerns."""
    clauses = []
    if p.start is not None:
        phrase = _choose(bank, "start", np.random.default_rng([seed, 0]).random(), style)
        if phrase is not None:
            clauses.append(phrase.format(room=p.start))
    for leg in p.legs:
        text = _leg_clause(bank, leg, _draws(seed, 1, leg.source[0]), style)
        if text:
            clauses.append(text)
    halt = _halt_clause(bank, p.halt, _draws(seed, 2), style)
    if halt:
        clauses.append(halt)
    join = _choose(bank, "join", np.random.default_rng([seed, 3]).random(), style)
    groups = len(clauses) if style.sentences is None else max(1, min(style.sentences,
                                                                      len(clauses)))
    bounds = np.linspace(0, len(clauses), groups + 1).round().astype(int)
    sentences = []
    for a, b in zip(bounds[:-1], bounds[1:]):
        part = clauses[a:b]
        if not part:
            continue
        glue = f", {join} " if join else ", "
        s = glue.join(part)
        sentences.append(s[0].upper() + s[1:] + ".")
    return " ".join(sentences), tuple(clauses)


def describe(desc: PathDescription, bank: PhraseBank, config: DescriberConfig, seed: int,
             example: str | None = None) -> Described:
    """One instruction for a described path, with the errors it carries.

    Args:
      desc: the executed path's facts.
      bank: the phrase bank over the dataset's vocabulary.
      config: mode, error rate and kinds.
      seed: the wording's and the errors' seed (the same seed words a path the same at any
        error rate: texts at rates 0 and 0.4 differ only where an error was made).
      example: the expert example instruction I* (read by in_context only).
    """
    style = example_style(example, config.mode)
    level = style.level
    if level is None:  # the detail level whose faithful text is closest to the example's length
        lengths = [len(tokenize(word(plan(desc, bank, k, style.distances), bank, style, seed)[0]))
                   for k in range(LEVELS)]
        level = int(np.argmin([abs(n - style.target) for n in lengths]))
    p = plan(desc, bank, level, style.distances)
    rng = np.random.default_rng([seed, 0xE77])
    errors = []
    if rng.random() < config.error_rate:
        kinds = applicable(p, desc, bank, config.kinds)
        if kinds:
            p, record = inject(p, desc, bank, kinds[int(rng.integers(len(kinds)))], rng)
            errors.append(record)
    text, clauses = word(p, bank, style, seed)
    return Described(text, clauses, tuple(errors))


class Describer:
    """The describer as a `speakers.base.Backend`. Each request's seed is one draw of the call's
    `rng`; `last` holds the `Described` of the latest call's requests (their errors), and
    `error_counts` the errors of every call so far by kind (`texts` the texts written)."""

    needs = SpeakerNeeds()

    def __init__(self, config: DescriberConfig, vocab: Vocab):
        self.config, self.bank = config, PhraseBank(vocab)
        self.last: list[Described] = []
        self.error_counts: Counter = Counter()
        self.texts = 0

    def __call__(self, requests: Sequence[Request], rng: np.random.Generator) -> list[str]:
        seeds = rng.integers(2**63, size=len(requests))
        out = []
        for r, seed in zip(requests, seeds):
            n = max(len(r.pose), 1)
            desc = describe_path(r.house, r.pose[:n, :2], r.pose[:n, 2],
                                 np.asarray(r.actions[:n]))
            out.append(describe(desc, self.bank, self.config, int(seed),
                                r.example if self.config.mode == "in_context" else None))
        self.last = out
        self.texts += len(out)
        self.error_counts.update(e.kind for d in out for e in d.errors)
        return [d.text for d in out]

    def error_rate(self) -> float:
        """The share of the texts written so far that carry an error."""
        return sum(self.error_counts.values()) / max(self.texts, 1)


def describer_backend(vocab: Vocab | None = None, mode: str = "in_context", error_rate: float = 0.0,
                      kinds: Sequence[str] = ERROR_KINDS) -> Describer:
    """`Describer` over `vocab` (the dataset's: `SplitData.vocab`)."""
    if not isinstance(vocab, Vocab):
        raise ValueError("the describer speaker needs the dataset's vocabulary (option vocab, a "
                         f"data.vocab.Vocab), got {type(vocab).__name__}")
    return Describer(DescriberConfig(mode, float(error_rate), tuple(kinds)), vocab)
