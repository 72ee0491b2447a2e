"""experiments/reproduce/, the suite orchestrator (issue 7): the paper suite's plan for both
presets, the clear errors for an unknown suite or experiment, and the runner's bookkeeping (skip a
done run of the same code, keep other code's folder and run into a sibling, resume an interrupted
run, `--runs` patterns) on a fake experiment whose run is a `python -c` that writes a small result
file, not real training; and RESULTS.md's Findings from synthetic rows (held, did not hold,
inconclusive)."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from experiments.reproduce import report as report_lib
from experiments.reproduce import suite as suite_lib
from experiments.reproduce.cli import lvlm_models
from experiments.reproduce.collect import collect
from experiments.reproduce.fingerprints import RUNNER_FILES
from experiments.reproduce.parsers import (
    METRICS,
    parse_alignment,
    parse_figure,
    parse_train,
    read_json,
)
from experiments.reproduce.plan import Setup, build_suite, select
from experiments.reproduce.report import render_figure, render_results
from experiments.reproduce.runner import run_suite
from experiments.reproduce.suite import Experiment, Run, SuiteError
from phinav_jax import provenance
from phinav_jax.evaluation import stats

ROOT = Path(__file__).resolve().parents[1]


def test_paper_plan_both_presets(tmp_path):
    for preset in ("small", "r2r"):
        suite = build_suite("paper", Setup(preset))
        names = [e.name for e in suite]
        assert {"assets", "table1", "table1_etp", "table4", "table5", "table7"} <= set(names)
        by = {e.name: e for e in suite}
        assert len(by["table1"].runs) == 4 * 3 and len(by["table5"].runs) == 4 * 3
        # Table 5's TIAW-dagger row is Table 1's ETP-SS w/ Phi-Nav runs themselves (its defaults)
        assert [r.name for r in by["table5"].runs[-3:]] == [
            f"table1_etp/etp_ss_phinav/seed{k}" for k in range(3)]
        assert all(r in by["table1_etp"].runs for r in by["table5"].runs[-3:])
        assert not any(r.name.startswith("table5/tiaw_dagger") for r in by["table5"].runs)
        assert len(by["table1_etp"].runs) == 2 * 3 and not by["table1_etp"].skipped
        assert not by["table2"].skipped and not any(e.skipped for e in suite
                                                    if e.name.startswith("figure_"))
        assert not by["table6"].skipped and len(by["table2"].runs) == 3 + 2 * 3
        # Table 6: its 4-view speaker, the learned rows, the narrator row shared with Table 1
        assert [r.name for r in by["table6"].runs] == ["table6/assets/speaker_pano"] + [
            f"table6/learned/seed{k}" for k in range(3)] + [
            f"table1_etp/etp_ss_phinav/seed{k}" for k in range(3)]
        assert all(r in by["table1_etp"].runs for r in by["table6"].runs[-3:])
        assert len(by["figure_sample"].runs) == 2 * 3 * 3 + 1  # 50/70/90%, then the figure
        fig = by["figure_sample"].runs[-1]
        curves = sorted(ref for _, ref in fig.refs)
        assert len(curves) == 2 * 4 * 3 and "table1/cma_d_phinav/seed2" in curves
        assert "figure_sample/cma_d/f90/seed1" in curves and not any("p_a" in c for c in curves)
        every = {r.name: "--config.eval.every=1" in r.args for e in suite for r in e.runs}
        assert every["table1/cma_d/seed0"] and not every["table1/cma_d_p_a/seed0"]
        args = {r.name: r.args for r in by["figure_sample"].runs}
        assert "--config.expert.fraction=0.7" in args["figure_sample/cma_d_phinav/f70/seed0"]
        assert dict(by["figure_tiaw"].runs[0].refs) == {
            f"p{k}": f"table1/cma_d_phinav/seed{k}" for k in range(3)}
        refs = {r.name: dict(r.refs) for e in suite for r in e.runs}
        assert refs["table1_etp/etp_ss/seed0"] == {"data": "assets/data",
                                                   "waypoints": "assets/waypoints"}
        assert refs["table1_etp/etp_ss_phinav/seed2"] == refs["table5/tiaw/seed1"] == {
            "data": "assets/data", "waypoints": "assets/waypoints", "navclip": "assets/navclip"}
        log: list[str] = []
        run_suite(suite, tmp_path / preset, dry_run=True, log=log.append)
        assert not (tmp_path / preset / "RESULTS.md").exists()  # a dry run writes nothing
        text = "\n".join(log)
        assert f"experiments/configs/cma_dagger.py:{preset}" in text
        assert ("--config.trainer.update_size=1000" in text) == (preset == "r2r")
        assert "--config.phinav.fixed_lambda=0.1" in text and "--what=pairs" in text
        assert "[skipped]" not in text
        assert text.index("assets/speaker") < text.index("table1/cma_d_phinav/seed0")
        plan = {s.split(":")[0].split("] ")[1]: s.split(": ", 1)[1] for s in log
                if s.startswith("[new]")}
        runs = tmp_path / preset / "runs"
        width = "64" if preset == "r2r" else "32"
        t6 = plan["table6/learned/seed1"]
        assert f"experiments/configs/etp_scheduled_sampling_phinav.py:{preset} " in t6
        assert "--config.phinav.speaker=learned --config.phinav.speaker_dir=" \
            f"{runs}/table6/assets/speaker_pano --config.phinav.navclip_dir=" \
            f"{runs}/assets/navclip" in t6 and "speaker=narrator" not in t6
        assert f"--config.etp.waypoint_dir={runs}/assets/waypoints" in t6
        assert plan["table6/assets/speaker_pano"].endswith(
            f"--out={runs}/table6/assets/speaker_pano --views=pano"
            + (" --width=64 --steps=800 --batch_size=64 --examples=1" if preset == "r2r" else ""))
        assert text.index("[new] table6/assets/speaker_pano") < text.index("table6/learned/seed0")
        assert plan["assets/waypoints"] == (
            f"python -m experiments.train_waypoints --data_dir={runs}/assets/data/data "
            f"--out={runs}/assets/waypoints --width={width} --height={width}")
        assert text.index("[new] assets/waypoints") < text.index("table1_etp/etp_ss/seed0")
        etp, etp_p = plan["table1_etp/etp_ss/seed1"], plan["table1_etp/etp_ss_phinav/seed1"]
        assert etp.startswith(
            f"python -m experiments.train --config=experiments/configs/etp_scheduled_sampling.py:"
            f"{preset} --workdir={runs}/table1_etp/etp_ss/seed1 ")
        assert f"experiments/configs/etp_scheduled_sampling_phinav.py:{preset} " in etp_p
        for cmd in (etp, etp_p):
            assert f"--config.etp.waypoint_dir={runs}/assets/waypoints" in cmd
            assert "--config.seed=1" in cmd
            assert ("--config.trainer.decay_every=30" in cmd) == (preset == "r2r")
            assert "update_size" not in cmd and "speaker_dir" not in cmd
        assert "phinav" not in etp
        assert "--config.phinav.speaker=narrator" in etp_p and "speaker=learned" not in etp_p
        assert f"--config.phinav.navclip_dir={runs}/assets/navclip" in etp_p
        t5 = plan["table5/lambda0.1/seed0"]
        assert f"experiments/configs/etp_scheduled_sampling_phinav.py:{preset} " in t5
        assert "cma_scheduled_sampling" not in text
        assert f"--config.etp.waypoint_dir={runs}/assets/waypoints" in t5
        assert "--config.phinav.speaker=narrator" in t5 and t5.endswith(
            "--config.phinav.lambda_mode=fixed --config.phinav.fixed_lambda=0.1")
        # Table 2: its own rxr dataset, navclip and waypoints, and the nDTW teacher
        assert plan["table2/assets/data"] == (
            f"python -m experiments.build_dataset --preset={preset} --style=rxr "
            f"--out_dir={runs}/table2/assets/data/data --overwrite")
        rxr_data = f"--data_dir={runs}/table2/assets/data/data"
        assert rxr_data in plan["table2/assets/navclip"]
        assert rxr_data in plan["table2/assets/waypoints"]
        t2, t2_p = plan["table2/etp_ss/seed2"], plan["table2/etp_ss_phinav/seed0"]
        for cmd in (t2, t2_p):
            assert f"--config.data_dir={runs}/table2/assets/data/data" in cmd
            assert f"--config.etp.waypoint_dir={runs}/table2/assets/waypoints" in cmd
            assert cmd.endswith("--config.etp.teacher=ndtw")
            assert ("--config.trainer.decay_every=30" in cmd) == (preset == "r2r")
        assert f"--config.phinav.navclip_dir={runs}/table2/assets/navclip" in t2_p
        assert "phinav" not in t2 and "--config.phinav.speaker=narrator" in t2_p
        assert "teacher=ndtw" not in etp and "teacher=ndtw" not in t5
    # --only keeps the assets that a selected experiment's runs reference
    suite = build_suite("paper", Setup("small", seeds=(0,)))
    log = []
    run_suite(select(suite, ["table4"]), tmp_path / "o", dry_run=True, full=suite,
                 log=log.append)
    assert [s.split(":")[0] for s in log if s.startswith("[new]")] == \
        ["[new] assets/data", "[new] assets/navclip", "[new] table4/tiaw"]
    log = []
    run_suite(select(suite, ["table1_etp"]), tmp_path / "e", dry_run=True, full=suite,
                 log=log.append)
    assert [s.split(":")[0] for s in log if s.startswith("[new]")] == \
        ["[new] assets/data", "[new] assets/waypoints", "[new] table1_etp/etp_ss/seed0",
         "[new] assets/navclip", "[new] table1_etp/etp_ss_phinav/seed0"]


@pytest.mark.slow
def test_unknown_names():
    with pytest.raises(SuiteError, match="unknown suite 'nope'; known: paper"):
        build_suite("nope", Setup("small"))
    with pytest.raises(SuiteError, match="unknown preset"):
        build_suite("paper", Setup("huge"))
    suite = build_suite("paper", Setup("small"))
    with pytest.raises(SuiteError, match=r"unknown experiment\(s\) table9; known: assets"):
        select(suite, ["table1", "table9"])
    proc = subprocess.run([sys.executable, "-m", "experiments.reproduce", "--only=table9",
                           "--out_dir=/nonexistent/x"], cwd=ROOT, capture_output=True, text=True,
                          env=dict(os.environ, PYTHONPATH=str(ROOT)))
    assert proc.returncode == 2 and "unknown experiment(s) table9" in proc.stderr


# The fake run: appends to calls.txt; fails once when FAIL_ONCE names a file not yet there (an
# interrupted run), else writes result.json with the value it is given.
FAKE = ("import json, os, sys; w = sys.argv[1]; open(os.path.join(w, 'calls.txt'), 'a')"
        ".write('x'); f = os.environ.get('FAIL_ONCE'); "
        "(f and not os.path.exists(f)) and (open(f, 'w').close(), sys.exit(3)); "
        "json.dump({'value': float(sys.argv[2])}, open(os.path.join(w, 'result.json'), 'w'))")


def fake_suite(value: str = "1.5") -> list[Experiment]:
    parse = lambda w: read_json(w / "result.json")  # noqa: E731
    run = Run("fake/a", ("-c", FAKE, "{workdir}", value), parse=parse)
    render = lambda r: f"value {r['fake/a']['value'] if r.get('fake/a') else '-'}"  # noqa: E731
    return [Experiment("fake", "Fake", (run,), render, lambda r: []),
            Experiment("missing", "Missing thing", skipped="not built")]


def calls(folder: Path) -> int:
    return len((folder / "calls.txt").read_text())


def _code(monkeypatch, version: str) -> None:
    """Pretends the checkout's code fingerprint is `version` (as if phinav_jax/ had changed)."""
    monkeypatch.setattr(provenance, "code_version", lambda *a, **k: version)


