"""The paper's sample-efficiency figure (Sec. 4.4), from the learning curves training runs wrote.

A run trained with `--config.eval.every=N` appends one point every N DAgger iterations (or
scheduled-sampling updates) to its `curve.jsonl` (`training.run.learning_curve`): the greedy SR,
SPL and NE of each of its seeds on `eval.curve_split`. Its `config.json` says the method (Phi-Nav
on or off: `phinav.enabled`) and the share of the expert episodes it trained on
(`expert.fraction`). From a set of such runs `sample_efficiency` draws

  (a) SR against training iterations, baseline and Phi-Nav, at fraction 1.0: the mean over seeds
      with a band of one (population) std;
  (b) the best SR of the curve against the fraction of expert demonstrations used (e.g. 0.5,
      0.7, 0.9, 1.0), mean and std over seeds;

and answers the paper's question: does Phi-Nav with 90% of the expert data reach the baseline's
best SR with 100%? The PNG and a JSON of the numbers behind it are written atomically. A run below
100% whose speaker, navclip or waypoint predictor was trained on more (or other) expert episodes
than its own share is refused (`data.expert_share`, the assets' expert_share.json): its point
would credit Phi-Nav with data the arm does not have.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from phinav_jax.data.expert_share import ShareError, check_asset
from phinav_jax.data.r2r_format import write_report
from phinav_jax.evaluation.figures import FigureError, _save
from phinav_jax.evaluation.curve import read_curve

METHODS = ("baseline", "Φ-Nav")
COLOURS = {"baseline": "tab:blue", "Φ-Nav": "tab:orange"}


def _asset_dir(stored: str, run: Path) -> Path:
    """A config.json path: absolute, else against the run's folder (`training.run`'s rule),
    else against the current directory (runs made before it)."""
    path = Path(stored).expanduser()
    if path.is_absolute() or (run / path).exists():
        return path if path.is_absolute() else run / path
    return path


def check_assets(run: Path, config: dict) -> None:
    """Raises FigureError where a run's assets were trained on other expert episodes than the
    run's share (`expert.fraction`, `expert.subset_seed`)."""
    expert = config.get("expert", {})
    fraction, seed = float(expert.get("fraction", 1.0)), int(expert.get("subset_seed", 0))
    phinav = config.get("phinav", {})
    assets = []
    if phinav.get("enabled", False) and phinav.get("speaker") == "learned":
        assets.append(("speaker", phinav.get("speaker_dir", "")))
    if phinav.get("enabled", False) and phinav.get("lambda_mode") != "fixed" and \
            phinav.get("scorer") == "navclip":
        assets.append(("navclip", phinav.get("navclip_dir", "")))
    if config.get("etp", {}).get("waypoint_dir"):
        assets.append(("waypoint predictor", config["etp"]["waypoint_dir"]))
    for what, stored in assets:
        try:
            check_asset(_asset_dir(stored, run), fraction, seed, f"{run}: its {what}")
        except ShareError as e:
            raise FigureError(str(e)) from e


def run_series(run: str | os.PathLike) -> list[dict]:
    """One series per seed of a run: method, fraction, seed and its curve (steps, SR)."""
    run = Path(run)
    try:
        config = json.loads((run / "config.json").read_text())
    except (OSError, ValueError) as e:
        raise FigureError(f"{run}/config.json: cannot read the run's config ({e})") from e
    check_assets(run, config)
    points = read_curve(run)
    if not points:
        raise FigureError(f"{run}/curve.jsonl: no learning curve (train with "
                          "--config.eval.every=N)")
    seeds = [config.get("seed", 0) + k for k in range(config.get("num_seeds", 1))]
    method = "Φ-Nav" if config.get("phinav", {}).get("enabled", False) else "baseline"
    fraction = float(config.get("expert", {}).get("fraction", 1.0))
    if any(len(p["sr"]) != len(seeds) for p in points):
        raise FigureError(f"{run}/curve.jsonl: a point without {len(seeds)} seeds' SR")
    out = []
    for k, seed in enumerate(seeds):
        out.append({"run": str(run), "method": method, "fraction": fraction, "seed": seed,
                    "split": points[0]["split"], "steps": [p["step"] for p in points],
                    "sr": [100.0 * p["sr"][k] for p in points]})
    return out


def _mean_std(xs) -> tuple[float, float]:
    xs = np.asarray(xs, np.float64)
    return float(xs.mean()), float(xs.std())


