"""VLN-CE navigation metrics (TL, NE, OSR, SR, SPL, nDTW, SDTW), batched over episodes in JAX.

Definitions follow VLN-CE: SPL from Anderson et al. 2018, nDTW and SDTW from Ilharco et al. 2019
(nDTW = exp(-DTW(P, R) / (|R| * d_th)), d_th = 3 m; SDTW = SR * nDTW), computed on the agent path
as VLN-CE's `NDTW` measure (habitat_extensions/measures.py) builds it: a position is appended
only when it differs from the previous one (exact equality), so turns, STOP and blocked moves add
no point. The reference R (the `locations` of `{split}_gt.json.gz`) is used as it is, and |R|
counts its points, as VLN-CE does. VLN-CE computes the DTW with `fastdtw` (approximate, radius 1);
this module computes it exactly, which can only be lower or equal (tests/test_metrics.py checks
both and their agreement).

Versions (`METRICS_VERSION`, to be written beside every aggregate, see `tag_version`):
  1  nDTW/SDTW over every step's position; geodesic from the 16-connected grid.
  2  nDTW/SDTW on the deduplicated path (VLN-CE); the any-angle geodesic.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

SUCCESS_DISTANCE = 3.0
METRICS_VERSION = 2
METRIC_KEYS = ("tl", "ne", "osr", "sr", "spl", "ndtw", "sdtw")

# Metres are printed as they are; the rest are fractions printed as percentages.
_METRE_KEYS = frozenset({"tl", "ne"})
_HEADERS = {
    "tl": "TL",
    "ne": "NE↓",
    "osr": "OSR↑",
    "sr": "SR↑",
    "spl": "SPL↑",
    "ndtw": "nDTW↑",
    "sdtw": "SDTW↑",
}

# Stands in for +inf inside the DTW table, so that no inf ever reaches arithmetic.
_BIG = 1e30


def _norm(x: jax.Array) -> jax.Array:
    return jnp.sqrt(jnp.sum(x * x, axis=-1))


def _min_plus_compose(
    earlier: tuple[jax.Array, jax.Array], later: tuple[jax.Array, jax.Array]
) -> tuple[jax.Array, jax.Array]:
    """Composes two maps x -> min(e, c + x): `later` applied after `earlier` (associative)."""
    e_earlier, c_earlier = earlier
    e_later, c_later = later
    return jnp.minimum(e_later, c_later + e_earlier), c_later + c_earlier


def vlnce_keep(a: jax.Array, a_len: jax.Array) -> jax.Array:
    """The agent positions VLN-CE's NDTW measure keeps: the first, then each one that differs
    (in any coordinate, exactly) from the one before it (jittable).

    Dropping a run of repeats this way equals comparing with the last kept position, as VLN-CE
    does, since every dropped position equals the kept one before it.

    Args:
        a: Agent positions, [T, 3]; rows from `a_len` on are padding and are never kept.
        a_len: Number of valid agent positions, [] int.

    Returns:
        The mask of kept rows, [T] bool; row 0 is kept whenever `a_len` > 0.
    """
    a = jnp.asarray(a)  # [T, 3]
    valid = jnp.arange(a.shape[0]) < a_len  # [T]
    changed = jnp.any(a[1:] != a[:-1], axis=-1)  # [T - 1]
    return valid & jnp.concatenate([jnp.ones((1,), jnp.bool_), changed])


def dedup_path(a: jax.Array, a_len: jax.Array) -> tuple[jax.Array, jax.Array]:
    """The path VLN-CE's NDTW measure records, compacted to the front of a padded array
    (jittable; the slots come from a cumulative sum of `vlnce_keep`).

    Args:
        a: Agent positions, [T, 3], valid up to `a_len`.
        a_len: Number of valid agent positions, [] int.

    Returns:
        (positions [T, 3], valid up to the new length, zeros after it; the new length [] int32).
    """
    a = jnp.asarray(a, jnp.float32)  # [T, 3]
    keep = vlnce_keep(a, a_len)  # [T]
    slot = jnp.where(keep, jnp.cumsum(keep) - 1, a.shape[0])  # [T], dropped rows out of range
    out = jnp.zeros_like(a).at[slot].set(a, mode="drop")  # [T, 3]
    return out, jnp.sum(keep).astype(jnp.int32)


def dtw(
    a: jax.Array,
    a_len: jax.Array,
    b: jax.Array,
    b_len: jax.Array,
    keep: jax.Array | None = None,
) -> jax.Array:
    """Exact dynamic time warping between one padded agent path and one padded reference.

    D[0, 0] = c(0, 0); D[i, j] = c(i, j) + min(D[i-1, j], D[i, j-1], D[i-1, j-1]), with the
    Euclidean point cost c; the result is D[n - 1, b_len - 1] over the n rows used. A `lax.scan`
    walks the agent steps (rows); within a row, D[i, j] = min(enter_j, c(i, j) + D[i, j-1]) is a
    chain of min-plus affine maps, solved for all j at once by `lax.associative_scan` (sums of
    non-negative costs only, so no cancellation). A row left out by `keep` leaves the table as
    it was, which is the DTW of the path without that row.

    Args:
        a: Agent positions, [T, 3]; rows from `a_len` on are padding and are never read.
        a_len: Number of valid agent positions, [] int.
        b: Reference points, [R, 3]; rows from `b_len` on are padding.
        b_len: Number of valid reference points, [] int, at least 1.
        keep: Optional [T] bool, the agent rows to use (e.g. `vlnce_keep(a, a_len)`); default
            every valid row.

    Returns:
        The DTW distance, [] float32; +inf when no agent row is used.
    """
    a = jnp.asarray(a, jnp.float32)  # [T, 3]
    b = jnp.asarray(b, jnp.float32)  # [R, 3]
    num_ref = b.shape[0]
    ref_valid = jnp.arange(num_ref) < b_len  # [R]
    used = jnp.arange(a.shape[0]) < a_len  # [T]
    if keep is not None:
        used = used & jnp.asarray(keep, jnp.bool_)
    big = jnp.float32(_BIG)

    def row(
        carry: tuple[jax.Array, jax.Array], inputs: tuple[jax.Array, jax.Array]
    ) -> tuple[tuple[jax.Array, jax.Array], None]:
        prev, started = carry
        use, point = inputs
        cost = jnp.where(ref_valid, _norm(b - point), 0.0)  # [R]
        # D[i-1, j-1], with D[-1, -1] = 0 so that the first used row starts at c(0, 0).
        corner = jnp.where(started, big, 0.0)
        diag = jnp.concatenate([corner[None], prev[:-1]])  # [R]
        enter = cost + jnp.minimum(prev, diag)  # [R] from above or the diagonal
        current, _ = jax.lax.associative_scan(_min_plus_compose, (enter, cost))  # [R]
        current = jnp.minimum(current, big)
        return (jnp.where(use, current, prev), started | use), None

    init = (jnp.full((num_ref,), big), jnp.bool_(False))  # D[-1, :]
    (last_row, started), _ = jax.lax.scan(row, init, (used, a))  # [R]
    value = last_row[jnp.clip(b_len - 1, 0, num_ref - 1)]
    return jnp.where(started, value, jnp.inf)


def _normalise(
    distance: jax.Array, nonempty: jax.Array, b_len: jax.Array, success_distance: float
) -> jax.Array:
    scale = jnp.maximum(b_len, 1).astype(jnp.float32) * success_distance
    return jnp.where(nonempty, jnp.exp(-jnp.minimum(distance, _BIG) / scale), 0.0)


def ndtw(
    a: jax.Array,
    a_len: jax.Array,
    b: jax.Array,
    b_len: jax.Array,
    success_distance: float = SUCCESS_DISTANCE,
) -> jax.Array:
    """VLN-CE's nDTW, exp(-DTW / (b_len * success_distance)), for one pair; 0 for an empty path.

    The DTW runs over the agent positions that `vlnce_keep` keeps (consecutive repeats dropped),
    so an agent that turns in place is one point, as in VLN-CE.

    Args:
        a: Agent positions, [T, 3], valid up to `a_len`.
        a_len: Number of valid agent positions, [] int.
        b: Reference points, [R, 3], valid up to `b_len`.
        b_len: Number of valid reference points, [] int, at least 1.
        success_distance: The success threshold in metres.

    Returns:
        nDTW in [0, 1], [] float32.
    """
    distance = dtw(a, a_len, b, b_len, keep=vlnce_keep(a, a_len))
    return _normalise(distance, a_len > 0, b_len, success_distance)


def ndtw_every_step(
    a: jax.Array,
    a_len: jax.Array,
    b: jax.Array,
    b_len: jax.Array,
    success_distance: float = SUCCESS_DISTANCE,
) -> jax.Array:
    """nDTW of metrics version 1: as `ndtw`, but over every step's position (repeats kept).

    Not VLN-CE's number: each repeated position pays its distance again, so this is lower
    (never higher) than `ndtw`. Kept to compare with results made before version 2.

    Args:
        a: Agent positions, [T, 3], valid up to `a_len`.
        a_len: Number of valid agent positions, [] int.
        b: Reference points, [R, 3], valid up to `b_len`.
        b_len: Number of valid reference points, [] int, at least 1.
        success_distance: The success threshold in metres.

    Returns:
        nDTW in [0, 1], [] float32.
    """
    distance = dtw(a, a_len, b, b_len)
    return _normalise(distance, a_len > 0, b_len, success_distance)


def _one_episode(
    positions: jax.Array,  # [T, 3]
    path_len: jax.Array,  # [] int
    geodesic_to_goal: jax.Array,  # [T]
    start_geodesic: jax.Array,  # []
    stop_called: jax.Array,  # [] bool
    reference: jax.Array,  # [R, 3]
    reference_len: jax.Array,  # [] int
    success_distance: float,
    every_step: bool,
) -> dict[str, jax.Array]:
    num_steps = positions.shape[0]
    valid = jnp.arange(num_steps) < path_len  # [T]
    nonempty = path_len > 0

    step_len = _norm(positions[1:] - positions[:-1])  # [T - 1]
    tl = jnp.sum(jnp.where(valid[1:], step_len, 0.0))

    last = jnp.clip(path_len - 1, 0, num_steps - 1)
    ne = jnp.where(nonempty, geodesic_to_goal[last], start_geodesic)
    ever_near = jnp.any(valid & (geodesic_to_goal < success_distance))
    osr = jnp.where(nonempty, ever_near, start_geodesic < success_distance)
    sr = (stop_called & (ne < success_distance)).astype(jnp.float32)

    denom = jnp.maximum(start_geodesic, tl)
    safe_denom = jnp.where(denom > 0, denom, 1.0)
    spl = jnp.where(denom > 0, sr * start_geodesic / safe_denom, sr)

    ndtw_fn = ndtw_every_step if every_step else ndtw
    ndtw_value = ndtw_fn(positions, path_len, reference, reference_len, success_distance)
    out = {
        "tl": tl,
        "ne": ne,
        "osr": osr,
        "sr": sr,
        "spl": spl,
        "ndtw": ndtw_value,
        "sdtw": sr * ndtw_value,
    }
    return {k: v.astype(jnp.float32) for k, v in out.items()}


def episode_metrics(
    positions: jax.Array,
    path_len: jax.Array,
    geodesic_to_goal: jax.Array,
    start_geodesic: jax.Array,
    stop_called: jax.Array,
    reference: jax.Array,
    reference_len: jax.Array,
    success_distance: float = SUCCESS_DISTANCE,
    every_step_ndtw: bool = False,
) -> dict[str, jax.Array]:
    """VLN-CE metrics of a batch of padded episodes (jittable), of version `METRICS_VERSION`.

    Args:
        positions: Agent positions in world metres, [B, T, 3]; the first valid one is the start.
        path_len: Number of valid positions per episode, [B] int (0 for an empty path).
        geodesic_to_goal: Geodesic distance to the goal at each position, [B, T].
        start_geodesic: Geodesic distance from the start to the goal (d_start), [B].
        stop_called: Whether the agent called stop, [B] bool.
        reference: Dense reference path, [B, R, 3].
        reference_len: Number of valid reference points per episode, [B] int, at least 1.
        success_distance: The success threshold in metres.
        every_step_ndtw: Version 1's nDTW/SDTW (every step's position, `ndtw_every_step`)
            instead of VLN-CE's; a Python bool (static under `jax.jit`).

    Returns:
        A dict of [B] float32 arrays with keys "tl", "ne", "osr", "sr", "spl", "ndtw", "sdtw";
        OSR, SR, SPL, nDTW and SDTW are fractions in [0, 1].

    Raises:
        ValueError: a concrete (not traced) `reference_len` below 1.
    """
    if not isinstance(reference_len, jax.core.Tracer):
        lengths = np.asarray(reference_len)  # [B]
        if lengths.size and int(lengths.min()) < 1:
            bad = int(np.argmin(lengths))
            raise ValueError(f"reference_len[{bad}] is {int(lengths[bad])}: every episode needs a "
                             "reference path of at least one point")
    batched = jax.vmap(_one_episode, in_axes=(0, 0, 0, 0, 0, 0, 0, None, None))
    return batched(
        jnp.asarray(positions, jnp.float32),
        jnp.asarray(path_len, jnp.int32),
        jnp.asarray(geodesic_to_goal, jnp.float32),
        jnp.asarray(start_geodesic, jnp.float32),
        jnp.asarray(stop_called, jnp.bool_),
        jnp.asarray(reference, jnp.float32),
        jnp.asarray(reference_len, jnp.int32),
        success_distance,
        bool(every_step_ndtw),
    )


def aggregate(metrics: Mapping[str, jax.Array]) -> dict[str, float]:
    """Means over episodes, as Python floats (fractions, not percentages).

    Args:
        metrics: Per-episode metrics, each [B], as returned by `episode_metrics`.

    Returns:
        The mean of each metric over the B episodes.
    """
    return {k: float(np.mean(np.asarray(v, np.float64))) for k, v in metrics.items()}


def tag_version(record: Mapping, version: int = METRICS_VERSION) -> dict:
    """A copy of `record` (e.g. an eval JSON's top level) with "metrics_version" set.

    Args:
        record: Any mapping; an `aggregate` dict or the report that holds one.
        version: The metrics version its numbers were computed with.

    Returns:
        A new dict, `record`'s items and "metrics_version": `version`.
    """
    return {**record, "metrics_version": int(version)}


def format_table(
    rows: Mapping[str, Mapping[str, float]], keys: Sequence[str] = METRIC_KEYS
) -> str:
    """A plain-text table of named rows in the paper's layout.

    TL and NE are printed in metres, the other metrics as percentages, all with 2 decimals.

    Args:
        rows: Row name (e.g. "expert", "random") to aggregated metrics, as from `aggregate`.
        keys: The metric columns, in order.

    Returns:
        The table, a header line then one line per row, without a trailing newline.
    """
    name_width = max([len(name) for name in rows] + [0])
    headers = [_HEADERS.get(k, k) for k in keys]
    width = max([7] + [len(h) for h in headers])
    lines = [" " * name_width + "".join(f" {h:>{width}}" for h in headers)]
    for name, values in rows.items():
        cells = []
        for k in keys:
            value = values[k] if k in _METRE_KEYS else 100.0 * values[k]
            cells.append(f" {value:>{width}.2f}")
        lines.append(f"{name:<{name_width}}" + "".join(cells))
    return "\n".join(lines)