def test_skip_other_code_and_resume(tmp_path, monkeypatch):
    monkeypatch.setenv("PHINAV_COMMIT", "aaaa111")
    _code(monkeypatch, "c0de000000000001")
    monkeypatch.delenv("FAIL_ONCE", raising=False)
    out, a = tmp_path / "out", tmp_path / "out" / "runs" / "fake" / "a"
    res = run_suite(fake_suite(), out, log=lambda s: None)
    assert res["fake/a"] == {"value": 1.5}
    done = json.loads((a / "done.json").read_text())
    assert done["commit"] == "aaaa111" and done["wall_s"] >= 0 and done["device"]
    assert done["code"] == "c0de000000000001"
    assert done["host_cpu"] and done["cpu_count"] >= 1
    assert done["config_hash"] == fake_suite()[0].runs[0].config_hash() and "-c" in done["argv"]
    md = (out / "RESULTS.md").read_text()
    assert "value 1.5" in md and "**Missing thing** (missing): not built" in md
    assert "Written by commit aaaa111 (code c0de000000000001)" in md and "the same code" not in md
    assert f"runs on {done['device']} (1 run)." in md
    # done with the same command and code: skipped
    log: list[str] = []
    run_suite(fake_suite(), out, log=log.append)
    assert calls(a) == 1 and any(s.startswith("[done] fake/a") for s in log)
    # another commit of the same code (a commit of docs alone): still skipped, and said so
    monkeypatch.setenv("PHINAV_COMMIT", "bbbb222")
    log = []
    run_suite(fake_suite(), out, log=log.append)
    assert calls(a) == 1 and not any("warning" in s for s in log)
    md = (out / "RESULTS.md").read_text()
    assert "Written by commit bbbb222" in md and "with runs of commits aaaa111, the same code" in md
    assert "value 1.5" in md
    # other code: a warning, a sibling folder, both kept
    _code(monkeypatch, "c0de000000000002")
    log = []
    run_suite(fake_suite(), out, log=log.append)
    assert any("another code c0de000000000001 (here c0de000000000002)" in s for s in log)
    a2 = a.with_name("a.2")
    assert json.loads((a2 / "done.json").read_text())["code"] == "c0de000000000002"
    assert json.loads((a / "done.json").read_text())["commit"] == "aaaa111" and calls(a) == 1
    # another config (the command's value): a third folder, the others kept
    res = run_suite(fake_suite("2.5"), out, log=log.append)
    assert res["fake/a"] == {"value": 2.5} and (a.with_name("a.3") / "done.json").exists()
    assert calls(a2) == 1
    # interrupted: started.json but no done.json; the next suite reruns the same folder
    monkeypatch.setenv("FAIL_ONCE", str(tmp_path / "failed_once"))
    with pytest.raises(RuntimeError, match="fake/a failed \\(exit 3\\)"):
        run_suite(fake_suite("7"), out, log=lambda s: None)
    a4 = a.with_name("a.4")
    assert (a4 / "started.json").exists() and not (a4 / "done.json").exists()
    assert "failed (exit 3)" in (out / "RESULTS.md").read_text()
    log = []
    res = run_suite(fake_suite("7"), out, log=log.append)
    assert any(s.startswith("[resume] fake/a") for s in log)
    assert res["fake/a"] == {"value": 7.0} and calls(a4) == 2 and (a4 / "done.json").exists()
    assert not a.with_name("a.5").exists()


