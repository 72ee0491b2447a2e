"""The benchmark's stages on the tiny preset, checked on the rows of its JSON file (`--json`): each
stage's rows, their rates against the work and the timed seconds, and other devices' keys kept;
the Markdown file's sections are checked as sections, and its table cells once, on fixed rows
(`test_tables_show_the_rows_numbers`). No wall-clock thresholds."""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest

from experiments.benchmark.harness import BenchConfig
from experiments.benchmark.output import SECTION_MARK, stage_key, update_json, update_markdown
from experiments.benchmark.runner import run
from experiments.benchmark.tables import (
    ENV_COLUMNS,
    POLICY_COLUMNS,
    RENDER_COLUMNS,
    cell,
    format_table,
)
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


def _sections(text: str) -> dict[str, str]:
    """The Markdown file's sections by key (the text after each `<!-- benchmark: KEY -->`)."""
    out = {}
    for part in text.split(f"{SECTION_MARK} ")[1:]:
        key, _, body = part.partition(" -->")
        out[key] = body
    return out


def _positive(cell: str) -> bool:
    return float(cell.replace(",", "").rstrip("%")) > 0


@pytest.mark.slow
def test_benchmark_writes_tables_and_json(tmp_path):
    md, js = tmp_path / "docs" / "benchmarks.md", tmp_path / "docs" / "benchmarks.json"
    update_markdown(md, OTHER, f"{SECTION_MARK} {OTHER} -->\n## keep me\n")
    update_json(js, OTHER, {"rows": []})
    assert TINY_CAMERA == CameraConfig(width=16, height=16)
    cfg = BenchConfig(
        what=("env", "render"), preset="tiny", houses=2, batch_sizes=(1, 2), repeats=1, steps=2,
        camera=TINY_CAMERA, out=str(md), json=str(js), command="pytest",
    )
    results = run(cfg)
    device = jax.devices()[0].device_kind
    data = json.loads(js.read_text())
    assert set(data) == {OTHER, f"{device}/env", f"{device}/render"}
    assert data == {OTHER: {"rows": []}, **json.loads(json.dumps(results))}
    meta = data[f"{device}/env"]["meta"]
    assert {"device", "jax_version", "commit", "date", "command", "cpu_count"} <= set(meta)
    assert meta["command"] == "pytest" and meta["device"] == device and meta["commit"]
    assert meta["resolution"] == "16x16" and meta["steps"] == 2 and meta["repeats"] == 1

    env_rows = data[f"{device}/env"]["rows"]
    assert [(r["stage"], r["batch"]) for r in env_rows] == [
        ("env", 1), ("env", 2), ("env (no render)", 1), ("env (no render)", 2)]
    assert [(r["views"], r["caster"], r["resolution"]) for r in env_rows] == (
        [("mono", "house", "16x16")] * 2 + [("-", "-", "-")] * 2)
    for r in env_rows:
        assert r["status"] == "ok" and len(r["times_s"]) == 1 and r["steps"] == 2
        # the rate is the work (batch x steps) over the timed seconds
        assert r["steps_per_s_median"] == pytest.approx(r["batch"] * 2 / r["times_s"][0])
        assert r["steps_per_s_median"] >= r["steps_per_s_min"] > 0 and r["compile_s"] > 0

    render_rows = data[f"{device}/render"]["rows"]
    assert [r["caster"] for r in render_rows] == [
        "jax house", "jax house (scan)", "jax fast", "jax fast (scan)", "jax mjx",
        "jax mjx (scan)", "mujoco C"] * 2
    assert [r["batch"] for r in render_rows] == [1] * 7 + [2] * 7
    for r in render_rows:
        assert r["status"] == "ok" and r["rays_per_call"] == r["batch"] * 16 * 16
        casts = r.get("casts_per_run", 1)
        assert casts == (2 if r["caster"].endswith("(scan)") else 1)
        assert r["rays_per_s_median"] == pytest.approx(
            r["rays_per_call"] * casts / r["times_s"][0])
        assert r["rays_per_s_per_core"] > 0
        if r["caster"].startswith("jax"):
            c_row = next(c for c in render_rows
                         if c["caster"] == "mujoco C" and c["batch"] == r["batch"])
            assert r["vs_c"] == pytest.approx(r["rays_per_s_median"] / c_row["rays_per_s_median"])
        if r["caster"] in ("jax house", "jax fast", "jax mjx"):
            assert r["geom_agreement"] >= 0.99  # the same rays as mj_multiRay's
            assert r["depth_max_abs_diff"] < 1e-3

    # The roofline of the house and fast casters: positive counts, rates = rays/s x counts.
    roof = {r["caster"]: r for r in render_rows if "flops_per_ray" in r and r["batch"] == 2}
    assert set(roof) == {"jax house", "jax house (scan)", "jax fast", "jax fast (scan)"}
    for r in roof.values():
        assert r["flops_per_ray"] > 0 and r["bytes_per_ray"] > 0 and r["geoms_tested_per_ray"] > 0
        assert r["gflops"] == pytest.approx(r["rays_per_s_median"] * r["flops_per_ray"] / 1e9)
        assert r["gbs"] == pytest.approx(r["rays_per_s_median"] * r["bytes_per_ray"] / 1e9)
    # fast tests every slot, house only the used non-wall ones: fewer tests, fewer FLOPs
    assert roof["jax fast"]["geoms_tested_per_ray"] > roof["jax house"]["geoms_tested_per_ray"]
    assert roof["jax fast"]["flops_per_ray"] > roof["jax house"]["flops_per_ray"]

    # The Markdown file: one section per key, the other device's kept, a table and its notes.
    sections = _sections(md.read_text())
    assert set(sections) == set(data) and "## keep me" in sections[OTHER]
    assert "Roofline of the `house`" in sections[f"{device}/render"]
    # A second run of the same device replaces its section, leaving the others.
    update_markdown(md, f"{device}/env", f"{SECTION_MARK} {device}/env -->\n## replaced\n")
    after = _sections(md.read_text())
    assert after[f"{device}/env"].strip() == "## replaced"
    assert after[OTHER] == sections[OTHER]
    assert after[f"{device}/render"] == sections[f"{device}/render"]


