"""The paired hierarchical bootstrap (evaluation/stats.py): calibration by simulation, pairing,
clustering, Holm on known p-values, the verdict, per-episode records and bad input."""

from __future__ import annotations

import numpy as np
import pytest

from phinav_jax.evaluation import stats


def _arms(rng, houses=12, paths=10, per_path=3, seeds=10, effect=0.0, house_sd=1.0,
          interaction_sd=0.0, seed_sd=0.3, shared_seed=False, noise=1.0, iid_ids=False):
    """Two arms on one simulated episode set: house and path difficulty shared by both arms,
    an optional house x arm interaction (the arms' difference correlated within a house), seed
    effects (shared by both arms when `shared_seed`: seeds paired), episode noise."""
    n = houses * paths * per_path
    house = np.repeat(np.arange(houses), paths * per_path)  # [E]
    traj = np.arange(n) // per_path + 1  # [E]
    base = rng.normal(0, house_sd, houses)[house] + rng.normal(0, 0.5, houses * paths)[traj - 1]
    common_seed = rng.normal(0, seed_sd, (seeds, 1))
    out = []
    for k, eff in enumerate((effect, 0.0)):
        seed_eff = common_seed if shared_seed else rng.normal(0, seed_sd, (seeds, 1))
        inter = rng.normal(0, interaction_sd, houses)[house]
        v = base + inter + eff + seed_eff + rng.normal(0, noise, (seeds, n))  # [K, E]
        scenes = np.array([f"scenes/h{h}.xml" for h in house])
        ids = (np.arange(n), traj, scenes)
        if iid_ids:  # every episode its own path and house: the plain episode bootstrap
            ids = (np.arange(n), np.arange(n), np.array([f"e{i}" for i in range(n)]))
        out.append(stats.Arm(f"arm{k}", tuple(range(seeds)), *ids, {"sr": v}))
    return out


def test_calibration_no_effect_covers_zero():
    """With no true effect the 95% interval covers 0 about 95% of the time."""
    rng = np.random.default_rng(1)
    n = 120
    cover = sum(
        c.ci_low <= 0.0 <= c.ci_high
        for c in (stats.bootstrap_diff(*_arms(rng), "sr", paired_seeds=False, resamples=400,
                                       seed=i) for i in range(n)))
    assert 0.88 <= cover / n <= 0.995, cover / n


def test_large_effect_detected():
    rng = np.random.default_rng(2)
    for i in range(10):
        a, b = _arms(rng, effect=1.0)
        c = stats.bootstrap_diff(a, b, "sr", resamples=1000, seed=i)
        assert c.ci_low > 0 and c.p_value < 0.01
        assert stats.verdict(c) == "held"
        assert stats.verdict(stats.bootstrap_diff(b, a, "sr", resamples=1000)) == "did not hold"


def test_pairing_seeds_narrows_the_interval():
    """Seeds paired by index (a seed's effect shared by both arms) cancel in the difference."""
    rng = np.random.default_rng(3)
    a, b = _arms(rng, seed_sd=1.0, shared_seed=True, noise=0.3)
    paired = stats.bootstrap_diff(a, b, "sr", paired_seeds=True, resamples=2000)
    unpaired = stats.bootstrap_diff(a, b, "sr", paired_seeds=False, resamples=2000)
    assert paired.diff == unpaired.diff
    assert (paired.ci_high - paired.ci_low) < 0.5 * (unpaired.ci_high - unpaired.ci_low)


def test_clustering_widens_the_interval_of_correlated_episodes():
    """A house x arm interaction: the iid episode bootstrap is too narrow, the house-level one
    is not."""
    rng = np.random.default_rng(4)
    a, b = _arms(rng, interaction_sd=0.5, seed_sd=0.05, noise=0.5)
    rng = np.random.default_rng(4)
    ai, bi = _arms(rng, interaction_sd=0.5, seed_sd=0.05, noise=0.5, iid_ids=True)
    np.testing.assert_array_equal(a.values["sr"], ai.values["sr"])
    clustered = stats.bootstrap_diff(a, b, "sr", resamples=2000)
    iid = stats.bootstrap_diff(ai, bi, "sr", resamples=2000)
    assert (clustered.houses, iid.houses) == (12, 360)
    assert (clustered.ci_high - clustered.ci_low) > 2.0 * (iid.ci_high - iid.ci_low)