def test_the_runner_is_left_out_of_the_code_fingerprint(tmp_path, monkeypatch):
    """A change to experiments/reproduce/ (how the report is rendered) keeps the finished runs: the
    fingerprint the runner records leaves it out."""
    monkeypatch.delenv("FAIL_ONCE", raising=False)
    monkeypatch.setattr(provenance, "code_version",
                        lambda root=None, exclude=(): "code-but-" + ",".join(exclude))
    run_suite(fake_suite(), tmp_path / "out", log=lambda s: None)
    done = json.loads((tmp_path / "out" / "runs" / "fake" / "a" / "done.json").read_text())
    package = sorted((ROOT / "experiments" / "reproduce").glob("*.py"))
    assert RUNNER_FILES == tuple(f"experiments/reproduce/{f.name}" for f in package)
    assert {"experiments/reproduce/plan.py", "experiments/reproduce/report.py"} <= set(RUNNER_FILES)
    assert done["code"] == "code-but-" + ",".join(RUNNER_FILES)


def test_record_without_code_is_matched_on_its_commit(tmp_path, monkeypatch):
    """A done.json from before the code fingerprint (docs/results' older runs) counts as this
    code's only when its commit is this one."""
    monkeypatch.delenv("FAIL_ONCE", raising=False)
    monkeypatch.setenv("PHINAV_COMMIT", "eeee555")
    _code(monkeypatch, "c0de000000000003")
    out, a = tmp_path / "out", tmp_path / "out" / "runs" / "fake" / "a"
    run_suite(fake_suite(), out, log=lambda s: None)
    done = json.loads((a / "done.json").read_text())
    del done["code"]
    (a / "done.json").write_text(json.dumps(done))
    _code(monkeypatch, "c0de000000000004")
    log: list[str] = []
    run_suite(fake_suite(), out, log=log.append)  # same commit: skipped
    assert calls(a) == 1 and any(s.startswith("[done] fake/a") for s in log)
    monkeypatch.setenv("PHINAV_COMMIT", "ffff666")
    log = []
    run_suite(fake_suite(), out, log=log.append)
    assert any("another commit eeee555 (here ffff666)" in s for s in log)
    assert json.loads((a.with_name("a.2") / "done.json").read_text())["code"] == \
        "c0de000000000004"


def test_config_hash_is_relative_to_the_checkout(monkeypatch):
    """The same run in another copy of the checkout (the device machine's) hashes the same; a
    dataset outside the checkout, or another dataset, does not."""
    here = Run("x", (f"--data_dir={suite_lib.ROOT}/data/r2r", "--seed=0")).config_hash()
    monkeypatch.setattr(suite_lib, "ROOT", Path("/elsewhere/phinav"))
    assert Run("x", ("--data_dir=/elsewhere/phinav/data/r2r", "--seed=0")).config_hash() == here
    assert Run("x", ("--data_dir=/elsewhere/phinav/data/r2r_b",
                        "--seed=0")).config_hash() != here
    assert Run("x", ("--data_dir=/other/data/r2r", "--seed=0")).config_hash() != here


@pytest.mark.slow
def test_runs_patterns(tmp_path):
    """--runs narrows the selected experiments to matching runs; their references still run
    first, and a pattern that matches nothing is an error naming it."""
    suite = build_suite("paper", Setup("small"))
    chosen = select(suite, ["table3", "table4"], ["table3/alignment/*", "table4/*"])
    assert [r.name for e in chosen for r in e.runs] == [
        "table3/alignment/seed0", "table3/alignment/seed1", "table3/alignment/seed2",
        "table4/tiaw"]
    log: list[str] = []
    run_suite(chosen, tmp_path / "o", dry_run=True, full=suite, log=log.append)
    assert [s.split(":")[0] for s in log if s.startswith("[new]")] == [
        "[new] assets/data", "[new] assets/speaker", "[new] table3/alignment/seed0",
        "[new] table3/alignment/seed1", "[new] table3/alignment/seed2", "[new] assets/navclip",
        "[new] table4/tiaw"]
    one = select(suite, ["table1"], ["table1/*/seed0"])
    assert [r.name for r in one[0].runs] == [
        "table1/cma_d/seed0", "table1/cma_d_phinav/seed0", "table1/cma_d_p_a/seed0",
        "table1/cma_d_p_a_phinav/seed0"]
    assert len(select(suite, [], ["assets/*"])) == len(suite)  # every experiment, few runs
    with pytest.raises(SuiteError, match=r"--runs: 'table9/\*' matches no run of table1 "
                       r"\(runs are named like table1/cma_d/seed0\)"):
        select(suite, ["table1"], ["table1/*/seed0", "table9/*"])
    proc = subprocess.run([sys.executable, "-m", "experiments.reproduce", "--only=table4",
                           "--runs=table3/*", "--out_dir=/nonexistent/x"], cwd=ROOT,
                          capture_output=True, text=True,
                          env=dict(os.environ, PYTHONPATH=str(ROOT)))
    assert proc.returncode == 2 and "--runs: 'table3/*' matches no run of table4" in proc.stderr