@pytest.mark.slow
def test_rollout_and_train_stages_with_the_policy(tmp_path):
    md, js = tmp_path / "benchmarks.md", tmp_path / "benchmarks.json"
    cfg = BenchConfig(
        what=("rollout", "train"), preset="tiny", houses=2, batch_sizes=(2,), repeats=1,
        steps=3, train_steps=3, policy="tiny", camera=TINY_CAMERA, out=str(md), json=str(js),
        command="pytest",
    )
    run(cfg)
    device = jax.devices()[0].device_kind
    data = json.loads(js.read_text())
    keys = [f"{device}/rollout/tiny-16x16", f"{device}/train/tiny-16x16"]
    assert set(data) == set(keys) == set(_sections(md.read_text()))
    (rollout,), (train,) = (data[k]["rows"] for k in keys)
    assert [(r["stage"], r["batch"], r["steps"], r["unit"], r["devices"])
            for r in (rollout, train)] == [("rollout", 2, 3, "steps/s", 1),
                                           ("train", 2, 3, "updates/s", 1)]
    for r in (rollout, train):
        assert r["status"] == "ok" and r["rate_median"] >= r["rate_min"] > 0
        assert r["policy"].startswith("tiny (") and r["compile_s"] > 0
        assert r["scaling"] == pytest.approx(1.0)  # one device against itself
    assert rollout["rate_median"] == pytest.approx(2 * 3 / rollout["times_s"][0])
    assert rollout["samples_per_s"] == rollout["rate_median"]
    assert train["rate_median"] == pytest.approx(1 / train["times_s"][0])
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
    cfg = BenchConfig(
        what=("pairs",), policy="tiny", batch_sizes=(2,), camera=TINY_CAMERA, budget_s=0.5,
        data_dir=str(tiny_data), navclip_dir=str(tmp_path / "no_navclip"),
        speakers=("narrator", "lvlm"), out=str(md), json=str(js), command="pytest")
    run(cfg)
    (section,) = json.loads(js.read_text()).values()
    rows = {r["policy"]: r for r in section["rows"]}
    assert set(rows) == {"baseline", "phinav/narrator"}  # lvlm skipped: no --lvlm_model
    base, phi = rows["baseline"], rows["phinav/narrator"]
    assert base["pairs"] == base["trajectories"] > 0  # one pair (the expert's) per rollout
    assert phi["pairs"] == 2 * phi["trajectories"]  # + the hindsight pair (fixed lambda 1)
    for r in (base, phi):
        assert r["status"] == "ok" and r["batch"] == 2 and r["unit"] == "TPS"
        assert r["trajectories"] % 2 == 0  # whole chunks of 2 episodes
        assert r["rate_median"] == pytest.approx(r["pairs"] / r["seconds"])
        assert r["rate_min"] == pytest.approx(r["action_pairs"] / r["seconds"])
        assert r["samples_per_s"] == pytest.approx(r["trajectories"] / r["seconds"])
        assert r["action_pairs"] > r["pairs"] and r["scorer"] == "fixed"
        assert r["seconds"] >= 0.5  # the budget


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
    cfg = BenchConfig(
        what=("speaker", "tiaw", "phinav"), preset="tiny", houses=1, batch_sizes=(2,),
        repeats=1, train_steps=8, camera=TINY_CAMERA, data_dir=str(tiny_data),
        navclip_dir=str(tmp_path / "no_navclip"), speaker_dir=str(tmp_path / "no_speaker"),
        speakers=("narrator",), updates=1, iterations=1, out=str(md), json=str(js),
        command="pytest")
    run(cfg)
    device = jax.devices()[0].device_kind
    data = json.loads(js.read_text())
    assert set(data) == {f"{device}/{w}" for w in cfg.what} == set(_sections(md.read_text()))

    (speaker,) = data[f"{device}/speaker"]["rows"]
    assert speaker["speaker"] == "narrator" and speaker["status"] == "ok"
    assert speaker["requests"] == 2 and speaker["failures"] == 0 and speaker["words_mean"] > 0
    assert speaker["rate_median"] == pytest.approx(2 / speaker["generate_s"])
    assert speaker["end_to_end_per_s"] == pytest.approx(
        2 / (speaker["render_s"] + speaker["generate_s"]))
    assert speaker["end_to_end_per_s"] <= speaker["rate_median"]
    assert speaker["frames"] <= 8  # the paths cut at train_steps

    pipeline, pure = data[f"{device}/tiaw"]["rows"]
    assert "untrained" in pipeline["scorer"] and pure["scorer"] == "jnp tiaw only"
    parts = pipeline["spacy_s"] + pipeline["encode_s"] + pipeline["tiaw_s"]
    assert min(pipeline["spacy_s"], pipeline["encode_s"], pipeline["tiaw_s"]) > 0
    assert pipeline["rate_median"] == pytest.approx(2 / parts)
    assert pipeline["with_render_per_s"] == pytest.approx(2 / (parts + pipeline["render_s"]))
    assert pipeline["frames"] % 16 == 0 and pure["frames"] == pipeline["frames"]
    assert pure["rate_median"] == pytest.approx(2 / pure["tiaw_s"])

    rows = {r["policy"]: r for r in data[f"{device}/phinav"]["rows"]}
    assert set(rows) == {"baseline", "phinav/narrator"}
    for r in rows.values():
        assert r["status"] == "ok" and r["episodes"] == 4 and r["updates"] == 1
        assert r["env_steps_per_s"] == pytest.approx(r["env_steps"] / r["seconds"])
        assert r["tps"] == pytest.approx(r["pairs"] / r["seconds"])
        assert r["aps"] == pytest.approx(r["action_pairs"] / r["seconds"])
        assert r["collect_share"] + r["host_share"] + r["update_share"] == pytest.approx(1.0)
        assert r["steps"] == 60 and r["compile_s"] > 0  # the tiny config's rollout_steps
        assert 0 < r["env_steps"] <= 4 * 60
    base, phi = rows["baseline"], rows["phinav/narrator"]
    assert base["pairs"] == 4 and phi["pairs"] == 8  # + a hindsight pair each (lambda 1)
    assert base["scorer"] == "-" and phi["scorer"] == "fixed"
    assert base["host_share"] < phi["host_share"]
    (target,) = base["targets"]  # the targets name the baseline and the learned speaker
    assert target.startswith(f"env-steps/s {cell(base['env_steps_per_s'])} vs >= 30,000: ")
    assert phi["targets"] == []


