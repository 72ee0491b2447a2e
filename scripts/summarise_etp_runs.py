"""The panoramic topological agent (ETP-SS) with and without Phi-Nav over K vmapped seeds, against
CMA-DAgger's seeds (docs/results.md).

Reads two `experiments.train` run directories (the baseline and the Phi-Nav run, each with
`--config.num_seeds=K`: `eval_<split>.json` holds every seed's aggregate), checks each seed's
aggregate against the mean over its episodes, and

  * writes OUT/summary.json: per method and split every seed's metrics (percent; TL and NE in
    metres), their mean and population std (ddof 0, as the trainer's), the updates made and
    whether `trainer.time_budget_s` stopped the run, the forced STOPs, and Welch t-tests of
    ETP-SS vs CMA-DAgger and ETP-SS + Phi-Nav vs ETP-SS per metric;
  * copies each run's config.json, run.json, metrics.jsonl and the eval aggregates (without the
    per-episode records) to OUT/<run folder name>/;
  * prints the markdown tables.

    python scripts/summarise_etp_runs.py --baseline=runs/gpu/r2r_etp_ss \
        --phinav=runs/gpu/r2r_etp_ss_phinav --cma=docs/results/r2r_cma_dagger/summary.json \
        --out=docs/results/r2r_etp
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
PERCENT = {"osr", "sr", "spl", "ndtw", "sdtw"}


def scaled(agg: dict) -> dict:
    return {k: float(agg[k]) * (100.0 if k in PERCENT else 1.0) for k in METRICS}


def read_run(workdir: Path, split: str) -> dict:
    path = workdir / f"eval_{split}.json"
    try:
        ev = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise SystemExit(f"{path}: cannot read the evaluation ({e})")
    eps = ev.get("seed_episodes", [ev["episodes"]])
    for k, (agg, per) in enumerate(zip(ev["seed_aggregates"], eps)):
        mean_sr = float(np.mean([e["sr"] for e in per]))
        if abs(mean_sr - agg["sr"]) > 1e-6:
            raise SystemExit(f"{path}: seed_aggregates[{k}].sr={agg['sr']} but its episodes' "
                             f"mean success is {mean_sr}")
    run = json.loads((workdir / "run.json").read_text())
    return {"seeds": ev["seeds"], "per_seed": [scaled(a) for a in ev["seed_aggregates"]],
            "episodes": len(eps[0]), "forced_stop_rate": ev.get("forced_stop_rate"),
            "run": run}


def mean_std(rows: list[dict]) -> tuple[dict, dict]:
    return ({k: float(np.mean([r[k] for r in rows])) for k in METRICS},
            {k: float(np.std([r[k] for r in rows])) for k in METRICS})


def welch(a: list[dict], b: list[dict]) -> dict:
    out = {}
    for k in METRICS:
        x, y = [r[k] for r in a], [r[k] for r in b]
        t, p = stats.ttest_ind(x, y, equal_var=False)
        out[k] = {"diff": float(np.mean(x) - np.mean(y)), "t": float(t), "p": float(p)}
    return out


def cma_seeds(path: Path, split: str) -> list[dict]:
    d = json.loads(path.read_text())["methods"]["cma_dagger"]
    return [s["splits"][split]["metrics"] for s in d["seeds"]]


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--baseline", required=True, type=Path)
    ap.add_argument("--phinav", required=True, type=Path)
    ap.add_argument("--cma", type=Path, default=Path("docs/results/r2r_cma_dagger/summary.json"))
    ap.add_argument("--splits", default="val_unseen")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    summary = {"metrics": METRICS, "units": "percent; TL and NE in metres",
               "std": "population (ddof 0)", "splits": {}}
    for split in args.splits.split(","):
        base, phi = read_run(args.baseline, split), read_run(args.phinav, split)
        cma = cma_seeds(args.cma, split) if args.cma.exists() else None
        rows = {"CMA-DAgger": cma, "ETP-SS": base["per_seed"],
                "ETP-SS + Φ-Nav": phi["per_seed"]}
        block = {"methods": {}, "comparison": {
            "etp_ss_vs_cma_dagger": welch(base["per_seed"], cma) if cma else None,
            "phinav_vs_etp_ss": welch(phi["per_seed"], base["per_seed"])}}
        print(f"\n{split}\n\n| method | " + " | ".join(HEAD) + " |")
        print("|---" * (len(HEAD) + 1) + "|")
        for name, per in rows.items():
            if per is None:
                continue
            m, s = mean_std(per)
            print(f"| {name} ({len(per)} seeds) | "
                  + " | ".join(f"{m[k]:.2f} ± {s[k]:.2f}" for k in METRICS) + " |")
            block["methods"][name] = {"per_seed": per, "mean": m, "std": s}
        for name, rec in (("ETP-SS", base), ("ETP-SS + Φ-Nav", phi)):
            r = rec["run"]
            block["methods"][name].update(
                seeds=rec["seeds"], episodes=rec["episodes"],
                forced_stop_rate=rec["forced_stop_rate"], updates=r.get("updates"),
                stopped_by_time_budget=r.get("stopped_by_time_budget"),
                train_wall_s=r.get("train_wall_s"), device=r.get("device"),
                commit=r.get("commit"))
            print(f"\n{name}: {r.get('updates')} updates"
                  + (" (stopped by trainer.time_budget_s)" if r.get("stopped_by_time_budget")
                     else "")
                  + f", {r.get('train_wall_s', 0):.0f} s on {r.get('device')}, forced STOPs "
                  + ", ".join(f"{100 * f:.1f}%" for f in rec["forced_stop_rate"] or []))
        for key, comp in block["comparison"].items():
            if comp:
                print(f"{key}: " + ", ".join(f"{k} {v['diff']:+.2f} (p={v['p']:.3f})"
                                              for k, v in comp.items() if k in ("sr", "spl")))
        summary["splits"][split] = block
    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
        write_report(args.out / "summary.json", summary, sort_keys=True)
        for wd in (args.baseline, args.phinav):
            dest = args.out / wd.name
            dest.mkdir(exist_ok=True)
            for name in ("config.json", "run.json", "metrics.jsonl"):
                if (wd / name).exists():
                    shutil.copy(wd / name, dest / name)
            for split in args.splits.split(","):
                ev = json.loads((wd / f"eval_{split}.json").read_text())
                ev.pop("episodes", None)
                ev.pop("seed_episodes", None)
                write_report(dest / f"eval_{split}_summary.json", ev, sort_keys=True)
        print(f"\nwrote {args.out}/summary.json and the run records")


if __name__ == "__main__":
    main()
