"""Word tables of the stand-in annotator: synonyms of rooms, objects, verbs and turns, and numbers.

All wording is the project's own. The first word of each table is the plain one; the others are
drawn less often. `LOOSE_NAMES` are deliberate imprecisions ("chair" for an armchair).
"""

from __future__ import annotations

import numpy as np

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
