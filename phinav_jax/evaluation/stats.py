"""The statistics of a controlled comparison of two arms (issue 42): per-episode records, a paired
hierarchical bootstrap of the difference of the arms' mean metric, Holm-Bonferroni across the
primary claims, and the verdict.

The unit of variation is twofold: training seeds (an arm is trained K times) and evaluation
episodes, which are clustered (R2R-CE gives three instructions per path, `trajectory_id`, and many
paths per house, `scene_id`). One bootstrap resample

1. draws K seed indices with replacement (the same indices for both arms when the protocol pairs
   seeds, e.g. arms sharing a data order per seed; else independently per arm),
2. draws houses with replacement, then within each drawn house as many paths as it has, with
   replacement (a two-stage cluster bootstrap, Davison & Hinkley 1997, Sec. 3.8; Field & Welsh
   2007), every episode of a drawn path kept,
3. weights the episodes of both arms with the same draw (the arms are paired on episodes: both
   are evaluated on the same split),

and computes mean_A - mean_B, the mean over the drawn seeds of each seed's weighted episode
mean.

Seeds and episodes are crossed (every seed runs every episode), and resampling both factors
counts their interaction (seed x episode noise: most of a success's variance) three times
instead of once (McCullagh 2000, "Resampling and exchangeable arrays"; Owen 2007, "The pigeonhole
bootstrap"), so the plain two-factor bootstrap is conservative. With V the two-factor bootstrap
variance, V_S that of seeds alone and V_E that of episodes alone (V ~ A + B + 3I, V_S ~ A + I,
V_E ~ B + I), the variance A + B + I of the estimate is 2 (V_S + V_E) - V, bounded below by
max(V_S, V_E); V_S and V_E are first scaled by n / (n - 1) of their n units (seeds, houses),
the bootstrap's small-sample shortfall. The two-factor draws are rescaled about the estimate
to that variance (`Comparison.shrink`, mostly below 1). The 95% interval is the percentile interval of the shrunk draws; the
p-value is their two-sided tail probability of 0, 2 min(P*(d <= 0), P*(d >= 0)), with the +1
correction of Davison & Hinkley (Eq. 4.11) so that it is never 0.

Verdict (`verdict`): held when the interval lies above 0 (above -margin for a non-inferiority
claim) and, for a primary claim, the Holm-adjusted p-value is below alpha; did not hold when it
lies below; inconclusive when it spans 0.
"""

from __future__ import annotations

import dataclasses
import gzip
import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from phinav_jax.data.r2r_format import atomic_write_bytes

# The scalar fields of a per-episode record (`episodes_<split>.jsonl.gz`), besides `seed`.
RECORD_FIELDS = ("episode_id", "trajectory_id", "scene_id", "success", "spl", "ne", "ndtw",
                 "sdtw", "tl", "steps", "stop_called")
# metric name (metrics.METRIC_KEYS) -> the record's field
RECORD_METRIC = {"sr": "success", "spl": "spl", "ne": "ne", "ndtw": "ndtw", "sdtw": "sdtw",
                 "tl": "tl"}
LOWER_IS_BETTER = frozenset({"ne"})


class StatsError(ValueError):
    """Bad input to the statistics: an empty or mismatched episode set, too few seeds."""


def records_path(workdir: str | os.PathLike, split: str) -> Path:
    """Where the per-episode scalar records of `split` lie, beside `eval_<split>.json`."""
    return Path(workdir) / f"episodes_{split}.jsonl.gz"


