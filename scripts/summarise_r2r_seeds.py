"""The r2r comparison CMA-DAgger vs CMA-DAgger + Phi-Nav over three seeds (docs/results.md).

Reads the run directories of seeds 1 and 2 (`runs/gpu/...`, from `scripts/gpu_run.sh`), adds
seed 0 of each method (the figures docs/results.md gives for it: those run directories were not
kept in this checkout, so seed 0 enters at the two decimals printed there), and

  * writes docs/results/r2r_cma_dagger/summary.json: per method and split, every seed's TL, NE,
    OSR, SR, SPL, nDTW, SDTW and their mean and std over the seeds (population std, numpy's
    default ddof=0), the difference of the means, whether the mean +- std intervals overlap, a
    Welch t-test per metric, the commits, device and wall times, and Phi-Nav's hindsight stats;
  * copies each run's config.json, run.json and metrics.jsonl next to it (one folder per run);
  * prints the markdown tables of docs/results.md.

    python scripts/summarise_r2r_seeds.py [--runs=runs/gpu] [--out=docs/results/r2r_cma_dagger]

Before anything is written, each seed's aggregate is checked against the mean over its
episodes in the eval file, and the NE of every episode against the geodesic sentinel.
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

import numpy as np
from scipy import stats

from phinav_jax.data.r2r_format import write_report

METRICS = ("tl", "ne", "osr", "sr", "spl", "ndtw", "sdtw")
HEAD = ("TL", "NE↓", "OSR↑", "SR↑", "SPL↑", "nDTW↑", "SDTW↑")
PERCENT = {"osr", "sr", "spl", "ndtw", "sdtw"}  # fractions in the eval files; shown x100
SPLITS = ("val_seen", "val_unseen")
UNREACHABLE = 1e4  # sim.geodesic.UNREACHABLE

# Seed 0 of both methods, as docs/results.md prints them (percent; TL and NE in metres).
SEED0 = {
    "cma_dagger": {
        "val_seen": {"tl": 10.41, "ne": 21.22, "osr": 36.12, "sr": 14.65, "spl": 13.22,
                     "ndtw": 41.02, "sdtw": 11.96},
        "val_unseen": {"tl": 10.07, "ne": 8.73, "osr": 31.05, "sr": 14.52, "spl": 12.99,
                       "ndtw": 37.51, "sdtw": 11.72},
    },
    "cma_dagger_phinav": {
        "val_seen": {"tl": 11.03, "ne": 8.13, "osr": 39.72, "sr": 17.74, "spl": 15.62,
                     "ndtw": 41.79, "sdtw": 14.21},
        "val_unseen": {"tl": 10.81, "ne": 8.12, "osr": 39.31, "sr": 17.29, "spl": 15.49,
                       "ndtw": 40.44, "sdtw": 13.99},
    },
}
SEED0_RUN = {
    "cma_dagger": {
        "commit": "before b990e70 (the commit that recorded its figures; before the geodesic "
                  "lookup fallback and geodesic.fill_pockets)",
        "train_wall_s": 159.0, "updates": 378, "gpu_shared": False,
        "val_seen_ne_median": 7.98,
        "note": "val_seen NE 21.22 includes one episode (619) scored at the geodesic sentinel "
                "(10,000 m); median NE 7.98, mean without it 8.38. Run directory not kept here.",
    },
    "cma_dagger_phinav": {
        "commit": "18e0042 (run.json records e94ae82: the device's copy carried a stale .git)",
        "train_wall_s": 349.0, "updates": 752, "gpu_shared": False,
        "val_seen_ne_median": 7.86,
        "note": "mean lambda 0.49 in every iteration, no speaker failure. Run directory not "
                "kept here.",
    },
}
# The run directories of seeds 1 and 2 under --runs, and how each ran.
RUNS = {
    "cma_dagger": [{
        "dir": "r2r_cma_dagger_seeds", "gpu_shared": True, "measured": "2026-12-14",
        "command": "PARTS=seeds DAGGER_LIMIT=575 PHINAV_LIMIT=575 bash scripts/gpu_run.sh "
                   "(seeds 1 and 2 vmapped in one program)",
        "note": "a two-seed Phi-Nav program ran beside it on the same GPU (it did not finish "
                "within the call and was lost): its wall time is not comparable to seed 0's",
    }],
    "cma_dagger_phinav": [{
        "dir": f"r2r_cma_dagger_phinav_seed{s}", "gpu_shared": False, "measured": "2026-12-14",
        "command": f'PARTS=phinav PHINAV_EXTRA="--config.seed={s}" bash scripts/gpu_run.sh',
        "note": "alone on the GPU",
    } for s in (1, 2)],
}
LABEL = {"cma_dagger": "CMA-DAgger", "cma_dagger_phinav": "CMA-DAgger + Φ-Nav"}


def shown(metric: str, value: float) -> float:
    return float(value) * (100.0 if metric in PERCENT else 1.0)


def load_run(path: Path) -> list[dict]:
    """One record per seed of a run directory: metrics (shown units), NE median, run facts."""
    run = json.loads((path / "run.json").read_text())
    config = json.loads((path / "config.json").read_text())
    metrics_log = [json.loads(line) for line in (path / "metrics.jsonl").read_text().splitlines()]
    seeds = run["seeds"]
    per_seed = [{"seed": s, "commit": run["commit"], "device": run["device"],
                 "train_wall_s": run["train_wall_s"], "updates": run["updates"],
                 "seeds_in_program": seeds, "config_seed": config["seed"],
                 "num_seeds": config["num_seeds"], "splits": {}} for s in seeds]
    for split in SPLITS:
        ev = json.loads((path / f"eval_{split}.json").read_text())
        assert ev["seeds"] == seeds, (path, split, ev["seeds"], seeds)
        episodes = ev.get("seed_episodes") or [ev["episodes"]]
        for k, rec in enumerate(per_seed):
            agg, eps = ev["seed_aggregates"][k], episodes[k]
            for m in METRICS:  # the aggregate is the plain mean over the split's episodes
                assert abs(np.mean([e[m] for e in eps]) - agg[m]) < 1e-6, (path, split, k, m)
            ne = np.array([e["ne"] for e in eps])
            rec["splits"][split] = {
                "metrics": {m: shown(m, agg[m]) for m in METRICS},
                "episodes": len(eps),
                "ne_median": float(np.median(ne)),
                "ne_max": float(ne.max()),
                "sentinel_episodes": int((ne >= UNREACHABLE * 0.5).sum()),
            }
    hind = [r for r in metrics_log if "lambda_mean" in r]
    if hind:
        for rec in per_seed:
            rec["hindsight"] = {
                "lambda_mean_per_iteration": [r["lambda_mean"] for r in hind],
                "pairs_per_iteration": [r["hindsight_pairs"] for r in hind],
                "kept_per_iteration": [r["hindsight_kept"] for r in hind],
                "speaker_failures": sum(r["speaker_failures"] for r in hind),
                "truncated": sum(r["hindsight_truncated"] for r in hind),
            }
    return per_seed


def seed0_record(method: str) -> dict:
    facts = SEED0_RUN[method]
    rec = {"seed": 0, "commit": facts["commit"], "device": "NVIDIA H100 80GB HBM3",
           "train_wall_s": facts["train_wall_s"], "updates": facts["updates"],
           "seeds_in_program": [0], "gpu_shared": facts["gpu_shared"], "note": facts["note"],
           "source": "docs/results.md (two decimals)", "splits": {}}
    for split in SPLITS:
        rec["splits"][split] = {"metrics": dict(SEED0[method][split])}
    rec["splits"]["val_seen"]["ne_median"] = facts["val_seen_ne_median"]
    return rec


def summarise(runs: Path) -> dict:
    out = {"metrics": list(METRICS), "units": "TL, NE in metres; the others in percent",
           "std": "population std over the seeds (numpy ddof=0)", "methods": {}}
    for method, dirs in RUNS.items():
        seeds = [seed0_record(method)]
        for d in dirs:
            for rec in load_run(runs / d["dir"]):
                rec.update(gpu_shared=d["gpu_shared"], command=d["command"], note=d["note"],
                           measured=d["measured"], run_dir=f"runs/gpu/{d['dir']}",
                           copied_to=d["dir"])
                seeds.append(rec)
        assert [r["seed"] for r in seeds] == [0, 1, 2], [r["seed"] for r in seeds]
        splits = {}
        for split in SPLITS:
            table = {m: [r["splits"][split]["metrics"][m] for r in seeds] for m in METRICS}
            splits[split] = {
                "per_seed": {str(r["seed"]): r["splits"][split]["metrics"] for r in seeds},
                "mean": {m: float(np.mean(v)) for m, v in table.items()},
                "std": {m: float(np.std(v)) for m, v in table.items()},
            }
        out["methods"][method] = {"label": LABEL[method], "seeds": seeds, "splits": splits}
    base, phi = out["methods"]["cma_dagger"], out["methods"]["cma_dagger_phinav"]
    out["comparison"] = {}
    for split in SPLITS:
        cmp = {}
        for m in METRICS:
            b = [base["splits"][split]["per_seed"][s][m] for s in "012"]
            p = [phi["splits"][split]["per_seed"][s][m] for s in "012"]
            bm, bs, pm, ps = np.mean(b), np.std(b), np.mean(p), np.std(p)
            bs1, ps1 = np.std(b, ddof=1), np.std(p, ddof=1)
            t = stats.ttest_ind(p, b, equal_var=False)
            cmp[m] = {"phinav_minus_baseline": float(pm - bm),
                      "intervals_overlap": bool(pm - ps <= bm + bs and bm - bs <= pm + ps),
                      # the same with the sample std (ddof=1), for comparison
                      "intervals_overlap_ddof1": bool(pm - ps1 <= bm + bs1
                                                      and bm - bs1 <= pm + ps1),
                      "welch_df": float(t.df),
                      "welch_t": float(t.statistic), "welch_p_two_sided": float(t.pvalue),
                      # NE: lower is better; TL has no better direction
                      "phinav_seeds_better_than_every_baseline_seed": (
                          None if m == "tl" else int(sum(x < min(b) for x in p)) if m == "ne"
                          else int(sum(x > max(b) for x in p)))}
        out["comparison"][split] = cmp
    out["comparison"]["test"] = ("scipy.stats.ttest_ind(phinav, baseline, equal_var=False) on 3 "
                                 "vs 3 seeds: a weak test")
    return out


def fmt_row(label: str, values: dict, width: int) -> str:
    return f"{label:<{width}}" + "".join(f"{values[m]:8.2f}" for m in METRICS)


def tables(s: dict) -> str:
    """The two tables of docs/results.md (the baseline's seeds; Phi-Nav's seeds against the
    baseline's mean), then the per-metric comparison."""
    width, lines = 27, []
    base = s["methods"]["cma_dagger"]
    for method in ("cma_dagger", "cma_dagger_phinav"):
        meth = s["methods"][method]
        short = "CMA-DAgger" if method == "cma_dagger" else "Φ-Nav"
        lines.append("```")
        for split in SPLITS:
            lines.append(f"{split:<{width}}" + "".join(f"{h:>8}" for h in HEAD))
            for seed, vals in meth["splits"][split]["per_seed"].items():
                lines.append(fmt_row(f"{short} seed {seed}", vals, width))
            lines.append(fmt_row(f"{short} mean", meth["splits"][split]["mean"], width))
            lines.append(fmt_row(f"{short} std", meth["splits"][split]["std"], width))
            if method == "cma_dagger_phinav":
                lines.append(fmt_row("CMA-DAgger mean", base["splits"][split]["mean"], width))
                lines.append(fmt_row("CMA-DAgger std", base["splits"][split]["std"], width))
                diff = {m: v["phinav_minus_baseline"] for m, v in s["comparison"][split].items()}
                lines.append(fmt_row("Φ-Nav - CMA-DAgger", diff, width))
        lines.append("```")
        lines.append("")
    lines.append("| split | metric | Φ-Nav - CMA-DAgger (means) | mean ± std intervals overlap "
                 "| Φ-Nav seeds better than every baseline seed | Welch t | two-sided p |")
    lines.append("| --- | --- | --- | --- | --- | --- | --- |")
    for split in SPLITS:
        for m, h in zip(METRICS, HEAD):
            c = s["comparison"][split][m]
            n = c["phinav_seeds_better_than_every_baseline_seed"]
            better = "-" if n is None else f"{n} of 3"
            lines.append(f"| {split} | {h.rstrip('↑↓')} | {c['phinav_minus_baseline']:+.2f} | "
                         f"{'yes' if c['intervals_overlap'] else 'no'} | "
                         f"{better} | "
                         f"{c['welch_t']:.2f} | {c['welch_p_two_sided']:.3f} |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--runs", default="runs/gpu")
    parser.add_argument("--out", default="docs/results/r2r_cma_dagger")
    args = parser.parse_args()
    runs, out = Path(args.runs), Path(args.out)
    summary = summarise(runs)
    out.mkdir(parents=True, exist_ok=True)
    write_report(out / "summary.json", summary, ensure_ascii=False)
    for dirs in RUNS.values():
        for d in dirs:
            (out / d["dir"]).mkdir(exist_ok=True)
            for name in ("config.json", "run.json", "metrics.jsonl"):
                shutil.copyfile(runs / d["dir"] / name, out / d["dir"] / name)
    print(tables(summary))
    for method, meth in summary["methods"].items():
        for r in meth["seeds"]:
            seen = r["splits"]["val_seen"]
            print(f"{method} seed {r['seed']}: {r['commit']}, {r['train_wall_s']:.1f} s, "
                  f"{r['updates']} updates, val_seen NE median {seen.get('ne_median', 'n/a')}"
                  + (f", sentinel episodes {seen['sentinel_episodes']}/"
                     f"{r['splits']['val_unseen']['sentinel_episodes']}"
                     if "sentinel_episodes" in seen else "")
                  + (f", lambda {r['hindsight']['lambda_mean_per_iteration']}, failures "
                     f"{r['hindsight']['speaker_failures']}, pairs "
                     f"{r['hindsight']['pairs_per_iteration']}" if "hindsight" in r else ""))


if __name__ == "__main__":
    main()
