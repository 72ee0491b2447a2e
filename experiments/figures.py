"""Draws paper figures from finished training runs (no training): Appendix B's TIAW distribution
and Figure 3's qualitative trajectory-instruction alignment, from each run's hindsight.jsonl, and
Sec. 4.4's sample efficiency from the runs' curve.jsonl (trained with --config.eval.every=N).

  python -m experiments.figures --what=tiaw_distribution \
      --runs=runs/gpu/r2r_cma_dagger_phinav_seed1,runs/gpu/r2r_cma_dagger_phinav_seed2 \
      --out_dir=docs/results/figures [--bins=500] [--tag=r2r]
  python -m experiments.figures --what=qualitative --runs=runs/gpu/r2r_cma_dagger_phinav_seed1 \
      --data_dir=data/r2r --out_dir=docs/results/figures [--episodes=6631,9522,7777]
  python -m experiments.figures --what=sample_efficiency --runs=W_base,W_phinav,W_phinav_f0.9 \
      --out_dir=docs/results/figures --tag=small

Writes <out_dir>/<figure>_<tag>.png|.json for each figure;
<tag> defaults to the name of the runs' dataset folder (config.json's data_dir).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from absl import app, flags

from phinav_jax.data.r2r_format import DatasetError
from phinav_jax.evaluation import figures

WHAT = ("tiaw_distribution", "qualitative", "sample_efficiency")


def define_flags() -> None:
    """The flags, defined only when this runs as a script: the tests import it beside
    other scripts that define flags of the same names (data_dir, out_dir, ...)."""
    global _WHAT, _RUNS, _DATA, _OUT, _BINS, _EPISODES, _TAG
    _WHAT = flags.DEFINE_list("what", ["tiaw_distribution"], f"Figures to draw, of {WHAT}.")
    _RUNS = flags.DEFINE_list("runs", None, "Run folders (or hindsight.jsonl files).")
    _DATA = flags.DEFINE_string("data_dir", None, "The runs' dataset (qualitative; default: the "
                                "run's config.json data_dir).")
    _OUT = flags.DEFINE_string("out_dir", "docs/results/figures", "Folder to write the figures.")
    _BINS = flags.DEFINE_integer("bins", figures.DEFAULT_BINS, "Histogram bins (paper: 500).")
    _EPISODES = flags.DEFINE_list("episodes", None, "Train episode indices for the qualitative "
                                  "figure (default: the lowest, median and highest TIAW).")
    _TAG = flags.DEFINE_string("tag", None, "Suffix of the file names (default: the dataset name).")


def _config_data_dir(run: str) -> str | None:
    cfg = Path(figures.hindsight_path(run)).parent / "config.json"
    if not cfg.is_file():
        return None
    try:
        return json.loads(cfg.read_text()).get("data_dir")
    except (json.JSONDecodeError, AttributeError):
        return None


def default_tag(runs: list[str]) -> str:
    """The shared dataset folder name of `runs` (from config.json), else the first run's name."""
    names = {Path(d).name for d in (_config_data_dir(r) for r in runs) if d}
    if len(names) == 1:
        return names.pop()
    return Path(figures.hindsight_path(runs[0])).parent.name


def parse_episodes(values: list[str] | None) -> list[int] | None:
    if not values:
        return None
    out = []
    for v in values:
        try:
            out.append(int(v))
        except ValueError:
            raise figures.FigureError(f"--episodes: {v!r} is not an integer episode index")
    return out


def make_figures(what: list[str], runs: list[str], out_dir: str, data_dir: str | None = None,
                 bins: int = figures.DEFAULT_BINS, episodes: list[int] | None = None,
                 tag: str | None = None) -> dict[str, dict]:
    """Draws each figure of `what`; returns {name: the JSON written}.

    Raises:
      FigureError: an unknown figure, no runs, a bad hindsight.jsonl or dataset."""
    unknown = [w for w in what if w not in WHAT]
    if unknown:
        raise figures.FigureError(f"unknown --what {', '.join(map(repr, unknown))}; expected "
                                  f"some of {', '.join(WHAT)}")
    if not what:
        raise figures.FigureError(f"--what is empty; expected some of {', '.join(WHAT)}")
    if not runs:
        raise figures.FigureError("no runs given (flag --runs)")
    tag = tag or default_tag(runs)
    out = Path(out_dir)
    results = {}
    if "sample_efficiency" in what:
        from phinav_jax.evaluation.sample_efficiency import sample_efficiency

        results["sample_efficiency"] = sample_efficiency(runs, out / f"sample_efficiency_{tag}.png")
    if "tiaw_distribution" in what:
        results["tiaw_distribution"] = figures.tiaw_distribution(
            runs, out / f"tiaw_distribution_{tag}.png", bins=bins)
    if "qualitative" in what:
        if len(runs) != 1:
            raise figures.FigureError(f"the qualitative figure takes one run, got {len(runs)} "
                                      "(flag --runs)")
        data = data_dir or _config_data_dir(runs[0])
        if not data:
            raise figures.FigureError("the qualitative figure needs --data_dir (the run's "
                                      "config.json names none)")
        if not Path(data).is_dir():
            raise figures.FigureError(f"{data}: dataset folder not found (flag --data_dir)")
        from phinav_jax.data.dataset import load_split

        split = load_split(data, "train")
        results["qualitative"] = figures.qualitative(runs[0], split,
                                                     out / f"qualitative_{tag}.png", episodes)
    return results


def _report(name: str, result: dict) -> None:
    print(f"wrote {name}: {result['png']} (+ .json)")
    if name == "sample_efficiency":
        for method, c in result["curves"].items():
            print(f"  (a) {method}: SR " + ", ".join(
                f"{t}: {m:.1f} ± {s:.1f}" for t, m, s in zip(c["steps"], c["mean"], c["std"])))
        for method, rows in result["best"].items():
            print(f"  (b) {method}: best SR " + ", ".join(
                f"{k}: {r['mean']:.1f} ± {r['std']:.1f}" for k, r in rows.items()))
        q = result["phinav_90_vs_baseline_100"]
        if q:
            print(f"  Phi-Nav at 90% {'reaches' if q['reaches'] else 'does not reach'} the "
                  f"baseline's best at 100% ({q['phinav_90_mean']:.1f} vs "
                  f"{q['baseline_100_mean']:.1f})")
    elif name == "tiaw_distribution":
        for s in result["series"] + [{"label": "pooled", **result["pooled"]}]:
            st, c = s["stats"], s["counts"]
            print(f"  {s['label']:>10}: n={st['count']} mean={st['mean']:.4f} std={st['std']:.4f}"
                  f" min={st['min']:.4f} max={st['max']:.4f}  lambda=0: {c['lambda_zero']}, "
                  f"left out: {c['records'] - c['used']}")
    else:
        for p in result["panels"]:
            print(f"  ({p['label']}) episode_index {p['episode_index']} (id {p['episode_id']}): "
                  f"TIAW {p['tiaw']:.3f}, {len(p['landmark_spans'])} landmark spans")


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {argv[1:]}")
    try:
        results = make_figures(_WHAT.value, _RUNS.value or [], _OUT.value, _DATA.value,
                               _BINS.value, parse_episodes(_EPISODES.value), _TAG.value)
    except DatasetError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(1)
    for name, result in results.items():
        _report(name, result)


if __name__ == "__main__":
    define_flags()
    app.run(main)