def episode_scalars(episodes: Sequence[Mapping], run: Mapping[str, np.ndarray],
                    per: Mapping[str, np.ndarray], seed: int) -> list[dict]:
    """The scalar record of every episode of one seed's evaluation.

    Args:
        episodes: The split's episodes (R2R-CE dicts with episode_id, trajectory_id, scene_id).
        run: The raw rollout: `path_len` [E] int, `stop_called` [E] bool.
        per: Per-episode metrics, each [E] (`metrics.episode_metrics`'s keys).
        seed: The training seed.

    Returns:
        One dict per episode: `seed` and `RECORD_FIELDS`; `steps` is the number of positions
        the agent recorded after its start (one per action, STOP included).
    """
    out = []
    for i, ep in enumerate(episodes):
        out.append({
            "seed": int(seed), "episode_id": ep["episode_id"],
            "trajectory_id": ep["trajectory_id"], "scene_id": ep["scene_id"],
            "success": int(round(float(per["sr"][i]))), "spl": round(float(per["spl"][i]), 5),
            "ne": round(float(per["ne"][i]), 4), "ndtw": round(float(per["ndtw"][i]), 5),
            "sdtw": round(float(per["sdtw"][i]), 5), "tl": round(float(per["tl"][i]), 4),
            "steps": int(run["path_len"][i]) - 1, "stop_called": bool(run["stop_called"][i]),
        })
    return out


def write_records(path: str | os.PathLike, records: Sequence[Mapping]) -> None:
    """Writes records as gzip'd JSON lines (sorted keys, mtime 0: same records, same bytes)."""
    text = "".join(json.dumps(r, sort_keys=True, separators=(",", ":")) + "\n" for r in records)
    atomic_write_bytes(path, gzip.compress(text.encode(), compresslevel=9, mtime=0))


def read_records(path: str | os.PathLike) -> list[dict]:
    """The records of a `write_records` file; a missing or broken file is a `StatsError`."""
    path = Path(path)
    if not path.exists():
        raise StatsError(f"{path}: no per-episode records (evaluate the run again to write them)")
    try:
        lines = gzip.decompress(path.read_bytes()).decode().splitlines()
        return [json.loads(line) for line in lines if line.strip()]
    except (OSError, EOFError, ValueError) as e:
        raise StatsError(f"{path}: not a complete gzip'd JSON-lines file ({e})") from e


@dataclasses.dataclass(frozen=True)
class Arm:
    """One arm's per-episode values: every seed evaluated on the same episodes.

    Attributes:
        name: The arm's name (errors name it).
        seeds: The training seeds, [K].
        episode_ids: [E] int, ascending.
        trajectory_ids: [E] int, the path of each episode.
        scene_ids: [E] str, the house of each episode.
        values: metric name -> [K, E] float64.
    """

    name: str
    seeds: tuple[int, ...]
    episode_ids: np.ndarray
    trajectory_ids: np.ndarray
    scene_ids: np.ndarray
    values: dict[str, np.ndarray]


def arm_from_records(name: str, records: Sequence[Mapping]) -> Arm:
    """An `Arm` from scalar records of one or more seeds (`episode_scalars`'s, any order).

    Args:
        name: The arm's name.
        records: Dicts with `seed` and `RECORD_FIELDS`.

    Returns:
        The arm, episodes sorted by id.

    Raises:
        StatsError: No records, a missing field, or seeds evaluated on different episodes.
    """
    if not records:
        raise StatsError(f"arm {name!r}: no per-episode records")
    by_seed: dict[int, dict] = {}
    for r in records:
        missing = [k for k in ("seed", *RECORD_FIELDS) if k not in r]
        if missing:
            raise StatsError(f"arm {name!r}: a record lacks field(s) {', '.join(missing)}")
        seen = by_seed.setdefault(int(r["seed"]), {})
        if r["episode_id"] in seen:
            raise StatsError(f"arm {name!r}: seed {r['seed']} has episode {r['episode_id']} "
                             "twice (records of two evaluations mixed)")
        seen[r["episode_id"]] = r
    seeds = tuple(sorted(by_seed))
    ids = sorted(by_seed[seeds[0]])
    for s in seeds[1:]:
        if sorted(by_seed[s]) != ids:
            raise StatsError(f"arm {name!r}: seed {s} was evaluated on other episodes than seed "
                             f"{seeds[0]} ({len(by_seed[s])} against {len(ids)})")
    first = [by_seed[seeds[0]][i] for i in ids]
    values = {m: np.array([[float(by_seed[s][i][f]) for i in ids] for s in seeds])  # [K, E]
              for m, f in RECORD_METRIC.items()}
    return Arm(name, seeds, np.array(ids), np.array([r["trajectory_id"] for r in first]),
               np.array([str(r["scene_id"]) for r in first]), values)


