"""Occupancy grid of a house: rasterised wall and obstacle footprints, and the agent's navigable
set.

A cell is occupied when its square overlaps a wall or an obstacle footprint; it is navigable when
no occupied cell lies within the agent's radius plus one cell diagonal, so that an agent centred
anywhere inside a navigable cell keeps its whole sphere clear of every wall and obstacle.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from phinav_jax.scenes.house import Grid


def rasterise_rectangles(
    shape: tuple[int, int],
    origin: tuple[float, float],
    resolution: float,
    rects: list[tuple[float, float, float, float, float]],
) -> np.ndarray:
    """Marks every cell whose square overlaps one of the oriented rectangles.

    Args:
      shape: (H, W) cells.
      origin: world (x, y) of cell (0, 0)'s lower-left corner.
      resolution: cell size in metres.
      rects: (cx, cy, half_x, half_y, yaw) per rectangle.

    Returns:
      [H, W] bool.
    """
    h, w = shape
    out = np.zeros(shape, dtype=bool)
    half_cell = 0.5 * resolution
    for cx, cy, hx, hy, yaw in rects:
        c, s = np.cos(yaw), np.sin(yaw)
        # Axis-aligned bound of the rectangle, to visit only nearby cells.
        ex = abs(c) * hx + abs(s) * hy
        ey = abs(s) * hx + abs(c) * hy
        j0 = max(int(np.floor((cx - ex - origin[0]) / resolution)), 0)
        j1 = min(int(np.floor((cx + ex - origin[0]) / resolution)) + 1, w)
        i0 = max(int(np.floor((cy - ey - origin[1]) / resolution)), 0)
        i1 = min(int(np.floor((cy + ey - origin[1]) / resolution)) + 1, h)
        if j0 >= j1 or i0 >= i1:
            continue
        xs = origin[0] + (np.arange(j0, j1) + 0.5) * resolution
        ys = origin[1] + (np.arange(i0, i1) + 0.5) * resolution
        gx, gy = np.meshgrid(xs - cx, ys - cy)
        # Separating-axis test of the cell square against the rectangle: in the rectangle's frame
        # the square's half-extent along each rectangle axis is half_cell * (|c| + |s|).
        u = c * gx + s * gy
        v = -s * gx + c * gy
        pad = half_cell * (abs(c) + abs(s))
        hit = (np.abs(u) <= hx + pad) & (np.abs(v) <= hy + pad)
        if abs(s) > 1e-6 and abs(c) > 1e-6:  # rotated: also test the square's own axes
            hit &= (np.abs(gx) <= ex + half_cell) & (np.abs(gy) <= ey + half_cell)
        out[i0:i1, j0:j1] |= hit
    return out


def navigable_from_occupied(occupied: np.ndarray, resolution: float, radius: float) -> np.ndarray:
    """Cells where the agent's centre may be: farther than radius + a cell diagonal from
    occupancy."""
    dist = ndimage.distance_transform_edt(~occupied) * resolution  # to nearest occupied centre
    # The nearest occupied square is at most half a diagonal closer than its centre, and the agent
    # is at most half a diagonal from its own cell's centre.
    return dist > radius + np.sqrt(2.0) * resolution


def largest_component(mask: np.ndarray) -> np.ndarray:
    """The largest 8-connected component of a boolean mask."""
    labels, n = ndimage.label(mask, structure=np.ones((3, 3), dtype=bool))
    if n == 0:
        return np.zeros_like(mask)
    counts = np.bincount(labels.ravel())
    counts[0] = 0
    return labels == int(np.argmax(counts))


def build_grid(
    size: tuple[float, float],
    resolution: float,
    walls: list[tuple[float, float, float, float, float]],
    obstacles: list[tuple[float, float, float, float, float]],
    rooms: list[tuple[float, float, float, float]],
    radius: float,
) -> Grid:
    """Occupancy, navigable set and per-cell room index for a house spanning [0, size]."""
    shape = (int(np.ceil(size[1] / resolution)), int(np.ceil(size[0] / resolution)))
    origin = (0.0, 0.0)
    occupied = rasterise_rectangles(shape, origin, resolution, walls + obstacles)
    navigable = navigable_from_occupied(occupied, resolution, radius)
    room_index = np.full(shape, -1, dtype=np.int16)
    ys = (np.arange(shape[0]) + 0.5) * resolution
    xs = (np.arange(shape[1]) + 0.5) * resolution
    for k, (x0, y0, x1, y1) in enumerate(rooms):
        # A room owns the cells of its cell in the room grid (its walls and half the doorway).
        rows = (ys >= y0) & (ys < y1)
        cols = (xs >= x0) & (xs < x1)
        room_index[np.ix_(rows, cols)] = k
    return Grid(origin, resolution, occupied, navigable, room_index)
