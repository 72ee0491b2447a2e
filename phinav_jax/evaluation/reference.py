"""A plain-numpy, loop-based reference of the VLN-CE metrics in `metrics.py`, one episode at a time.

Written for reading, not speed; the tests check the JAX implementation against it.
"""

from __future__ import annotations

import math

import numpy as np

SUCCESS_DISTANCE = 3.0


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

    Returns:
        A dict of [B] float64 arrays, keys "tl", "ne", "osr", "sr", "spl", "ndtw", "sdtw".
    """
    keys = ("tl", "ne", "osr", "sr", "spl", "ndtw", "sdtw")
    out = {k: [] for k in keys}
    for ep in range(len(path_len)):
        n = int(path_len[ep])
        m = int(reference_len[ep])
        path = np.asarray(positions[ep, :n], np.float64)  # [n, 3]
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

        if n == 0:
            ndtw = 0.0
        else:
            ndtw = math.exp(-dtw_np(path, ref) / (m * success_distance))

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
