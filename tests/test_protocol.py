"""The pre-registered protocol (experiments/protocol.py and experiments/protocols/): validation,
claims evaluated from per-episode records, Holm, missing seeds, the CLI and the forest plot."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from experiments import protocol as pr
from phinav_jax.evaluation import metrics, stats


def test_the_registered_protocol_is_valid_and_complete():
    p = pr.load_protocol()
    assert p.split == "test" and p.primary_metric == "sr"
    assert p.secondary_metrics == ("spl", "ndtw") and len(p.seeds) == 10
    assert set(p.presets) == {"small", "r2r"}
    for agent in ("cma_d", "etp_ss"):
        for arm in ("B0", "B1", "C1", "C2", "phinav_learned", "phinav_learned_lambda1"):
            assert f"{arm}_{agent}" in p.arms
        for e in ("0", "0.2", "0.4"):
            for lam in ("", "_lambda1"):
                ov = p.arms[f"phinav_describer_e{e}{lam}_{agent}"]["overrides"]
                assert ov["phinav.speaker"] == "describer"
                assert ov["phinav.describer_error_rate"] == float(e)
                assert ov["phinav.lambda_mode"] == ("fixed" if lam else "tiaw_landmark")
        for f in (50, 70, 90):  # sample efficiency: the share and assets trained on it
            arm = p.arms[f"phinav_learned_{agent}_f{f}"]
            assert arm["share"] == arm["overrides"]["expert.fraction"] == f / 100
            assert arm["overrides"]["phinav.speaker_dir"].endswith(f"_f{f}")
            assert arm["overrides"]["phinav.navclip_dir"].endswith(f"_f{f}")
        assert p.arms[f"phinav_learned_etp_ss_f{f}"]["overrides"]["etp.waypoint_dir"]
        assert p.arms[f"B1_{agent}"]["match_compute"] == f"phinav_learned_{agent}"
        for c, speaker in (("C1", "own_instruction"), ("C2", "random_instruction")):
            ov = p.arms[f"{c}_{agent}"]["overrides"]
            assert ov["phinav.speaker"] == speaker and ov["phinav.lambda_mode"] == "fixed"
            assert ov["phinav.fixed_lambda"] == 1.0
    for name, arm in p.arms.items():  # every policy arm names its config
        assert arm["kind"] == "instruction_source" or arm["config"].startswith(
            "experiments/configs/"), name
    primary = [c for c in p.claims if c.primary]
    assert {(c.a, c.b) for c in primary} == {
        ("phinav_learned_cma_d", "B1_cma_d"), ("phinav_learned_etp_ss", "B1_etp_ss"),
        ("phinav_learned_cma_d", "C1_cma_d"), ("phinav_learned_cma_d", "C2_cma_d")}
    assert all(c.metric in metrics.METRIC_KEYS or c.metric == "lambda" for c in p.claims)
    assert p.analysis["alpha"] == 0.05 and p.analysis["resamples"] >= 1000
    (eff,) = [c for c in p.claims if c.id == "sample_efficiency_f90"]
    assert eff.margin > 0 and eff.b == "B1_cma_d"


def _edit(tmp_path, change):
    doc = json.loads(pr.DEFAULT_PROTOCOL.read_text())
    change(doc)
    path = tmp_path / "p.json"
    path.write_text(json.dumps(doc))
    return path


@pytest.mark.parametrize("change, message", [
    (lambda d: d["claims"][0].update(a="B7_cma_d"), "unknown arm 'B7_cma_d'"),
    (lambda d: d["claims"][0].update(metric="bleu4"), "unknown metric 'bleu4'"),
    (lambda d: d.update(primary_metric="success_rate"), "unknown metric 'success_rate'"),
    (lambda d: d["secondary_metrics"].append("ndtw2"), "unknown metric 'ndtw2'"),
    (lambda d: d["claims"][0].update(b="tiaw_reference"), "compares a policy with an"),
    (lambda d: next(c for c in d["claims"] if c["id"] == "tiaw_reference_vs_in_context")
     .update(metric="sr"), "unknown metric 'sr'"),
    (lambda d: d["arms"]["B0_cma_d"].update(overides={}), "unknown field 'overides'"),
    (lambda d: d["arms"]["B0_cma_d"].update(config="experiments/configs/nope.py"),
     "nope.py not found"),
    (lambda d: d["arms"]["B0_cma_d"].pop("config"), "missing field 'config'"),
    (lambda d: d["arms"]["C1_cma_d"]["overrides"].update({"phinav": 1}), "'phinav' is no config"),
    (lambda d: d["arms"]["C1_cma_d"]["overrides"].update({"speaker.x": 1}), "is no config key"),
    (lambda d: d["arms"]["C1_cma_d"]["overrides"].update({"phinav.mode": [1]}),
     "must be a string, number or bool"),
    (lambda d: d["arms"]["phinav_learned_cma_d_f50"].update(share=0.7), "share 0.7 but"),
    (lambda d: d["arms"]["phinav_learned_cma_d_f50"].update(share=1.5),
     r"share must be .* \(0, 1\]"),
    (lambda d: d["arms"]["B1_cma_d"].update(match_compute="B7"), "match_compute: unknown arm"),
    (lambda d: d.pop("seeds"), "missing field 'seeds'"),
    (lambda d: d["claims"].append(d["claims"][0]), "appears twice"),
    (lambda d: d["analysis"].update(correction="bonferroni"), "unknown 'bonferroni'"),
    (lambda d: d["analysis"].update(match_more=10), r"analysis.match_more must be a share"),
])
def test_bad_protocols_are_refused_in_one_line(tmp_path, change, message):
    with pytest.raises(pr.ProtocolError, match=message) as e:
        pr.load_protocol(_edit(tmp_path, change))
    assert "\n" not in str(e.value) and "p.json" in str(e.value)


def _write_arm(root, name, seeds, rate, rng, houses=4, paths=5):
    """Run folders of one arm, one per seed, each with its episodes_test.jsonl.gz."""
    dirs = []
    n = houses * paths * 3
    for s in seeds:
        success = rng.random(n) < rate
        recs = [{"seed": s, "episode_id": i + 1, "trajectory_id": i // 3 + 1,
                 "scene_id": f"scenes/test_{i // (3 * paths):03d}.xml",
                 "success": int(success[i]), "spl": 0.8 * success[i], "ne": 5.0 - 3 * success[i],
                 "ndtw": 0.3 + 0.4 * success[i], "sdtw": 0.7 * success[i], "tl": 8.0,
                 "steps": 40, "stop_called": True} for i in range(n)]
        d = root / name / f"seed{s}"
        stats.write_records(stats.records_path(d, "test"), recs)
        dirs.append(str(d))
    return dirs


def test_analysis_from_records_holm_and_missing_seeds(tmp_path):
    p = pr.load_protocol()
    rng = np.random.default_rng(0)
    seeds = list(p.seeds)
    dirs = {"phinav_learned_cma_d": _write_arm(tmp_path, "p", seeds, 0.8, rng),
            "B1_cma_d": _write_arm(tmp_path, "b1", seeds, 0.2, rng),
            "C1_cma_d": _write_arm(tmp_path, "c1", seeds, 0.8, rng),
            "C2_cma_d": _write_arm(tmp_path, "c2", seeds[:3], 0.1, rng)}
    arms = {k: pr.load_arm(k, v, "test") for k, v in dirs.items()}
    out = pr.analyse(p, arms)
    rows = {r["id"]: r for r in out["claims"]}
    b1 = rows["phinav_vs_b1_cma_d"]
    assert b1["verdict"] == "held" and b1["comparison"]["ci_low"] > 0
    assert b1["p_holm"] >= b1["comparison"]["p_value"]
    assert set(b1["secondary"]) == {"spl", "ndtw"}
    assert rows["phinav_vs_c1_cma_d"]["verdict"].startswith("inconclusive")
    assert rows["phinav_vs_c2_cma_d"]["verdict"] == (
        "inconclusive (arm C2_cma_d has 3 of the 10 seeds the protocol names "
        "(missing [3, 4, 5, 6, 7, 8, 9]))")
    assert rows["phinav_vs_b1_etp_ss"]["verdict"] == "inconclusive (arm phinav_learned_etp_ss " \
        "not run)"
    assert out["primary_claims"] == 2  # Holm over the primary claims evaluated
    assert "held: Φ-Nav raises test SR" in pr.format_analysis(out)
    with pytest.raises(pr.ProtocolError, match="unknown arm 'B9'"):
        pr.analyse(p, arms | {"B9": arms["B1_cma_d"]})
    with pytest.raises(pr.ProtocolError, match="arm 'B1_cma_d': seed 0 is in both"):
        pr.load_arm("B1_cma_d", dirs["B1_cma_d"] + dirs["B1_cma_d"][:1], "test")


def test_cli_writes_the_analysis_and_the_forest_plot(tmp_path, capsys):
    rng = np.random.default_rng(1)
    seeds = range(10)
    a = _write_arm(tmp_path, "p", seeds, 0.7, rng)
    b = _write_arm(tmp_path, "b", seeds, 0.3, rng)
    out, png = tmp_path / "analysis.json", tmp_path / "forest.png"
    rc = pr.main([f"--arm=phinav_learned_cma_d={','.join(a)}", f"--arm=B1_cma_d={','.join(b)}",
                  f"--out={out}", f"--forest={png}"])
    assert rc == 0
    res = json.loads(out.read_text())
    assert res["claims"][0]["verdict"] == "held"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "held: Φ-Nav raises test SR" in capsys.readouterr().out
    # an existing output is never overwritten; an unknown arm or a missing record is one line
    assert pr.main([f"--arm=B1_cma_d={b[0]}", f"--out={out}"]) == 2
    assert "exists" in capsys.readouterr().err
    assert pr.main([f"--arm=B5={b[0]}"]) == 2
    assert "error: --arm: unknown arm 'B5'" in capsys.readouterr().err
    assert pr.main([f"--arm=B1_cma_d={tmp_path}"]) == 2
    assert "no per-episode records" in capsys.readouterr().err


def test_calibration_simulation_separates_the_rules():
    """No effect: the bootstrap's interval covers 0 and rarely says held; a large effect is
    found by it."""
    null = pr.simulate_calibration(4, 6, 3, 5, 0.0, reps=20, resamples=300)
    assert null["ci_covers_effect"] >= 0.8 and null["bootstrap_held"] <= 0.2
    big = pr.simulate_calibration(4, 6, 3, 5, 0.3, reps=10, resamples=300)
    assert big["bootstrap_held"] >= 0.9
    assert set(null) == {"bootstrap_held", "std_overlap_held", "ci_covers_effect", "seed_sr_std"}


def test_cli_calibrate(capsys):
    assert pr.main(["--calibrate=tiny", "--reps=3"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["preset"] == "tiny" and out["seeds"] == 10 and out["reps"] == 3
    assert pr.main(["--calibrate=huge"]) == 2
    assert "error: --calibrate: unknown preset 'huge'" in capsys.readouterr().err


def test_forest_plot_rows_and_bad_input(tmp_path):
    from phinav_jax.evaluation.figures import forest_plot

    comp = {"diff": 0.05, "ci_low": 0.01, "ci_high": 0.09}
    analysis = {"protocol": "p", "split": "test", "claims": [
        {"id": "a", "text": "A", "metric": "sr", "verdict": "held", "comparison": comp},
        {"id": "b", "text": "B", "metric": "ne", "verdict": "inconclusive (arm X not run)",
         "comparison": None},
        {"id": "c", "text": "C", "metric": "sr", "verdict": "held", "comparison": comp,
         "margin": 0.02}]}
    out = forest_plot(analysis, tmp_path / "f.png")
    assert [r["diff"] for r in out["rows"]][0] == pytest.approx(5.0)  # SR in points
    assert np.isnan(out["rows"][1]["diff"]) and out["rows"][1]["scale"] == 1.0
    assert (tmp_path / "f.png").read_bytes()[:4] == b"\x89PNG"
    with pytest.raises(ValueError, match="no claims"):
        forest_plot({"claims": []}, tmp_path / "g.png")


# ARM CONFIGS AND THE SHARE OF EXPERT EPISODES


def test_arm_configs_build_with_their_overrides():
    p = pr.load_protocol()
    for name, arm in p.arms.items():
        if arm["kind"] != "policy":
            with pytest.raises(pr.ProtocolError, match="instruction source"):
                pr.arm_config(p, name)
            continue
        c = pr.arm_config(p, name, "tiny")
        for key, value in arm["overrides"].items():
            section, leaf = key.rsplit(".", 1)
            assert c[section][leaf] == value, (name, key)
        assert c.phinav.enabled == name.startswith(("C1", "C2", "phinav")), name
    with pytest.raises(pr.ProtocolError, match="unknown arm 'B7'"):
        pr.arm_config(p, "B7")


def _asset(path, share, seed=0):
    from phinav_jax.data import expert_share

    path.mkdir(parents=True)
    if share is not None:  # None: an asset from before --share (the whole train split)
        (path / expert_share.SHARE_FILE).write_text(json.dumps(
            {"share": share, "subset_seed": seed, "episodes": 1, "of": 2, "episode_ids": [1]}))
    return str(path)


def _run(path, fraction, speaker_dir, navclip_dir, waypoint_dir="", seed=0):
    path.mkdir(parents=True)
    config = {"expert": {"fraction": fraction, "subset_seed": seed},
              "phinav": {"enabled": True, "speaker": "learned", "speaker_dir": speaker_dir,
                         "navclip_dir": navclip_dir, "scorer": "navclip",
                         "lambda_mode": "tiaw_landmark"},
              "etp": {"waypoint_dir": waypoint_dir}}
    (path / "config.json").write_text(json.dumps(config))
    return path


def test_a_run_whose_assets_saw_more_expert_episodes_is_refused(tmp_path, capsys):
    p = pr.load_protocol()
    s50, n50, w50 = (_asset(tmp_path / f"{k}50", 0.5) for k in ("s", "n", "w"))
    n_full, s90 = _asset(tmp_path / "n_full", None), _asset(tmp_path / "s90", 0.9)
    s50_other = _asset(tmp_path / "s50b", 0.5, seed=3)
    ok = _run(tmp_path / "ok", 0.5, s50, n50, w50)
    assert [r["share"] for r in pr.check_run(p, "phinav_learned_etp_ss_f50", ok)] == [0.5] * 3
    for name, run, message in (
            ("phinav_learned_cma_d_f50", _run(tmp_path / "r1", 0.5, s50, n_full),
             r"its navclip: .*n_full was trained on 100% of the expert episodes, more than the "
             r"50% the run allows; retrain it with --share=0.5 --subset_seed=0"),
            ("phinav_learned_cma_d_f50", _run(tmp_path / "r2", 0.5, s90, n50), "s90 was trained "
             "on 90%"),
            ("phinav_learned_cma_d_f50", _run(tmp_path / "r3", 0.5, s50_other, n50),
             r"another subset .* subset_seed 3\) than the run's \(50%, subset_seed 0\)"),
            ("phinav_learned_etp_ss_f50", _run(tmp_path / "r4", 0.5, s50, n50, s90),
             "its waypoint predictor"),
            ("phinav_learned_cma_d_f50", _run(tmp_path / "r5", 0.7, s50, n50),
             "trained on 70% of the expert episodes, the arm declares 50%")):
        with pytest.raises(pr.ProtocolError, match=message) as e:
            pr.check_run(p, name, run)
        assert "\n" not in str(e.value)
    # Full-data arms accept assets from before --share; the CLI refuses in one line.
    assert pr.check_run(p, "phinav_learned_cma_d", _run(tmp_path / "full", 1.0, n_full, n_full))
    bad = _run(tmp_path / "cli", 0.5, s90, n50)
    assert pr.main([f"--arm=phinav_learned_cma_d_f50={bad}"]) == 2
    assert "s90 was trained on 90%" in capsys.readouterr().err
