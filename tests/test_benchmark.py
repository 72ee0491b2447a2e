"""The benchmark script's main logic on the tiny preset: both stages write their Markdown table and
JSON record, keep other devices' sections, and report positive rates (no wall-clock thresholds)."""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest

from experiments import benchmark
from phinav_jax.scenes.mjcf import CameraConfig
from tests.conftest import TINY_CAMERA, build_tiny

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

    # The roofline of the house and fast casters: positive counts, rates = rays/s x counts.
    roof = {r["caster"]: r for r in data[f"{device}/render"]["rows"]
            if "flops_per_ray" in r and r["batch"] == 2}
    assert set(roof) == {"jax house", "jax house (scan)", "jax fast", "jax fast (scan)"}
    for r in roof.values():
        assert r["flops_per_ray"] > 0 and r["bytes_per_ray"] > 0 and r["geoms_tested_per_ray"] > 0
        assert r["gflops"] == pytest.approx(r["rays_per_s_median"] * r["flops_per_ray"] / 1e9)
        assert r["gbs"] == pytest.approx(r["rays_per_s_median"] * r["bytes_per_ray"] / 1e9)
    # fast tests every slot, house only the used non-wall ones: fewer tests, fewer FLOPs
    assert roof["jax fast"]["geoms_tested_per_ray"] > roof["jax house"]["geoms_tested_per_ray"]
    assert roof["jax fast"]["flops_per_ray"] > roof["jax house"]["flops_per_ray"]
    assert "| jax house (scan) | 2 |" in text and "Roofline of the `house`" in text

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


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    """A built tiny dataset, shared by the stages that read one (pairs, speaker, tiaw, phinav)."""

    root = tmp_path_factory.mktemp("bench") / "data"
    build_tiny(root)
    return root


