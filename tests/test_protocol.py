"""The pre-registered protocol (experiments/protocol.py and experiments/protocols/): validation,
claims evaluated from per-episode records, Holm, missing seeds, the CLI and the forest plot."""

from __future__ import annotations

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
        for arm in ("B0", "B1", "C1", "C2", "phinav_learned"):
            assert f"{arm}_{agent}" in p.arms
        for e in ("0", "0.2", "0.4"):
            assert {f"phinav_narrator_e{e}_{agent}", f"phinav_narrator_e{e}_lambda1_{agent}"} \
                <= set(p.arms)
    assert {f"phinav_learned_cma_d_f{f}" for f in (50, 70, 90)} <= set(p.arms)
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
    (lambda d: d["claims"][8].update(metric="sr"), "unknown metric 'sr'"),
    (lambda d: d.pop("seeds"), "missing field 'seeds'"),
    (lambda d: d["claims"].append(d["claims"][0]), "appears twice"),
    (lambda d: d["analysis"].update(correction="bonferroni"), "unknown 'bonferroni'"),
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
