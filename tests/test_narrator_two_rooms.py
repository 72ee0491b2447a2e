"""The narrator speaker on the hand-made two-room walk of tests/houses.py, without a dataset build
(the fast tier's test of speakers/narrator.py; the tiny dataset's paths: tests/test_narrator.py):
the template names the walk's rooms and turn, in_context follows the example's length, the
corruption is seeded apart from the wording, and the config's errors."""

from __future__ import annotations

import numpy as np
import pytest

from phinav_jax.data.path_facts import describe_path
from phinav_jax.data.vocab import tokenize
from phinav_jax.speakers.narrator import NarratorConfig, narrate, narrate_trajectory
from tests import houses


@pytest.fixture(scope="module")
def walk():
    house = houses.two_room_house()
    locs, heads = houses.walk(*houses.TWO_ROOM_START, houses.TWO_ROOM_ACTIONS)
    return house, np.asarray(locs), np.asarray(heads), list(houses.TWO_ROOM_ACTIONS)


def test_the_template_names_the_rooms_and_the_turn(walk):
    house, locs, heads, actions = walk
    desc = describe_path(house, locs, heads, actions)
    text = narrate(desc, np.random.default_rng(0), NarratorConfig(mode="template"))
    assert text == narrate(desc, np.random.default_rng(9), NarratorConfig(mode="template"))
    assert text.startswith("Start in the living room.") and "into the kitchen" in text
    assert "Turn left" in text and text.endswith(".") and "Stop in the kitchen" in text


def test_in_context_follows_the_examples_length(walk):
    house, locs, heads, actions = walk
    desc = describe_path(house, locs, heads, actions)
    short = [len(tokenize(narrate(desc, np.random.default_rng(s), NarratorConfig(),
                                  example="Go left and stop."))) for s in range(8)]
    long = [len(tokenize(narrate(desc, np.random.default_rng(s), NarratorConfig(),
                                 example=" ".join(["word"] * 60)))) for s in range(8)]
    assert np.mean(short) < np.mean(long)


def test_trajectory_rows_and_config_errors(walk):
    house, locs, heads, actions = walk
    n = len(locs)
    pose = np.zeros((n + 4, 3), np.float32)  # a Stage 1 row: valid steps, then padding
    pose[:n, :2], pose[:n, 2] = locs[:, :2], heads
    acts = np.zeros(n + 4, np.int32)
    acts[: len(actions)] = actions
    config = NarratorConfig(mode="template")
    text = narrate_trajectory(house, pose, acts, n, np.random.default_rng(0), config)
    assert text == narrate(describe_path(house, locs, heads, acts[:n]),
                           np.random.default_rng(0), config)
    with pytest.raises(ValueError, match="expert example"):
        narrate_trajectory(house, pose, acts, n, np.random.default_rng(0), NarratorConfig())
    with pytest.raises(ValueError, match="unknown speaker mode"):
        NarratorConfig(mode="few_shot")
    with pytest.raises(ValueError, match="omission_rate"):
        NarratorConfig(omission_rate=-0.1)