def test_tables_show_the_rows_numbers():
    # the Markdown tables render the JSON rows: each cell from its field, on fixed rows
    meta = {"device": "Dev", "commit": "abc1234"}
    env = {"stage": "env", "views": "mono", "caster": "house", "batch": 64, "resolution": "16x16",
           "status": "ok", "steps_per_s_median": 12345.6, "steps_per_s_min": 987.5,
           "compile_s": 3.14159}
    oom = {"stage": "env", "views": "mono", "caster": "house", "batch": 128,
           "resolution": "16x16", "status": "OOM"}
    (ok_row, oom_row) = _table_rows(format_table("env", [env, oom], meta), ENV_COLUMNS)
    assert list(ok_row.values()) == ["env", "mono", "house", "64", "16x16", "12,346", "987.5",
                                     "3.1", "Dev", "abc1234"]
    assert list(oom_row.values())[5:] == ["OOM", "-", "-", "Dev", "abc1234"]
    render = {"stage": "render", "views": "mono", "caster": "jax fast", "batch": 2,
              "resolution": "16x16", "status": "ok", "rays_per_s_median": 2.5e6,
              "rays_per_s_min": 2.0e6, "rays_per_s_per_core": 1.25e6, "vs_c": 4.0,
              "vs_c_per_core": 2.0, "geom_agreement": 0.995, "compile_s": 1.0}
    (row,) = _table_rows(format_table("render", [render], meta), RENDER_COLUMNS)
    assert [row[c] for c in RENDER_COLUMNS[5:11]] == ["2.50", "2.00", "1.25", "4.00", "2.00",
                                                      "99.50%"]
    train = {"stage": "train", "views": "mono", "policy": "tiny (1,234)", "batch": 2,
             "resolution": "16x16", "steps": 3, "status": "ok", "rate_median": 0.5,
             "rate_min": 0.25, "unit": "updates/s", "samples_per_s": 3.0, "compile_s": 9.0,
             "devices": 1, "scaling": 1.0}
    (row,) = _table_rows(format_table("train", [train], meta), POLICY_COLUMNS)
    assert [row[c] for c in POLICY_COLUMNS[5:12]] == ["3", "0.500 updates/s", "0.250", "3.0",
                                                      "9.0", "1", "1.00"]


