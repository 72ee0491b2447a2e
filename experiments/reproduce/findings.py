"""The Findings of RESULTS.md: each claim of the paper against the runs' numbers, mean +- std over
seeds and a paired bootstrap over episodes where the runs recorded them (`evaluation.stats`)."""

from __future__ import annotations

import math
from typing import Sequence

from experiments.reproduce.parsers import mean_std
from phinav_jax.evaluation import stats

RESAMPLES = 10000  # the bootstrap's resamples behind each finding
NO_RECORDS = "inconclusive (no per-episode records)"


def fmt(ms: tuple[float, float], scale: float = 1.0, digits: int = 2) -> str:
    m, s = ms
    if math.isnan(m):
        return "-"
    return f"{scale * m:.{digits}f} ± {scale * s:.{digits}f}"


def seed_stats(records: Sequence[dict | None], split: str, key: str) -> tuple[float, float]:
    vals = [r[split][key] for r in records if r and split in r]
    return mean_std(vals)


def claim(text: str, ours: tuple[float, float], theirs: tuple[float, float], what: str,
          scale: float = 1.0, digits: int = 2) -> str:
    """A finding's line from aggregates only (no per-episode records: BLEU over the paths, TIAW's
    mean and std, a timing): 'not run', or inconclusive, since no test can be made from a
    mean and a spread (issue 42); the numbers are shown."""
    verdict = "not run" if any(math.isnan(x) for x in (*ours, *theirs)) else NO_RECORDS
    return (f"**{verdict}**: {text} ({what} {fmt(ours, scale, digits)} against "
            f"{fmt(theirs, scale, digits)})")


def _episode_records(runs: Sequence[dict | None], split: str) -> list[dict] | None:
    """The per-episode records of the runs (seeds) that evaluated `split`; None where one of
    them has aggregates only."""
    present = [r for r in runs if r and split in r]
    if not present or any(split not in r.get("records", {}) for r in present):
        return None
    return [x for r in present for x in r["records"][split]]


def claim_runs(text: str, ours: Sequence[dict | None], theirs: Sequence[dict | None],
               split: str, key: str, what: str, scale: float = 100.0, digits: int = 2,
               names: tuple[str, str] = ("ours", "theirs"), margin: float = 0.0) -> str:
    """A finding's line from the runs (seeds) of two arms: the paired hierarchical bootstrap
    of the difference of their mean `key` on `split` (`stats.bootstrap_diff`: seeds, houses,
    paths within house; seeds paired by index where both arms have the same seeds), its 95%
    interval deciding held / did not hold / inconclusive. Without per-episode records (runs of
    before they were written) it is inconclusive; with fewer than two seeds on a side too (no
    seed variance)."""
    ms_a, ms_b = seed_stats(ours, split, key), seed_stats(theirs, split, key)
    shown = f"{what} {fmt(ms_a, scale, digits)} against {fmt(ms_b, scale, digits)}"
    n = (sum(1 for r in ours if r and split in r), sum(1 for r in theirs if r and split in r))
    if min(n) == 0:
        return f"**not run**: {text} ({shown})"
    ra, rb = _episode_records(ours, split), _episode_records(theirs, split)
    if ra is None or rb is None:
        return f"**{NO_RECORDS}**: {text} ({shown})"
    higher = key not in stats.LOWER_IS_BETTER
    try:
        a, b = stats.arm_from_records(names[0], ra), stats.arm_from_records(names[1], rb)
        comp = stats.bootstrap_diff(a, b, key, paired_seeds=a.seeds == b.seeds,
                                    resamples=RESAMPLES)
    except stats.StatsError as e:
        return f"**not compared ({e})**: {text} ({shown})"
    verdict = stats.verdict(comp, higher, margin)
    if min(n) < 2 and verdict in ("held", "did not hold"):
        verdict = f"inconclusive ({min(n)} seed(s) on a side: no seed variance)"
    scale_diff = 1.0 if key in ("tl", "ne") else 100.0
    return (f"**{verdict}**: {text} ({shown}; difference "
            f"{stats.format_comparison(comp, scale_diff, digits)})")