def test_suite_in_parts(tmp_path, monkeypatch):
    """`--only` one experiment at a time: RESULTS.md keeps the parts finished before (same
    code and config), shows the ones not run yet, and drops a part of other code."""
    monkeypatch.setenv("PHINAV_COMMIT", "cccc333")
    _code(monkeypatch, "c0de000000000005")
    monkeypatch.delenv("FAIL_ONCE", raising=False)
    parse = lambda w: read_json(w / "result.json")  # noqa: E731
    suite = [Experiment(name, name.upper(), (Run(f"{name}/r", ("-c", FAKE, "{workdir}", v),
                                                       parse=parse),),
                           lambda r, n=name: f"{n} value " + (
                               str(r[f"{n}/r"]["value"]) if r.get(f"{n}/r") else "not run yet"))
             for name, v in (("one", "1.25"), ("two", "2.75"))]
    out = tmp_path / "out"
    res = run_suite(select(suite, ["one"]), out, full=suite, log=lambda s: None)
    assert list(res) == ["one/r"]
    md = (out / "RESULTS.md").read_text()
    assert "one value 1.25" in md and "two value not run yet" in md
    monkeypatch.setenv("PHINAV_COMMIT", "cccc334")  # RESULTS.md committed: the same code
    run_suite(select(suite, ["two"]), out, full=suite, log=lambda s: None)
    md = (out / "RESULTS.md").read_text()
    assert "one value 1.25" in md and "two value 2.75" in md
    assert "with runs of commits cccc333, the same code" in md
    assert calls(out / "runs" / "one" / "r") == 1  # read, not run again
    _code(monkeypatch, "c0de000000000006")  # other code: its results are not mixed in
    run_suite(select(suite, ["two"]), out, full=suite, log=lambda s: None)
    md = (out / "RESULTS.md").read_text()
    assert "one value not run yet" in md and "two value 2.75" in md


def _episodes(split, rate, seed, houses=4, paths=25):
    """Per-episode records (stats.episode_scalars's fields) of one seed: 3 instructions a path,
    `paths` paths a house, the share `rate` of them successes at seeded places."""
    n = houses * paths * 3
    hit = np.zeros(n, bool)
    hit[np.random.default_rng([seed, len(split), round(1000 * rate)]).permutation(n)[
        :round(rate * n)]] = True
    return [{"seed": seed, "episode_id": i + 1, "trajectory_id": i // 3 + 1,
             "scene_id": f"scenes/{split}_{i // (3 * paths):03d}.xml", "success": int(hit[i]),
             "spl": 0.5 * hit[i], "ne": 5.0 - 3.0 * hit[i], "ndtw": 0.4, "sdtw": 0.4 * hit[i],
             "tl": 9.0, "steps": 40, "stop_called": True} for i in range(n)]


def _train_rec(sr_seen, sr_unseen, seed=None):
    """parse_train's record of a run; with `seed`, its per-episode records too."""
    base = {"tl": 9.0, "ne": 5.0, "osr": 0.5, "spl": 0.2}
    rec = {"val_seen": base | {"sr": sr_seen}, "val_unseen": base | {"sr": sr_unseen}}
    if seed is not None:
        rec["records"] = {"val_seen": _episodes("val_seen", sr_seen, seed),
                          "val_unseen": _episodes("val_unseen", sr_unseen, seed)}
    return rec


