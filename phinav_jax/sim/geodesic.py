"""Geodesic distance fields on a house's navigable grid, and their lookup in JAX.

A field holds, for every navigable cell, the shortest-path length to one goal over a
16-connected grid graph (straight, diagonal and knight moves, never cutting a blocked corner),
which overestimates Euclidean length along a straight line by at most about 3%. Blocked cells hold
`UNREACHABLE`; navigable cells that the graph does not join to the goal (pockets behind a
blocked corner, which the agent's sliding sub-steps can still reach) get `fill_pockets`'s value.
The fields drive the expert, NE, SPL's d_start and the progress target.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

UNREACHABLE = 1e4  # metres; larger than any house
FALLBACK_CELLS = 3  # lookup's search radius (cells) where no neighbouring cell is reachable

# (drow, dcol) moves and the cells each one passes through (which must be navigable too).
_MOVES = [
    ((0, 1), []),
    ((1, 0), []),
    ((1, 1), [(0, 1), (1, 0)]),
    ((1, -1), [(0, -1), (1, 0)]),
    ((1, 2), [(0, 1), (1, 1)]),
    ((2, 1), [(1, 0), (1, 1)]),
    ((1, -2), [(0, -1), (1, -1)]),
    ((2, -1), [(1, 0), (1, -1)]),
]


class GridGraph:
    """The navigable cells of one grid as a sparse, symmetric graph."""

    def __init__(self, navigable: np.ndarray, resolution: float):
        self.shape = navigable.shape
        self.resolution = resolution
        h, w = navigable.shape
        self.node = np.full(navigable.shape, -1, dtype=np.int64)
        rows, cols = np.nonzero(navigable)
        self.node[rows, cols] = np.arange(rows.size)
        self.rows, self.cols = rows, cols
        src, dst, wgt = [], [], []
        pad = np.zeros((h + 4, w + 4), dtype=bool)
        pad[2:-2, 2:-2] = navigable

        def ok(dr, dc):
            return pad[rows + 2 + dr, cols + 2 + dc]

        for (dr, dc), via in _MOVES:
            keep = ok(dr, dc)
            for vr, vc in via:
                keep &= ok(vr, vc)
            a = self.node[rows[keep], cols[keep]]
            b = self.node[rows[keep] + dr, cols[keep] + dc]
            src.append(a)
            dst.append(b)
            wgt.append(np.full(a.size, np.hypot(dr, dc) * resolution))
        src, dst, wgt = map(np.concatenate, (src, dst, wgt))
        n = rows.size
        self.matrix = coo_matrix(
            (np.concatenate([wgt, wgt]), (np.concatenate([src, dst]), np.concatenate([dst, src]))),
            shape=(n, n),
        ).tocsr()

    def fields(self, goal_cells: np.ndarray) -> np.ndarray:
        """[K, 2] (row, col) goal cells -> [K, H, W] float32 fields (UNREACHABLE where blocked)."""
        idx = self.node[goal_cells[:, 0], goal_cells[:, 1]]
        if np.any(idx < 0):
            bad = goal_cells[np.nonzero(idx < 0)[0][0]].tolist()
            raise ValueError(f"goal cell {bad} is not navigable")
        dist = dijkstra(self.matrix, directed=False, indices=idx)
        out = np.full((len(idx),) + self.shape, UNREACHABLE, dtype=np.float32)
        dist = np.where(np.isfinite(dist), dist, UNREACHABLE).astype(np.float32)
        out[:, self.rows, self.cols] = dist
        return out


def fill_pockets(fields: np.ndarray, navigable: np.ndarray, resolution: float) -> np.ndarray:
    """Fields [K, H, W] with each navigable cell the graph left UNREACHABLE set to the value of
    the nearest reached cell plus the straight-line distance to it (metres).

    Such a pocket touches the reached space only across a blocked corner, which the graph never
    cuts but the agent's sliding sub-steps can; without a value there, an agent that ends in one
    scores the UNREACHABLE sentinel as its NE. `navigable` is [h, w] with h <= H, w <= W (the
    fields may be padded); blocked cells stay UNREACHABLE.
    """
    from scipy import ndimage

    out = np.array(fields, np.float32, copy=True)
    nav = np.zeros(out.shape[1:], bool)
    nav[: navigable.shape[0], : navigable.shape[1]] = navigable
    for k in range(len(out)):
        reached = out[k] < UNREACHABLE
        pocket = nav & ~reached
        if not pocket.any() or not reached.any():
            continue
        dist, (ri, ci) = ndimage.distance_transform_edt(~reached, return_indices=True)
        out[k][pocket] = out[k][ri[pocket], ci[pocket]] + resolution * dist[pocket]
    return out


def lookup(field: jax.Array, origin: jax.Array, resolution: float, xy: jax.Array) -> jax.Array:
    """Geodesic distance at world (x, y), bilinear over the reachable neighbouring cell centres.

    Args:
      field: [H, W] one goal's field; origin: [2] world (x, y) of cell (0, 0)'s corner.
      xy: [..., 2] query points.

    Returns:
      [...] metres. Where none of the four neighbouring cell centres is reachable (the agent's
      sub-steps can slip past a blocked corner that the 16-connected graph does not cut, into a
      pocket the field never reaches), the nearest reachable cell within `FALLBACK_CELLS` plus
      the straight-line distance to it; UNREACHABLE only beyond that.
    """
    h, w = field.shape
    u = (xy[..., 0] - origin[0]) / resolution - 0.5  # continuous column of cell centres
    v = (xy[..., 1] - origin[1]) / resolution - 0.5
    c0 = jnp.floor(u).astype(jnp.int32)
    r0 = jnp.floor(v).astype(jnp.int32)
    fu, fv = u - c0, v - r0
    vals, wts = [], []
    for dr, dc, wgt in ((0, 0, (1 - fu) * (1 - fv)), (0, 1, fu * (1 - fv)),
                        (1, 0, (1 - fu) * fv), (1, 1, fu * fv)):
        r = jnp.clip(r0 + dr, 0, h - 1)
        c = jnp.clip(c0 + dc, 0, w - 1)
        val = field[r, c]
        good = val < UNREACHABLE
        vals.append(jnp.where(good, val, 0.0))
        wts.append(jnp.where(good, wgt, 0.0))
    total = sum(wts)
    interp = sum(v_ * w_ for v_, w_ in zip(vals, wts)) / jnp.maximum(total, 1e-9)
    # Query point outside every reachable neighbour's support: the nearest reachable cell of
    # the window around its own cell, plus the way there.
    rc = jnp.floor(v + 0.5).astype(jnp.int32)
    cc = jnp.floor(u + 0.5).astype(jnp.int32)
    k = FALLBACK_CELLS
    best = jnp.full(jnp.shape(u), UNREACHABLE, field.dtype)
    for dr in range(-k, k + 1):
        for dc in range(-k, k + 1):
            r, c = jnp.clip(rc + dr, 0, h - 1), jnp.clip(cc + dc, 0, w - 1)
            val = field[r, c]
            away = resolution * jnp.hypot(u - c.astype(u.dtype), v - r.astype(v.dtype))
            best = jnp.where(val < UNREACHABLE, jnp.minimum(best, val + away), best)
    return jnp.where(total > 1e-6, interp, best)
