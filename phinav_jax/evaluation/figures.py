"""Paper figures drawn from what a Phi-Nav training run already wrote (its `hindsight.jsonl`).

Two producers, both reading the per-pair records the trainer appends to `<run>/hindsight.jsonl`
(one JSON object a line: seed, step, episode_index, text, lambda and, with a TIAW scorer, tiaw,
coarse, fine, landmarks):

  * `tiaw_distribution` reproduces the paper's Appendix B figure "Distribution of
    Trajectory-Instruction Alignment Weights" (fig:dist): a histogram of TIAW over the on-policy
    trajectories of each seed (the paper: 5,000 trajectories a seed, 500 bins) with the mean,
    standard deviation, minimum and maximum of each distribution; here also pooled over seeds.
  * `qualitative` reproduces the paper's Figure 3 "Trajectory-Instruction Alignment"
    (fig:instructions): for a few hindsight pairs, the generated instruction with its landmarks
    in bold and underlined inside a green box, the expert instruction in grey below it, and the
    TIAW value; here beside a top-down map of the house with the episode's expert reference path.
    The executed on-policy path is not stored in hindsight.jsonl, so it is not drawn.

And `forest_plot` (issue 42) draws the pre-registered claims' analysis (`experiments.protocol`):
each claim's difference of the arms' mean metric with its 95% bootstrap interval.

Each producer writes a PNG and a JSON beside it (the numbers behind the figure), atomically.
"""

from __future__ import annotations

import json
import math
import os
import re
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import FancyBboxPatch

from phinav_jax.data.r2r_format import DatasetError, atomic_write_bytes, write_report

HINDSIGHT_FILE = "hindsight.jsonl"
DEFAULT_BINS = 500
_DPI = 100
_NUMBER = (int, float)
# field -> (required, check, what it must be)
_FIELDS = {
    "seed": (True, lambda v: isinstance(v, int) and not isinstance(v, bool), "an integer"),
    "episode_index": (True, lambda v: isinstance(v, int) and not isinstance(v, bool) and v >= 0,
                      "a non-negative integer"),
    "lambda": (True, lambda v: isinstance(v, _NUMBER) and not isinstance(v, bool), "a number"),
    "text": (True, lambda v: v is None or isinstance(v, str), "a string or null"),
    "step": (False, lambda v: isinstance(v, list) and all(isinstance(s, int) for s in v),
             "a list of integers"),
    "tiaw": (False, lambda v: isinstance(v, _NUMBER) and not isinstance(v, bool), "a number"),
    "coarse": (False, lambda v: isinstance(v, _NUMBER) and not isinstance(v, bool), "a number"),
    "fine": (False, lambda v: isinstance(v, _NUMBER) and not isinstance(v, bool), "a number"),
    "landmarks": (False, lambda v: isinstance(v, list) and all(isinstance(s, str) for s in v),
                  "a list of strings"),
    "path": (False, lambda v: isinstance(v, list) and all(
        isinstance(q, list) and len(q) == 2 and all(isinstance(c, _NUMBER) for c in q)
        for q in v), "a list of [x, y] positions"),
}
EXECUTED_PATH_NOTE = (
    "Runs written before hindsight.jsonl recorded the executed path (its 'path' field) hold only "
    "the episode index, the hindsight text and its scores: their maps show the episode's expert "
    "reference path, start and goal (the eval json's per-episode positions are val episodes, "
    "not these train episodes, and are not used). Where 'path' is present, the executed path "
    "that I_H describes is drawn beside the reference.")


class FigureError(DatasetError):
    """A hindsight log or a figure request is missing, empty, malformed or inconsistent."""


# --- reading hindsight.jsonl --------------------------------------------------------------------


def hindsight_path(run: str | os.PathLike) -> Path:
    """`run`'s hindsight.jsonl (`run` may also be the file itself)."""
    p = Path(run)
    return p if p.suffix == ".jsonl" else p / HINDSIGHT_FILE


