"""The narrator hindsight speaker on the tiny dataset's expert paths: its three modes, the
corruptions that make it unfaithful on purpose, and its errors."""

from __future__ import annotations

import numpy as np
import pytest

from phinav_jax.data.dataset import load_split
from phinav_jax.data.path_facts import describe_path
from phinav_jax.data.r2r_format import per_action_locations
from phinav_jax.data.vocab import tokenize
from phinav_jax.speakers.narrator import NarratorConfig, _word, corrupt, narrate, narrate_trajectory
from tests.conftest import build_tiny


@pytest.fixture(scope="module")
def paths(tmp_path_factory):
    root = tmp_path_factory.mktemp("narrator") / "tiny"
    build_tiny(root)
    split = load_split(root, "train")
    houses = {h.scene_id: h for h in split.houses}
    out = []
    for ep in split.episodes[::3]:
        gt = split.gt[str(ep["episode_id"])]
        loc = np.asarray(per_action_locations(gt))  # [T + 1, 3] one per action
        house = houses[ep["scene_id"]]
        # Headings from the actions: the dataset's start yaw, then +-15 degrees per turn.
        yaw = [split.start_yaw[split.episodes.index(ep)]]
        for a in gt["actions"]:
            yaw.append(yaw[-1] + {2: np.radians(15), 3: -np.radians(15)}.get(a, 0.0))
        out.append((house, loc, np.asarray(yaw[: len(loc)]), gt["actions"], ep))
    return out


def test_modes_write_text_of_their_kind(paths):
    rng = np.random.default_rng(0)
    lengths = {"short": [], "long": [], "zero_shot": []}
    for house, loc, yaw, actions, ep in paths:
        desc = describe_path(house, loc, yaw, actions)
        short = narrate(desc, rng, NarratorConfig(), example="Go left and stop.")
        long = narrate(desc, rng, NarratorConfig(), example=" ".join(["word"] * 60))
        zero = narrate(desc, rng, NarratorConfig(mode="zero_shot"))
        lengths["short"].append(len(tokenize(short)))
        lengths["long"].append(len(tokenize(long)))
        lengths["zero_shot"].append(len(tokenize(zero)))
        t1 = narrate(desc, rng, NarratorConfig(mode="template"))
        t2 = narrate(desc, np.random.default_rng(99), NarratorConfig(mode="template"))
        assert t1 == t2 and t1.startswith(f"Start in the {desc.start_room}.")
        assert t1.endswith(".") and f"Stop in the {desc.stop.room}" in t1
    # in_context follows the example's granularity; zero_shot writes the other (rxr) style.
    assert np.mean(lengths["short"]) < np.mean(lengths["long"])
    assert np.mean(lengths["zero_shot"]) > np.mean(lengths["long"])


def test_hallucination_swaps_and_omission_drops_landmarks(paths):
    rng = np.random.default_rng(1)
    some = 0
    for house, loc, yaw, actions, _ in paths:
        desc = describe_path(house, loc, yaw, actions)
        seen = {lm.category for lm in desc.all_landmarks()}
        some += len(seen)
        fake = corrupt(desc, rng, hallucination_rate=1.0, omission_rate=0.0)
        assert len(list(fake.all_landmarks())) == len(list(desc.all_landmarks()))
        assert not {lm.category for lm in fake.all_landmarks()} & seen
        assert corrupt(desc, rng, 0.0, 0.0) == desc
        gone = corrupt(desc, rng, 0.0, 1.0)
        assert not list(gone.all_landmarks()) and gone.stop.relation is None
        text = narrate(desc, rng, NarratorConfig(mode="template", omission_rate=1.0))
        assert not any(f" {c} " in f" {text} " for c in seen if len(c) > 3)
    assert some > 0  # the paths do pass landmarks


def test_min_hallucinations_puts_a_swapped_landmark_in_the_text(paths):
    """At a low rate most texts come out faithful; with `min_hallucinations=1` every text that
    names a landmark names a swapped one, worded as at rate 0 otherwise."""
    kept = forced = 0
    for k, (house, loc, yaw, actions, ep) in enumerate(paths):
        desc = describe_path(house, loc, yaw, actions)
        seen = {lm.category for lm in desc.all_landmarks()}
        example = ep["instruction"]["instruction_text"]
        for mode in ("in_context", "zero_shot", "template"):
            def text(**kw):
                cfg = NarratorConfig(mode=mode, **kw)
                return narrate(desc, np.random.default_rng(k), cfg, example)

            faithful, free = text(), text(hallucination_rate=0.05)
            one = text(hallucination_rate=0.05, min_hallucinations=1)
            rng = np.random.default_rng(k)
            rng.integers(2**63)  # narrate's draw for the corruption
            names = _word(desc, rng, NarratorConfig(mode=mode), example)[1]
            assert {c for _, c in names} <= seen
            assert text(min_hallucinations=3) == faithful  # rate 0: nothing to force
            if names:
                assert one != faithful
                kept += free == faithful
                forced += free == faithful and one != faithful
            else:
                assert one == faithful
    assert kept > 0 and forced == kept  # the independent pass alone left texts faithful
    with pytest.raises(ValueError, match="min_hallucinations"):
        NarratorConfig(min_hallucinations=-1)


def test_narrate_trajectory_and_errors(paths):
    house, loc, yaw, actions, ep = paths[0]
    n = len(loc)
    pose = np.zeros((n + 5, 3), np.float32)
    pose[:n, :2], pose[:n, 2] = loc[:, :2], yaw
    acts = np.zeros(n + 5, np.int32)
    acts[: len(actions)] = actions
    text = narrate_trajectory(house, pose, acts, n, np.random.default_rng(0), NarratorConfig(),
                              example=ep["instruction"]["instruction_text"])
    assert len(tokenize(text)) > 3
    with pytest.raises(ValueError, match="unknown speaker mode"):
        NarratorConfig(mode="few_shot")
    with pytest.raises(ValueError, match="hallucination_rate"):
        NarratorConfig(hallucination_rate=1.5)
    with pytest.raises(ValueError, match="expert example"):
        narrate_trajectory(house, pose, acts, n, np.random.default_rng(0), NarratorConfig())


def test_backend_in_worker_processes_writes_the_same_texts(paths):
    from phinav_jax.speakers import make_speaker
    from phinav_jax.speakers.base import Request

    reqs = []
    for house, loc, yaw, actions, ep in paths[:6]:
        pose = np.concatenate([loc[:, :2], np.asarray(yaw)[:, None]], 1).astype(np.float32)
        reqs.append(Request(house=house, pose=pose, actions=np.asarray(actions[: len(pose)]),
                            example=ep["instruction"]["instruction_text"]))
    here = make_speaker("narrator", "in_context")(reqs, np.random.default_rng(3))
    pooled = make_speaker("narrator", "in_context", workers=2)(reqs, np.random.default_rng(3))
    assert here == pooled and len(set(here)) > 1  # per-request generators: any split agrees
    with pytest.raises(ValueError, match="speaker_workers must be >= 0"):
        make_speaker("narrator", workers=-1)
