"""The any-angle geodesic (`sim.geodesic.VisibilityField`) against an exact shortest path.

The reference here shares no code with the shipped field: its segment test is a brute-force
separating-axis test of the segment against every blocked cell (open squares), plus the two edge
cases of the rule (running along an edge between two blocked cells, passing through a pinch
corner); its graph has every visible pair of nodes as an edge, and on small random grids every
lattice point and cell centre as a node (so the "bends only at convex corners" shortcut is checked
too). Coordinates are doubled cell units, (row, col): cell (r, c)'s centre is (2r + 1, 2c + 1).

Relative errors are taken over start cells whose exact distance is at least `NEAR_CELLS` cells
from the goal (closer, a relative error of a few millimetres is ill-defined).

    python -m tests.test_geodesic [--houses N]   # docs/design.md's figures, from the repo root
"""

from __future__ import annotations

import argparse

import numpy as np
import pytest
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from phinav_jax.data.presets import PRESETS
from phinav_jax.scenes.generator import generate_house
from phinav_jax.sim import batch, geodesic

NEAR_CELLS = 3  # starts closer than this many cells (exact distance) to the goal are left out


# ---------------------------------------------------------------- the independent reference
_PREP: dict = {}


def _ref_prep(nav: np.ndarray):
    """The grid padded with a blocked ring, its blocked cells and its pinch corners (doubled)."""
    key = (nav.shape, nav.tobytes())
    if key not in _PREP:
        pad = np.pad(nav, 1)  # outside the grid is blocked; shifts by one cell (2 doubled units)
        br, bc = np.nonzero(~pad)
        lat = np.pad(pad, 1)
        a, b, c, d = lat[:-1, :-1], lat[:-1, 1:], lat[1:, :-1], lat[1:, 1:]
        pinch = 2 * np.argwhere((a & d & ~b & ~c) | (b & c & ~a & ~d))  # pad's lattice, doubled
        _PREP[key] = pad, br, bc, pinch
    return _PREP[key]


