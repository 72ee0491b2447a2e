"""Stage 2's protocols (speakers/base.py, scoring/base.py): a speaker's declared needs, the fixed-lambda scorer, and
Stage 2's stats over a collection (training/phinav.py)."""

from __future__ import annotations

import numpy as np
import pytest

from phinav_jax.scoring.base import FixedLambda, Pairs, Scorer, ScorerNeeds
from phinav_jax.speakers.base import SpeakerNeeds, speaker_needs
from phinav_jax.training import phinav


def test_a_plain_callable_needs_nothing_and_declared_needs_are_read_as_declared():
    assert speaker_needs(lambda requests, rng: ["go"] * len(requests)) == SpeakerNeeds()

    class Declared:
        needs = SpeakerNeeds(frames=True, example_frames=True)

        def __call__(self, requests, rng):
            return ["go"] * len(requests)

    assert speaker_needs(Declared()) == SpeakerNeeds(frames=True, example_frames=True)

    # The in-tree speakers declare theirs.
    from phinav_jax.speakers.controls import OwnInstruction
    from phinav_jax.speakers.learned.backend import LearnedSpeaker
    from phinav_jax.speakers.lvlm import LVLMBackend

    assert LearnedSpeaker.needs == SpeakerNeeds(frames=True, frame_steps=True, on_device=True)
    assert LVLMBackend.needs == SpeakerNeeds(frames=True, example_frames=True)
    assert speaker_needs(OwnInstruction()) == SpeakerNeeds()

    class Wrong:
        needs = {"frames": True}

    with pytest.raises(TypeError, match="Wrong: `needs` must be a SpeakerNeeds, got dict"):
        speaker_needs(Wrong())


def test_fixed_lambda_scores_every_pair_alike_and_needs_nothing():
    scorer = FixedLambda(0.25)
    assert isinstance(scorer, Scorer) and scorer.needs == ScorerNeeds()
    pairs = Pairs(episodes=np.arange(3), pose=np.zeros((3, 4, 3), np.float32),
                  mask=np.ones((3, 4), bool), texts=["a", "", "b"],
                  tokens=np.zeros((3, 5), np.int32))
    scored = scorer(pairs)
    assert scored.lam.dtype == np.float32
    np.testing.assert_array_equal(scored.lam, np.full(3, 0.25, np.float32))
    assert scored.records == [{}, {}, {}] and scored.stats == {}


def test_stage2_stats_sum_counts_and_weigh_means_by_episodes():
    totals: dict = {}
    phinav.add_stats(totals, {"hindsight_pairs": 3, "lambda_mean": 0.5, "speaker_s": 1.0}, 4)
    phinav.add_stats(totals, {"hindsight_pairs": 1, "lambda_mean": 1.0, "speaker_s": 2.0}, 1)
    totals["example_text"] = "walk"
    out = phinav.stats_summary(totals)
    assert out["hindsight_pairs"] == 4 and out["speaker_s"] == 3.0
    assert out["lambda_mean"] == pytest.approx((0.5 * 4 + 1.0) / 5)
    assert out["example_text"] == "walk" and "_n" not in out and "_n" in totals