def test_results_findings():
    suite = build_suite("paper", Setup("small"))
    res = {}
    for s, (b, p, ba, pa) in enumerate([(0.20, 0.30, 0.30, 0.31), (0.21, 0.31, 0.30, 0.33),
                                        (0.22, 0.32, 0.30, 0.29)]):
        res[f"table1/cma_d/seed{s}"] = _train_rec(0.30, b, s)
        res[f"table1/cma_d_phinav/seed{s}"] = _train_rec(0.10, p, s)  # val_seen: lower
        res[f"table1/cma_d_p_a/seed{s}"] = _train_rec(0.30, ba, s)
        res[f"table1/cma_d_p_a_phinav/seed{s}"] = _train_rec(0.30, pa, s)
        res[f"table1_etp/etp_ss/seed{s}"] = _train_rec(0.40, 0.30 + b, s)  # above CMA-D
        res[f"table1_etp/etp_ss_phinav/seed{s}"] = _train_rec(0.42, 0.40 + b, s)
    res["table7/pairs"] = {"baseline": {"tps": 1.0, "aps": 30.0},
                           "phinav/learned": {"tps": 1.8, "aps": 50.0}}
    md = render_results(suite, res)
    findings = md.split("## Findings")[1].split("\n## ")[0]
    assert "**held**: Φ-Nav raises CMA-D's val_unseen SR (Table 1) (SR 31.00 ± 0.82 against " \
        "21.00 ± 0.82; difference +10.00 [" in findings
    assert "**did not hold**: Φ-Nav raises CMA-D's val_seen SR" in findings
    assert "**inconclusive (CI spans 0)**: Φ-Nav raises CMA-D-P-A's val_unseen SR" in findings
    assert "**inconclusive (CI spans 0)**: Φ-Nav raises CMA-D-P-A's val_seen SR (Table 1) " \
        "(SR 30.00 ± 0.00 against 30.00 ± 0.00; difference +0.00 [" in findings
    # a timing, BLEU, TIAW's mean: aggregates only, no test
    assert "**inconclusive (no per-episode records)**: Φ-Nav makes more pairs per second than " \
        "the baseline (Table 7, one timing each) (TPS 1.80" in findings
    assert "**not run**: TIAW† gives a higher val_unseen SR than λ = 0.1" in findings
    assert "**held**: Φ-Nav raises ETP-SS's val_unseen SR (Table 1) (SR 61.00 ± 0.82 against " \
        "51.00 ± 0.82; difference +10.00" in findings
    assert "Φ-Nav raises ETP-SS's val_seen SR (Table 1) (SR 42.00 ± 0.00 against " \
        "40.00 ± 0.00; difference +2.00" in findings
    assert "**held**: the scheduled-sampling topological agent beats CMA-D on val_unseen SR " \
        "(ETPNav vs CMA in Table 1) (SR 51.00 ± 0.82 against 21.00 ± 0.82; difference +30.00" \
        in findings
    assert "spreads overlap" not in md and "paired hierarchical bootstrap" in md
    # the same aggregates without per-episode records (runs of before them): no verdict
    old = {k: {s: v for s, v in r.items() if s != "records"} for k, r in res.items()
           if k.startswith("table1/")}
    assert "**inconclusive (no per-episode records)**: Φ-Nav raises CMA-D's val_unseen SR " \
        "(Table 1) (SR 31.00 ± 0.82 against 21.00 ± 0.82)" in render_results(suite, old)
    etp_table = md.split("## Table 1: R2R-CE, scheduled sampling")[1].split("\n## ")[0]
    assert "| ETP-SS w/ Φ-Nav (3/3 seeds) | 9.00 ± 0.00 | 5.00 ± 0.00 | 50.00 ± 0.00 | " \
        "42.00 ± 0.00 | 20.00 ± 0.00 | 9.00 ± 0.00 | 5.00 ± 0.00 | 50.00 ± 0.00 | " \
        "61.00 ± 0.82 | 20.00 ± 0.00 |" in etp_table
    assert "| ETP-SS (3/3 seeds) |" in etp_table and "CMA-D" not in etp_table
    assert "| SR↑ (seen) |" in etp_table and "| SR↑ (unseen) |" in etp_table
    t5_md = md.split("## Table 5")[1].split("\n## ")[0]
    assert "ETP-SS + Φ-Nav (narrator" in t5_md
    assert "| TIAW† (3/3 seeds) | 9.00 ± 0.00 | 5.00 ± 0.00 | 61.00 ± 0.82 | 20.00 ± 0.00 |" \
        in t5_md and "| λ = 0.1 (0/3 seeds) | - |" in t5_md  # the shared Table 1 runs
    for s in range(3):
        res[f"table5/lambda0.1/seed{s}"] = _train_rec(0.4, 0.50 + s / 100, s)
    t5 = next(e for e in suite if e.name == "table5")
    assert t5.findings(res)[0].startswith(
        "**held**: TIAW† gives a higher val_unseen SR than λ = 0.1 (Table 5) (SR 61.00 ± 0.82 "
        "against 51.00 ± 0.82; difference +10.00 [")
    assert "## Skipped" not in md  # every experiment runs here (Table 6 without LVLM rows)
    assert "| CMA-D w/ Φ-Nav (3/3 seeds) | 9.00 ± 0.00 | 5.00 ± 0.00 | 50.00 ± 0.00 | " \
        "10.00 ± 0.00 | 20.00 ± 0.00 |" in md
    assert md.index("## Findings") < md.index("## Table 1") < md.index("## Table 6")
    assert "**not run**: Φ-Nav with 90% of the expert data reaches" in findings
    assert "(not run yet)" in md.split("## Figure: sample efficiency")[1].split("\n## ")[0]
    png = Path("/x/out/runs/figure_sample/figure/sample_efficiency_small.png")
    res["figure_sample/figure"] = {
        "png_path": str(png), "curves": {"baseline": {"steps": [1, 2], "seeds": [0, 1, 2],
                                                      "mean": [10.0, 20.0], "std": [1.0, 1.0]}},
        "best": {"baseline": {"1": {"mean": 20.0, "std": 1.0}},
                 "Φ-Nav": {"0.9": {"mean": 25.0, "std": 1.0}}},
        "phinav_90_vs_baseline_100": {"phinav_90_mean": 25.0, "phinav_90_std": 1.0,
                                      "baseline_100_mean": 20.0, "baseline_100_std": 1.0}}
    md = render_results(suite, res)
    assert "![sample efficiency](runs/figure_sample/figure/sample_efficiency_small.png)" in md
    assert report_lib._png({"png_path": "/work/runs/repro/runs/figure_tiaw/figure/t.png"}, "t") == \
        "![t](runs/figure_tiaw/figure/t.png)"  # OUT under a folder named runs
    assert "| baseline (3 seeds) | 10.00 ± 1.00 | 20.00 ± 1.00 |" in md
    assert "| Φ-Nav | 25.00 ± 1.00 | - |" in md and "best SR, 90% expert data" in md
    assert "**inconclusive (no per-episode records)**: Φ-Nav with 90% of the expert data " \
        "reaches the baseline's best SR" in md
    one = {"table1/cma_d/seed0": _train_rec(0.3, 0.2, 0), "table1/cma_d_phinav/seed0":
           _train_rec(0.3, 0.4, 0)}
    assert "**inconclusive (1 seed(s) on a side: no seed variance)**: Φ-Nav raises CMA-D's " \
        "val_unseen" in render_results(suite, one)
    other = dict(one)  # the two arms on different episode sets: named, not compared
    other["table1/cma_d/seed0"]["records"]["val_unseen"] = _episodes("val_unseen", 0.2, 0,
                                                                     paths=5)
    assert "**not compared (arm 'CMA-D': evaluated on other episodes than arm 'CMA-D w/ Φ-Nav'" \
        in render_results(suite, other)
    # ETP-SS without the table1 runs: no CMA-D to compare with
    etp_only = {f"table1_etp/etp_ss/seed{s}": _train_rec(0.4, 0.3 + s / 100) for s in range(3)}
    etp = next(e for e in suite if e.name == "table1_etp")
    assert etp.findings(etp_only)[2].startswith("**not run**: the scheduled-sampling topological")
    assert etp.findings(etp_only)[0].startswith("**not run**: Φ-Nav raises ETP-SS's val_unseen")
    assert "| ETP-SS w/ Φ-Nav (0/3 seeds) | - | - |" in etp.render(etp_only)


