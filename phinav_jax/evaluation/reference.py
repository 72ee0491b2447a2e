"""A plain-numpy, loop-based reference of the VLN-CE metrics in `metrics.py`, one episode at a time.

Written for reading, not speed; the tests check the JAX implementation against it. nDTW follows
VLN-CE's `NDTW` measure: the agent path is first reduced as VLN-CE records it (`dedup_np`: a
position is appended only when it differs exactly from the previous one), then
nDTW = exp(-DTW / (|R| * 3 m)) with the exact DTW, and SDTW = SR * nDTW.
"""

from __future__ import annotations

import math

import numpy as np

SUCCESS_DISTANCE = 3.0


def dedup_np(path: np.ndarray) -> np.ndarray:
    """The positions VLN-CE's NDTW measure appends: the first, then each that differs exactly
    (in some coordinate) from the last one appended.

    Args:
        path: Agent positions, [n, 3].

    Returns:
        The kept positions, [k, 3] (k <= n, k = 0 only for an empty path), in order.
    """
    path = np.asarray(path)  # [n, 3]
    kept: list[np.ndarray] = []
    for point in path:
        if not kept or not np.array_equal(point, kept[-1]):
            kept.append(point)
    return np.asarray(kept, path.dtype).reshape(-1, 3)


def ndtw_np(
    path: np.ndarray,
    reference: np.ndarray,
    success_distance: float = SUCCESS_DISTANCE,
    every_step: bool = False,
) -> float:
    """nDTW of one unpadded agent path against its reference; 0 for an empty path.

    Args:
        path: Agent positions, [n, 3].
        reference: Reference path, [m, 3], m >= 1 (a single point is a valid reference).
        success_distance: The success threshold in metres.
        every_step: Metrics version 1: keep repeated positions (not VLN-CE's definition).

    Returns:
        nDTW in [0, 1].

    Raises:
        ValueError: an empty reference.
    """
    m = len(reference)
    if m < 1:
        raise ValueError("the reference path is empty: it needs at least one point")
    if len(path) == 0:
        return 0.0
    used = path if every_step else dedup_np(path)
    return math.exp(-dtw_np(used, reference) / (m * success_distance))


def dtw_np(a: np.ndarray, b: np.ndarray) -> float:
    """Exact DTW with Euclidean point cost between two unpadded paths.

    Args:
        a: Agent path, [n, 3].
        b: Reference path, [m, 3], m >= 1.

    Returns:
        D[n-1, m-1]; +inf when n is 0.
    """
    a = np.asarray(a, np.float64)  # [n, 3]
    b = np.asarray(b, np.float64)  # [m, 3]
    n, m = len(a), len(b)
    if n == 0:
        return math.inf
    table = np.full((n, m), math.inf)  # [n, m]
    for i in range(n):
        for j in range(m):
            cost = float(np.linalg.norm(a[i] - b[j]))
            if i == 0 and j == 0:
                table[i, j] = cost
                continue
            best = math.inf
            if i > 0:
                best = min(best, table[i - 1, j])
            if j > 0:
                best = min(best, table[i, j - 1])
            if i > 0 and j > 0:
                best = min(best, table[i - 1, j - 1])
            table[i, j] = cost + best
    return float(table[n - 1, m - 1])


def episode_metrics_np(
    positions: np.ndarray,
    path_len: np.ndarray,
    geodesic_to_goal: np.ndarray,
    start_geodesic: np.ndarray,
    stop_called: np.ndarray,
    reference: np.ndarray,
    reference_len: np.ndarray,
    success_distance: float = SUCCESS_DISTANCE,
    every_step_ndtw: bool = False,
) -> dict[str, np.ndarray]:
    """The same metrics as `metrics.episode_metrics`, same arguments, by a loop over episodes.

    Args:
        positions: [B, T, 3] agent positions, valid up to `path_len`.
        path_len: [B] number of valid positions.
        geodesic_to_goal: [B, T] geodesic distance to the goal at each position.
        start_geodesic: [B] d_start.
        stop_called: [B] bool.
        reference: [B, R, 3] reference points, valid up to `reference_len`.
        reference_len: [B] number of valid reference points.
        success_distance: The success threshold in metres.
        every_step_ndtw: Version 1's nDTW (every step's position) instead of VLN-CE's.

    Returns:
        A dict of [B] float64 arrays, keys "tl", "ne", "osr", "sr", "spl", "ndtw", "sdtw".

    Raises:
        ValueError: an episode whose reference has no point.
    """
    keys = ("tl", "ne", "osr", "sr", "spl", "ndtw", "sdtw")
    out = {k: [] for k in keys}
    for ep in range(len(path_len)):
        n = int(path_len[ep])
        m = int(reference_len[ep])
        if m < 1:
            raise ValueError(f"reference_len[{ep}] is {m}: every episode needs a reference path "
                             "of at least one point")
        path = np.asarray(positions[ep, :n], np.float64)  # [n, 3], float32 -> 64 is exact
        geo = np.asarray(geodesic_to_goal[ep, :n], np.float64)  # [n]
        ref = np.asarray(reference[ep, :m], np.float64)  # [m, 3]
        d_start = float(start_geodesic[ep])

        tl = 0.0
        for t in range(1, n):
            tl += float(np.linalg.norm(path[t] - path[t - 1]))

        if n == 0:
            ne = d_start
            osr = d_start < success_distance
        else:
            ne = float(geo[n - 1])
            osr = any(float(g) < success_distance for g in geo)

        sr = 1.0 if (bool(stop_called[ep]) and ne < success_distance) else 0.0

        if max(d_start, tl) == 0.0:
            spl = sr
        else:
            spl = sr * d_start / max(d_start, tl)

        ndtw = ndtw_np(path, ref, success_distance, every_step_ndtw)

        values = {
            "tl": tl,
            "ne": ne,
            "osr": 1.0 if osr else 0.0,
            "sr": sr,
            "spl": spl,
            "ndtw": ndtw,
            "sdtw": sr * ndtw,
        }
        for k in keys:
            out[k].append(values[k])
    return {k: np.asarray(v, np.float64) for k, v in out.items()}