def read_hindsight(path: str | os.PathLike) -> list[dict]:
    """Reads and checks a hindsight.jsonl; each record gains "_line" (its 1-based line number).

    Raises:
      FigureError: "FILE: not found", "FILE: no hindsight records (empty file)", or
        "FILE:LINE: ..." naming the field that is missing or of the wrong type, or the JSON error.
    """
    path = Path(path)
    if not path.is_file():
        raise FigureError(f"{path}: not found")
    records = []
    with open(path, encoding="utf-8") as f:
        for n, line in enumerate(f, start=1):
            if not line.strip():
                continue
            try:
                rec = json.loads(line)
            except json.JSONDecodeError as e:
                raise FigureError(f"{path}:{n}: not valid JSON ({e.msg} at column {e.colno})")
            if not isinstance(rec, dict):
                raise FigureError(f"{path}:{n}: expected a JSON object, got "
                                  f"{type(rec).__name__}")
            for name, (required, ok, what) in _FIELDS.items():
                if name not in rec:
                    if required:
                        raise FigureError(f"{path}:{n}: field {name!r} missing")
                    continue
                if not ok(rec[name]):
                    raise FigureError(f"{path}:{n}: field {name!r} must be {what}, got "
                                      f"{rec[name]!r}")
            rec["_line"] = n
            records.append(rec)
    if not records:
        raise FigureError(f"{path}: no hindsight records (empty file)")
    return records


def record_value(rec: dict) -> float:
    """The TIAW of a record: its raw `tiaw` (before the clip at 0) when scored, else `lambda`."""
    return float(rec["tiaw"] if "tiaw" in rec else rec["lambda"])


def value_field(records: Sequence[dict]) -> str:
    """"tiaw" when every record has a raw TIAW, "lambda" when none does, else "tiaw|lambda"."""
    has = sum("tiaw" in r for r in records)
    return "tiaw" if has == len(records) else "lambda" if has == 0 else "tiaw|lambda"


def summarize(values) -> dict:
    """count, mean, std (population, ddof=0), min, max, median and the share in [0.1, 0.6]."""
    v = np.asarray(values, np.float64)
    if v.size == 0:
        return {"count": 0, "mean": None, "std": None, "min": None, "max": None, "median": None,
                "frac_0.1_to_0.6": None}
    return {"count": int(v.size), "mean": float(v.mean()), "std": float(v.std()),
            "min": float(v.min()), "max": float(v.max()), "median": float(np.median(v)),
            "frac_0.1_to_0.6": float(np.mean((v >= 0.1) & (v <= 0.6)))}


def split_values(records: Sequence[dict]) -> dict:
    """The values a histogram shows and what was left out of it.

    Returns:
      values [n] f64: `record_value` of the records whose speaker produced a text and whose
        value is finite; lambda [N] f64 of all records; counts: records, speaker_failures (text
        null: lambda 0, no hindsight pass), nonfinite (a NaN/inf TIAW: lambda 0), lambda_zero
        (every lambda = 0 entry, i.e. the episodes that got no hindsight pass),
        clipped_negative (a finite TIAW < 0, clipped to lambda = 0), and used.
    """
    values, lam = [], []
    failures = nonfinite = clipped = zero = 0
    for r in records:
        lam.append(float(r["lambda"]))
        zero += float(r["lambda"]) == 0.0
        if r["text"] is None:
            failures += 1
            continue
        v = record_value(r)
        if not math.isfinite(v):
            nonfinite += 1
            continue
        clipped += "tiaw" in r and v < 0.0
        values.append(v)
    return {"values": np.asarray(values, np.float64), "lambda": np.asarray(lam, np.float64),
            "counts": {"records": len(records), "speaker_failures": failures,
                       "nonfinite": nonfinite, "lambda_zero": int(zero),
                       "clipped_negative": int(clipped), "used": len(values)}}


# --- the TIAW distribution (Appendix B) ---------------------------------------------------------


def _series(runs: Sequence[str | os.PathLike]) -> list[dict]:
    """One series per (run, seed), in run order then seed order."""
    out = []
    for run in runs:
        path = hindsight_path(run)
        records = read_hindsight(path)
        for seed in sorted({r["seed"] for r in records}):
            out.append({"run": str(path.parent), "file": str(path), "seed": seed,
                        "records": [r for r in records if r["seed"] == seed]})
    seeds = [s["seed"] for s in out]
    for s in out:
        unique = seeds.count(s["seed"]) == 1
        s["label"] = f"seed {s['seed']}" if unique else f"{Path(s['run']).name} seed {s['seed']}"
    return out