def test_table_cells_keep_small_rates_visible():
    # a slow caster's Mrays/s per core must not print as 0.00 (and then read as zero)
    assert cell(0.0046, 2) == "0.0046" and _positive(cell(0.0046, 2))
    assert cell(0.0, 2) == "0.00" and cell(None) == "-"
    assert cell(12345.6) == "12,346" and cell(3.14159, 2) == "3.14"


def test_spacy_processes_get_a_section_of_their_own():
    # a --landmark_workers run must not overwrite the one-process rows of the same stage
    one, eight = BenchConfig(), BenchConfig(landmark_workers=8)
    assert stage_key(one, "GPU", "tiaw") == "GPU/tiaw"
    assert stage_key(eight, "GPU", "tiaw") == "GPU/tiaw/spacy-x8"
    assert stage_key(eight, "GPU", "phinav") == "GPU/phinav/spacy-x8"
    assert stage_key(eight, "GPU", "render") == "GPU/render"  # parses nothing
    big = BenchConfig(speaker_batch=512, landmark_workers=8)  # the learned speaker's
    assert stage_key(big, "GPU", "speaker") == "GPU/speaker/speaker-b512"
    assert stage_key(big, "GPU", "phinav") == "GPU/phinav/spacy-x8/speaker-b512"
    assert stage_key(big, "GPU", "tiaw") == "GPU/tiaw/spacy-x8"  # no speaker there
    small = BenchConfig(policy="tiny", camera=TINY_CAMERA)
    assert stage_key(small, "GPU", "train") == "GPU/train/tiny-16x16"
