"""Host-side assembly of env inputs: houses to `Scene` arrays, episodes to batched `Episode`s."""

from __future__ import annotations

from collections.abc import Sequence

import jax
import numpy as np

from phinav_jax.scenes.house import House
from phinav_jax.scenes.mjcf import GeomBudget, scene_arrays
from phinav_jax.sim import geodesic
from phinav_jax.sim.env import Episode, Scene


def pad_grid(a: np.ndarray, shape: tuple[int, int], fill) -> np.ndarray:
    """Pads a [H, W] grid at the high ends to `shape`."""
    if a.shape[0] > shape[0] or a.shape[1] > shape[1]:
        raise ValueError(f"grid {a.shape} larger than the batch grid {shape}")
    out = np.full(shape, fill, dtype=a.dtype)
    out[: a.shape[0], : a.shape[1]] = a
    return out


def scene_from_house(house: House, budget: GeomBudget, grid_shape: tuple[int, int]) -> Scene:
    """One house as the env's `Scene` (numpy leaves), grids padded to `grid_shape`."""
    arr = scene_arrays(house, budget)
    return Scene(
        geom_pos=arr["geom_pos"],
        geom_quat=arr["geom_quat"],
        geom_size=arr["geom_size"],
        geom_rgba=arr["geom_rgba"],
        geom_semantic=arr["geom_semantic"],
        geom_instance=arr["geom_instance"],
        navigable=pad_grid(house.grid.navigable, grid_shape, False),
        origin=np.asarray(house.grid.origin, np.float32),
    )


def padded_chunks(n: int, batch_size: int):
    """Yields (idx, padded) over range(n) in chunks: `idx` the real indices, `padded` the same
    topped up with its first index to exactly `batch_size`, so one compiled shape serves all."""
    for s in range(0, n, batch_size):
        idx = np.arange(s, min(s + batch_size, n))
        yield idx, np.concatenate([idx, np.repeat(idx[:1], batch_size - len(idx))])


def stack(trees: Sequence) -> object:
    """Stacks a list of equal pytrees along a new leading axis (numpy)."""
    return jax.tree.map(lambda *xs: np.stack(xs), *trees)


def make_episode(scene: Scene, start_xy, start_yaw: float, goal_xy, field: np.ndarray) -> Episode:
    """One episode's env input (numpy leaves); `field` is the goal's padded geodesic field."""
    return Episode(
        scene=scene,
        start_position=np.array([start_xy[0], start_xy[1], 0.0], np.float32),
        start_yaw=np.float32(start_yaw),
        goal_position=np.array([goal_xy[0], goal_xy[1], 0.0], np.float32),
        geodesic=field.astype(np.float32),
    )


def goal_fields(house: House, goals_xy: np.ndarray, grid_shape: tuple[int, int],
                fill: bool = True) -> np.ndarray:
    """[K, 2] goal positions -> [K, *grid_shape] padded geodesic fields, their pockets filled
    (`geodesic.fill_pockets`) unless `fill` is False.

    The fields are exact any-angle distances from each cell centre to the goal's cell centre
    (`geodesic.VisibilityField`; the grid's corner visibility is built once and reused).
    """
    field = geodesic.visibility_field(house.grid.navigable, house.grid.resolution)
    cells = house.grid.world_to_cell(np.asarray(goals_xy))
    f = field.fields(cells)
    out = np.full((len(f),) + tuple(grid_shape), geodesic.UNREACHABLE, np.float32)
    out[:, : f.shape[1], : f.shape[2]] = f
    if fill:
        out = geodesic.fill_pockets(out, house.grid.navigable, house.grid.resolution)
    return out