def tiaw_distribution(runs: Sequence[str | os.PathLike], out_png: str | os.PathLike,
                      bins: int = DEFAULT_BINS, value_range: tuple[float, float] | None = None,
                      title: str | None = None) -> dict:
    """Histograms of TIAW per seed (one panel each) with their stats, pooled stats in the title.

    Every panel shares the same `bins` edges over `value_range` (default: the pooled min to max),
    so bin counts compare across seeds; the y axis is the count per bin, scaled to each panel.

    Args:
      runs: run folders (or hindsight.jsonl files); their seeds are the records' "seed".
      out_png: where to write the figure; the JSON goes beside it (same name, .json).
      bins: number of histogram bins (the paper: 500).
      value_range: (lo, hi) of the bins.
      title: the figure's title.

    Returns:
      The JSON written: per series its label, run, file, seed, counts (see `split_values`),
      stats (see `summarize`) of the shown values and of lambda, per-step stats and the bin
      counts; pooled the same; the bin edges and the field shown.

    Raises:
      FigureError: no runs, a bad hindsight.jsonl, bins < 1, or nothing finite to show.
    """
    if not runs:
        raise FigureError("no runs given (flag --runs)")
    if bins < 1:
        raise FigureError(f"bins must be >= 1, got {bins} (flag --bins)")
    series = _series(runs)
    for s in series:
        s.update(split_values(s["records"]))
    pooled_values = np.concatenate([s["values"] for s in series])
    if pooled_values.size == 0:
        raise FigureError(f"{', '.join(sorted({s['file'] for s in series}))}: no finite TIAW "
                          "or lambda to show (every record is a speaker failure or NaN)")
    lo, hi = value_range or (float(pooled_values.min()), float(pooled_values.max()))
    if not hi > lo:
        lo, hi = lo - 0.5, hi + 0.5
    edges = np.linspace(lo, hi, bins + 1)
    all_records = [r for s in series for r in s["records"]]
    field = value_field(all_records)

    out_series = []
    for s in series:
        counts, _ = np.histogram(s["values"], edges)
        by_step = {}
        for r in s["records"]:
            key = ",".join(str(x) for x in r.get("step", []))
            by_step.setdefault(key, []).append(r)
        out_series.append({
            "label": s["label"], "run": s["run"], "file": s["file"], "seed": s["seed"],
            "field": value_field(s["records"]), "counts": s["counts"],
            "stats": summarize(s["values"]), "lambda_stats": summarize(s["lambda"]),
            "by_step": {k: summarize(split_values(v)["values"]) for k, v in by_step.items()},
            "histogram": counts.astype(int).tolist()})
    pooled = split_values(all_records)
    pooled_counts, _ = np.histogram(pooled["values"], edges)
    result = {
        "figure": "paper Appendix B, 'Distribution of Trajectory-Instruction Alignment Weights'",
        "field": field,
        "note": ("values are the raw 'tiaw' of each record (before the clip at 0 that gives "
                 "'lambda') when present, else 'lambda'; records whose speaker failed (text "
                 "null) or whose value is not finite are left out and counted; lambda_zero "
                 "counts every lambda = 0 entry (no hindsight pass); std is the population std"),
        "bins": int(bins), "bin_edges": edges.tolist(),
        "series": out_series,
        "pooled": {"counts": pooled["counts"], "stats": summarize(pooled["values"]),
                   "lambda_stats": summarize(pooled["lambda"]),
                   "histogram": pooled_counts.astype(int).tolist()},
    }
    _draw_distribution(result, out_png, title)
    result["png"] = str(out_png)
    write_report(Path(out_png).with_suffix(".json"), result)
    return result


def _stats_text(st: dict, counts: dict) -> str:
    text = (f"n = {st['count']}\nmean = {st['mean']:.3f}\nstd = {st['std']:.3f}\n"
            f"min = {st['min']:.3f}\nmax = {st['max']:.3f}")
    left_out = counts["records"] - counts["used"]
    if left_out or counts["lambda_zero"]:
        text += f"\nleft out: {left_out}\nlambda = 0: {counts['lambda_zero']}"
    return text