def test_table2_parse_render_findings(tmp_path):
    """Table 2 from eval files in experiments.train's layout: parse_train keeps nDTW and SDTW
    where the aggregate has them, and the table and findings use them."""
    res = {}
    for s in range(3):
        for method, sr, ndtw in (("etp_ss", 0.30, 0.40), ("etp_ss_phinav", 0.36, 0.40)):
            work = tmp_path / method / f"seed{s}"
            work.mkdir(parents=True)
            for split in ("val_seen", "val_unseen"):
                agg = {"tl": 12.0, "ne": 6.0, "osr": 0.5, "sr": sr + s / 100, "spl": 0.25,
                       "ndtw": ndtw + (s - 1) * 0.05, "sdtw": 0.2, "steps": 80.0}
                (work / f"eval_{split}.json").write_text(json.dumps({"aggregate": agg}))
                recs = _episodes(split, sr + s / 100, s, houses=10, paths=20)
                for r in recs:
                    r["ndtw"] = agg["ndtw"]
                stats.write_records(stats.records_path(work, split), recs)
            res[f"table2/{method}/seed{s}"] = parse_train(work)
    assert set(res["table2/etp_ss/seed0"]["val_unseen"]) == {"tl", "ne", "osr", "sr", "spl",
                                                              "ndtw", "sdtw"}
    assert len(res["table2/etp_ss/seed0"]["records"]["val_unseen"]) == 600
    old = tmp_path / "old"  # an aggregate without the DTW metrics still parses
    old.mkdir()
    (old / "eval_val_unseen.json").write_text(json.dumps({"aggregate": {
        "tl": 1.0, "ne": 2.0, "osr": 0.1, "sr": 0.1, "spl": 0.1}}))
    assert set(parse_train(old)["val_unseen"]) == set(METRICS)
    assert "records" not in parse_train(old)
    t2 = next(e for e in build_suite("paper", Setup("small")) if e.name == "table2")
    md = t2.render(res)
    assert "| NE↓ (seen) | SR↑ (seen) | SPL↑ (seen) | nDTW↑ (seen) | SDTW↑ (seen) |" in md
    assert "| ETP-SS w/ Φ-Nav (3/3 seeds) | 6.00 ± 0.00 | 37.00 ± 0.82 | 25.00 ± 0.00 | " \
        "40.00 ± 4.08 | 20.00 ± 0.00 |" in md
    found = t2.findings(res)
    assert found[0].startswith("**held**: Φ-Nav raises ETP-SS's val_unseen SR on RxR-style "
                               "instructions (Table 2) (SR 37.00 ± 0.82 against 31.00 ± 0.82; "
                               "difference +6.00 [")
    # nDTW the same per seed in both arms: the seeds paired by index, the difference 0
    assert found[1].startswith("**inconclusive (CI spans 0)**: Φ-Nav raises ETP-SS's "
                               "val_unseen nDTW")
    assert t2.findings({})[0].startswith("**not run**")


def _alignment_json(folder: Path, shift: float) -> None:
    """An instruction_alignment report with the fields parse_alignment reads."""
    def m(lex, struct):
        return {"lexical": {"bleu1": lex + 30, "bleu4": lex, "rouge_l": lex + 20},
                "structural": {"bleu1": struct + 20, "bleu4": struct, "rouge_l": struct + 10},
                "failures": 0}
    metrics = {"narrator/zero_shot": m(10 + shift, 26), "narrator/template": m(18, 47),
               "narrator/in_context": m(43 + shift, 70 + shift),
               "learned/zero_shot": m(23 + shift, 61.5), "learned/in_context": m(19, 61 + shift)}
    folder.mkdir(parents=True)
    (folder / "alignment.json").write_text(json.dumps({"split": "val_unseen", "paths": 60,
                                                       "metrics": metrics}))


def test_table3_plan_parse_render_findings(tmp_path):
    for preset, width in (("small", "32"), ("r2r", "64")):
        suite = build_suite("paper", Setup(preset))
        t3 = next(e for e in suite if e.name == "table3")
        nav = [f"table3/nav_{m}/seed{s}" for m in ("zero_shot", "template") for s in (0, 1, 2)]
        shared = [f"table1_etp/etp_ss_phinav/seed{s}" for s in (0, 1, 2)]
        assert not t3.skipped and [r.name for r in t3.runs] == [
            f"table3/alignment/seed{s}" for s in (0, 1, 2)] + nav + shared
        assert all(dict(r.refs) == {"data": "assets/data", "speaker": "assets/speaker"}
                   for r in t3.runs[:3])
        # in context, the Nav. SPL is Table 1's ETP-SS w/ Phi-Nav run itself, not a copy of it
        t1_etp = next(e for e in suite if e.name == "table1_etp")
        assert all(r in t1_etp.runs for r in t3.runs[-3:])
        log: list[str] = []
        run_suite(select(suite, ["table3"]), tmp_path / preset, dry_run=True, full=suite,
                     log=log.append)
        assert [s.split(":")[0] for s in log if s.startswith("[new]")] == [
            "[new] assets/data", "[new] assets/speaker", "[new] table3/alignment/seed0",
            "[new] table3/alignment/seed1", "[new] table3/alignment/seed2",
            "[new] assets/waypoints", "[new] assets/navclip"] + [f"[new] {n}" for n in nav + shared]
        runs = tmp_path / preset / "runs"
        plan = {s.split(":")[0].split("] ")[1]: s.split(": ", 1)[1] for s in log
                if s.startswith("[new]")}
        nav_cmd = plan["table3/nav_template/seed2"]
        assert nav_cmd.startswith("python -m experiments.train --config=experiments/configs/"
                                  f"etp_scheduled_sampling_phinav.py:{preset} ")
        assert nav_cmd.endswith("--config.phinav.speaker=narrator "
                                f"--config.phinav.navclip_dir={runs}/assets/navclip "
                                "--config.phinav.mode=template")
        assert "--config.seed=2" in nav_cmd and "--config.phinav.mode" not in \
            plan["table1_etp/etp_ss_phinav/seed2"]
        assert plan["table3/alignment/seed1"] == (
            f"python -m experiments.instruction_alignment --data_dir={runs}/assets/data/data "
            f"--split=val_unseen --speakers=narrator,learned --speaker_dir={runs}/assets/speaker "
            f"--width={width} --height={width} --seed=1 "
            f"--out={runs}/table3/alignment/seed1/alignment.json")
    # parse: the script's JSON -> seed records
    res = {}
    for seed in range(3):
        _alignment_json(tmp_path / f"s{seed}", seed / 2)
        res[f"table3/alignment/seed{seed}"] = parse_alignment(tmp_path / f"s{seed}")
    assert parse_alignment(tmp_path / "nothing") is None
    rec = res["table3/alignment/seed0"]
    assert rec["val_unseen"]["narrator/in_context/lexical_bleu4"] == 43.0
    assert rec["val_unseen"]["learned/zero_shot/structural_rouge_l"] == 71.5
    assert rec["failures"]["learned/in_context"] == 0 and rec["paths"] == 60
    suite = build_suite("paper", Setup("small"))
    md = render_results(suite, res)
    table = md.split("## Table 3: distributional alignment")[1].split("\n## ")[0]
    assert "| Narrator | Expert-In-Context | 73.50 ± 0.41 | 43.50 ± 0.41 | 63.50 ± 0.41 | " \
        "90.50 ± 0.41 | 70.50 ± 0.41 | 80.50 ± 0.41 | - |" in table
    assert "| Learned | Template | n/a | n/a | n/a | n/a | n/a | n/a | n/a |" in table
    assert "3/3 seeds" in table and "Nav. SPL" in table and "0/3 zero-shot" in table
    findings = md.split("## Findings")[1].split("\n## ")[0]
    # BLEU over the paths: aggregates only, no test
    assert "**inconclusive (no per-episode records)**: Narrator speaker: expert-in-context " \
        "instructions are closer to the ground-truth distribution than zero-shot ones, lexical " \
        "BLEU-4 (Table 3) (BLEU-4 43.50 ± 0.41 against 10.50 ± 0.41)" in findings
    assert "**inconclusive (no per-episode records)**: Learned speaker: expert-in-context " \
        "instructions are closer to the ground-truth distribution than zero-shot ones, " \
        "structural (POS) BLEU-4" in findings
    assert "## Table 3" in md and "## Skipped" not in md
    t3 = next(e for e in suite if e.name == "table3")
    assert all(f.startswith("**not run**") for f in t3.findings({}))
    assert "| Narrator | Zero-shot | - |" in t3.render({})
    # Nav. SPL: the zero-shot and template runs of table3, in context Table 1's ETP-SS w/ Phi-Nav
    nav = {}
    for s in range(3):
        for name, spl in (("table3/nav_zero_shot", 0.40), ("table3/nav_template", 0.30),
                          ("table1_etp/etp_ss_phinav", 0.50)):
            rec = _train_rec(0.3, 0.3)
            rec["val_unseen"]["spl"] = spl + s / 100
            rec["records"] = {"val_unseen": _episodes("val_unseen", spl + s / 100, s)}
            for r in rec["records"]["val_unseen"]:
                r["spl"] = float(r["success"])
            nav[f"{name}/seed{s}"] = rec
    nav_md = t3.render(res | nav)
    assert "| 80.50 ± 0.41 | 51.00 ± 0.82 |" in nav_md  # narrator in context
    assert "| 31.00 ± 0.82 |\n" in nav_md and "| 41.00 ± 0.82 |\n" in nav_md
    assert "3/3 zero-shot, 3/3 template, 3/3 expert-in-context" in nav_md
    assert t3.findings(res | nav)[-1].startswith(
        "**held**: Training with expert-in-context hindsight instructions gives a higher "
        "val_unseen SPL than with zero-shot ones (Table 3, narrator, ETP-SS + Φ-Nav) (SPL 51.00 "
        "± 0.82 against 41.00 ± 0.82; difference +10.00 [")