def _ref_clear(nav: np.ndarray, p, q) -> bool:
    """Whether segment p-q (doubled (row, col)) is clear: brute force over every blocked cell."""
    pad, br, bc, pinch = _ref_prep(nav)
    p = np.asarray(p, np.int64) + 2
    q = np.asarray(q, np.int64) + 2
    d = q - p
    lo, hi = np.minimum(p, q), np.maximum(p, q)
    # Separating axes: the grid's two axes (strict overlap with the open square) and the normal.
    box = (hi[0] > 2 * br) & (lo[0] < 2 * br + 2) & (hi[1] > 2 * bc) & (lo[1] < 2 * bc + 2)
    crosses = []
    for cr, cc in ((0, 0), (0, 2), (2, 0), (2, 2)):
        crosses.append(d[0] * (2 * bc[box] + cc - p[1]) - d[1] * (2 * br[box] + cr - p[0]))
    crosses = np.stack(crosses)
    if np.any((crosses.min(0) < 0) & (crosses.max(0) > 0)):
        return False
    for ax in (0, 1):  # along a grid line: each unit edge needs a navigable cell on one side
        if d[ax] == 0 and p[ax] % 2 == 0 and d[1 - ax] != 0:
            line = p[ax] // 2
            for k in range(lo[1 - ax] // 2, (hi[1 - ax] + 1) // 2):
                a, b = ((line - 1, k), (line, k)) if ax == 0 else ((k, line - 1), (k, line))
                if not pad[a] and not pad[b]:
                    return False
    # Through a pinch corner inside the segment.
    rel = pinch - p  # [P, 2]
    on_line = d[0] * rel[:, 1] - d[1] * rel[:, 0] == 0
    inside = (rel @ d > 0) & ((q - pinch) @ d > 0)
    return not np.any(on_line & inside)


def _ref_corners(nav: np.ndarray) -> np.ndarray:
    """Lattice points (doubled) with exactly three navigable cells around them."""
    h, w = nav.shape
    out = []
    for i in range(h + 1):
        for j in range(w + 1):
            around = [0 <= r < h and 0 <= c < w and nav[r, c]
                      for r, c in ((i - 1, j - 1), (i - 1, j), (i, j - 1), (i, j))]
            if sum(around) == 3:
                out.append((2 * i, 2 * j))
    return np.array(out, np.int64).reshape(-1, 2)


def _ref_distances(nav, resolution, goal_cell, start_cells, nodes=None) -> np.ndarray:
    """Exact shortest any-angle path lengths (m) from each start cell's centre to the goal cell's
    centre: Dijkstra over the full visibility graph of `nodes` (default: convex corners)."""
    nodes = _ref_corners(nav) if nodes is None else nodes
    g = 2 * np.asarray(goal_cell) + 1
    pts = np.concatenate([g[None], nodes])  # node 0 is the goal
    src, dst, wgt = [], [], []
    for i in range(len(pts)):
        for j in range(i + 1, len(pts)):
            if _ref_clear(nav, pts[i], pts[j]):
                src.append(i)
                dst.append(j)
                wgt.append(np.hypot(*(pts[i] - pts[j])) * resolution / 2)
    n = len(pts)
    m = coo_matrix((wgt + wgt, (src + dst, dst + src)), shape=(n, n)).tocsr()
    dist = dijkstra(m, directed=False, indices=0)  # [n]
    out = []
    for s in np.asarray(start_cells):
        c = 2 * s + 1
        best = np.inf
        for k in range(n):
            via = dist[k] + np.hypot(*(c - pts[k])) * resolution / 2
            if via < best and _ref_clear(nav, c, pts[k]):
                best = via
        out.append(best)
    return np.array(out)


# ---------------------------------------------------------------- segment test
def _grid_with_pinches(seed: int, shape=(12, 14)) -> np.ndarray:
    rng = np.random.default_rng(seed)
    nav = rng.random(shape) > 0.22
    nav[2:4, 2:4] = [[True, False], [False, True]]  # a pinch corner at lattice (3, 3)
    nav[5:7, 6:8] = [[False, True], [True, False]]  # and one the other way at (6, 7)
    return nav


def clear_on(nav, p, q) -> bool:
    """`segments_clear` of one segment."""
    return bool(geodesic.segments_clear(nav, np.array([p]), np.array([q]))[0])


def test_segment_rule_on_hand_cases():
    nav = np.ones((6, 6), bool)
    nav[2, 2] = False  # doubled rows and cols 4-6
    assert clear_on(nav, (5, 1), (3, 7))  # grazes the blocked cell's corner (4, 4)
    assert not clear_on(nav, (5, 3), (5, 7))  # through the blocked cell
    assert clear_on(nav, (4, 1), (4, 11))  # along its top edge (navigable cells above)
    assert not clear_on(nav, (4, 4), (6, 6))  # along its diagonal
    nav2 = np.ones((6, 6), bool)
    nav2[1:3, 2:4] = False  # a 2x2 block: doubled rows 2-6, cols 4-8
    assert not clear_on(nav2, (2, 6), (6, 6))  # along the line between two blocked cells
    assert clear_on(nav2, (2, 4), (6, 4))  # along its left edge: navigable cells on the left
    pinch = np.ones((4, 4), bool)
    pinch[1, 2] = pinch[2, 1] = False  # lattice (2, 2) joins cells (1, 1) and (2, 2) at a point
    assert not clear_on(pinch, (3, 3), (5, 5))  # through the pinch corner
    assert clear_on(pinch, (1, 1), (4, 4))  # ending on it


def test_segments_clear_matches_the_brute_force_test():
    for seed in range(3):
        nav = _grid_with_pinches(seed)
        h, w = nav.shape
        rng = np.random.default_rng(100 + seed)
        cells = np.argwhere(nav)
        lattice = np.argwhere(np.ones((h + 1, w + 1), bool)) * 2
        ends = np.concatenate([2 * cells + 1, lattice])  # centres and lattice points
        a = ends[rng.integers(len(ends), size=700)]
        b = ends[rng.integers(len(ends), size=700)]
        b[:60, 1] = a[:60, 1]  # some axis-aligned, some along grid lines
        b[60:120, 0] = a[60:120, 0]
        b[120:180] = a[120:180] + rng.integers(-6, 7, size=(60, 1)) * 2  # exact diagonals
        b = np.clip(b, 0, [2 * h, 2 * w])
        got = geodesic.segments_clear(nav, a, b)
        want = np.array([_ref_clear(nav, p, q) for p, q in zip(a, b)])
        assert got.any() and not got.all()
        np.testing.assert_array_equal(got, want)


# ---------------------------------------------------------------- the field
def test_field_on_random_grids_equals_the_all_nodes_visibility_graph():
    """Every lattice point and cell centre a node: checks the convex-corner shortcut and the
    tangent pruning of the shipped field, pinch corners included."""
    for seed in range(2):
        nav = _grid_with_pinches(seed, shape=(9, 10))
        h, w = nav.shape
        cells = np.argwhere(nav)
        goal = cells[len(cells) // 2]
        lat = np.pad(nav, 1)
        pinch = ((lat[:-1, :-1] & lat[1:, 1:] & ~lat[:-1, 1:] & ~lat[1:, :-1])
                 | (lat[:-1, 1:] & lat[1:, :-1] & ~lat[:-1, :-1] & ~lat[1:, 1:]))  # [h+1, w+1]
        assert pinch.sum() >= 2  # a path may not turn on one either (it would pass through)
        nodes = np.concatenate([np.argwhere(~pinch) * 2, 2 * cells + 1])
        want = _ref_distances(nav, 0.1, goal, cells, nodes=nodes)  # [N]
        got = geodesic.VisibilityField(nav, 0.1).fields(goal[None])[0][tuple(cells.T)]
        reached = np.isfinite(want)
        assert reached.sum() > len(cells) // 2
        np.testing.assert_allclose(got[reached], want[reached], rtol=1e-5, atol=1e-6)
        assert (got[~reached] == geodesic.UNREACHABLE).all()


def test_single_block_by_hand():
    nav = np.ones((5, 6), bool)
    nav[2, 2] = False
    f = geodesic.VisibilityField(nav, 1.0).fields(np.array([[2, 0]]))[0]
    # goal centre (2.5, 0.5) -> corner (2, 2) -> corner (2, 3) -> centre of (2, 3) at (2.5, 3.5)
    np.testing.assert_allclose(f[2, 3], np.hypot(0.5, 1.5) + 1.0 + np.hypot(0.5, 0.5), rtol=1e-6)
    np.testing.assert_allclose(f[1, 3], np.hypot(1, 3), rtol=1e-6)  # grazes corner (2, 2)
    assert f[2, 2] == geodesic.UNREACHABLE and f[2, 0] == 0.0
    old = geodesic.GridGraph(nav, 1.0).fields(np.array([[2, 0]]))[0]
    assert old[1, 3] > f[1, 3] + 0.05  # the 16-connected graph is longer (1 + sqrt(5))


def _house(preset: str, seed: int):
    from tests.conftest import TINY_HOUSE

    config = TINY_HOUSE if preset == "conftest" else PRESETS[preset].house
    return generate_house(f"scenes/{preset}_{seed:03d}.xml", seed, config)


def _errors(house, n_goals: int, n_starts: int, seed: int):
    """Relative errors [M] of the shipped and the 16-connected field against the reference, and
    [M] whether the exact distance is at least 2 m."""
    grid = house.grid
    rng = np.random.default_rng(seed)
    cells = np.argwhere(grid.navigable)
    new, old, far = [], [], []
    vf = geodesic.VisibilityField(grid.navigable, grid.resolution)
    gg = geodesic.GridGraph(grid.navigable, grid.resolution)
    for _ in range(n_goals):
        goal = cells[rng.integers(len(cells))]
        starts = cells[rng.choice(len(cells), size=n_starts, replace=False)]
        exact = _ref_distances(grid.navigable, grid.resolution, goal, starts)
        keep = np.isfinite(exact) & (exact >= NEAR_CELLS * grid.resolution)
        exact, starts = exact[keep], starts[keep]
        f_new = vf.fields(goal[None])[0][tuple(starts.T)]
        f_old = gg.fields(goal[None])[0][tuple(starts.T)]
        new.append(f_new / exact - 1)
        old.append(f_old / exact - 1)
        far.append(exact >= 2.0)
    return np.concatenate(new), np.concatenate(old), np.concatenate(far)


@pytest.mark.parametrize("preset,seed", [("conftest", 7), ("tiny", 1), ("small", 0),
                                         pytest.param("r2r", 0, marks=pytest.mark.slow)])
def test_field_within_half_a_percent_of_the_exact_path_and_the_old_graph_is_not(preset, seed):
    new, old, _ = _errors(_house(preset, seed), n_goals=2, n_starts=40, seed=seed)
    assert len(new) >= 40
    assert np.abs(new).max() <= 0.005, np.abs(new).max()
    # Contrast: the 16-connected graph the field replaces fails the same check (it is never
    # shorter than the exact path, and runs about 2% long on average).
    assert old.min() >= -1e-5 and old.mean() > 0.01 and old.max() > 0.005


def test_goal_fields_keep_their_shape_dtype_and_pockets(world):
    house = world.house
    cells = np.argwhere(house.grid.navigable)
    goals = house.grid.cell_to_world(cells[[0, len(cells) // 2]])
    shape = (house.grid.navigable.shape[0] + 3, house.grid.navigable.shape[1] + 2)
    f = batch.goal_fields(house, goals, shape)
    assert f.shape == (2,) + shape and f.dtype == np.float32
    assert f[1][tuple(cells[len(cells) // 2])] == 0.0
    assert (f[:, -3:] == geodesic.UNREACHABLE).all()  # padding
    assert (f[:, : house.grid.navigable.shape[0], : house.grid.navigable.shape[1]][
        :, ~house.grid.navigable] == geodesic.UNREACHABLE).all()
    with pytest.raises(ValueError, match="not navigable"):
        blocked = np.argwhere(~house.grid.navigable)[0]
        batch.goal_fields(house, house.grid.cell_to_world(blocked)[None], shape)


def test_a_pocket_behind_a_pinch_corner_is_filled():
    nav = np.zeros((10, 10), bool)
    nav[:4, :4] = True
    nav[4:8, 4:8] = True  # joined to the goal's room only through the pinch corner (4, 4)
    raw = geodesic.VisibilityField(nav, 0.1).fields(np.array([[0, 0]]))
    assert (raw[0, 4:8, 4:8] == geodesic.UNREACHABLE).all()
    filled = geodesic.fill_pockets(raw, nav, 0.1)
    np.testing.assert_allclose(filled[0, 4, 4], raw[0, 3, 3] + np.sqrt(2) * 0.1, rtol=1e-6)


def _cost(house, n_goals: int = 16) -> tuple[float, float, float]:
    """CPU seconds: the grid's VisibilityField build, then per field it and GridGraph."""
    import time

    grid = house.grid
    rng = np.random.default_rng(0)
    cells = np.argwhere(grid.navigable)
    goals = cells[rng.choice(len(cells), size=n_goals, replace=False)]
    t = time.process_time()
    vf = geodesic.VisibilityField(grid.navigable, grid.resolution)
    build = time.process_time() - t
    t = time.process_time()
    vf.fields(goals)
    per_new = (time.process_time() - t) / n_goals
    gg = geodesic.GridGraph(grid.navigable, grid.resolution)
    t = time.process_time()
    gg.fields(goals)
    per_old = (time.process_time() - t) / n_goals
    return build, per_new, per_old


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--houses", type=int, default=4, help="houses per preset")
    parser.add_argument("--goals", type=int, default=3)
    parser.add_argument("--starts", type=int, default=60)
    args = parser.parse_args()
    for preset in ("tiny", "small", "r2r"):
        new, old, far, cost = [], [], [], []
        for seed in range(args.houses):
            house = _house(preset, seed)
            n, o, f = _errors(house, args.goals, args.starts, seed)
            new.append(n)
            old.append(o)
            far.append(f)
            cost.append(_cost(house))
        new, old, far = np.concatenate(new), np.concatenate(old), np.concatenate(far)
        build, per_new, per_old = np.mean(cost, 0)
        print(f"{preset}: {args.houses} houses, {len(new)} starts; any-angle field error "
              f"mean {100 * new.mean():+.5f}% max |.| {100 * np.abs(new).max():.5f}%; "
              f"16-connected mean {100 * old.mean():+.2f}% max {100 * old.max():.2f}% "
              f"(starts >= 2 m: mean {100 * old[far].mean():+.2f}% "
              f"max {100 * old[far].max():.2f}%); "
              f"CPU s per grid {build:.2f}, per field {1e3 * per_new:.1f} ms "
              f"(16-connected {1e3 * per_old:.1f} ms)")


if __name__ == "__main__":
    main()
