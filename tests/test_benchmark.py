"""The benchmark script's main logic on the tiny preset: both stages write their Markdown table and
JSON record, keep other devices' sections, and report positive rates (no wall-clock thresholds)."""

from __future__ import annotations

import json

import jax
import pytest

from experiments import benchmark
from phinav_jax.scenes.mjcf import CameraConfig
from tests.conftest import TINY_CAMERA

OTHER = "Fake GPU/env"


def _table_rows(text: str, header: tuple[str, ...]) -> list[dict[str, str]]:
    """The rows of the Markdown table whose header line is `header`, as column -> cell."""
    lines = text.splitlines()
    start = lines.index("| " + " | ".join(header) + " |")
    rows = []
    for line in lines[start + 2:]:
        if not line.startswith("|"):
            break
        rows.append(dict(zip(header, (c.strip() for c in line.strip("|").split("|")))))
    return rows


def _positive(cell: str) -> bool:
    return float(cell.replace(",", "").rstrip("%")) > 0


@pytest.mark.slow
def test_benchmark_writes_tables_and_json(tmp_path):
    md, js = tmp_path / "docs" / "benchmarks.md", tmp_path / "docs" / "benchmarks.json"
    benchmark.update_markdown(md, OTHER, f"{benchmark.SECTION_MARK} {OTHER} -->\n## keep me\n")
    benchmark.update_json(js, OTHER, {"rows": []})
    assert TINY_CAMERA == CameraConfig(width=16, height=16)
    cfg = benchmark.BenchConfig(
        what=("env", "render"), preset="tiny", houses=2, batch_sizes=(1, 2), repeats=1, steps=2,
        camera=TINY_CAMERA, out=str(md), json=str(js), command="pytest",
    )
    results = benchmark.run(cfg)
    device = jax.devices()[0].device_kind
    text = md.read_text()
    assert "## keep me" in text
    for what in ("env", "render"):
        assert f"{benchmark.SECTION_MARK} {device}/{what} -->" in text

    env_rows = _table_rows(text, benchmark.ENV_COLUMNS)
    assert [(r["stage"], r["batch"]) for r in env_rows] == [
        ("env", "1"), ("env", "2"), ("env (no render)", "1"), ("env (no render)", "2")]
    for r in env_rows:
        assert all(_positive(r[c]) for c in ("env-steps/s (median)", "min", "compile s"))
        assert r["device"] == device and r["commit"]
    assert env_rows[0]["resolution"] == "16x16"
    render_rows = _table_rows(text, benchmark.RENDER_COLUMNS)
    assert [r["caster"] for r in render_rows] == [
        "jax house", "jax house (scan)", "jax fast", "jax fast (scan)", "jax mjx",
        "jax mjx (scan)", "mujoco C"] * 2
    for r in render_rows:
        assert _positive(r["Mrays/s (median)"]) and _positive(r["Mrays/s/core"])

    data = json.loads(js.read_text())
    assert set(data) == {OTHER, f"{device}/env", f"{device}/render"}
    assert data == {OTHER: {"rows": []}, **json.loads(json.dumps(results))}
    meta = data[f"{device}/env"]["meta"]
    assert {"device", "jax_version", "commit", "date", "command", "cpu_count"} <= set(meta)
    assert meta["command"] == "pytest"
    for r in data[f"{device}/env"]["rows"]:
        assert r["status"] == "ok" and len(r["times_s"]) == 1
        assert r["steps_per_s_median"] >= r["steps_per_s_min"] > 0 and r["compile_s"] > 0
    for r in data[f"{device}/render"]["rows"]:
        assert r["rays_per_call"] == r["batch"] * 16 * 16 and r["rays_per_s_median"] > 0
        if r["caster"].startswith("jax"):
            assert r["vs_c"] > 0
        if r["caster"] in ("jax house", "jax fast", "jax mjx"):
            assert r["geom_agreement"] >= 0.99  # the same rays as mj_multiRay's

    # A second run of the same device replaces its section, leaving the others.
    benchmark.update_markdown(md, f"{device}/env",
                              f"{benchmark.SECTION_MARK} {device}/env -->\n## replaced\n")
    text = md.read_text()
    assert "## replaced" in text and "## keep me" in text
    assert "| env (no render) |" not in text and "| render | mono | jax fast |" in text


@pytest.mark.slow
def test_rollout_and_train_stages_with_the_policy(tmp_path):
    md, js = tmp_path / "benchmarks.md", tmp_path / "benchmarks.json"
    cfg = benchmark.BenchConfig(
        what=("rollout", "train"), preset="tiny", houses=2, batch_sizes=(2,), repeats=1,
        steps=3, train_steps=3, policy="tiny", camera=TINY_CAMERA, out=str(md), json=str(js),
        command="pytest",
    )
    benchmark.run(cfg)
    device = jax.devices()[0].device_kind
    data = json.loads(js.read_text())
    keys = {f"{device}/rollout/tiny-16x16", f"{device}/train/tiny-16x16"}
    assert set(data) == keys
    text = md.read_text()
    cut = text.index("/train/")  # each stage has its own section and table
    rows = (_table_rows(text[:cut], benchmark.POLICY_COLUMNS)
            + _table_rows(text[cut:], benchmark.POLICY_COLUMNS))
    assert [(r["stage"], r["batch"], r["steps"]) for r in rows] == [
        ("rollout", "2", "3"), ("train", "2", "3")]
    assert rows[0]["rate (median)"].endswith("steps/s")
    assert rows[1]["rate (median)"].endswith("updates/s")
    for key in keys:
        (r,) = data[key]["rows"]
        assert r["status"] == "ok" and r["rate_median"] >= r["rate_min"] > 0
    (train,) = data[f"{device}/train/tiny-16x16"]["rows"]
    assert train["samples_per_s"] == pytest.approx(train["rate_median"] * 2 * 3)
    assert train["final_loss"] > 0


@pytest.mark.slow
def test_pairs_stage_counts_tps_and_aps_for_the_baseline_and_phinav(tmp_path):
    from phinav_jax.data.builder import build_dataset
    from phinav_jax.data.presets import get_preset

    build_dataset(get_preset("tiny"), tmp_path / "data", seed=0, log=lambda s: None)
    md, js = tmp_path / "benchmarks.md", tmp_path / "benchmarks.json"
    cfg = benchmark.BenchConfig(
        what=("pairs",), policy="tiny", batch_sizes=(2,), camera=TINY_CAMERA, budget_s=0.5,
        data_dir=str(tmp_path / "data"), navclip_dir=str(tmp_path / "no_navclip"),
        speakers=("narrator", "lvlm"), out=str(md), json=str(js), command="pytest")
    benchmark.run(cfg)
    (section,) = json.loads(js.read_text()).values()
    rows = {r["policy"]: r for r in section["rows"]}
    assert set(rows) == {"baseline", "phinav/narrator"}  # lvlm skipped: no --lvlm_model
    base, phi = rows["baseline"], rows["phinav/narrator"]
    assert base["pairs"] == base["trajectories"] > 0  # one pair (the expert's) per rollout
    assert phi["pairs"] == 2 * phi["trajectories"]  # + the hindsight pair (fixed lambda 1)
    for r in (base, phi):
        assert r["rate_median"] == pytest.approx(r["pairs"] / r["seconds"])
        assert r["rate_min"] == pytest.approx(r["action_pairs"] / r["seconds"])
        assert r["action_pairs"] > r["pairs"] and r["scorer"] == "fixed"
    assert "phinav/narrator" in md.read_text()