def test_table6_plan_render_findings(tmp_path):
    """Table 6: a row per local LVLM checkpoint given (checked: a transformers directory, folder
    names distinct), the table's note naming what is missing, and the speaker finding."""
    with pytest.raises(SuiteError, match=r"--lvlm_models: '.*nope' is not a transformers "
                       r"checkpoint directory \(no .*nope/config.json\)"):
        lvlm_models([str(tmp_path / "nope")])
    for name in ("a/Qwen2.5-VL-3B", "b/Qwen2.5-VL-3B", "Qwen3-VL-8B"):
        (tmp_path / name).mkdir(parents=True)
        (tmp_path / name / "config.json").write_text("{}")
    with pytest.raises(SuiteError, match="two checkpoints share a folder name"):
        lvlm_models([str(tmp_path / "a/Qwen2.5-VL-3B"), str(tmp_path / "b/Qwen2.5-VL-3B")])
    models = lvlm_models([str(tmp_path / "a/Qwen2.5-VL-3B"), str(tmp_path / "Qwen3-VL-8B")])
    assert models == (str(tmp_path / "a/Qwen2.5-VL-3B"), str(tmp_path / "Qwen3-VL-8B"))
    for device, hf in (("cpu", "cpu"), ("gpu", "cuda")):
        suite = build_suite("paper", Setup("small", (0, 1), device=device,
                                                 lvlm_models=models))
        t6 = next(e for e in suite if e.name == "table6")
        args = {r.name: " ".join(r.args) for r in t6.runs}
        assert list(args)[3:7] == ["table6/lvlm_qwen2_5_vl_3b/seed0",
                                   "table6/lvlm_qwen2_5_vl_3b/seed1",
                                   "table6/lvlm_qwen3_vl_8b/seed0", "table6/lvlm_qwen3_vl_8b/seed1"]
        lv = args["table6/lvlm_qwen3_vl_8b/seed1"]
        assert (f"--config.phinav.speaker=lvlm --config.phinav.lvlm_model={models[1]} "
                f"--config.phinav.hf_device={hf} --config.phinav.navclip_dir={{navclip}}") in lv
        assert "--config.seed=1" in lv and "speaker_dir" not in lv
    res = {}
    for s in range(3):
        res[f"table1_etp/etp_ss_phinav/seed{s}"] = _train_rec(0.4, 0.60 + s / 100, s)
        res[f"table6/learned/seed{s}"] = _train_rec(0.4, 0.40 + s / 100, s)
    plain = next(e for e in build_suite("paper", Setup("small")) if e.name == "table6")
    md = plain.render(res)
    assert "| narrator (privileged, in context) (3/3 seeds) | 9.00 ± 0.00 | 5.00 ± 0.00 | " \
        "61.00 ± 0.82 | 20.00 ± 0.00 |" in md
    assert "| learned (in-project, 4 views) (3/3 seeds) | 9.00 ± 0.00 | 5.00 ± 0.00 | " \
        "41.00 ± 0.82 |" in md
    assert "No Qwen-VL rows" in md and "--lvlm_models=DIR,DIR" in md
    (found,) = plain.findings(res)
    assert found.startswith(
        "**held**: the stronger speaker trains the better navigator: the privileged narrator's "
        "hindsight instructions give a higher val_unseen SR than the learned speaker's (Table 6: "
        "the weakest backbone is weakest on every metric) (SR 61.00 ± 0.82 against 41.00 ± 0.82; "
        "difference +20.00 [")
    with_lvlm = next(e for e in suite if e.name == "table6")
    md = with_lvlm.render(res)
    assert "| lvlm Qwen3-VL-8B (0/2 seeds) | - | - | - | - |" in md and "No Qwen-VL" not in md
    assert "**not run**" in plain.findings({})[0]