def sample_efficiency(runs: Sequence[str | os.PathLike], out_png: str | os.PathLike,
                      title: str | None = None) -> dict:
    """Panels (a) and (b) from `runs`; returns (and writes beside the PNG) their numbers.

    Raises:
      FigureError: no runs, a run without a curve or config, or no run at fraction 1.0.
    """
    if not runs:
        raise FigureError("no runs given (flag --runs)")
    series = [s for r in runs for s in run_series(r)]
    curves = {}
    for method in METHODS:
        full = [s for s in series if s["method"] == method and s["fraction"] == 1.0]
        if not full:
            continue
        steps = sorted(set.intersection(*(set(s["steps"]) for s in full)))
        sr = np.array([[s["sr"][s["steps"].index(t)] for t in steps] for s in full])
        curves[method] = {"steps": steps, "seeds": [s["seed"] for s in full],
                          "mean": sr.mean(0).tolist(), "std": sr.std(0).tolist()}
    if not curves:
        raise FigureError("no run trained on all the expert data (expert.fraction 1.0): "
                          "panel (a) needs one")
    best = {}
    for method in METHODS:
        rows = {}
        for f in sorted({s["fraction"] for s in series if s["method"] == method}):
            per_seed = [max(s["sr"]) for s in series
                        if s["method"] == method and s["fraction"] == f]
            m, sd = _mean_std(per_seed)
            rows[f"{f:g}"] = {"fraction": f, "best_sr": per_seed, "mean": m, "std": sd}
        if rows:
            best[method] = rows
    question = None
    if "1" in best.get("baseline", {}) and "0.9" in best.get("Φ-Nav", {}):
        base, phi = best["baseline"]["1"], best["Φ-Nav"]["0.9"]
        question = {"phinav_90_mean": phi["mean"], "phinav_90_std": phi["std"],
                    "baseline_100_mean": base["mean"], "baseline_100_std": base["std"],
                    "reaches": phi["mean"] >= base["mean"],
                    "spreads_overlap": abs(phi["mean"] - base["mean"]) <= phi["std"]
                    + base["std"]}
    result = {"figure": "paper Sec. 4.4, sample efficiency: (a) SR vs training iterations, "
                        "(b) best SR vs the fraction of expert demonstrations",
              "split": series[0]["split"], "unit": "SR in percent; std over seeds (ddof 0)",
              "curves": curves, "best": best, "phinav_90_vs_baseline_100": question,
              "runs": sorted({s["run"] for s in series})}
    _draw(result, out_png, title)
    result["png"] = str(out_png)
    write_report(Path(out_png).with_suffix(".json"), result, ensure_ascii=False)
    return result


def _draw(result: dict, out_png, title: str | None) -> None:
    fig = Figure(figsize=(10, 3.8), dpi=150)
    FigureCanvasAgg(fig)
    ax_a, ax_b = fig.subplots(1, 2)
    for method, c in result["curves"].items():
        x, m, s = (np.asarray(c[k], np.float64) for k in ("steps", "mean", "std"))
        ax_a.plot(x, m, marker="o", color=COLOURS[method],
                  label=f"{method} ({len(c['seeds'])} seeds)")
        ax_a.fill_between(x, m - s, m + s, color=COLOURS[method], alpha=0.2)
    ax_a.set_xlabel("training iteration")
    ax_a.set_ylabel(f"SR (%), {result['split']}")
    ax_a.set_title("(a) SR vs training iterations (100% expert data)", fontsize=9)
    ax_a.legend(fontsize=8)
    for method, rows in result["best"].items():
        x = np.array([r["fraction"] for r in rows.values()]) * 100
        m = np.array([r["mean"] for r in rows.values()])
        s = np.array([r["std"] for r in rows.values()])
        ax_b.plot(x, m, marker="o", color=COLOURS[method], label=method)
        ax_b.fill_between(x, m - s, m + s, color=COLOURS[method], alpha=0.2)
    q = result["phinav_90_vs_baseline_100"]
    if q:
        ax_b.axhline(q["baseline_100_mean"], color=COLOURS["baseline"], linestyle="--",
                     linewidth=0.8, label="baseline best at 100%")
    ax_b.set_xlabel("expert demonstrations used (%)")
    ax_b.set_ylabel("best SR (%)")
    ax_b.set_title("(b) best SR vs the share of expert data", fontsize=9)
    ax_b.legend(fontsize=8)
    for ax in (ax_a, ax_b):
        ax.grid(alpha=0.25, linewidth=0.5)
    fig.suptitle(title or "Sample efficiency", fontsize=10)
    fig.tight_layout()
    _save(fig, out_png)