def _draw_distribution(result: dict, out_png, title: str | None) -> None:
    series = result["series"]
    edges = np.asarray(result["bin_edges"])
    n = len(series)
    fig = Figure(figsize=(7.5, 1.2 + 2.1 * n), dpi=_DPI)
    FigureCanvasAgg(fig)
    axes = fig.subplots(n, 1, sharex=True, squeeze=False)[:, 0]
    colours = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown")
    for k, (ax, s) in enumerate(zip(axes, series)):
        counts = np.asarray(s["histogram"])
        colour = colours[k % len(colours)]
        ax.stairs(counts, edges, fill=True, color=colour, alpha=0.75)
        ax.set_ylim(0, max(1, int(counts.max())) * 1.15)
        ax.set_ylabel("frequency")
        st = s["stats"]
        if st["count"]:
            ax.axvline(st["mean"], color="black", linestyle="--", linewidth=0.8)
            ax.text(0.015, 0.93, _stats_text(st, s["counts"]), transform=ax.transAxes,
                    va="top", ha="left", fontsize=7.5, family="monospace",
                    bbox={"facecolor": "white", "alpha": 0.8, "edgecolor": "0.7"})
        ax.set_title(f"{s['label']} ({s['field']})", fontsize=9, loc="right")
        ax.grid(alpha=0.25, linewidth=0.5)
    axes[-1].set_xlabel(f"TIAW ({len(edges) - 1} bins over [{edges[0]:.3f}, {edges[-1]:.3f}])")
    p = result["pooled"]["stats"]
    head = title or "Distribution of Trajectory-Instruction Alignment Weights"
    fig.suptitle(f"{head}\npooled: n = {p['count']}, mean = {p['mean']:.3f}, "
                 f"std = {p['std']:.3f}, min = {p['min']:.3f}, max = {p['max']:.3f}",
                 fontsize=9.5)
    fig.tight_layout(rect=(0, 0, 1, 0.97))
    _save(fig, out_png)


def _save(fig: Figure, out_png) -> None:
    canvas = fig.canvas
    canvas.draw()
    image = np.asarray(canvas.buffer_rgba())[..., :3].copy()
    _write_png(out_png, image)


def _write_png(path, image: np.ndarray) -> None:
    import io

    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.asarray(image, np.uint8)).save(buf, format="PNG")
    atomic_write_bytes(path, buf.getvalue())


# --- landmarks in the text ----------------------------------------------------------------------


def landmark_spans(text: str, landmarks: Sequence[str]) -> list[tuple[int, int, str]]:
    """Non-overlapping (start, end, landmark) character spans of `landmarks` in `text`.

    Matching ignores case and needs word boundaries; longer landmarks are placed first, so
    "white desk" wins over "desk" where both fit, and every occurrence is marked."""
    taken = np.zeros(len(text), bool)
    spans = []
    for mark in sorted({m.strip() for m in landmarks if m.strip()}, key=lambda m: (-len(m), m)):
        words = [re.escape(w) for w in mark.split()]
        pattern = re.compile(r"(?<!\w)" + r"\s+".join(words) + r"(?!\w)", re.IGNORECASE)
        for m in pattern.finditer(text):
            if not taken[m.start():m.end()].any():
                taken[m.start():m.end()] = True
                spans.append((m.start(), m.end(), mark))
    return sorted(spans)


def marked_words(text: str, landmarks: Sequence[str]) -> list[tuple[str, bool]]:
    """`text` as (word, is_landmark) pairs, split on whitespace."""
    spans = landmark_spans(text, landmarks)
    out = []
    for m in re.finditer(r"\S+", text):
        inside = any(a < m.end() and m.start() < b for a, b, _ in spans)
        out.append((m.group(), inside))
    return out


# --- the qualitative figure (Figure 3) ----------------------------------------------------------


