"""The share of expert episodes an asset is trained on: the train scripts' --share draws the
agent's own subset (`training.run.expert_subset`), the waypoint predictor's houses are those the
share visits, and the record beside an asset reads back (`data.expert_share`)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from experiments import expert_share as flags_share
from phinav_jax.data import expert_share
from phinav_jax.data.dataset import load_split, subset_split
from phinav_jax.training.run import expert_subset
from tests.conftest import build_tiny


@pytest.fixture(scope="module")
def train(tmp_path_factory):
    root = tmp_path_factory.mktemp("share") / "tiny"
    build_tiny(root)
    return load_split(root, "train")


def test_the_share_is_the_agents_subset_and_its_record_reads_back(train, tmp_path):
    for share, seed in ((0.5, 0), (0.5, 3), (0.9, 0), (1.0, 0)):
        sub = flags_share.select(train, share, seed)
        agent = expert_subset(train, share, seed)  # what --config.expert.fraction trains on
        assert [e["episode_id"] for e in sub.episodes] == [e["episode_id"] for e in agent.episodes]
        assert len(sub) == max(1, round(share * len(train)))
        out = tmp_path / f"asset_{share}_{seed}"
        expert_share.record(out, [e["episode_id"] for e in sub.episodes], share, seed,
                            len(train))
        rec = expert_share.read(out)
        assert rec["recorded"] and rec["share"] == share and rec["subset_seed"] == seed
        assert rec["episode_ids"] == sorted(e["episode_id"] for e in sub.episodes)
        assert expert_share.check_asset(out, share, seed, "test")["share"] == share
    assert expert_share.read(tmp_path / "old_asset") == {"share": 1.0, "subset_seed": 0,
                                                          "recorded": False}
    with pytest.raises(expert_share.ShareError, match=r"--share=1.5: must be in \(0, 1\]"):
        flags_share.select(train, 1.5, 0)
    (tmp_path / "broken").mkdir()
    (tmp_path / "broken" / expert_share.SHARE_FILE).write_text(json.dumps({"share": 0.5}))
    with pytest.raises(expert_share.ShareError, match="not an expert_share.json"):
        expert_share.read(tmp_path / "broken")


def test_houses_of_keeps_only_the_houses_the_share_visits(train):
    # the episodes of the last house alone (a share of tiny's 18 visits both of its 2 houses)
    sub = subset_split(train, np.nonzero(train.scene_index == len(train.houses) - 1)[0], "one")
    kept = expert_share.houses_of(sub)
    used = sorted(set(sub.scene_index.tolist()))
    assert len(kept.houses) == len(used) < len(train.houses)
    assert [h.scene_id for h in kept.houses] == [train.houses[i].scene_id for i in used]
    for i, ep in enumerate(kept.episodes):
        assert kept.houses[kept.scene_index[i]].scene_id == ep["scene_id"]
    np.testing.assert_array_equal(np.asarray(kept.scenes.navigable),
                                  np.asarray(train.scenes.navigable)[used])
    assert expert_share.houses_of(train) is train


def test_the_sample_efficiency_figure_refuses_assets_trained_on_more(tmp_path):
    from phinav_jax.evaluation.figures import FigureError
    from phinav_jax.evaluation.sample_efficiency import sample_efficiency

    def asset(name, share):
        expert_share.record(tmp_path / name, [1], share, 0, 2)
        return name  # stored relative to the run's folder's parent below

    def run(name, fraction, speaker, navclip):
        d = tmp_path / name
        d.mkdir()
        config = {"seed": 0, "num_seeds": 1, "expert": {"fraction": fraction, "subset_seed": 0},
                  "phinav": {"enabled": True, "speaker": "learned", "lambda_mode":
                             "tiaw_landmark", "scorer": "navclip",
                             "speaker_dir": f"../{speaker}", "navclip_dir": f"../{navclip}"}}
        (d / "config.json").write_text(json.dumps(config))
        (d / "curve.jsonl").write_text(json.dumps({"step": 1, "split": "val_unseen", "sr": [0.5],
                                                   "spl": [0.4], "ne": [1.0]}) + "\n")
        return d

    s90, n90, s100 = asset("s90", 0.9), asset("n90", 0.9), asset("s100", 1.0)
    full = run("full", 1.0, s100, s100)
    res = sample_efficiency([full, run("ok90", 0.9, s90, n90)], tmp_path / "se.png")
    assert res["best"]["Φ-Nav"]["0.9"]["best_sr"] == [50.0]
    with pytest.raises(FigureError, match=r"bad90: its speaker: .*s100 was trained on 100% of "
                                          r"the expert episodes, more than the 90%"):
        sample_efficiency([full, run("bad90", 0.9, s100, n90)], tmp_path / "se2.png")