@dataclasses.dataclass(frozen=True)
class Comparison:
    """The bootstrap of mean_A - mean_B of one metric.

    Attributes:
        metric: The metric's name.
        diff: The observed difference (all seeds, all episodes).
        ci_low, ci_high: The percentile interval at `level`.
        p_value: The two-sided bootstrap tail probability of 0.
        level: The interval's coverage (0.95).
        resamples: The number of bootstrap resamples.
        seeds: (K_A, K_B).
        episodes, paths, houses: The size of the shared episode set.
        paired_seeds: Whether seeds were resampled with shared indices.
        shrink: The factor the two-factor draws were rescaled by (1: none; see the module doc).
    """

    metric: str
    diff: float
    ci_low: float
    ci_high: float
    p_value: float
    level: float
    resamples: int
    seeds: tuple[int, int]
    episodes: int
    paths: int
    houses: int
    paired_seeds: bool
    shrink: float = 1.0

    def to_json(self) -> dict:
        return dataclasses.asdict(self)


def _check_pair(a: Arm, b: Arm, metric: str, paired_seeds: bool) -> None:
    for arm in (a, b):
        if metric not in arm.values:
            raise StatsError(f"arm {arm.name!r}: no metric {metric!r}; "
                             f"expected one of {sorted(arm.values)}")
        if arm.values[metric].size == 0:
            raise StatsError(f"arm {arm.name!r}: an empty episode set")
    if not np.array_equal(a.episode_ids, b.episode_ids):
        raise StatsError(f"arm {b.name!r}: evaluated on other episodes than arm {a.name!r} "
                         f"({len(b.episode_ids)} against {len(a.episode_ids)}); evaluate both "
                         "on the same split")
    if (not np.array_equal(a.trajectory_ids, b.trajectory_ids)
            or not np.array_equal(a.scene_ids, b.scene_ids)):
        raise StatsError(f"arm {b.name!r}: the same episode ids as arm {a.name!r} but other "
                         "paths or houses: two different datasets")
    if paired_seeds and len(a.seeds) != len(b.seeds):
        raise StatsError(f"arm {b.name!r}: {len(b.seeds)} seeds against arm {a.name!r}'s "
                         f"{len(a.seeds)}; seeds paired by index need as many on each side")


