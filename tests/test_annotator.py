"""Path facts on hand-made houses, and the stand-in annotator's wording, grounding and lengths."""

from __future__ import annotations

import json
import math
import re

import numpy as np
import pytest

from phinav_jax.data import annotator, phrases
from phinav_jax.data.path_facts import PathDescription, describe_path, side_word, turn_word
from phinav_jax.scenes import catalogue as cat
from tests import houses


@pytest.fixture(scope="module")
def two_rooms() -> PathDescription:
    house = houses.two_room_house()
    locs, heads = houses.walk(*houses.TWO_ROOM_START, houses.TWO_ROOM_ACTIONS)
    return describe_path(house, locs, heads, houses.TWO_ROOM_ACTIONS)


@pytest.fixture(scope="module")
def synthetic() -> list[PathDescription]:
    rng = np.random.default_rng(20240601)
    return [houses.random_description(rng) for _ in range(240)]


# PATH FACTS


def test_rooms_turns_and_stop(two_rooms):
    d = two_rooms
    assert d.start_room == "living room"
    assert d.rooms == ("living room", "kitchen")
    assert [s.turn for s in d.segments] == ["none", "none", "left"]
    assert [s.room_entered for s in d.segments] == [None, "kitchen", None]
    assert [s.room for s in d.segments] == ["living room", "kitchen", "kitchen"]
    assert d.segments[0].exits_room and not d.segments[1].exits_room
    assert d.segments[2].turn_degrees == pytest.approx(90.0)
    assert [s.length for s in d.segments] == pytest.approx([2.5, 1.5, 1.25])
    assert d.path_length == pytest.approx(5.25)
    assert d.stop.room == "kitchen"
    assert (d.stop.landmark.category, d.stop.landmark.colour) == ("fridge", "silver")
    assert d.stop.relation == "next to" and d.stop.landmark.side == "right"


def test_visible_landmarks(two_rooms):
    d = two_rooms
    start = {lm.category: lm for lm in d.start_landmarks}
    assert start["sofa"].colour == "red" and start["lamp"].side == "behind"
    assert start["armchair"].side == "right"
    assert "cabinet" not in start  # 3.5 m away inside the field of view, but behind the wall
    sofa = next(lm for lm in d.segments[0].landmarks if lm.category == "sofa")
    assert sofa.side == "left" and sofa.passed
    assert "lamp" not in {lm.category for lm in d.segments[0].landmarks}  # behind: never in view
    assert "fridge" in {lm.category for lm in d.segments[2].landmarks}
    assert "cabinet" in {lm.category for lm in d.stop.landmarks}  # seen from the kitchen


def test_actions_optional_and_json(two_rooms):
    house = houses.two_room_house()
    locs, heads = houses.walk(*houses.TWO_ROOM_START, houses.TWO_ROOM_ACTIONS)
    assert describe_path(house, locs[:, :2], heads) == two_rooms
    blob = json.dumps(two_rooms.to_dict(), allow_nan=False)
    assert PathDescription.from_dict(json.loads(blob)) == two_rooms
    with pytest.raises(ValueError):
        describe_path(house, locs, heads[:-1])
    with pytest.raises(ValueError):
        describe_path(house, locs, heads, [7] * (len(locs) - 1))


def test_turn_around_at_start_and_right_turn():
    house = houses.two_room_house()
    # Facing west: turn around in place (12 x 15 deg), walk east, turn right, walk south.
    actions = [3] * 12 + [1] * 16 + [3] * 6 + [1] * 4 + [0]
    locs, heads = houses.walk((1.5, 2.0), math.pi, actions)
    d = describe_path(house, locs, heads, actions)
    assert [s.turn for s in d.segments] == ["around", "none", "right"]
    assert d.segments[2].turn_degrees == pytest.approx(-90.0)
    assert d.stop.room == "kitchen"


def test_door_ordinal():
    house = houses.two_door_house()
    locs, heads = houses.walk(*houses.TWO_DOOR_START, houses.TWO_DOOR_ACTIONS)
    d = describe_path(house, locs, heads, houses.TWO_DOOR_ACTIONS)
    assert d.rooms == ("hallway", "bedroom")
    seg = d.segments[-1]
    assert (seg.turn, seg.room_entered, seg.door_side, seg.door_ordinal) == (
        "left", "bedroom", "left", 2)
    assert (d.stop.landmark.category, d.stop.relation) == ("bed", "in front of")


def test_words_of_angles():
    assert [turn_word(x) for x in (0, 19, -30, 50, 90, -100, 170, -180)] == [
        "none", "none", "slight right", "slight left", "left", "right", "around", "around"]
    r = math.radians
    assert [side_word(r(x)) for x in (0, 44, 60, -90, 140, -179)] == [
        "ahead", "ahead", "left", "right", "behind", "behind"]


# ANNOTATOR


def _sentences_ok(text: str) -> bool:
    parts = re.split(r"(?<=\.) ", text)
    return all(p[0].isupper() and p.endswith(".") for p in parts) and "  " not in text


def test_three_different_instructions(two_rooms):
    for style in annotator.STYLES:
        texts = annotator.annotate(two_rooms, np.random.default_rng(0), style=style)
        assert len(texts) == 3 and len(set(texts)) == 3
        assert all(_sentences_ok(t) for t in texts), texts
    hits = 0
    for seed in range(10):
        for t in annotator.annotate(two_rooms, np.random.default_rng(seed)):
            hits += bool(re.search(r"\b(kitchen|fridge|refrigerator)\b", t))
    assert hits >= 24  # the goal room or its landmark in most of the 30


