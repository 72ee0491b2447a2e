"""The paper-figure producers (phinav_jax.evaluation.figures, experiments.figures): reading and
checking hindsight.jsonl, the TIAW distribution's stats and histogram (Appendix B), landmark
marking and the qualitative figure (Figure 3) on a tiny built dataset. No JAX compile."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from PIL import Image

from experiments import figures as cli
from phinav_jax.evaluation import figures
from tests.conftest import build_tiny


def _record(seed, i, tiaw, text="walk past the white desk and stop by the sofa", **extra):
    rec = {"seed": seed, "step": [i % 3], "episode_index": i, "text": text,
           "lambda": max(tiaw, 0.0) if math.isfinite(tiaw) else 0.0, "tiaw": tiaw,
           "coarse": tiaw + 0.1, "fine": tiaw - 0.1, "landmarks": ["white desk", "sofa"]}
    rec.update(extra)
    return rec


def _write(path, records):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(json.dumps(r) + "\n" for r in records))
    return path


@pytest.fixture
def two_runs(tmp_path):
    rng = np.random.default_rng(0)
    values = {1: rng.normal(0.3, 0.1, 200), 2: rng.normal(0.35, 0.08, 150)}
    runs = []
    for seed, v in values.items():
        recs = [_record(seed, i, float(x)) for i, x in enumerate(v)]
        runs.append(_write(tmp_path / f"run{seed}" / "hindsight.jsonl", recs).parent)
    return runs, values


def _png_size(path):
    with Image.open(path) as im:
        im.verify()
    with Image.open(path) as im:
        return im.format, im.size


# --- reading ------------------------------------------------------------------------------------


def test_read_errors_name_file_line_and_field(tmp_path):
    good = json.dumps(_record(1, 0, 0.3))
    missing = _record(1, 1, 0.3)
    del missing["lambda"]
    p = tmp_path / "h.jsonl"
    p.write_text(good + "\n" + json.dumps(missing) + "\n")
    with pytest.raises(figures.FigureError, match=rf"^{p}:2: field 'lambda' missing$"):
        figures.read_hindsight(p)
    p.write_text(good + "\n\n" + good[:-5] + "\n")
    with pytest.raises(figures.FigureError, match=rf"^{p}:3: not valid JSON"):
        figures.read_hindsight(p)
    p.write_text(json.dumps({**_record(1, 0, 0.3), "tiaw": "high"}) + "\n")
    with pytest.raises(figures.FigureError, match=rf"^{p}:1: field 'tiaw' must be a number"):
        figures.read_hindsight(p)
    p.write_text(json.dumps({**_record(1, 0, 0.3), "episode_index": -1}) + "\n")
    with pytest.raises(figures.FigureError, match=r":1: field 'episode_index' must be"):
        figures.read_hindsight(p)
    p.write_text("[1, 2]\n")
    with pytest.raises(figures.FigureError, match=r":1: expected a JSON object"):
        figures.read_hindsight(p)
    p.write_text("\n  \n")
    with pytest.raises(figures.FigureError, match=rf"^{p}: no hindsight records \(empty file\)"):
        figures.read_hindsight(p)
    with pytest.raises(figures.FigureError, match=r"nope\.jsonl: not found"):
        figures.read_hindsight(tmp_path / "nope.jsonl")
    p.write_text(good + "\n" + good + "\n")
    recs = figures.read_hindsight(p)
    assert [r["_line"] for r in recs] == [1, 2]


def test_split_values_counts_failures_nan_and_clips(tmp_path):
    recs = [_record(1, 0, 0.4), _record(1, 1, -0.2), _record(1, 2, float("nan")),
            _record(1, 3, 0.5, text=None, **{"lambda": 0.0}), _record(1, 4, 0.6)]
    p = _write(tmp_path / "h.jsonl", recs)  # json writes NaN, and reads it back
    out = figures.split_values(figures.read_hindsight(p))
    assert out["counts"] == {"records": 5, "speaker_failures": 1, "nonfinite": 1,
                             "lambda_zero": 3, "clipped_negative": 1, "used": 3}
    np.testing.assert_allclose(out["values"], [0.4, -0.2, 0.6])  # the raw TIAW, not lambda
    np.testing.assert_allclose(out["lambda"], [0.4, 0.0, 0.0, 0.0, 0.6])
    no_tiaw = [{k: v for k, v in r.items() if k != "tiaw"} for r in recs[:2]]
    assert figures.value_field(no_tiaw) == "lambda"
    np.testing.assert_allclose(figures.split_values(no_tiaw)["values"], [0.4, 0.0])
    assert figures.value_field(recs[:1] + no_tiaw) == "tiaw|lambda"


# --- the TIAW distribution ----------------------------------------------------------------------


def test_tiaw_distribution_stats_match_numpy(two_runs, tmp_path):
    runs, values = two_runs
    out_png = tmp_path / "figs" / "dist.png"
    result = figures.tiaw_distribution(runs, out_png, bins=40)
    written = json.loads(out_png.with_suffix(".json").read_text())
    assert written["bins"] == 40 and len(written["bin_edges"]) == 41
    assert [s["seed"] for s in written["series"]] == [1, 2]
    assert [s["label"] for s in written["series"]] == ["seed 1", "seed 2"]
    for s in written["series"]:
        v = values[s["seed"]]
        st = s["stats"]
        assert st["count"] == len(v)
        assert st["mean"] == pytest.approx(np.mean(v), abs=1e-12)
        assert st["std"] == pytest.approx(np.std(v), abs=1e-12)
        assert st["min"] == pytest.approx(np.min(v)) and st["max"] == pytest.approx(np.max(v))
        assert sum(s["histogram"]) == len(v) == s["counts"]["records"]
        assert sum(b["count"] for b in s["by_step"].values()) == len(v)
    pooled = np.concatenate([values[1], values[2]])
    assert written["pooled"]["stats"]["mean"] == pytest.approx(pooled.mean(), abs=1e-12)
    assert written["pooled"]["stats"]["std"] == pytest.approx(pooled.std(), abs=1e-12)
    assert sum(written["pooled"]["histogram"]) == len(pooled)
    assert written["bin_edges"][0] == pytest.approx(pooled.min())
    assert written["bin_edges"][-1] == pytest.approx(pooled.max())
    assert result["pooled"] == written["pooled"]
    fmt, (w, h) = _png_size(out_png)
    assert fmt == "PNG" and 600 <= w <= 1200 and 400 <= h <= 1200


def test_tiaw_distribution_same_seed_in_two_runs_and_bad_inputs(tmp_path):
    a = _write(tmp_path / "a" / "hindsight.jsonl", [_record(1, i, 0.1 * i) for i in range(5)])
    b = _write(tmp_path / "b" / "hindsight.jsonl", [_record(1, i, 0.2) for i in range(3)])
    result = figures.tiaw_distribution([a.parent, b], tmp_path / "d.png", bins=500)
    assert [s["label"] for s in result["series"]] == ["a seed 1", "b seed 1"]
    assert len(result["series"][1]["histogram"]) == 500
    assert sum(result["series"][1]["histogram"]) == 3
    with pytest.raises(figures.FigureError, match="bins must be >= 1"):
        figures.tiaw_distribution([a.parent], tmp_path / "d.png", bins=0)
    with pytest.raises(figures.FigureError, match="no runs"):
        figures.tiaw_distribution([], tmp_path / "d.png")
    bad = _write(tmp_path / "c" / "hindsight.jsonl",
                 [_record(1, 0, 0.3, text=None), _record(1, 1, float("nan"))])
    with pytest.raises(figures.FigureError, match="no finite TIAW"):
        figures.tiaw_distribution([bad.parent], tmp_path / "d.png")


# --- landmarks and picks ------------------------------------------------------------------------


def test_landmark_spans_longest_first_case_and_word_boundaries():
    text = "Walk past the White Desk, then the desk; avoid the desks and stop by the sofa."
    spans = figures.landmark_spans(text, ["desk", "white desk", "sofa", "piano", " "])
    assert [(text[a:b], m) for a, b, m in spans] == [
        ("White Desk", "white desk"), ("desk", "desk"), ("sofa", "sofa")]
    words = figures.marked_words(text, ["white desk", "sofa"])
    assert [w for w, m in words if m] == ["White", "Desk,", "sofa."]
    assert not dict(words)["desks"]
    assert figures.landmark_spans("a\n white   desk", ["white desk"]) == [(3, 15, "white desk")]


def test_pick_records_lowest_median_highest_and_episodes():
    recs = [dict(_record(1, i, v), _line=i + 1) for i, v in enumerate([0.5, 0.1, 0.9, 0.3, 0.7])]
    recs.append(dict(_record(1, 9, 0.0, text=None), _line=7))
    picks = figures.pick_records(recs)
    assert [figures.record_value(r) for r in picks] == [0.1, 0.5, 0.9]
    assert [r["episode_index"] for r in figures.pick_records(recs, [3, 0])] == [3, 0]
    with pytest.raises(figures.FigureError, match="episode_index 9 has no hindsight record"):
        figures.pick_records(recs, [9])


# --- the command line ---------------------------------------------------------------------------


def test_cli_errors_and_tag(two_runs, tmp_path):
    runs, _ = two_runs
    with pytest.raises(figures.FigureError, match=r"unknown --what 'tiaw'.*tiaw_distribution"):
        cli.make_figures(["tiaw"], [str(r) for r in runs], str(tmp_path))
    with pytest.raises(figures.FigureError, match="no runs"):
        cli.make_figures(["tiaw_distribution"], [], str(tmp_path))
    with pytest.raises(figures.FigureError, match="takes one run"):
        cli.make_figures(["qualitative"], [str(r) for r in runs], str(tmp_path), "x")
    with pytest.raises(figures.FigureError, match="not an integer"):
        cli.parse_episodes(["3", "x"])
    (runs[0] / "config.json").write_text(json.dumps({"data_dir": "data/r2r"}))
    (runs[1] / "config.json").write_text(json.dumps({"data_dir": "/elsewhere/r2r"}))
    assert cli.default_tag([str(r) for r in runs]) == "r2r"
    out = cli.make_figures(["tiaw_distribution"], [str(r) for r in runs], str(tmp_path / "o"),
                           bins=10)
    assert (tmp_path / "o" / "tiaw_distribution_r2r.png").is_file()
    assert sum(out["tiaw_distribution"]["pooled"]["histogram"]) == 350


# --- the qualitative figure on a tiny dataset ---------------------------------------------------


@pytest.fixture(scope="module")
def tiny_split(tmp_path_factory):
    from phinav_jax.data.dataset import load_split

    root = tmp_path_factory.mktemp("figures") / "tiny"
    build_tiny(root)
    return load_split(root, "train")


def test_qualitative_figure(tiny_split, tmp_path):
    n = len(tiny_split)
    recs = [_record(1, i % n, v, text=f"turn left into the hallway and stop by the Sofa {i}",
                    landmarks=["hallway", "sofa", "piano"])
            for i, v in enumerate([0.42, 0.05, 0.61, 0.3])]
    run = _write(tmp_path / "run" / "hindsight.jsonl", recs).parent
    out_png = tmp_path / "q" / "qualitative.png"
    result = figures.qualitative(run, tiny_split, out_png, column_px=400)
    written = json.loads(out_png.with_suffix(".json").read_text())
    assert written == json.loads(json.dumps(result))
    assert [p["tiaw"] for p in written["panels"]] == [0.05, 0.42, 0.61]
    for p in written["panels"]:
        i = p["episode_index"]
        assert p["expert_instruction"] == tiny_split.episodes[i]["instruction"]["instruction_text"]
        assert p["reference_points"] == int(tiny_split.reference_len[i])
        assert [s[2] for s in p["landmark_spans"]] == ["hallway", "sofa"]
        a, b, _ = p["landmark_spans"][1]
        assert p["hindsight_instruction"][a:b] == "Sofa"
    assert "'path' field" in written["note"]
    assert all(p["executed_points"] == 0 for p in written["panels"])  # no "path": not drawn
    fmt, (w, h) = _png_size(out_png)
    assert fmt == "PNG" and w == 3 * 400 + 2 * 12 and 300 <= h <= 2000
    one = figures.qualitative(run, tiny_split, tmp_path / "one.png", episodes=[recs[2]
                              ["episode_index"]], column_px=300)
    assert [p["tiaw"] for p in one["panels"]] == [0.61]
    assert _png_size(tmp_path / "one.png")[1][0] == 300
    # a record with its executed path: drawn (blue), counted, and the map differs
    walked = {**recs[2], "path": [[1.0, 1.0], [1.5, 1.2], [2.0, 1.6]]}
    run2 = _write(tmp_path / "run2" / "hindsight.jsonl", [walked]).parent
    drawn = figures.qualitative(run2, tiny_split, tmp_path / "drawn.png",
                                episodes=[walked["episode_index"]], column_px=300)
    assert drawn["panels"][0]["executed_points"] == 3
    assert (tmp_path / "drawn.png").read_bytes() != (tmp_path / "one.png").read_bytes()
    bad = _write(tmp_path / "bad" / "hindsight.jsonl", [{**recs[0], "path": [[1.0]]}])
    with pytest.raises(figures.FigureError, match=r":1: field 'path' must be a list of"):
        figures.read_hindsight(bad)
    far = _write(tmp_path / "far" / "hindsight.jsonl", [_record(1, n + 5, 0.3)])
    with pytest.raises(figures.FigureError, match=r"hindsight.jsonl:1: field 'episode_index'"):
        figures.qualitative(far.parent, tiny_split, tmp_path / "far.png")


def _curve_run(root, name: str, phinav: bool, fraction: float, sr: list[list[float]]):
    """A run folder as `experiments.train --config.eval.every=1` leaves it: config.json and
    curve.jsonl (sr [points][seeds], fractions)."""
    run = root / name
    run.mkdir()
    config = {"seed": 0, "num_seeds": len(sr[0]), "phinav": {"enabled": phinav},
              "expert": {"fraction": fraction, "subset_seed": 0}, "data_dir": "data/small"}
    (run / "config.json").write_text(json.dumps(config))
    lines = [{"step": t + 1, "split": "val_unseen", "updates": 10 * (t + 1), "sr": row,
              "spl": row, "ne": [1.0] * len(row)} for t, row in enumerate(sr)]
    lines.insert(1, {**lines[0], "sr": [0.0] * len(sr[0])})  # repeated point: the last counts
    lines[0], lines[1] = lines[1], lines[0]
    (run / "curve.jsonl").write_text("".join(json.dumps(x) + "\n" for x in lines))
    return run


def test_sample_efficiency_curves_best_sr_and_the_90_percent_question(tmp_path):
    from phinav_jax.evaluation.sample_efficiency import sample_efficiency

    runs = [_curve_run(tmp_path, "base", False, 1.0, [[0.1, 0.2], [0.3, 0.5], [0.2, 0.4]]),
            _curve_run(tmp_path, "phi", True, 1.0, [[0.2, 0.2], [0.4, 0.6], [0.6, 0.6]]),
            _curve_run(tmp_path, "phi90", True, 0.9, [[0.3, 0.1], [0.5, 0.3], [0.4, 0.5]])]
    res = sample_efficiency(runs, tmp_path / "fig" / "se.png")
    base = res["curves"]["baseline"]
    assert base["steps"] == [1, 2, 3] and base["seeds"] == [0, 1]
    np.testing.assert_allclose(base["mean"], [15.0, 40.0, 30.0])
    np.testing.assert_allclose(base["std"], [5.0, 10.0, 10.0])
    assert res["best"]["baseline"]["1"]["best_sr"] == pytest.approx([30.0, 50.0])
    assert res["best"]["Φ-Nav"]["0.9"]["best_sr"] == pytest.approx([50.0, 50.0])
    q = res["phinav_90_vs_baseline_100"]
    assert q["reaches"] and q["phinav_90_mean"] == pytest.approx(50.0)
    assert q["baseline_100_mean"] == pytest.approx(40.0) and q["spreads_overlap"]
    assert (tmp_path / "fig" / "se.png").stat().st_size > 1000
    assert json.loads((tmp_path / "fig" / "se.json").read_text())["best"] == res["best"]
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "config.json").write_text("{}")
    with pytest.raises(figures.FigureError, match="curve.jsonl: no learning curve"):
        sample_efficiency([empty], tmp_path / "x.png")
    with pytest.raises(figures.FigureError, match="expert.fraction 1.0"):
        sample_efficiency([runs[2]], tmp_path / "x.png")