def test_deterministic_and_chunking():
    rng = np.random.default_rng(5)
    a, b = _arms(rng, seeds=3)
    c1 = stats.bootstrap_diff(a, b, "sr", resamples=1000, seed=7)
    assert c1 == stats.bootstrap_diff(a, b, "sr", resamples=1000, seed=7)
    c2 = stats.bootstrap_diff(a, b, "sr", resamples=1000, seed=7, chunk=300)
    assert abs(c2.ci_low - c1.ci_low) < 0.1 and c2.diff == c1.diff


def test_holm_known_p_values():
    np.testing.assert_allclose(stats.holm([0.01, 0.04, 0.03, 0.005]), [0.03, 0.06, 0.06, 0.02])
    np.testing.assert_allclose(stats.holm([0.5]), [0.5])
    np.testing.assert_allclose(stats.holm([0.4, 0.6]), [0.8, 0.8])
    with pytest.raises(stats.StatsError, match="p-values"):
        stats.holm([1.5])


def test_verdict_rules():
    def comp(lo, hi):
        return stats.Comparison("sr", (lo + hi) / 2, lo, hi, 0.01, 0.95, 1000, (3, 3), 10, 5,
                                2, True)

    assert stats.verdict(comp(0.01, 0.05)) == "held"
    assert stats.verdict(comp(-0.05, -0.01)) == "did not hold"
    assert stats.verdict(comp(-0.01, 0.05)) == "inconclusive (CI spans 0)"
    assert stats.verdict(comp(0.01, 0.05), adjusted_p=0.2).startswith("inconclusive (Holm")
    assert stats.verdict(comp(-0.5, -0.1), higher_is_better=False) == "held"  # NE went down
    assert stats.verdict(comp(-0.01, 0.03), margin=0.02) == "held"  # non-inferiority
    assert stats.verdict(comp(-0.05, -0.03), margin=0.02) == "did not hold"


def _records(seed, n=6, success=1, scene=None):
    return [{"seed": seed, "episode_id": i + 1, "trajectory_id": i // 3 + 1,
             "scene_id": scene or f"scenes/test_{i // 3:03d}.xml", "success": success,
             "spl": 0.5 * success, "ne": 2.0, "ndtw": 0.4, "sdtw": 0.2, "tl": 5.0, "steps": 30,
             "stop_called": True} for i in range(n)]


def test_records_roundtrip_and_arm(tmp_path):
    path = stats.records_path(tmp_path, "test")
    recs = _records(0) + _records(1, success=0)
    stats.write_records(path, recs)
    first = path.read_bytes()
    stats.write_records(path, recs)
    assert path.read_bytes() == first and path.name == "episodes_test.jsonl.gz"
    assert stats.read_records(path) == recs
    arm = stats.arm_from_records("B1", stats.read_records(path))
    assert arm.seeds == (0, 1) and arm.values["sr"].shape == (2, 6)
    np.testing.assert_array_equal(arm.values["sr"].mean(1), [1.0, 0.0])
    with pytest.raises(stats.StatsError, match="no per-episode records"):
        stats.read_records(tmp_path / "missing.jsonl.gz")


def test_bad_input_names_the_arm():
    with pytest.raises(stats.StatsError, match="arm 'B1': no per-episode records"):
        stats.arm_from_records("B1", [])
    with pytest.raises(stats.StatsError, match="arm 'C1': seed 1 was evaluated on other"):
        stats.arm_from_records("C1", _records(0) + _records(1, n=3))
    with pytest.raises(stats.StatsError, match="arm 'C1': a record lacks field"):
        stats.arm_from_records("C1", [{"seed": 0}])
    a = stats.arm_from_records("phinav", _records(0))
    b = stats.arm_from_records("B1", _records(0, n=3))
    with pytest.raises(stats.StatsError, match="arm 'B1': evaluated on other episodes"):
        stats.bootstrap_diff(a, b, "sr")
    c = stats.arm_from_records("B1", _records(0, scene="scenes/other.xml"))
    with pytest.raises(stats.StatsError, match="two different datasets"):
        stats.bootstrap_diff(a, c, "sr")
    two = stats.arm_from_records("B0", _records(0) + _records(1))
    with pytest.raises(stats.StatsError, match="arm 'B0': 2 seeds against"):
        stats.bootstrap_diff(a, two, "sr", paired_seeds=True)
    assert stats.bootstrap_diff(a, two, "sr", paired_seeds=False, resamples=200).seeds == (1, 2)
    with pytest.raises(stats.StatsError, match="no metric 'bleu'"):
        stats.bootstrap_diff(a, two, "bleu", paired_seeds=False)