@pytest.mark.slow
def test_collect_from_parts_run_at_several_commits(tmp_path, monkeypatch):
    """`collect` reads finished runs from several suite folders (parts run at other commits) into
    one RESULTS.md, running nothing: an experiment's own runs from the first folder that has
    them, a run it shares from the folder of its own runs of that seed, a record of another
    config not read (with a warning), figures linked relative to RESULTS.md, and the sources
    listed."""
    monkeypatch.delenv("FAIL_ONCE", raising=False)
    parse = lambda w: read_json(w / "result.json")  # noqa: E731
    fig_parse = parse_figure("fig")

    def run(name, v):
        return Run(name, ("-c", FAKE, "{workdir}", v), parse=parse)

    base = tuple(run(f"base/r/seed{k}", "1.0") for k in (0, 1))
    abl = tuple(run(f"abl/r/seed{k}", "2.0") for k in (0, 1)) + base
    figure = Run("fig/figure", ("-c", "pass"), parse=fig_parse)

    def show(r, prefix):
        return " ".join(f"{k}={v['value']}" for k, v in sorted(r.items())
                        if k.startswith(prefix) and v and "value" in v)

    suite = [Experiment("base", "Base", base, lambda r: "base: " + show(r, "base/")),
             Experiment("abl", "Ablation", abl,
                           lambda r: "abl: " + show(r, "abl/") + " | shared: " + show(r, "base/")),
             Experiment("fig", "Figure", (figure,),
                           lambda r: render_figure(r, "fig/figure", "fig"))]

    def finish(src: Path, r: Run, value: float, commit: str, config_hash=None,
               device="GPU X"):
        folder = src / "runs" / r.name
        folder.mkdir(parents=True)
        (folder / "result.json").write_text(json.dumps({"value": value}))
        (folder / "done.json").write_text(json.dumps(
            {"name": r.name, "config_hash": config_hash or r.config_hash(), "commit": commit,
             "finished": 1.0, "device": device}))

    one, two, three = tmp_path / "one", tmp_path / "two", tmp_path / "three"
    for k in (0, 1):  # the base table at commit 1111111
        finish(one, base[k], 10.0 + k, "1111111")
    finish(two, abl[0], 20.0, "2222222")  # the ablation's seed 0, with its own base seed-0 run
    finish(two, base[0], 30.0, "2222222")
    finish(three, abl[1], 21.0, "3333333", device="cpu Y")  # seed 1: no base run there
    finish(three, base[1], 99.0, "3333333", config_hash="0" * 16)  # another command: not read
    finish(one, figure, 0.0, "1111111", config_hash="1" * 16)  # an older figure command...
    (one / "runs" / "fig" / "figure.2").mkdir(parents=True)  # ...and this suite's, beside it
    (one / "runs" / "fig" / "figure.2" / "fig_small.json").write_text(json.dumps({"x": 1}))
    (one / "runs" / "fig" / "figure.2" / "done.json").write_text(json.dumps(
        {"name": "fig/figure", "config_hash": figure.config_hash(), "commit": "1111111"}))
    out = tmp_path / "collected"
    log: list[str] = []
    picked = collect(suite, [one, two, three], out, log=log.append)
    md = (out / "RESULTS.md").read_text()
    assert "base: base/r/seed0=10.0 base/r/seed1=11.0" in md  # its own runs: the first folder
    # the ablation's seed-0 base row from its own folder (two), seed 1 from the first (one)
    assert "abl: abl/r/seed0=20.0 abl/r/seed1=21.0 | shared: base/r/seed0=30.0 " \
        "base/r/seed1=11.0" in md
    assert picked["abl/r/seed0"] == two / "runs" / "abl/r/seed0"
    assert any("three/runs/base/r/seed1/done.json is of another config" in s for s in log)
    assert "![fig](../one/runs/fig/figure.2/fig_small.png)" in md
    sources = md.split("## Sources")[1]
    assert f"| base | 2/2 | `{one}` (commit 1111111) | GPU X (2 runs) |" in sources
    assert f"| abl | 4/4 | `{one}` (commit 1111111); `{two}` (commit 2222222); `{three}` " \
        "(commit 3333333) | GPU X (3 runs), cpu Y (1 run) |" in sources
    assert "Collected by commit" in md and "no run was made" in md
    assert not (one / "runs" / "base" / "r" / "seed0" / "calls.txt").exists()  # nothing ran
    with pytest.raises(SuiteError, match="is not a suite folder"):
        collect(suite, [tmp_path / "nope"], out)
    proc = subprocess.run([sys.executable, "-m", "experiments.reproduce", f"--collect={one}",
                           "--only=table4", f"--out_dir={out}"], cwd=ROOT, capture_output=True,
                          text=True, env=dict(os.environ, PYTHONPATH=str(ROOT)))
    assert proc.returncode == 2 and "--collect runs nothing" in proc.stderr


def test_collect_refuses_a_claim_over_arms_of_different_code(tmp_path):
    """An experiment with findings whose arms were run by different code (fingerprint, or the
    commit of a record of before it) is refused in one line naming both runs; without findings
    (a table only) the parts may mix, as before."""
    parse = lambda w: read_json(w / "result.json")  # noqa: E731
    arms = tuple(Run(f"t/{arm}/seed0", ("-c", "pass", arm), parse=parse)
                 for arm in ("base", "ours"))
    claimed = Experiment("t", "T", arms, lambda r: "t", lambda r: ["a finding"])

    def finish(src, run, **rec):
        folder = src / "runs" / run.name
        folder.mkdir(parents=True)
        (folder / "result.json").write_text(json.dumps({"value": 1.0}))
        (folder / "done.json").write_text(json.dumps(
            {"name": run.name, "config_hash": run.config_hash(), "finished": 1.0} | rec))

    one, two = tmp_path / "one", tmp_path / "two"
    finish(one, arms[0], commit="1111111", code="c0de000000000001")
    finish(two, arms[1], commit="2222222", code="c0de000000000002")
    with pytest.raises(SuiteError, match=r"t's claims would compare arms run by different "
                       r"code: t/base/seed0 \(code c0de000000000001, .*\) and t/ours/seed0 "
                       r"\(code c0de000000000002") as e:
        collect([claimed], [one, two], tmp_path / "out", log=lambda s: None)
    assert "\n" not in str(e.value)
    table_only = dataclasses.replace(claimed, findings=None)
    collect([table_only], [one, two], tmp_path / "out", log=lambda s: None)
    # the same code at two commits (a docs-only commit between the parts) is one code
    three = tmp_path / "three"
    finish(three, arms[1], commit="3333333", code="c0de000000000001")
    collect([claimed], [one, three], tmp_path / "out2", log=lambda s: None)
    assert (tmp_path / "out2" / "RESULTS.md").exists()
    four = tmp_path / "four"  # a record of before the fingerprint: its commit decides
    finish(four, arms[1], commit="1111111")
    with pytest.raises(SuiteError, match=r"\(commit 1111111"):
        collect([claimed], [one, four], tmp_path / "out3", log=lambda s: None)
