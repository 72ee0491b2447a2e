"""Geodesic distance fields on a house's navigable grid, and their lookup in JAX.

A field holds, for every navigable cell, the length of the shortest any-angle path from the cell's
centre to the goal cell's centre through the navigable cells (`VisibilityField`, exact; the env,
the dataset builder and loader use it), or, kept for comparison, over a 16-connected grid graph
(`GridGraph`: straight, diagonal and knight moves, never cutting a blocked corner; 0-4% long).

The navigable region is the union of the closed navigable cells (outside the grid is blocked). A
straight segment is clear (`segments_clear`) when it (1) meets the open interior of no blocked
cell, (2) runs along no cell edge shared by two blocked cells, and (3) passes through no pinch
corner (a lattice point whose four cells are two blocked cells on one diagonal and two navigable
ones on the other). It may touch blocked cells' edges and corners. A shortest path under this
rule is a polyline that bends only at convex obstacle corners: lattice points with exactly three
navigable cells of four (Lozano-Perez & Wesley 1979, visibility graphs). So

    d(c) = |c - g|                                    if the segment c-g is clear,
    d(c) = min over corners v seen from c of |c - v| + D(v)   otherwise,        (1)

with D(v) the corner's distance to the goal over the corner visibility graph. Blocked cells hold
`UNREACHABLE`; navigable cells not joined to the goal (pockets reached only through a pinch
corner, which the agent's sliding sub-steps can still enter) get `fill_pockets`'s value. The
fields drive the expert, NE, SPL's d_start and the progress target.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra, shortest_path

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
    """The navigable cells of one grid as a sparse, symmetric 16-connected graph (the old field;
    runs up to ~4% longer than `VisibilityField`)."""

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


class _Strips:
    """One orientation of a grid for `segments_clear`: blocked cells padded by one, their row-wise
    prefix counts and the pinch corners."""

    def __init__(self, navigable: np.ndarray):
        nav = np.pad(np.asarray(navigable, bool), 1)  # [H+2, W+2], the ring is blocked
        blocked = ~nav
        self.blocked = blocked
        self.width = blocked.shape[1]
        self.prefix = np.concatenate(  # [H+2, W+3] blocked cells in row r left of padded col k
            [np.zeros((blocked.shape[0], 1), np.int32), np.cumsum(blocked, 1, dtype=np.int32)], 1
        ).ravel()
        p = np.pad(nav, 1)  # lattice point (i, j) of the padded grid touches p[i:i+2, j:j+2]
        a, b, c, d = p[:-1, :-1], p[:-1, 1:], p[1:, :-1], p[1:, 1:]
        self.pinch = ((a & d & ~b & ~c) | (b & c & ~a & ~d)).ravel()  # [(H+3) * (W+3)]
        self.lattice_width = p.shape[1] - 1
        self.any_pinch = bool(self.pinch.any())


def _clear_major_rows(s: _Strips, sy, sx, ty, tx) -> np.ndarray:
    """`segments_clear` for segments whose rows (first coordinate) grow at least as fast as their
    columns, ty > sy, in doubled units; one vectorised step per row strip crossed."""
    m = sy.size
    blocked = np.zeros(m, bool)
    dx = tx - sx
    den = 2 * (ty - sy)  # x (cells) at doubled row Y is (base + Y * dx) / den
    base = sx * (ty - sy) - sy * dx
    r0 = sy // 2
    n = (ty + 1) // 2 - r0  # row strips the segment crosses
    w, lw = s.width, s.lattice_width
    flat = s.blocked.ravel()
    idx = np.arange(m)
    cols = (sy, ty, dx, den, base, r0, r0 + n - 1, np.ones(m, bool))
    step = 0
    while idx.size:
        a_sy, a_ty, a_dx, a_den, a_base, a_r0, a_r1, live = cols
        r = np.minimum(a_r0 + step, a_r1)  # a finished entry repeats its last strip
        n_lo = a_base + np.maximum(2 * r, a_sy) * a_dx
        n_hi = a_base + np.minimum(2 * r + 2, a_ty) * a_dx
        lo = np.minimum(n_lo, n_hi)
        hi = np.maximum(n_lo, n_hi)
        kmin = lo // a_den
        kmax = -((-hi) // a_den) - 1
        row = (r + 1) * (w + 1)
        hit = s.prefix[row + np.maximum(kmax, kmin - 1) + 2] > s.prefix[row + kmin + 1]
        # Along a grid line (dx = 0 on an integer column): blocked only between two blocked cells.
        line = kmin > kmax
        if line.any():
            cells = (r[line] + 1) * w + kmin[line]
            hit[line] = flat[cells] & flat[cells + 1]
        # Through a lattice point on the strip's lower edge, inside the segment: no pinch corner.
        if s.any_pinch:
            n_edge = a_base + 2 * r * a_dx
            cross = (2 * r > a_sy) & (n_edge % a_den == 0)
            if cross.any():
                pts = (r[cross] + 1) * lw + n_edge[cross] // a_den[cross] + 1
                hit[cross] |= s.pinch[pts]
        hit &= live
        blocked[idx[hit]] = True
        step += 1
        done = hit | ~live | (a_r0 + step > a_r1)
        if done.all():
            break
        if done.mean() > 0.25 or step % 16 == 0:
            keep = ~done
            idx = idx[keep]
            cols = tuple(c[keep] for c in cols)
        else:  # finished entries ride along, masked
            live &= ~done
    return ~blocked


_STRIPS_CACHE: dict = {}


def segments_clear(navigable: np.ndarray, a2: np.ndarray, b2: np.ndarray) -> np.ndarray:
    """Whether each straight segment is clear of blocked cells (module docstring's rule).

    Args:
      navigable: [H, W] bool grid.
      a2, b2: [M, 2] int endpoints as (row, col) in doubled cell units: cell (r, c)'s centre is
        (2r + 1, 2c + 1) and the corner between cells (r - 1, c - 1) and (r, c) is (2r, 2c).
        Endpoints must lie in navigable cells (not checked); a zero-length segment is clear.

    Returns:
      [M] bool. Exact (integer arithmetic); cost is about one vectorised step per row (or
      column) the longer axis crosses.
    """
    a2 = np.asarray(a2, np.int64).reshape(-1, 2)
    b2 = np.asarray(b2, np.int64).reshape(-1, 2)
    key = (navigable.shape, navigable.tobytes())
    if key not in _STRIPS_CACHE:
        if len(_STRIPS_CACHE) > 8:
            _STRIPS_CACHE.clear()
        _STRIPS_CACHE[key] = (_Strips(navigable), _Strips(np.asarray(navigable).T))
    by_row, by_col = _STRIPS_CACHE[key]
    d = b2 - a2
    out = np.ones(len(a2), bool)
    rows_major = np.abs(d[:, 0]) >= np.abs(d[:, 1])
    for strips, sel, (i, j) in ((by_row, rows_major, (0, 1)), (by_col, ~rows_major, (1, 0))):
        sel = sel & np.any(d != 0, axis=1)
        if not sel.any():
            continue
        p, q = a2[sel], b2[sel]
        flip = q[:, i] < p[:, i]  # orient so the major coordinate grows
        p, q = np.where(flip[:, None], q, p), np.where(flip[:, None], p, q)
        out[np.nonzero(sel)[0]] = _clear_major_rows(strips, p[:, i], p[:, j], q[:, i], q[:, j])
    return out


def convex_corners(navigable: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Lattice points with exactly three navigable cells of four (where shortest paths bend).

    Returns:
      (corners [V, 2] int doubled (row, col), blocked_quadrant [V, 2] int in {-1, +1}: the
      direction from the corner into its blocked cell).
    """
    p = np.pad(np.asarray(navigable, bool), 1)
    quads = {(-1, -1): p[:-1, :-1], (-1, 1): p[:-1, 1:], (1, -1): p[1:, :-1], (1, 1): p[1:, 1:]}
    count = sum(q.astype(np.int32) for q in quads.values())  # [H+1, W+1]
    pts, quad = [], []
    for (qr, qc), free in quads.items():
        rc = np.argwhere((count == 3) & ~free)
        pts.append(2 * rc)
        quad.append(np.tile([qr, qc], (len(rc), 1)))
    pts, quad = np.concatenate(pts), np.concatenate(quad)
    order = np.lexsort((pts[:, 1], pts[:, 0]))
    return pts[order], quad[order]


class VisibilityField:
    """Exact any-angle distance fields (eq. 1) of one grid, to any goal cell.

    Built once per grid: the convex corners, their visibility graph and all-pairs distances, and
    the distance from every navigable cell centre to every corner it sees (only corners whose
    line to the cell is tangent to the corner's blocked cell: a path bending there must be).
    """

    GOAL_CHUNK = 8  # goals whose segments go through `segments_clear` together

    def __init__(self, navigable: np.ndarray, resolution: float):
        self.navigable = np.asarray(navigable, bool)
        self.shape = self.navigable.shape
        self.resolution = float(resolution)
        half = self.resolution / 2  # metres per doubled unit
        self.corners, quad = convex_corners(self.navigable)  # [V, 2], [V, 2]
        v = len(self.corners)
        rows, cols = np.nonzero(self.navigable)
        self.rows, self.cols = rows, cols
        self.centres = np.stack([2 * rows + 1, 2 * cols + 1], 1)  # [N, 2] doubled
        # Corner visibility graph and its all-pairs shortest paths.
        i, j = np.triu_indices(v, 1)
        ok = segments_clear(self.navigable, self.corners[i], self.corners[j])
        i, j = i[ok], j[ok]
        wgt = half * np.hypot(*(self.corners[i] - self.corners[j]).T)
        graph = coo_matrix((np.concatenate([wgt, wgt]), (np.concatenate([i, j]),
                                                         np.concatenate([j, i]))), shape=(v, v))
        self.corner_dist = shortest_path(graph.tocsr(), method="D", directed=False)  # [V, V]
        # Cell -> corner legs: the cell lies in one of the two quadrants beside the blocked one.
        d = self.centres[None, :, :] - self.corners[:, None, :]  # [V, N, 2], odd entries
        tangent = np.sign(d[..., 0]) * quad[:, None, 0] != np.sign(d[..., 1]) * quad[:, None, 1]
        vi, ci = np.nonzero(tangent)
        seen = segments_clear(self.navigable, self.corners[vi], self.centres[ci])
        vi, ci = vi[seen], ci[seen]
        self.leg = np.full((v, rows.size), np.inf, np.float32)  # [V, N] metres, inf: unseen
        self.leg[vi, ci] = half * np.hypot(*(self.centres[ci] - self.corners[vi]).T)

    def fields(self, goal_cells: np.ndarray) -> np.ndarray:
        """[K, 2] (row, col) goal cells -> [K, H, W] float32 fields (UNREACHABLE where blocked
        or not joined to the goal)."""
        goal_cells = np.asarray(goal_cells, np.int64).reshape(-1, 2)
        h, w = self.shape
        inside = (goal_cells >= 0).all(1) & (goal_cells[:, 0] < h) & (goal_cells[:, 1] < w)
        if not inside.all() or not self.navigable[tuple(goal_cells.T)].all():
            bad = goal_cells[np.nonzero(~inside | ~self.navigable[
                tuple(np.clip(goal_cells, 0, [h - 1, w - 1]).T)])[0][0]].tolist()
            raise ValueError(f"goal cell {bad} is not navigable")
        half = self.resolution / 2
        out = np.full((len(goal_cells),) + self.shape, UNREACHABLE, dtype=np.float32)
        v, n = len(self.corners), len(self.centres)
        goals2 = 2 * goal_cells + 1  # [K, 2] doubled centres
        for s in range(0, len(goals2), self.GOAL_CHUNK):
            g = goals2[s : s + self.GOAL_CHUNK]  # [k, 2]
            k = len(g)
            direct = segments_clear(self.navigable, np.repeat(g, n, 0),
                                    np.tile(self.centres, (k, 1))).reshape(k, n)
            seen = segments_clear(self.navigable, np.repeat(g, v, 0),
                                  np.tile(self.corners, (k, 1))).reshape(k, v)
            for j in range(k):
                via = np.full(n, np.inf, np.float32)
                if v:
                    first = np.where(seen[j], half * np.hypot(*(self.corners - g[j]).T), np.inf)
                    d_corner = np.min(first[:, None] + self.corner_dist, axis=0)  # [V]
                    via = np.min(self.leg + d_corner[:, None].astype(np.float32), axis=0)  # [N]
                dist = np.where(direct[j], half * np.hypot(*(self.centres - g[j]).T), via)  # [N]
                out[s + j, self.rows, self.cols] = np.where(np.isfinite(dist), dist, UNREACHABLE)
        return out


_FIELD_CACHE: dict = {}


def visibility_field(navigable: np.ndarray, resolution: float) -> VisibilityField:
    """A `VisibilityField` of this grid, reused while the same grid comes back (the last few).

    Args:
      navigable: [H, W] bool grid; resolution: metres per cell.

    Returns:
      The grid's `VisibilityField` (build cost: docs/design.md, "The geodesic").
    """
    nav = np.asarray(navigable, bool)
    key = (nav.shape, nav.tobytes(), float(resolution))
    if key not in _FIELD_CACHE:
        while len(_FIELD_CACHE) >= 4:
            _FIELD_CACHE.pop(next(iter(_FIELD_CACHE)))
        _FIELD_CACHE[key] = VisibilityField(nav, resolution)
    return _FIELD_CACHE[key]


def fill_pockets(fields: np.ndarray, navigable: np.ndarray, resolution: float) -> np.ndarray:
    """Fields [K, H, W] with each navigable cell the field left UNREACHABLE set to the value of
    the nearest reached cell plus the straight-line distance to it (metres).

    Such a pocket touches the reached space only at a pinch corner, which no path of the field
    passes (nor the old graph's) but the agent's sliding sub-steps can; without a value there, an agent that ends in one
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
      sub-steps can slip through a pinch corner that no path of the field passes, into a pocket
      the field never reaches), the nearest reachable cell within `FALLBACK_CELLS` plus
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