def pick_records(records: Sequence[dict], episodes: Sequence[int] | None = None,
                 n: int = 3) -> list[dict]:
    """The records to show: the lowest, median and highest TIAW (n = 3; else n evenly spaced by
    rank) among records with a text and a finite value, or the first record of each of
    `episodes` (episode indices into the train split).

    Raises:
      FigureError: an episode index with no record, or no usable record."""
    usable = [r for r in records if r["text"] is not None and math.isfinite(record_value(r))]
    if episodes:
        out = []
        for e in episodes:
            hit = next((r for r in usable if r["episode_index"] == e), None)
            if hit is None:
                raise FigureError(f"episode_index {e} has no hindsight record with a text "
                                  "(flag --episodes)")
            out.append(hit)
        return out
    if not usable:
        raise FigureError("no hindsight record with a text and a finite TIAW to show")
    ranked = sorted(usable, key=lambda r: (record_value(r), r["_line"]))
    n = min(n, len(ranked))
    picks = np.unique(np.round(np.linspace(0, len(ranked) - 1, n)).astype(int)) if n > 1 else [
        len(ranked) // 2]
    return [ranked[i] for i in picks]


def _layout_words(fig: Figure, renderer, words: list[tuple[str, bool]], x0: float, y0: float,
                  width: float, size: float, colour, mark_colour, line_h: float) -> float:
    """Places `words` left to right from (x0, y0) (pixels from the figure's top left), wrapping
    at `width`; landmark words bold, underlined, in `mark_colour`. Returns the y after the last
    line."""
    fw, fh = fig.bbox.width, fig.bbox.height
    x, y = x0, y0
    space = None
    for word, mark in words:
        t = fig.text(x / fw, 1 - y / fh, word, fontsize=size, va="top", ha="left",
                     color=mark_colour if mark else colour,
                     fontweight="bold" if mark else "normal")
        box = t.get_window_extent(renderer)
        if space is None:
            probe = fig.text(0, 0, "a a", fontsize=size)
            one = fig.text(0, 0, "aa", fontsize=size)
            space = probe.get_window_extent(renderer).width - one.get_window_extent(
                renderer).width
            probe.remove()
            one.remove()
        if x > x0 and x + box.width > x0 + width:
            x, y = x0, y + line_h
            t.set_position((x / fw, 1 - y / fh))
        if mark:
            under = 1 - (y + size * 1.3) / fh
            fig.add_artist(Line2D([x / fw, (x + box.width) / fw], [under, under],
                                  color=mark_colour, linewidth=1.0))
        x += box.width + space
    return y + line_h


def _text_panel(width_px: int, rec: dict, expert: str, header: str) -> np.ndarray:
    """[H, width_px, 3] uint8: the header, the hindsight instruction (green box, landmarks bold
    and underlined), the expert instruction in grey and the TIAW line."""
    fig = Figure(figsize=(width_px / _DPI, 12.0), dpi=_DPI)
    canvas = FigureCanvasAgg(fig)
    renderer = canvas.get_renderer()
    fw, fh = fig.bbox.width, fig.bbox.height
    pad, size, line_h = 12.0, 10.0, 17.0
    green, grey = (0.05, 0.45, 0.15), (0.42, 0.42, 0.42)
    fig.text(pad / fw, 1 - pad / fh, header, fontsize=9, va="top", ha="left",
             fontweight="bold", color=(0.15, 0.15, 0.15))
    y = pad + 22.0
    top = y
    hind = marked_words(rec["text"], rec.get("landmarks", []))
    y = _layout_words(fig, renderer, [("Hindsight:", False)] + hind, 2 * pad, y + 6.0,
                      width_px - 4 * pad, size, (0.1, 0.1, 0.1), green, line_h)
    fig.add_artist(FancyBboxPatch((pad / fw, 1 - (y + 2.0) / fh), (width_px - 2 * pad) / fw,
                                  (y + 2.0 - top) / fh, boxstyle="round,pad=0,rounding_size=0.01",
                                  facecolor=(0.86, 0.95, 0.86), edgecolor=green, linewidth=1.2,
                                  zorder=-1))
    y += 12.0
    y = _layout_words(fig, renderer, [("Expert:", False)]
                      + [(w, False) for w in expert.split()], pad, y, width_px - 2 * pad,
                      size - 0.5, grey, grey, line_h - 1.0)
    y += 6.0
    tiaw = record_value(rec)
    parts = [f"TIAW = {tiaw:.3f}", f"lambda = {float(rec['lambda']):.3f}"]
    parts += [f"{k} = {float(rec[k]):.3f}" for k in ("coarse", "fine") if k in rec]
    fig.text(pad / fw, 1 - y / fh, ",  ".join(parts), fontsize=size, va="top", ha="left",
             fontweight="bold", color=(0.1, 0.1, 0.1))
    y += line_h + pad
    canvas.draw()
    image = np.asarray(canvas.buffer_rgba())[..., :3].copy()
    return image[: int(math.ceil(min(y, fh)))]


def _pad_to(image: np.ndarray, height: int) -> np.ndarray:
    extra = height - image.shape[0]
    if extra <= 0:
        return image
    return np.concatenate([image, np.full((extra, *image.shape[1:]), 255, np.uint8)])


def qualitative(run: str | os.PathLike, split, out_png: str | os.PathLike,
                episodes: Sequence[int] | None = None, n: int = 3,
                column_px: int = 560) -> dict:
    """Figure 3: for each picked hindsight pair a column with the house map (expert reference
    path, start, goal), the hindsight instruction with its landmarks marked, the expert
    instruction I* and the TIAW (lambda, coarse, fine).

    Args:
      run: the run folder (or its hindsight.jsonl); its records' episode_index are rows of
        `split`.
      split: the train `SplitData` the run was trained on (`dataset.load_split(..., "train")`).
      out_png: where to write the figure; the JSON goes beside it.
      episodes: episode indices to show (default: the lowest, median and highest TIAW).
      n: how many to pick without `episodes`.
      column_px: width of one column in pixels.

    Returns:
      The JSON written: per panel the record (file, line, seed, step, episode_index), the
      episode's id, scene and expert instruction, the hindsight text, its landmarks and the
      spans found, the scores; and the note on the executed path.
    """
    from phinav_jax.evaluation.visualize import SUCCESS_RADIUS, top_down_map

    path = hindsight_path(run)
    records = read_hindsight(path)
    picks = pick_records(records, episodes, n)
    columns, panels = [], []
    for k, rec in enumerate(picks):
        i = rec["episode_index"]
        if i >= len(split):
            raise FigureError(f"{path}:{rec['_line']}: field 'episode_index' = {i} is out of "
                              f"range for {len(split)} episodes of {split.data_dir} "
                              f"({split.split}); is --data_dir the run's dataset?")
        ep = split.episodes[i]
        expert = str(ep["instruction"]["instruction_text"])
        reference = np.asarray(split.reference[i, :int(split.reference_len[i])])
        goal = ep["goals"][0]
        step = ",".join(str(s) for s in rec.get("step", []))
        label = chr(ord("a") + k)
        executed = np.asarray(rec["path"], np.float64) if rec.get("path") else None
        map_image = top_down_map(
            split.houses[int(split.scene_index[i])], reference=reference, agent_path=executed,
            goal=goal["position"], start=ep["start_position"],
            start_yaw=float(split.start_yaw[i]),
            success_radius=float(goal.get("radius", SUCCESS_RADIUS)),
            # with the executed path drawn, the legend (reference, agent, goal) names the lines
            # and a longer title would run into it
            title=(f"({label}) {Path(str(ep['scene_id'])).stem}"
                   + ("" if executed is not None else ", expert path")),
            width_px=column_px)
        header = (f"({label}) seed {rec['seed']}, step [{step}], train episode index {i} "
                  f"(id {ep['episode_id']}), {float(split.geodesic_distance[i]):.1f} m")
        text = _text_panel(column_px, rec, expert, header)
        columns.append((map_image, text))
        panels.append({
            "label": label, "file": str(path), "line": rec["_line"], "seed": rec["seed"],
            "step": rec.get("step", []), "episode_index": i,
            "episode_id": str(ep["episode_id"]), "scene_id": str(ep["scene_id"]),
            "expert_instruction": expert, "hindsight_instruction": rec["text"],
            "landmarks": rec.get("landmarks", []),
            "landmark_spans": [list(s) for s in landmark_spans(rec["text"],
                                                               rec.get("landmarks", []))],
            "tiaw": record_value(rec), "lambda": float(rec["lambda"]),
            "coarse": rec.get("coarse"), "fine": rec.get("fine"),
            "reference_points": int(len(reference)),
            "executed_points": 0 if executed is None else int(len(executed)),
            "geodesic_distance": float(split.geodesic_distance[i])})
    map_h = max(m.shape[0] for m, _ in columns)
    text_h = max(t.shape[0] for _, t in columns)
    gap = np.full((map_h + text_h, 12, 3), 255, np.uint8)
    body = []
    for k, (m, t) in enumerate(columns):
        if k:
            body.append(gap)
        body.append(np.concatenate([_pad_to(m, map_h), _pad_to(t, text_h)]))
    body = np.concatenate(body, axis=1)
    caption = _caption(body.shape[1])
    image = np.concatenate([body, caption])
    _write_png(out_png, image)
    result = {
        "figure": "paper Figure 3, 'Trajectory-Instruction Alignment'",
        "run": str(path.parent), "data_dir": str(split.data_dir), "split": split.split,
        "selection": "episodes" if episodes else "lowest, median and highest TIAW",
        "note": EXECUTED_PATH_NOTE, "panels": panels, "png": str(out_png)}
    write_report(Path(out_png).with_suffix(".json"), result)
    return result


def _caption(width_px: int) -> np.ndarray:
    lines = math.ceil(len(EXECUTED_PATH_NOTE) * 5.0 / (0.97 * width_px))  # ~5 px a character
    height_in = 0.42 + 0.14 * lines
    fig = Figure(figsize=(width_px / _DPI, height_in), dpi=_DPI)
    canvas = FigureCanvasAgg(fig)
    head = ("Trajectory-Instruction Alignment. Hindsight instructions in green boxes, landmarks "
            "(the scorer's) in bold and underlined; the expert instruction in grey below.")
    fig.text(0.01, 1 - 0.1 / height_in, head, fontsize=9, va="top", ha="left",
             fontweight="bold", wrap=True)
    fig.text(0.01, 1 - 0.36 / height_in, EXECUTED_PATH_NOTE, fontsize=7.5, va="top", ha="left",
             wrap=True, color=(0.3, 0.3, 0.3))
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()


_VERDICT_COLOURS = {"held": "tab:green", "did not hold": "tab:red"}


def forest_plot(analysis: dict, out_png: str | os.PathLike, title: str | None = None) -> dict:
    """A forest plot of `experiments.protocol.analyse`'s result: one row per claim, its
    difference A - B (percentage points for fractions, metres for NE/TL, raw lambda) with the
    bootstrap interval, coloured by verdict (green held, red did not hold, grey inconclusive);
    a claim not evaluated is listed with its reason. Writes the PNG (and returns the rows drawn).

    Args:
        analysis: {"claims": [{"text", "metric", "verdict", "comparison": {diff, ci_low,
            ci_high} or None, "margin"}], "split", "protocol"}.
        out_png: The PNG's path.
        title: The figure title (default: the protocol and split).

    Returns:
        {"rows": [{"id", "diff", "ci_low", "ci_high", "scale", "verdict"}], "png_path"}.
    """
    claims = analysis.get("claims") or []
    if not claims:
        raise ValueError("forest_plot: the analysis has no claims (run experiments.protocol)")
    rows = []
    for c in claims:
        comp = c.get("comparison")
        scale = 1.0 if c["metric"] in ("tl", "ne", "lambda") else 100.0
        rows.append({"id": c.get("id", c["text"]), "text": c["text"], "metric": c["metric"],
                     "verdict": c["verdict"], "scale": scale, "margin": c.get("margin", 0.0),
                     **({k: scale * comp[k] for k in ("diff", "ci_low", "ci_high")} if comp
                        else {"diff": math.nan, "ci_low": math.nan, "ci_high": math.nan})})
    n = len(rows)
    fig = Figure(figsize=(9.0, 0.45 * n + 1.2), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    for i, r in enumerate(rows):
        y = n - 1 - i
        colour = _VERDICT_COLOURS.get(r["verdict"], "tab:gray")
        if math.isnan(r["diff"]):
            ax.text(0.0, y, "not evaluated: " + r["verdict"], va="center", ha="center",
                    fontsize=7, color="tab:gray")
            continue
        ax.plot([r["ci_low"], r["ci_high"]], [y, y], color=colour, lw=2)
        ax.plot([r["diff"]], [y], "o", color=colour, ms=5)
        if r["margin"]:
            ax.plot([-r["scale"] * r["margin"]] * 2, [y - 0.35, y + 0.35], ":", color="k", lw=1)
    ax.axvline(0.0, color="k", lw=0.8)
    ax.set_yticks(range(n))
    ax.set_yticklabels([f"{r['id']} ({r['metric']})" for r in reversed(rows)], fontsize=7)
    ax.set_ylim(-0.7, n - 0.3)
    ax.set_xlabel("difference A - B with 95% bootstrap CI (SR, SPL, nDTW in points; NE, TL in m)",
                  fontsize=8)
    ax.set_title(title or f"{analysis.get('protocol', 'claims')}: {analysis.get('split', '')}",
                 fontsize=9)
    fig.tight_layout()
    _save(fig, out_png)
    return {"rows": rows, "png_path": str(out_png)}