def test_deterministic(two_rooms, synthetic):
    for d in (two_rooms, *synthetic[:5]):
        for style in annotator.STYLES:
            a = annotator.annotate(d, np.random.default_rng(7), style=style)
            assert a == annotator.annotate(d, np.random.default_rng(7), style=style)
    assert annotator.annotate(two_rooms, np.random.default_rng(1)) != annotator.annotate(
        two_rooms, np.random.default_rng(2))


def test_personas(two_rooms):
    assert len(annotator.ANNOTATOR_STYLES) >= 5 and "terse" in annotator.ANNOTATOR_STYLES
    anns = annotator.annotate_detailed(two_rooms, np.random.default_rng(0), num=3)
    assert len({a.persona for a in anns}) == 3
    anns = annotator.annotate_detailed(two_rooms, np.random.default_rng(0), num=4,
                                       styles=("terse", "chatty"))
    assert sorted(a.persona for a in anns) == ["chatty", "chatty", "terse", "terse"]
    with pytest.raises(ValueError):
        annotator.annotate(two_rooms, np.random.default_rng(0), styles=("poet",))
    with pytest.raises(ValueError):
        annotator.annotate(two_rooms, np.random.default_rng(0), style="long")


@pytest.mark.slow
def test_word_counts(synthetic):
    rng = np.random.default_rng(3)
    counts = {}
    for style in annotator.STYLES:
        counts[style] = np.array([annotator.word_count(t) for d in synthetic
                                  for t in annotator.annotate(d, rng, style=style)])
    r2r, rxr = counts["r2r"], counts["rxr"]
    assert 26 <= r2r.mean() <= 36, r2r.mean()
    assert np.mean((r2r >= 15) & (r2r <= 60)) >= 0.85
    assert 90 <= rxr.mean() <= 130, rxr.mean()
    assert np.median(rxr) > 2.5 * np.median(r2r)


def _phrase_in(phrase: str, text: str) -> bool:
    return re.search(rf"\b{re.escape(phrase.lower())}\b", text.lower()) is not None


def _check_grounded(d: PathDescription, text: str) -> None:
    lms = list(d.all_landmarks())
    # Objects: every object word used names a landmark of the description.
    said = {w for c in phrases.OBJECT_NAMES for w in phrases.object_words(c) if _phrase_in(w, text)}
    allowed = {w for lm in lms for w in phrases.object_words(lm.category)}
    assert said <= allowed, (said - allowed, text)
    # Colours: a colour word is always followed by a word of a landmark of that colour.
    toks = re.findall(r"[a-z']+", text.lower())
    for k, tok in enumerate(toks):
        if tok in cat.COLOURS:
            rest = " ".join(toks[k + 1: k + 4])
            names = {w for lm in lms if lm.colour == tok for w in phrases.object_words(lm.category)}
            assert any(rest.startswith(n.lower()) for n in names), (tok, rest, text)
    # Rooms: only rooms on the path.
    for room_type, words in phrases.ROOM_NAMES.items():
        if room_type not in d.rooms:
            assert not any(_phrase_in(w, text) for w in words), (room_type, text)


def test_grounded(two_rooms, synthetic):
    rng = np.random.default_rng(11)
    for d in [two_rooms] * 10 + synthetic[:120]:
        for style in annotator.STYLES:
            for t in annotator.annotate(d, rng, style=style):
                _check_grounded(d, t)


@pytest.mark.slow
def test_imperfection_rates(synthetic):
    rng = np.random.default_rng(5)
    notes = {"turns": 0, "lr_slip": 0, "ordinals": 0, "ordinal_slip": 0}
    for d in synthetic:
        for style in annotator.STYLES:
            for a in annotator.annotate_detailed(d, rng, style=style):
                for k in notes:
                    notes[k] += a.notes.get(k, 0)
    assert notes["turns"] > 1000 and notes["ordinals"] > 30
    assert 0.005 <= notes["lr_slip"] / notes["turns"] <= 0.045
    assert 0.03 <= notes["ordinal_slip"] / notes["ordinals"] <= 0.35


def test_door_count_in_words():
    house = houses.two_door_house()
    locs, heads = houses.walk(*houses.TWO_DOOR_START, houses.TWO_DOOR_ACTIONS)
    d = describe_path(house, locs, heads, houses.TWO_DOOR_ACTIONS)
    texts = [t for seed in range(30) for t in annotator.annotate(d, np.random.default_rng(seed))]
    second = sum("second" in t for t in texts)
    wrong = sum(bool(re.search(r"\b(first|third)\b", t)) for t in texts)
    assert second >= 10 and wrong <= second // 2


def test_rxr_is_fine_grained(two_rooms):
    rng = np.random.default_rng(4)
    r2r = annotator.annotate_detailed(two_rooms, rng, "r2r", num=6)
    rxr = annotator.annotate_detailed(two_rooms, rng, "rxr", num=6)
    assert np.mean([a.notes.get("landmarks", 0) for a in rxr]) > np.mean(
        [a.notes.get("landmarks", 0) for a in r2r])
    assert all(re.search(r"\b(left|right)\b", a.text) for a in rxr)
