"""A house as plain data: rooms, doorways, landmark objects, the geoms that draw them, and the grid.

This is the metadata that travels beside each exported MJCF file (`<scene_id>.json` plus the
occupancy grid in `<scene_id>.npz`). Coordinates are the MJCF world frame: z up, metres.
"""

from __future__ import annotations

import dataclasses
import json
from typing import Any

import numpy as np


@dataclasses.dataclass(frozen=True)
class Room:
    index: int
    type: str  # a catalogue room type, e.g. "kitchen"
    cell: tuple[int, int]  # (row, col) in the house's room grid
    extent: tuple[float, float, float, float]  # (xmin, ymin, xmax, ymax) of the floor, inside walls
    wall_colour: str
    floor_colour: str


@dataclasses.dataclass(frozen=True)
class Door:
    rooms: tuple[int, int]
    center: tuple[float, float]  # (x, y) of the doorway's middle, on the wall line
    width: float
    axis: str  # "x": the wall runs along x (the door is crossed moving in y); "y": the other way


@dataclasses.dataclass(frozen=True)
class SceneObject:
    index: int
    category: str  # a catalogue category, e.g. "sofa"
    colour: str  # a colour word of the catalogue
    room: int  # index of the room it stands in
    position: tuple[float, float, float]  # footprint centre on the floor (z = 0)
    yaw: float  # radians about z
    size: tuple[float, float, float]  # (L, D, H) metres
    geoms: tuple[int, ...]  # indices into the template's geom list


@dataclasses.dataclass(frozen=True)
class Geom:
    """One primitive of the scene, as the MJCF template lays it out."""

    type: str  # box | sphere | capsule | ellipsoid
    pos: tuple[float, float, float]
    size: tuple[float, float, float]  # MuJoCo size (half-sizes / radius / radius, half-length)
    yaw: float
    rgba: tuple[float, float, float, float]
    semantic: int  # catalogue.SEMANTIC_ID
    instance: int  # object index, or -1 (walls, floors)
    room: int  # room index, or -1


@dataclasses.dataclass(frozen=True)
class Grid:
    """Occupancy grid of the floor: cell (i, j) covers x in origin_x + j*res, y in
    origin_y + i*res."""

    origin: tuple[float, float]
    resolution: float
    occupied: np.ndarray  # [H, W] bool: walls and obstacles (no inflation)
    navigable: np.ndarray  # [H, W] bool: where the agent's centre may be (free, inflated by radius)
    room_index: np.ndarray  # [H, W] int16: room of each cell, -1 outside every room

    def world_to_cell(self, xy: np.ndarray) -> np.ndarray:
        """[..., 2] world (x, y) -> [..., 2] integer (row, col), unclipped."""
        xy = np.asarray(xy, dtype=np.float64)
        col = np.floor((xy[..., 0] - self.origin[0]) / self.resolution).astype(np.int64)
        row = np.floor((xy[..., 1] - self.origin[1]) / self.resolution).astype(np.int64)
        return np.stack([row, col], axis=-1)

    def cell_to_world(self, rc: np.ndarray) -> np.ndarray:
        """[..., 2] (row, col) -> [..., 2] world (x, y) of the cell centre."""
        rc = np.asarray(rc, dtype=np.float64)
        x = self.origin[0] + (rc[..., 1] + 0.5) * self.resolution
        y = self.origin[1] + (rc[..., 0] + 0.5) * self.resolution
        return np.stack([x, y], axis=-1)

    def room_at(self, xy: np.ndarray) -> np.ndarray:
        rc = self.world_to_cell(xy)
        h, w = self.room_index.shape
        inside = (rc[..., 0] >= 0) & (rc[..., 0] < h) & (rc[..., 1] >= 0) & (rc[..., 1] < w)
        rc = np.clip(rc, 0, [h - 1, w - 1])
        return np.where(inside, self.room_index[rc[..., 0], rc[..., 1]], -1)


@dataclasses.dataclass(frozen=True)
class House:
    scene_id: str
    seed: int
    grid_shape: tuple[int, int]  # rows, cols of the room grid
    size: tuple[float, float]  # (x extent, y extent) of the whole house, metres
    rooms: tuple[Room, ...]
    doors: tuple[Door, ...]
    objects: tuple[SceneObject, ...]
    geoms: tuple[Geom, ...]  # only the used ones; the template pads to its budget
    grid: Grid
    wall_height: float
    agent_radius: float

    def metadata(self) -> dict[str, Any]:
        """The JSON metadata (everything but the grid arrays and the geoms)."""
        return {
            "scene_id": self.scene_id,
            "seed": self.seed,
            "grid_shape": list(self.grid_shape),
            "size": list(self.size),
            "wall_height": self.wall_height,
            "agent_radius": self.agent_radius,
            "rooms": [dataclasses.asdict(r) for r in self.rooms],
            "doors": [dataclasses.asdict(d) for d in self.doors],
            "objects": [dataclasses.asdict(o) for o in self.objects],
            "geoms": [dataclasses.asdict(g) for g in self.geoms],
            "occupancy": {
                "origin": list(self.grid.origin),
                "resolution": self.grid.resolution,
                "shape": list(self.grid.occupied.shape),
            },
        }

    def room_names(self) -> list[str]:
        return [r.type for r in self.rooms]


def _tuples(d: dict[str, Any], keys: tuple[str, ...]) -> dict[str, Any]:
    return {k: (tuple(v) if k in keys and isinstance(v, list) else v) for k, v in d.items()}


def house_from_metadata(meta: dict[str, Any], arrays: dict[str, np.ndarray]) -> House:
    """Inverse of `House.metadata` plus the grid arrays of the `.npz`."""
    occ = meta["occupancy"]
    grid = Grid(
        origin=tuple(occ["origin"]),
        resolution=float(occ["resolution"]),
        occupied=np.asarray(arrays["occupied"], dtype=bool),
        navigable=np.asarray(arrays["navigable"], dtype=bool),
        room_index=np.asarray(arrays["room_index"], dtype=np.int16),
    )
    return House(
        scene_id=meta["scene_id"],
        seed=int(meta["seed"]),
        grid_shape=tuple(meta["grid_shape"]),
        size=tuple(meta["size"]),
        rooms=tuple(Room(**_tuples(r, ("cell", "extent"))) for r in meta["rooms"]),
        doors=tuple(Door(**_tuples(d, ("rooms", "center"))) for d in meta["doors"]),
        objects=tuple(
            SceneObject(**_tuples(o, ("position", "size", "geoms"))) for o in meta["objects"]
        ),
        geoms=tuple(Geom(**_tuples(g, ("pos", "size", "rgba"))) for g in meta["geoms"]),
        grid=grid,
        wall_height=float(meta["wall_height"]),
        agent_radius=float(meta["agent_radius"]),
    )


def dumps_metadata(house: House) -> str:
    """Deterministic JSON text (sorted keys, fixed float repr) so the same seed gives the same
    bytes."""
    return json.dumps(house.metadata(), sort_keys=True, indent=1)
