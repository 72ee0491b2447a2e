"""A finished run's result files read back as a record (the trainer's evaluation, TIAW, the
alignment statistics, the pairs benchmark, a figure)."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Callable, Sequence

from phinav_jax.evaluation import stats

METRICS = ("tl", "ne", "osr", "sr", "spl")
DTW_METRICS = ("ndtw", "sdtw")  # read where the eval records them (Table 2)
EVAL_SPLITS = ("val_seen", "val_unseen")  # what the Findings read (test: experiments.protocol)


def read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def mean_std(xs: Sequence[float]) -> tuple[float, float]:
    n = len(xs)
    if n == 0:
        return math.nan, math.nan
    m = sum(xs) / n
    return m, math.sqrt(sum((x - m) ** 2 for x in xs) / n)  # ddof 0, as the trainer's


def parse_train(workdir: Path) -> dict | None:
    """`experiments.train`'s eval_<split>.json -> {split: {metric: value}} (fractions, metres);
    nDTW and SDTW too where the aggregate has them; and "records": {split: the per-episode
    scalar records of episodes_<split>.jsonl.gz} where the run wrote them (runs of before it
    did have aggregates only)."""
    out: dict = {}
    records = {}
    for split in EVAL_SPLITS:
        rec = read_json(workdir / f"eval_{split}.json")
        if rec is not None:
            agg = rec["aggregate"]
            out[split] = {k: float(agg[k]) for k in METRICS + DTW_METRICS if k in agg}
            path = stats.records_path(workdir, split)
            if path.exists():
                try:
                    records[split] = stats.read_records(path)
                except stats.StatsError:
                    pass  # a broken file counts as none: the finding says so
    if records:
        out["records"] = records
    return out or None


def parse_tiaw(workdir: Path) -> dict | None:
    """tiaw_analysis's JSON -> {mode: {source: (mean, std) of lambda over the paths}}."""
    rec = read_json(workdir / "tiaw.json")
    if rec is None:
        return None
    return {mode: {src: mean_std(r["lambda"]) for src, r in per.items()}
            for mode, per in rec["per_episode"].items()}


def parse_alignment(workdir: Path) -> dict | None:
    """instruction_alignment's JSON -> {split: {"<speaker>/<mode>/<lexical|structural>_<metric>":
    value (0-100)}, "failures": {"<speaker>/<mode>": count}}."""
    rec = read_json(workdir / "alignment.json")
    if rec is None:
        return None
    cells = {f"{row}/{group}_{k}": float(v) for row, m in rec["metrics"].items()
             for group in ("lexical", "structural") for k, v in m[group].items()}
    return {rec["split"]: cells, "paths": rec["paths"],
            "failures": {row: m["failures"] for row, m in rec["metrics"].items()}}


def parse_pairs(workdir: Path) -> dict | None:
    """benchmark --what=pairs's JSON -> {method: {"tps": ..., "aps": ...}}."""
    rec = read_json(workdir / "benchmarks.json")
    if rec is None:
        return None
    out = {}
    for section in rec.values():
        for row in section.get("rows", []):
            if row.get("stage") == "pairs" and row.get("status") == "ok":
                out[row["policy"]] = {"tps": row["rate_median"], "aps": row["rate_min"]}
    return out or None


def parse_figure(name: str) -> Callable[[Path], dict | None]:
    """experiments.figures's JSON `<name>_*.json` in the run folder -> that JSON and the PNG's
    path."""
    def parse(workdir: Path) -> dict | None:
        found = sorted(workdir.glob(f"{name}_*.json"))
        rec = read_json(found[0]) if found else None
        if rec is None:
            return None
        return rec | {"png_path": str(found[0].with_suffix(".png"))}

    return parse