@pytest.mark.slow
def test_pairs_stage_counts_tps_and_aps_for_the_baseline_and_phinav(tmp_path, tiny_data):
    md, js = tmp_path / "benchmarks.md", tmp_path / "benchmarks.json"
    cfg = benchmark.BenchConfig(
        what=("pairs",), policy="tiny", batch_sizes=(2,), camera=TINY_CAMERA, budget_s=0.5,
        data_dir=str(tiny_data), navclip_dir=str(tmp_path / "no_navclip"),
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


def test_roofline_counts_scale_with_the_geoms_tested():
    from phinav_jax.scenes import catalogue as cat
    from phinav_jax.sim import roofline

    counts = (6, 4, 4, 4)  # box, sphere, capsule, ellipsoid slots
    wall, other = cat.SEMANTIC_ID["wall"], cat.SEMANTIC_ID["wall"] + 1
    parked = np.zeros(18, np.int64)
    assert roofline.geoms_tested(parked, counts, "house").tolist() == [0, 0, 0, 0]
    walls = parked.copy()
    walls[:4] = wall  # walls cost the per-pixel wall rule, not a test each
    assert roofline.geoms_tested(walls, counts, "house").tolist() == [0, 0, 0, 0]
    one = walls.copy()
    one[4] = other  # a used box: one sweep chunk of 4 slots
    one[6] = other  # a used sphere
    assert roofline.geoms_tested(one, counts, "house").tolist() == [4, 4, 0, 0]
    base = roofline.flops_per_ray(roofline.geoms_tested(walls, counts, "house"), counts,
                                  "house", 16)
    more = roofline.flops_per_ray(roofline.geoms_tested(one, counts, "house"), counts,
                                  "house", 16)
    assert base > 0 and more - base == pytest.approx(4 * 11 + 4 * 29)
    assert roofline.geoms_tested(one, counts, "fast").tolist() == list(counts)
    fast = roofline.flops_per_ray(np.asarray(counts), counts, "fast", 16)
    assert fast == pytest.approx(6 * 55 + 4 * 53 + 4 * 89 + 4 * 53 + 1) and fast > more
    assert roofline.bytes_per_ray(18, 256) == pytest.approx(20 + 64 * 18 / 256)

    h100 = roofline.device_peaks("NVIDIA H100 80GB HBM3", "gpu")
    assert (h100["flops"], h100["bytes"]) == (67e12, 3.35e12)
    assert roofline.device_peaks("NVIDIA H200", "gpu")["bytes"] == 4.8e12
    assert roofline.device_peaks("Some GPU", "gpu")["flops"] is None
    r = roofline.roofline(1e9, 100.0, 20.0, h100)
    assert r["gflops"] == pytest.approx(100.0) and r["gbs"] == pytest.approx(20.0)
    assert r["flops_frac"] == pytest.approx(100e9 / 67e12) and r["arith_intensity"] == 5.0
    with pytest.raises(ValueError, match="caster 'mjx'"):
        roofline.geoms_tested(one, counts, "mjx")


@pytest.mark.slow
def test_speaker_tiaw_and_phinav_stages(tmp_path, tiny_data):
    md, js = tmp_path / "benchmarks.md", tmp_path / "benchmarks.json"
    cfg = benchmark.BenchConfig(
        what=("speaker", "tiaw", "phinav"), preset="tiny", houses=1, batch_sizes=(2,),
        repeats=1, train_steps=8, camera=TINY_CAMERA, data_dir=str(tiny_data),
        navclip_dir=str(tmp_path / "no_navclip"), speaker_dir=str(tmp_path / "no_speaker"),
        speakers=("narrator",), updates=1, iterations=1, out=str(md), json=str(js),
        command="pytest")
    benchmark.run(cfg)
    device = jax.devices()[0].device_kind
    data = json.loads(js.read_text())
    assert set(data) == {f"{device}/{w}" for w in cfg.what}
    text = md.read_text()

    (speaker,) = data[f"{device}/speaker"]["rows"]
    assert speaker["speaker"] == "narrator" and speaker["status"] == "ok"
    assert speaker["requests"] == 2 and speaker["failures"] == 0 and speaker["words_mean"] > 0
    assert speaker["rate_median"] == pytest.approx(2 / speaker["generate_s"])
    assert speaker["end_to_end_per_s"] <= speaker["rate_median"]
    (row,) = _table_rows(text, benchmark.SPEAKER_COLUMNS)
    assert row["speaker"] == "narrator" and _positive(row["instr/s generate (median)"])

    pipeline, pure = data[f"{device}/tiaw"]["rows"]
    assert "untrained" in pipeline["scorer"] and pure["scorer"] == "jnp tiaw only"
    parts = pipeline["spacy_s"] + pipeline["encode_s"] + pipeline["tiaw_s"]
    assert min(pipeline["spacy_s"], pipeline["encode_s"], pipeline["tiaw_s"]) > 0
    assert pipeline["rate_median"] == pytest.approx(2 / parts)
    assert pipeline["frames"] % 16 == 0 and pure["rate_median"] > 0
    assert [r["scorer"] for r in _table_rows(text, benchmark.TIAW_COLUMNS)] == [
        pipeline["scorer"], "jnp tiaw only"]

    rows = {r["policy"]: r for r in data[f"{device}/phinav"]["rows"]}
    assert set(rows) == {"baseline", "phinav/narrator"}
    for r in rows.values():
        assert r["status"] == "ok" and r["episodes"] == 4 and r["updates"] == 1
        assert r["env_steps_per_s"] == pytest.approx(r["env_steps"] / r["seconds"])
        assert r["collect_share"] + r["host_share"] + r["update_share"] == pytest.approx(1.0)
        assert r["steps"] == 60 and r["compile_s"] > 0  # the tiny config's rollout_steps
    base, phi = rows["baseline"], rows["phinav/narrator"]
    assert base["pairs"] == 4 and phi["pairs"] == 8  # + a hindsight pair each (lambda 1)
    assert base["host_share"] < phi["host_share"]
    assert len(base["targets"]) == 1 and "30,000" in base["targets"][0]
    assert phi["targets"] == []  # the targets name the baseline and the learned speaker
    table = _table_rows(text, benchmark.PHINAV_COLUMNS)
    assert [r["method"] for r in table] == ["baseline", "phinav/narrator"]
    for r, cells in zip(rows.values(), table):  # executed steps per rollout, as counted
        assert float(cells["steps/episode"]) == pytest.approx(r["env_steps"] / 4, abs=0.05)
    assert "missed by" in table[0]["vs target (GPU)"] or "met" in table[0]["vs target (GPU)"]


def test_table_cells_keep_small_rates_visible():
    # a slow caster's Mrays/s per core must not print as 0.00 (and then read as zero)
    assert benchmark._num(0.0046, 2) == "0.0046" and _positive(benchmark._num(0.0046, 2))
    assert benchmark._num(0.0, 2) == "0.00" and benchmark._num(None) == "-"
    assert benchmark._num(12345.6) == "12,346" and benchmark._num(3.14159, 2) == "3.14"


def test_spacy_processes_get_a_section_of_their_own():
    # a --landmark_workers run must not overwrite the one-process rows of the same stage
    one, eight = benchmark.BenchConfig(), benchmark.BenchConfig(landmark_workers=8)
    assert benchmark.stage_key(one, "GPU", "tiaw") == "GPU/tiaw"
    assert benchmark.stage_key(eight, "GPU", "tiaw") == "GPU/tiaw/spacy-x8"
    assert benchmark.stage_key(eight, "GPU", "phinav") == "GPU/phinav/spacy-x8"
    assert benchmark.stage_key(eight, "GPU", "render") == "GPU/render"  # parses nothing
    big = benchmark.BenchConfig(speaker_batch=512, landmark_workers=8)  # the learned speaker's
    assert benchmark.stage_key(big, "GPU", "speaker") == "GPU/speaker/speaker-b512"
    assert benchmark.stage_key(big, "GPU", "phinav") == "GPU/phinav/spacy-x8/speaker-b512"
    assert benchmark.stage_key(big, "GPU", "tiaw") == "GPU/tiaw/spacy-x8"  # no speaker there
    small = benchmark.BenchConfig(policy="tiny", camera=TINY_CAMERA)
    assert benchmark.stage_key(small, "GPU", "train") == "GPU/train/tiny-16x16"