def cluster_weights(scene_ids: np.ndarray, trajectory_ids: np.ndarray, resamples: int,
                    rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Two-stage cluster bootstrap weights: houses with replacement, then paths within each.

    Args:
        scene_ids: [E] the house of each episode.
        trajectory_ids: [E] the path of each episode (unique within a house).
        resamples: B.
        rng: The generator.

    Returns:
        (path weights [B, P] float64: how often each path is drawn; path_of_episode [E] int).
    """
    houses, house_of_ep = np.unique(scene_ids, return_inverse=True)
    keys = np.stack([house_of_ep, np.asarray(trajectory_ids)], axis=1)  # [E, 2]
    path_keys, path_of_ep = np.unique(keys, axis=0, return_inverse=True)
    path_of_ep = path_of_ep.reshape(-1)
    house_of_path = path_keys[:, 0]  # [P], sorted by house
    n_paths = np.bincount(house_of_path, minlength=len(houses))  # [H]
    start = np.concatenate([[0], np.cumsum(n_paths)[:-1]])  # [H]
    h, p = len(houses), len(path_keys)
    drawn = rng.integers(0, h, size=(resamples, h))  # [B, H] houses
    width = int(n_paths.max())
    u = rng.random((resamples, h, width))  # [B, H, W]
    n = n_paths[drawn][..., None]  # [B, H, 1]
    local = np.minimum((u * n).astype(np.int64), n - 1)  # [B, H, W]
    valid = np.arange(width)[None, None, :] < n  # [B, H, W]
    path = start[drawn][..., None] + local  # [B, H, W] global path index
    flat = (np.arange(resamples)[:, None, None] * p + path)[valid]
    weights = np.bincount(flat, minlength=resamples * p).reshape(resamples, p).astype(np.float64)
    return weights, path_of_ep


def _seed_means(values: np.ndarray, path_of_ep: np.ndarray, weights: np.ndarray,
                n_paths: int) -> np.ndarray:
    """Each seed's weighted episode mean under each resample: [K, B]."""
    sums = np.zeros((values.shape[0], n_paths))  # [K, P]
    np.add.at(sums.T, path_of_ep, values.T)
    counts = np.bincount(path_of_ep, minlength=n_paths).astype(np.float64)  # [P]
    return (sums @ weights.T) / (weights @ counts)[None, :]  # [K, B]


def bootstrap_diff(a: Arm, b: Arm, metric: str, *, paired_seeds: bool = True,
                   resamples: int = 10000, level: float = 0.95, seed: int = 0,
                   chunk: int = 2000, crossed_correction: bool = True) -> Comparison:
    """The paired hierarchical bootstrap of mean_A(metric) - mean_B(metric).

    Args:
        a, b: The arms, evaluated on the same episodes.
        metric: A key of the arms' `values` ("sr", "spl", "ndtw", ...).
        paired_seeds: Resample seed indices shared by both arms (needs K_A = K_B); else each
            arm's seeds independently.
        resamples: B.
        level: The interval's coverage.
        seed: The bootstrap's random seed (same inputs and seed, same result).
        chunk: Resamples drawn at once (memory B x P).
        crossed_correction: Rescale the draws to the variance of the crossed design (module
            doc); False: the plain two-factor bootstrap (conservative for 0/1 success).

    Returns:
        The `Comparison`.

    Raises:
        StatsError: An empty or mismatched episode set (naming the arm), an unknown metric, or
            paired seeds of unequal count.
    """
    _check_pair(a, b, metric, paired_seeds)
    if resamples < 100:
        raise StatsError(f"resamples={resamples}: use at least 100 (10000 for a report)")
    va, vb = a.values[metric], b.values[metric]  # [Ka, E], [Kb, E]
    ka, kb = va.shape[0], vb.shape[0]
    rng = np.random.default_rng([seed, 0xB007])
    both, seeds_only, eps_only = [], [], []
    n_paths = 0
    full_a, full_b = va.mean(1), vb.mean(1)  # [Ka], [Kb] each seed's mean over all episodes
    for lo in range(0, resamples, chunk):
        nb = min(chunk, resamples - lo)
        weights, path_of_ep = cluster_weights(a.scene_ids, a.trajectory_ids, nb, rng)
        n_paths = weights.shape[1]
        ma = _seed_means(va, path_of_ep, weights, n_paths)  # [Ka, B]
        mb = _seed_means(vb, path_of_ep, weights, n_paths)  # [Kb, B]
        sa = rng.integers(0, ka, size=(ka, nb))  # [Ka, B]
        sb = sa if paired_seeds else rng.integers(0, kb, size=(kb, nb))
        cols = np.arange(nb)[None, :]
        both.append(ma[sa, cols].mean(0) - mb[sb, cols].mean(0))  # [B]
        seeds_only.append(full_a[sa].mean(0) - full_b[sb].mean(0))  # [B]
        eps_only.append(ma.mean(0) - mb.mean(0))  # [B]
    d = np.concatenate(both)  # [B]
    observed = float(va.mean() - vb.mean())
    shrink = 1.0
    v = float(d.var())
    if crossed_correction and v > 0:
        # each factor's bootstrap variance is short by (n - 1) / n of its n units (seeds, houses)
        k, h = min(ka, kb), len(np.unique(a.scene_ids))
        v_s = float(np.concatenate(seeds_only).var()) * (k / (k - 1) if k > 1 else 1.0)
        v_e = float(np.concatenate(eps_only).var()) * (h / (h - 1) if h > 1 else 1.0)
        target = max(2.0 * (v_s + v_e) - v, v_s, v_e)
        shrink = float(np.sqrt(target / v))
        d = observed + shrink * (d - d.mean())
    alpha = 1.0 - level
    lo_q, hi_q = np.quantile(d, [alpha / 2, 1 - alpha / 2])
    tail = min(np.sum(d <= 0.0) + 1, np.sum(d >= 0.0) + 1) / (resamples + 1)
    return Comparison(
        metric=metric, diff=observed, ci_low=float(lo_q), ci_high=float(hi_q),
        p_value=float(min(1.0, 2.0 * tail)), level=level, resamples=resamples, seeds=(ka, kb),
        episodes=int(va.shape[1]), paths=n_paths, houses=int(len(np.unique(a.scene_ids))),
        paired_seeds=paired_seeds, shrink=shrink)


def holm(p_values: Sequence[float]) -> np.ndarray:
    """Holm-Bonferroni adjusted p-values (Holm 1979): reject H_i at alpha iff adjusted_i < alpha.

    Args:
        p_values: [m] the raw p-values.

    Returns:
        [m] float64: the i-th smallest gets max over j <= i of min(1, (m - j + 1) p_(j)).
    """
    p = np.asarray(p_values, np.float64)  # [m]
    if p.size == 0:
        return p
    if np.any((p < 0) | (p > 1) | ~np.isfinite(p)):
        raise StatsError(f"p-values must lie in [0, 1], got {p.tolist()}")
    m = p.size
    order = np.argsort(p, kind="stable")
    scaled = np.minimum(1.0, (m - np.arange(m)) * p[order])  # [m]
    out = np.empty(m)
    out[order] = np.maximum.accumulate(scaled)
    return out


def verdict(comp: Comparison, higher_is_better: bool = True, margin: float = 0.0,
            adjusted_p: float | None = None, alpha: float = 0.05) -> str:
    """'held', 'did not hold' or 'inconclusive (...)' of the claim "A beats B" on `comp`.

    Args:
        comp: The bootstrap of A - B.
        higher_is_better: False for NE (metres to the goal): the sign flips.
        margin: > 0 for a non-inferiority claim ("A reaches B"): held when the interval lies
            above -margin, did not hold when it lies below -margin.
        adjusted_p: The Holm-adjusted p-value of a primary claim (None: a secondary one).
        alpha: The family-wise error rate.

    Returns:
        The verdict.
    """
    sign = 1.0 if higher_is_better else -1.0
    low, high = sorted((sign * comp.ci_low, sign * comp.ci_high))
    if low > -margin:
        if margin == 0.0 and adjusted_p is not None and adjusted_p >= alpha:
            return f"inconclusive (Holm-adjusted p = {adjusted_p:.3g} ≥ {alpha:g})"
        return "held"
    if high < -margin:
        return "did not hold"
    return "inconclusive (CI spans 0)" if margin == 0.0 else \
        f"inconclusive (CI spans -{margin:g})"


def format_comparison(comp: Comparison, scale: float = 100.0, digits: int = 2) -> str:
    """'+3.10 [0.85, 5.40], p = 0.004' (the difference and its interval, scaled)."""
    return (f"{scale * comp.diff:+.{digits}f} [{scale * comp.ci_low:.{digits}f}, "
            f"{scale * comp.ci_high:.{digits}f}], p = {comp.p_value:.3g}")
