"""The stand-in annotator's words: synonyms, numbers, and the R2R and RxR clause templates.

All wording is the project's own. The first word of each table is the plain one, drawn most often;
`LOOSE_NAMES` are deliberate imprecisions ("chair" for an armchair).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Protocol

import numpy as np

from phinav_jax.data.path_facts import Landmark, PathDescription


class Writer(Protocol):
    """What the templates below need of the realisation they write into: the annotator's
    `annotator.Writer` is one. Declared here, so that the templates do not import the annotator
    that calls them."""

    desc: PathDescription
    p: Any  # the annotator's Persona
    clauses: list[tuple[str, str]]
    role: str
    last_exit: bool
    last_turn: str
    last_room: str | None

    def fresh(self, r: np.random.Generator, key: str, options: tuple[str, ...]) -> str: ...
    def rng(self, *key: int) -> np.random.Generator: ...
    def on(self, *key) -> bool: ...
    def add(self, kind: str, text: str, role: str = "") -> None: ...
    def obj(self, lm: Landmark, r: np.random.Generator) -> str: ...
    def room(self, room_type: str, r: np.random.Generator) -> str: ...
    def direction(self, d: str, r: np.random.Generator) -> str: ...
    def ordinal(self, k: int, r: np.random.Generator) -> int: ...
    def verb(self, r: np.random.Generator) -> str: ...
    def turn(self, turn: str, r: np.random.Generator) -> str: ...
    def distance(self, metres: float, r: np.random.Generator) -> str: ...
    def usable(self, lm: Landmark | None) -> bool: ...
    def segment_landmarks(self, i: int, limit: int) -> list[Landmark]: ...

# ROOMS: the first name is the common one.
ROOM_NAMES: dict[str, tuple[str, ...]] = {
    "living room": ("living room", "lounge", "family room", "sitting room"),
    "kitchen": ("kitchen",),
    "dining room": ("dining room", "dining area"),
    "bedroom": ("bedroom",),
    "bathroom": ("bathroom", "restroom", "washroom"),
    "office": ("office", "study"),
    "hallway": ("hallway", "hall", "corridor"),
    "laundry room": ("laundry room", "laundry"),
    "gym": ("gym", "exercise room", "workout room"),
}

# OBJECTS: exact names (a synonym names the same thing).
OBJECT_NAMES: dict[str, tuple[str, ...]] = {
    "sofa": ("sofa", "couch"),
    "armchair": ("armchair",),
    "bed": ("bed",),
    "table": ("table",),
    "dining table": ("dining table",),
    "coffee table": ("coffee table",),
    "counter": ("counter", "countertop"),
    "fridge": ("fridge", "refrigerator"),
    "stove": ("stove", "oven"),
    "sink": ("sink",),
    "toilet": ("toilet",),
    "bathtub": ("bathtub", "tub"),
    "mirror": ("mirror",),
    "painting": ("painting", "picture"),
    "plant": ("plant", "potted plant"),
    "lamp": ("lamp", "floor lamp"),
    "bookshelf": ("bookshelf", "bookcase"),
    "desk": ("desk",),
    "chair": ("chair",),
    "tv": ("TV", "television"),
    "wardrobe": ("wardrobe",),
    "dresser": ("dresser", "chest of drawers"),
    "washing machine": ("washing machine", "washer"),
    "cabinet": ("cabinet", "cupboard"),
    "rug": ("rug", "carpet"),
    "piano": ("piano",),
    "treadmill": ("treadmill",),
    "exercise ball": ("exercise ball", "yoga ball"),
    "vase": ("vase",),
}

# Looser words an annotator sometimes uses instead (a documented imprecision).
LOOSE_NAMES: dict[str, tuple[str, ...]] = {
    "armchair": ("chair",),
    "dining table": ("table",),
    "coffee table": ("table",),
    "exercise ball": ("ball",),
    "bookshelf": ("shelves",),
    "wardrobe": ("closet",),
    "dresser": ("drawers",),
}


def object_words(category: str) -> tuple[str, ...]:
    """Every word the annotator may use for a category: exact names, then loose ones."""
    return OBJECT_NAMES[category] + LOOSE_NAMES.get(category, ())


def room_words(room_type: str) -> tuple[str, ...]:
    """Every word the annotator may use for a room type."""
    return ROOM_NAMES[room_type]


# VERBS AND TURNS
MOVE_VERBS = ("walk", "go", "head", "proceed", "make your way", "move")
CASUAL_VERBS = ("walk", "go", "head")
STOP_VERBS = ("stop", "wait", "stand", "come to a stop")
TURN_SHARP = ("turn {d}", "take a {d}", "make a {d}", "turn to your {d}", "go {d}")
TURN_CASUAL = ("hang a {d}", "take a {d}", "turn {d}", "swing {d}")
TURN_SLIGHT = ("bear {d}", "veer {d}", "turn slightly {d}", "make a slight {d}", "go slightly {d}")
TURN_AROUND = ("turn around", "turn all the way around", "turn back", "make a u-turn")
TURN_AROUND_CASUAL = ("turn around", "do a 180", "spin around")
APPROX = ("about", "around", "roughly", "approximately", "maybe")
STRAIGHT = ("straight", "forward", "ahead", "straight ahead")

NUMBER_WORDS = ("zero", "one", "two", "three", "four", "five", "six", "seven", "eight", "nine",
                "ten", "eleven", "twelve", "thirteen", "fourteen", "fifteen", "sixteen",
                "seventeen", "eighteen", "nineteen", "twenty")
ORDINALS = ("zeroth", "first", "second", "third", "fourth", "fifth", "sixth")

OPENERS_CHATTY = ("Okay, so", "Alright,", "So", "Okay,", "Now,")
ENDINGS_CHATTY = ("That's it.", "You're done.", "That's your spot.", "You have arrived.")
ENDINGS_RXR = ("That's your destination.", "That is the end point.", "You're done.",
               "This is where you stop.", "That's the goal.")


def pick(rng: np.random.Generator, options: tuple[str, ...] | list[str], bias: float = 0.0) -> str:
    """One of `options`; with `bias` > 0 the first (plain) option is favoured that much more."""
    n = len(options)
    if n == 1:
        return options[0]
    w = np.ones(n)
    w[0] += bias * (n - 1)
    return options[int(rng.choice(n, p=w / w.sum()))]


def article(np_text: str) -> str:
    """'a' or 'an' for a noun phrase."""
    return "an" if np_text[:1] in "aeiou" else "a"


def number(n: int, rng: np.random.Generator, digits: float) -> str:
    """A count as a word ("three") or, with probability `digits`, as digits ("3")."""
    if n < len(NUMBER_WORDS) and rng.random() >= digits:
        return NUMBER_WORDS[n]
    return str(n)


def distance(metres: float, rng: np.random.Generator, unit: str, digits: float,
             precise: bool = False) -> str:
    """An approximate distance phrase: "about three meters", "a few steps", "ten feet".

    The number is the true length times a small random error (a human estimate), rounded.
    """
    est = metres * float(np.exp(rng.normal(0.0, 0.08 if precise else 0.15)))
    if est < 1.1:
        return pick(rng, ("a few steps", "a couple of steps", "a step or two", "a few feet"))
    if unit == "mixed":
        unit = pick(rng, ("meters", "steps", "feet"), bias=1.0)
    approx = pick(rng, APPROX, bias=1.5) + " "
    if precise and rng.random() < 0.35:
        approx = ""
    if unit == "steps":
        n = max(2, round(est / 0.7))
        return f"{approx}{number(n, rng, digits)} steps"
    if unit == "feet":
        n = max(5, 5 * round(est * 3.28 / 5))
        return f"{approx}{number(n, rng, digits)} feet"
    if precise and est < 6 and rng.random() < 0.3:
        half = round(est * 2) / 2
        if half != int(half):
            return f"{approx}{half:.1f} meters"
    n = max(1, round(est))
    return f"{approx}{'a meter' if n == 1 else number(n, rng, digits) + ' meters'}"


def ordinal(k: int) -> str:
    """'first', 'second', ..."""
    return ORDINALS[k] if 0 < k < len(ORDINALS) else f"{k}th"


# TEMPLATES: the clauses of one instruction, written through a `Writer` (above).

LR = ("left", "right")


def side_phrase(side: str, r: np.random.Generator) -> str:
    """'on your left', 'behind you', 'in front of you', ..."""
    if side == "behind":
        return "behind you"
    if side == "ahead":
        return pick(r, ("in front of you", "ahead of you", "straight ahead"))
    return pick(r, (f"on your {side}", f"to your {side}", f"on the {side}"), bias=1.0)


def _anchor_prep(side: str, r: np.random.Generator) -> str:
    if side == "behind":
        return pick(r, ("after", "once you pass", "just past"))
    if side == "ahead":
        return pick(r, ("at", "when you reach", "when you get to"))
    return pick(r, ("at", "by", "next to"))


def _enter(w: Writer, name: str | None, verb: str, r: np.random.Generator) -> str:
    if name is None:
        return w.fresh(r, "enter", ("go through the doorway", f"{verb} through the door",
                                    "enter the next room"))
    return w.fresh(r, "enter", (f"{verb} into the {name}", f"enter the {name}",
                                f"{verb} through the doorway into the {name}",
                                f"step into the {name}"))


def _exit(w: Writer, i: int, entered: bool, name: str | None, verb: str, r) -> str:
    seg = w.desc.segments[i]
    if name is not None:
        return w.fresh(r, "exit", (f"exit the {name}", f"walk out of the {name}",
                                   f"leave the {name}", f"{verb} out of the {name}"))
    if entered:
        if seg.room == "hallway":
            return pick(r, (f"{verb} down the hallway", "continue down the hallway"))
        return w.fresh(r, "exit", ("walk to the next doorway", "continue to the next door",
                                   "head for the next doorway", f"{verb} across to the next door"))
    return w.fresh(r, "exit", ("exit the room", "walk out of the room", "head out the door",
                               "go out the door", "leave the room"))


def r2r_clauses(w: Writer) -> None:
    """R2R-style clauses: one or two per segment, landmarks as short phrases."""
    desc, r = w.desc, w.rng(0)
    starts = [lm for k, lm in enumerate(desc.start_landmarks) if w.on("start_lm", k)]
    starts = [lm for lm in starts if w.usable(lm)]
    if starts and r.random() < 0.7:
        lm = starts[0]
        n = w.obj(lm, r)
        if lm.side == "ahead":
            w.add("lead", pick(r, (f"facing the {n},", f"with the {n} in front of you,")))
        elif lm.side == "behind":
            w.add("lead", pick(r, (f"with the {n} behind you,", f"with your back to the {n},")))
        else:
            w.add("lead", f"with the {n} on your {lm.side},")
    for i in range(len(desc.segments)):
        if w.on("seg", i):
            _r2r_segment(w, i)
        else:
            w.last_exit = False  # no "out of the hall into the kitchen" across a skipped leg
    _r2r_stop(w)


def _leg(w: Writer, i: int):
    """Segment i with its slight turn dropped when the plan leaves it out."""
    seg = w.desc.segments[i]
    if seg.turn.startswith("slight") and not w.on("turn", i):
        return dataclasses.replace(seg, turn="none")
    return seg


def _r2r_segment(w: Writer, i: int) -> None:
    seg, r = _leg(w, i), w.rng(10, i)
    entered = seg.room_entered is not None
    verb = w.verb(r)

    def name() -> str | None:
        return w.room(seg.room, r) if w.on("room", i) else None

    def turn() -> str:  # "turn left again" after a "turn left" just before
        t = w.turn(seg.turn, r)
        again = w.clauses and w.clauses[-1][0] == "main" and w.role == "turn"
        w.last_turn, t = seg.turn, t + (" again" if again and w.last_turn == seg.turn else "")
        return t

    # DECISION POINT
    if entered and seg.turn in LR and seg.door_ordinal and w.on("ord", i):
        k = w.ordinal(seg.door_ordinal, r)
        d = w.direction(seg.turn, r)
        door = pick(r, ("door", "doorway", "opening"), bias=2.0)
        o = "" if k == 1 and r.random() < 0.5 else ordinal(k) + " "
        text = pick(r, (f"take the {o}{door} on your {d}", f"go through the {o}{door} on the {d}",
                        f"turn {d} through the {o}{door}", f"take the {o}{door} to your {d}"))
        room = name()
        w.add("main", text + (f" into the {room}" if room and r.random() < 0.6 else ""), "enter")
    elif entered and seg.turn != "none":
        t, room = turn(), name()
        if r.random() < 0.6:
            into = f" into the {room}" if room else pick(
                r, (" through the doorway", " through the door", " into the next room"))
            w.add("main", t + into, "enter")
        else:
            w.add("main", t, "turn")
            w.add("main", _enter(w, room, verb, r), "enter")
    elif seg.turn != "none":
        t = turn()
        a = seg.anchor if w.on("anchor", i) and w.usable(seg.anchor) else None
        if a is None:
            w.add("main", t, "turn")
        else:
            prep, n = _anchor_prep(a.side, r), w.obj(a, r)
            if r.random() < 0.5:
                w.add("main", f"{t} {prep} the {n}", "turn")
            else:
                w.add("lead", f"{prep} the {n},")
                w.add("main", t, "turn")
    elif entered:
        room = name()
        if w.last_exit and room and r.random() < 0.6:
            w.add("tail", f" and into the {room}" if w.clauses[-1][0] == "tail" and (
                r.random() < 0.7) else f" into the {room}")
        else:
            w.add("main", _enter(w, room, verb, r), "enter")
    has_main = any(k == "main" for k, _ in w.clauses)

    # WALK: the leg itself, said when planned (or when nothing else has been said yet).
    lms = w.segment_landmarks(i, 3)
    dist = w.on("dist", i) and seg.length >= 0.8
    moved = seg.turn != "none" or entered
    walk = dist or (w.on("walk", i) and seg.length >= 1.0) or not (has_main or lms)
    if seg.exits_room and w.on("exit", i):
        if dist:
            w.add("main", f"{verb} {pick(r, STRAIGHT)} {w.distance(seg.length, r)}", "move")
        here = (w.room(seg.room, r) if w.on("start_room") else None) if i == 0 else (
            None if entered else name())
        w.add("main", _exit(w, i, entered, here, w.verb(r) if dist else verb, r), "exit")
        w.last_exit = moved = True
    elif walk:
        room = name() if seg.room == "hallway" or (not entered and r.random() < 0.4) else None
        if seg.room == "hallway" and r.random() < 0.7:
            h = room or "hallway"
            core = f"{verb} {w.distance(seg.length, r)} down the {h}" if dist else pick(
                r, (f"{verb} down the {h}", f"{verb} along the {h}", f"continue down the {h}",
                    f"follow the {h}"))
        elif dist:
            d, s = w.distance(seg.length, r), pick(r, STRAIGHT)
            core = pick(r, (f"{verb} {s} {d}", f"{verb} {s} for {d}", f"{verb} {d} {s}"))
        elif room and seg.room != "hallway":
            core = pick(r, (f"{verb} across the {room}", f"{verb} through the {room}"))
        else:
            more = ("continue straight", "keep going straight", "keep walking") if i else ()
            core = pick(r, (f"{verb} {pick(r, STRAIGHT)}",) + more)
        w.add("main", core, "move")
        moved = True

    # LANDMARKS: short phrases on the last clause (plain ones before comma ones), or clauses.
    tails: list[str] = []

    def flush_tails() -> None:
        for x in sorted(tails, key=lambda x: x.startswith(",")):
            w.add("tail", x)
        tails.clear()

    for lm in lms:
        n, s = w.obj(lm, r), lm.side
        role = w.role if moved else ""
        if lm.passed and s in LR:
            forms = [f" past the {n}", f", passing the {n} on your {s}",
                     f", with the {n} on your {s}"] + ([f" past the {n} on your {s}"]
                                                       if role == "move" else [])
            main = pick(r, (f"pass the {n} on your {s}", f"{verb} past the {n}", f"go by the {n}"))
        elif lm.passed:
            forms, main = [f" past the {n}", f", passing the {n}"], f"{verb} past the {n}"
        elif s == "ahead":
            forms = [f" towards the {n}", f" toward the {n}"] + (
                [f" until you reach the {n}", f" up to the {n}"] if role == "move" else
                [f" to face the {n}"] if role == "turn" else [])
            main = pick(r, (f"{verb} towards the {n}", f"head for the {n}"))
        else:
            forms = [f", with the {n} on your {s}", f", keeping the {n} on your {s}"]
            main = f"keep the {n} on your {s}"
        ahead = s == "ahead" and not lm.passed
        attach = role in ("move", "enter", "exit") or (role == "turn" and ahead)
        if attach and len(tails) < 2:
            tails.append(pick(r, forms))
            continue
        flush_tails()
        w.add("main", main, "move")
        moved = True
    flush_tails()


def _r2r_stop(w: Writer) -> None:
    st, r = w.desc.stop, w.rng(2)
    verb = pick(r, STOP_VERBS, bias=2.0)
    lm = st.landmark if w.on("stop_lm") else None
    said = w.last_room == st.room
    room = w.room(st.room, r) if w.on("stop_room") and not (said and r.random() < 0.7) else None
    if lm is not None:
        n = w.obj(lm, r)
        rel = "just past" if st.relation == "past" and r.random() < 0.6 else st.relation
        forms = [f"{verb} {rel} the {n}"]
        if st.relation in ("next to", "in front of"):
            forms += [f"stop once you reach the {n}", f"stop when you get to the {n}"]
        if room:
            forms = [f + f" in the {room}" for f in forms] + [f"{verb} in the {room} {rel} the {n}"]
        w.add("main", pick(r, forms, bias=1.0), "stop")
    elif room:
        w.add("main", pick(r, (f"{verb} in the {room}", f"{verb} inside the {room}",
                               f"stop once you are in the {room}",
                               f"stop when you get into the {room}")))
    else:
        w.add("main", pick(r, (f"{verb} there", verb, f"{verb} right there")))
    if w.on("fill") and r.random() < w.p.filler * 0.5:
        w.add("sent", pick(r, ENDINGS_CHATTY))


def _cap(s: str) -> str:
    return s[:1].upper() + s[1:]


def rxr_clauses(w: Writer) -> None:
    """RxR-style clauses: every segment, what is on each side, distances, the final position."""
    desc, r = w.desc, w.rng(0)
    starts = [lm for k, lm in enumerate(desc.start_landmarks) if w.on("start_lm", k)]
    starts = [lm for lm in starts if w.usable(lm)]
    facing = next((lm for lm in starts if lm.side == "ahead"), None)
    if w.on("start_room"):
        room = w.room(desc.start_room, r)
        a = article(room)
        s = pick(r, (f"You are starting in {a} {room}", f"You're standing in {a} {room}",
                     f"You begin in the {room}", f"You start out in {a} {room}"))
        if facing is not None:
            n = w.obj(facing, r)
            s += f", facing {article(n)} {n}"
        w.add("sent", s + ".")
    elif facing is not None:
        n = w.obj(facing, r)
        w.add("sent", pick(r, (f"You are facing {article(n)} {n}.", f"You start facing the {n}.")))
    for lm in starts:
        if w.usable(lm):
            n = w.obj(lm, r)
            a, sp = article(n), side_phrase(lm.side, r)
            w.add("sent", w.fresh(r, "start", (f"There is {a} {n} {sp}.",
                                               f"You can see {a} {n} {sp}.",
                                               f"{_cap(sp)} there's {a} {n}.")))
    for i in range(len(desc.segments)):
        if w.on("seg", i):
            _rxr_segment(w, i)
    _rxr_stop(w)


def _rxr_segment(w: Writer, i: int) -> None:
    seg, r = _leg(w, i), w.rng(10, i)
    entered = seg.room_entered is not None
    verb = w.verb(r)
    now = ""
    if w.on("fill") and r.random() < 0.6:
        now = pick(r, ("now ", "then ", "now ", "okay, now "))
    room = w.room(seg.room, r) if w.on("room", i) and (entered or seg.room == "hallway") else None

    # DECISION POINT
    if entered and seg.turn in LR and seg.door_ordinal and w.on("ord", i):
        k, d = w.ordinal(seg.door_ordinal, r), w.direction(seg.turn, r)
        w.add("main", f"{now}take the {ordinal(k)} doorway on your {d}")
        now = ""
    elif seg.turn != "none":
        t = w.turn(seg.turn, r)
        a = seg.anchor if w.on("anchor", i) and w.usable(seg.anchor) else None
        if a is not None:
            t += f" {_anchor_prep(a.side, r)} the {w.obj(a, r)}"
        w.add("main", now + t, "turn")
        now = ""
    if entered:
        if room is None:
            w.add("main", now + pick(r, ("go through the doorway", f"{verb} through the door",
                                         "walk through the doorway")))
        elif r.random() < 0.5:
            w.add("main", now + pick(r, ("go through the doorway", f"{verb} through the door")))
            w.add("sent", pick(r, (f"You are now in the {room}.", f"This is the {room}.",
                                   f"You'll be in the {room} now.",
                                   f"You should be in {article(room)} {room}.")))
        else:
            w.add("main", now + pick(r, (f"enter the {room}", f"{verb} into the {room}",
                                         f"step into the {room}")))
        now = ""

    # WALK
    dist = w.on("dist", i) and seg.length >= 0.8
    if dist or (w.on("walk", i) and seg.length >= 1.0):
        s = pick(r, STRAIGHT)
        if dist:
            d = w.distance(seg.length, r)
            forms = [f"{verb} {s} {d}", f"{verb} forward for {d}", f"keep walking for {d}",
                     f"{verb} {d} {s}"]
            if seg.room == "hallway":
                forms.append(f"{verb} {d} down the {room or 'hallway'}")
        else:
            forms = [f"{verb} {s}", "keep going straight", f"continue {s}"]
        w.add("main", now + pick(r, forms), "move")
    lms = w.segment_landmarks(i, 4)
    for j, lm in enumerate(lms):
        n, s = w.obj(lm, r), lm.side
        a = article(n)
        if j == 0 and w.role == "move" and w.clauses[-1][0] == "main" and r.random() < 0.35:
            if lm.passed or s != "ahead":
                w.add("tail", f", passing {a} {n} on your {s}" if s in LR else f" past the {n}")
            else:
                w.add("tail", f" towards the {n}")
        elif lm.passed and s in LR:
            w.add("sent", w.fresh(r, "pass", (
                f"As you walk, you will pass {a} {n} on your {s}.",
                f"You will pass {a} {n} on your {s}.",
                f"Along the way there is {a} {n} on your {s}.",
                f"On your {s} you'll see {a} {n}.",
                f"There will be {a} {n} on your {s} as you walk.",
                f"You'll walk past {a} {n}, which will be on your {s}.")))
        elif lm.passed:
            w.add("sent", w.fresh(r, "by", (f"You will walk past {a} {n}.",
                                            f"You'll go by {a} {n}.")))
        elif s == "ahead":
            w.add("sent", w.fresh(r, "ahead", (f"You'll see {a} {n} in front of you.",
                                               f"Ahead of you there is {a} {n}.",
                                               f"There's {a} {n} straight ahead.")))
        else:
            w.add("sent", w.fresh(r, "side", (f"{_cap(a)} {n} will be on your {s}.",
                                              f"You'll have {a} {n} to your {s}.")))
    if seg.exits_room and w.on("exit", i):
        if w.on("door", i):
            w.add("sent", pick(r, ("You will see a doorway in front of you.",
                                   "There is a doorway ahead of you.",
                                   "In front of you there's a door.",
                                   "You should see an open doorway ahead.")))
        here = None
        if not entered:
            named = w.on("start_room") if i == 0 else w.on("room", i)
            here = w.room(seg.room, r) if named else None
        w.add("main", pick(r, ("walk towards the doorway", f"{verb} to the door",
                               "head for the doorway")
                            + ((f"make your way out of the {here}", f"leave the {here}")
                               if here else ())))
        w.last_exit = True


def _rxr_stop(w: Writer) -> None:
    st, r = w.desc.stop, w.rng(2)
    verb = pick(r, STOP_VERBS, bias=2.0)
    lm = st.landmark if w.on("stop_lm") else None
    if lm is not None:
        n = w.obj(lm, r)
        near = {"next to": "right ", "past": "just ", "in front of": "right ", "beside": "right "}
        rel = (near[st.relation] if r.random() < 0.5 else "") + st.relation
        w.add("main", pick(r, (f"{verb} {rel} the {n}", f"stop when you are {rel} the {n}")))
        if lm.side in LR and st.relation != "in front of" and r.random() < 0.6:
            w.add("tail", f", which should be on your {lm.side}")
    else:
        w.add("main", pick(r, (f"{verb} there", "come to a stop", f"{verb} right there")))
    extras = [x for k, x in enumerate(st.landmarks) if w.on("stop_extra", k) and w.usable(x)]
    for x in sorted(extras, key=lambda x: x.side == "behind")[:2]:
        if w.usable(x):
            n = w.obj(x, r)
            sp = side_phrase(x.side, r)
            a = article(n)
            w.add("sent", w.fresh(r, "extra", (f"The {n} should be {sp}.",
                                               f"You'll have {a} {n} {sp}.",
                                               f"There is {a} {n} {sp}.")))
    if w.on("stop_room"):
        room = w.room(st.room, r)
        w.add("sent", pick(r, (f"You should now be in the {room}.", f"You are now in the {room}.",
                               f"This is the {room}.", f"You will end up in the {room}.")))
    if w.on("fill"):
        w.add("sent", pick(r, ENDINGS_RXR))