def test_evaluate_params_writes_every_seeds_scalar_records(tmp_path):
    """`run.evaluate_params` writes episodes_<split>.jsonl.gz beside eval_<split>.json: one
    scalar record per seed and episode, the input of the bootstrap."""
    import json
    import types

    from phinav_jax.training import run

    eps = [{"episode_id": i + 1, "trajectory_id": i // 3 + 1,
            "scene_id": f"scenes/test_{i // 3:03d}.xml"} for i in range(6)]
    t = 4
    raw = {"path": np.zeros((6, t, 3), np.float32), "path_len": np.array([4, 3, 4, 2, 4, 1]),
           "stop_called": np.array([1, 1, 0, 1, 1, 0], bool),
           "geodesic_to_goal": np.full((6, t), 2.0, np.float32)}

    def evaluate(params):
        out = []
        for k in range(2):
            sr = np.array([1, 0, 1, 0, 1, 0], np.float32) * (1 - k)
            per = {"tl": np.full(6, 3.0), "ne": np.full(6, 2.0), "osr": sr, "sr": sr,
                   "spl": 0.5 * sr, "ndtw": np.full(6, 0.25), "sdtw": 0.25 * sr}
            out.append(({m: float(np.mean(v)) for m, v in per.items()}, per, raw))
        return out

    evaluate.split, evaluate.seeds = types.SimpleNamespace(episodes=eps, split="test"), [3, 4]
    out = run.evaluate_params({"name": "x"}, None, "test", tmp_path, log=lambda s: None,
                              evaluate=evaluate)
    assert json.loads((tmp_path / "eval_test.json").read_text())["seeds"] == out["seeds"]
    recs = stats.read_records(tmp_path / "episodes_test.jsonl.gz")
    assert len(recs) == 12 and {r["seed"] for r in recs} == {3, 4}
    assert set(recs[0]) == {"seed", *stats.RECORD_FIELDS}
    assert [r["steps"] for r in recs[:6]] == [3, 2, 3, 1, 3, 0]
    arm = stats.arm_from_records("x", recs)
    np.testing.assert_allclose(arm.values["sr"].mean(1), [out["seed_aggregates"][0]["sr"], 0.0])
    assert arm.values["spl"][0, 0] == 0.5 and arm.scene_ids[3] == "scenes/test_001.xml"


def test_crossed_correction_calibrates_binary_success():
    """Success is 0/1: the seed x episode noise dominates, and the plain two-factor bootstrap
    counts it three times (too wide); the corrected interval covers 0 about 95% of the time
    under no effect and is narrower."""
    rng = np.random.default_rng(6)
    houses, paths, k = 6, 10, 10
    n = houses * paths * 3
    house = np.repeat(np.arange(houses), paths * 3)
    traj = np.arange(n) // 3 + 1
    scenes = np.array([f"h{h}" for h in house])
    cover, width, width_plain = 0, [], []
    reps = 80
    for r in range(reps):
        p = np.clip(0.4 + rng.normal(0, 0.1, houses)[house]
                    + rng.normal(0, 0.15, houses * paths)[traj - 1], 0.01, 0.99)
        a, b = (stats.Arm(name, tuple(range(k)), np.arange(n), traj, scenes, {"sr": (
            rng.random((k, n)) < np.clip(p + rng.normal(0, 0.02, (k, 1)), 0, 1)).astype(float)})
            for name in "ab")
        c = stats.bootstrap_diff(a, b, "sr", resamples=400, seed=r)
        plain = stats.bootstrap_diff(a, b, "sr", resamples=400, seed=r, crossed_correction=False)
        assert c.shrink < 1.0 and plain.shrink == 1.0
        cover += c.ci_low <= 0.0 <= c.ci_high
        width.append(c.ci_high - c.ci_low)
        width_plain.append(plain.ci_high - plain.ci_low)
    assert 0.85 <= cover / reps <= 0.99, cover / reps
    assert np.mean(width_plain) > 1.15 * np.mean(width)
