"""Seeded procedural houses: a grid of typed rooms joined by doorways, furnished with landmarks.

Doorways follow a random spanning tree of the room grid plus a few extra edges (loops), so paths
have real decisions. Each room gets its own four walls (inset into its cell, coloured by its type),
so a wall between two rooms shows each room's colour on its own side. Same seed, same house.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from phinav_jax.scenes import catalogue as cat
from phinav_jax.scenes.house import Door, Geom, Grid, House, Room, SceneObject
from phinav_jax.scenes.occupancy import build_grid, largest_component


@dataclasses.dataclass(frozen=True)
class HouseConfig:
    """Size and furnishing of the generated houses."""

    rows: tuple[int, int] = (2, 3)  # inclusive range of room-grid rows
    cols: tuple[int, int] = (2, 3)
    room_size: tuple[float, float] = (3.6, 5.0)  # range of each column's width / row's depth
    wall_thickness: float = 0.1  # of each room's own wall (0.2 between two rooms)
    wall_height: float = 2.6
    door_width: float = 1.0
    loop_prob: float = 0.3  # chance that each non-tree adjacency also gets a doorway
    objects_per_room: tuple[int, int] = (2, 4)  # optional objects beyond the required ones
    agent_radius: float = 0.1
    grid_resolution: float = 0.1

    def max_rooms(self) -> int:
        return self.rows[1] * self.cols[1]


class _Builder:
    """Accumulates geoms of a house; every geom belongs to a room, an object or neither."""

    def __init__(self) -> None:
        self.geoms: list[Geom] = []

    def add(self, type_, pos, size, yaw, colour, semantic, instance=-1, room=-1, alpha=1.0) -> int:
        rgb = cat.COLOURS[colour]
        self.geoms.append(
            Geom(
                type=type_,
                pos=tuple(round(float(v), 5) for v in pos),
                size=tuple(round(float(v), 5) for v in size),
                yaw=round(float(yaw), 6),
                rgba=(rgb[0], rgb[1], rgb[2], alpha),
                semantic=int(semantic),
                instance=int(instance),
                room=int(room),
            )
        )
        return len(self.geoms) - 1


def _spanning_tree_and_loops(rows: int, cols: int, rng: np.random.Generator, loop_prob: float):
    """Edges ((r, c), (r2, c2)) of a random spanning tree of the grid plus random loop edges."""
    cells = [(r, c) for r in range(rows) for c in range(cols)]
    edges = []
    for r, c in cells:
        if c + 1 < cols:
            edges.append(((r, c), (r, c + 1)))
        if r + 1 < rows:
            edges.append(((r, c), (r + 1, c)))
    order = rng.permutation(len(edges))
    parent = {cell: cell for cell in cells}

    def find(x):
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    tree, rest = [], []
    for k in order:
        a, b = edges[k]
        ra, rb = find(a), find(b)
        if ra != rb:
            parent[ra] = rb
            tree.append(edges[k])
        else:
            rest.append(edges[k])
    loops = [e for e in rest if rng.random() < loop_prob]
    return sorted(tree + loops)


def _assign_room_types(n: int, rng: np.random.Generator) -> list[str]:
    """Distinct room types while they last; then repeats of bedrooms, bathrooms and hallways."""
    names = [r.name for r in cat.ROOM_TYPES]
    chosen = list(rng.permutation(names))[: min(n, len(names))]
    repeatable = ["bedroom", "bathroom", "hallway", "office"]
    while len(chosen) < n:
        chosen.append(repeatable[int(rng.integers(len(repeatable)))])
    rng.shuffle(chosen)
    return [str(c) for c in chosen]


def generate_house(scene_id: str, seed: int, config: HouseConfig = HouseConfig()) -> House:
    """Builds one house, deterministically from `seed`."""
    rng = np.random.default_rng(seed)
    rows = int(rng.integers(config.rows[0], config.rows[1] + 1))
    cols = int(rng.integers(config.cols[0], config.cols[1] + 1))
    widths = rng.uniform(*config.room_size, size=cols)
    depths = rng.uniform(*config.room_size, size=rows)
    xs = np.concatenate([[0.0], np.cumsum(widths)])
    ys = np.concatenate([[0.0], np.cumsum(depths)])
    t, hgt = config.wall_thickness, config.wall_height
    types = _assign_room_types(rows * cols, rng)

    rooms: list[Room] = []
    cell_extent: list[tuple[float, float, float, float]] = []
    for r in range(rows):
        for c in range(cols):
            rt = cat.ROOM_TYPE_BY_NAME[types[len(rooms)]]
            x0, x1, y0, y1 = xs[c], xs[c + 1], ys[r], ys[r + 1]
            cell_extent.append((float(x0), float(y0), float(x1), float(y1)))
            rooms.append(
                Room(
                    index=len(rooms),
                    type=rt.name,
                    cell=(r, c),
                    extent=(round(x0 + t, 5), round(y0 + t, 5), round(x1 - t, 5), round(y1 - t, 5)),
                    wall_colour=str(rt.wall_colours[int(rng.integers(len(rt.wall_colours)))]),
                    floor_colour=rt.floor_colour,
                )
            )
    index_of = {room.cell: room.index for room in rooms}

    # DOORWAYS: one per edge, at a random place along the shared wall, clear of the corners.
    doors: list[Door] = []
    for a, b in _spanning_tree_and_loops(rows, cols, rng, config.loop_prob):
        ia, ib = index_of[a], index_of[b]
        margin = 0.35 + config.door_width / 2
        if a[0] == b[0]:  # side by side along x: the wall runs along y at x = xs[c+1]
            lo, hi = ys[a[0]] + margin, ys[a[0] + 1] - margin
            centre = (float(xs[b[1]]), float(rng.uniform(lo, hi)))
            axis = "y"
        else:  # one above the other: the wall runs along x at y = ys[r+1]
            lo, hi = xs[a[1]] + margin, xs[a[1] + 1] - margin
            centre = (float(rng.uniform(lo, hi)), float(ys[b[0]]))
            axis = "x"
        doors.append(Door((ia, ib), (round(centre[0], 5), round(centre[1], 5)), config.door_width,
                          axis))

    builder = _Builder()
    wall_rects: list[tuple[float, float, float, float, float]] = []
    for room in rooms:
        x0, y0, x1, y1 = cell_extent[room.index]
        # FLOOR: a thin box per room, coloured by the room type.
        builder.add(
            cat.BOX, ((x0 + x1) / 2, (y0 + y1) / 2, -0.05), ((x1 - x0) / 2, (y1 - y0) / 2, 0.05),
            0.0, room.floor_colour, cat.SEMANTIC_ID["floor"], room=room.index,
        )
        # WALLS: four per room, each split around the doorways that pierce it.
        sides = {
            "south": ("x", y0 + t / 2, x0, x1),
            "north": ("x", y1 - t / 2, x0, x1),
            "west": ("y", x0 + t / 2, y0, y1),
            "east": ("y", x1 - t / 2, y0, y1),
        }
        for axis, line, lo, hi in sides.values():
            gaps = []
            for d in doors:
                if room.index not in d.rooms or d.axis != axis:
                    continue
                along, across = ((d.center[0], d.center[1]) if axis == "x"
                                 else (d.center[1], d.center[0]))
                if abs(across - line) <= t:  # this door pierces this wall
                    gaps.append((along - d.width / 2, along + d.width / 2))
            cuts = [lo] + [v for g in sorted(gaps) for v in g] + [hi]
            for s0, s1 in zip(cuts[0::2], cuts[1::2]):
                if s1 - s0 < 1e-3:
                    continue
                mid, half = (s0 + s1) / 2, (s1 - s0) / 2
                if axis == "x":
                    pos, size = (mid, line, hgt / 2), (half, t / 2, hgt / 2)
                else:
                    pos, size = (line, mid, hgt / 2), (t / 2, half, hgt / 2)
                builder.add(cat.BOX, pos, size, 0.0, room.wall_colour, cat.SEMANTIC_ID["wall"],
                            room=room.index)
                wall_rects.append((pos[0], pos[1], size[0], size[1], 0.0))

    # FURNITURE: required then optional categories, against walls or free-standing.
    objects: list[SceneObject] = []
    obstacle_rects: list[tuple[float, float, float, float, float]] = []
    for room in rooms:
        rt = cat.ROOM_TYPE_BY_NAME[room.type]
        n_opt = int(rng.integers(config.objects_per_room[0], config.objects_per_room[1] + 1))
        opt = [str(o) for o in rng.permutation(rt.optional)[:n_opt]]
        placed: list[tuple[float, float, float, float]] = []  # axis-aligned bounds in this room
        for name in list(rt.required) + opt:
            obj = _place_object(
                cat.CATEGORY_BY_NAME[name], room, doors, placed, rng, len(objects), builder, config
            )
            if obj is None:
                continue
            objects.append(obj)
            if cat.CATEGORY_BY_NAME[name].obstacle:
                L, D, _ = obj.size
                obstacle_rects.append((obj.position[0], obj.position[1], L / 2, D / 2, obj.yaw))

    size = (float(xs[-1]), float(ys[-1]))
    grid = build_grid(size, config.grid_resolution, wall_rects, obstacle_rects, cell_extent,
                      config.agent_radius)
    # An object that cuts the house in two is dropped (rare); the navigable set is recomputed.
    grid, objects, builder = _ensure_connected(grid, objects, builder, doors, rooms, size,
                                               wall_rects, cell_extent, config)
    return House(
        scene_id=scene_id,
        seed=seed,
        grid_shape=(rows, cols),
        size=(round(size[0], 5), round(size[1], 5)),
        rooms=tuple(rooms),
        doors=tuple(doors),
        objects=tuple(objects),
        geoms=tuple(builder.geoms),
        grid=grid,
        wall_height=hgt,
        agent_radius=config.agent_radius,
    )


def _place_object(category, room, doors, placed, rng, index, builder, config):
    """Samples a pose for one object in a room; adds its geoms; returns None if nothing fits."""
    x0, y0, x1, y1 = room.extent
    lo, hi = np.array(category.size_min), np.array(category.size_max)
    L, D, H = (lo + rng.uniform(size=3) * (hi - lo)).tolist()
    colour = str(category.colours[int(rng.integers(len(category.colours)))])
    door_pts = [d.center for d in doors if room.index in d.rooms]
    clear = config.door_width / 2 + 0.8  # keep doorways and their approach free
    for _ in range(40):
        free_standing = category.name in ("rug", "coffee table", "dining table", "exercise ball",
                                          "table") and rng.random() < 0.7
        if free_standing:
            yaw = float(rng.integers(4)) * math.pi / 2
            hx, hy = (L / 2, D / 2) if int(round(yaw / (math.pi / 2))) % 2 == 0 else (D / 2, L / 2)
            if x1 - x0 < 2 * hx + 1.6 or y1 - y0 < 2 * hy + 1.6:
                continue
            cx = rng.uniform(x0 + hx + 0.8, x1 - hx - 0.8)
            cy = rng.uniform(y0 + hy + 0.8, y1 - hy - 0.8)
            z0 = 0.0
        else:
            # Back against a wall: the object's -y (its back) faces the wall.
            side = int(rng.integers(4))
            yaw = [0.0, math.pi, -math.pi / 2, math.pi / 2][side]  # south, north, west, east walls
            gap = 0.005 if category.wall_mounted else 0.02
            if side in (0, 1):
                hx, hy = L / 2, D / 2
                if x1 - x0 < 2 * hx + 0.2:
                    continue
                cx = rng.uniform(x0 + hx + 0.1, x1 - hx - 0.1)
                cy = y0 + hy + gap if side == 0 else y1 - hy - gap
            else:
                hx, hy = D / 2, L / 2
                if y1 - y0 < 2 * hy + 0.2:
                    continue
                cy = rng.uniform(y0 + hy + 0.1, y1 - hy - 0.1)
                cx = x0 + hx + gap if side == 2 else x1 - hx - gap
            z0 = float(rng.uniform(1.0, 1.3)) if category.wall_mounted else 0.0
        box = (cx - hx, cy - hy, cx + hx, cy + hy)
        near_door = any(
            max(box[0] - px, 0, px - box[2]) ** 2 + max(box[1] - py, 0, py - box[3]) ** 2 < clear**2
            for px, py in door_pts
        )
        # Wall-mounted objects only avoid other wall-mounted ones; floor ones avoid floor ones.
        overlap = any(
            box[0] < b[2] + 0.15 and b[0] < box[2] + 0.15
            and box[1] < b[3] + 0.15 and b[1] < box[3] + 0.15
            for b in placed if b[4] == category.wall_mounted
        )
        if near_door or overlap:
            continue
        placed.append((*box, category.wall_mounted))
        geoms = []
        c, s = math.cos(yaw), math.sin(yaw)
        for part in category.parts:
            px, py, pz = part.pos[0] * L, part.pos[1] * D, part.pos[2] * H
            if part.shape == cat.BOX:
                size = (part.size[0] * L, part.size[1] * D, part.size[2] * H)
            elif part.shape == cat.SPHERE:
                size = (min(part.size[0] * L, part.size[1] * D, part.size[2] * H), 0.0, 0.0)
            elif part.shape == cat.CAPSULE:
                r = min(part.size[0] * L, part.size[1] * D)
                size = (r, max(part.size[2] * H - r, 0.01), 0.0)
            else:
                size = (part.size[0] * L, part.size[1] * D, part.size[2] * H)
            wx, wy = cx + c * px - s * py, cy + s * px + c * py
            geoms.append(builder.add(part.shape, (wx, wy, z0 + pz), size, yaw, colour,
                                     cat.SEMANTIC_ID[category.name], instance=index,
                                     room=room.index))
        return SceneObject(
            index=index, category=category.name, colour=colour, room=room.index,
            position=(round(cx, 5), round(cy, 5), round(z0, 5)), yaw=round(yaw, 6),
            size=(round(L, 5), round(D, 5), round(H, 5)), geoms=tuple(geoms),
        )
    return None


def _ensure_connected(grid: Grid, objects, builder, doors, rooms, size, wall_rects, cell_extent,
                      config):
    """Drops obstacles, last placed first, until every room's floor is one navigable component."""
    def reachable_all(g: Grid) -> bool:
        comp = largest_component(g.navigable)
        present = set(np.unique(g.room_index[comp]).tolist())
        return all(r.index in present for r in rooms)

    while not reachable_all(grid) and objects:
        dropped = objects[-1]
        objects = objects[:-1]
        for gi in dropped.geoms:  # park the dropped object's geoms out of sight
            g = builder.geoms[gi]
            builder.geoms[gi] = dataclasses.replace(g, pos=(0.0, 0.0, -50.0), instance=-1)
        rects = [(o.position[0], o.position[1], o.size[0] / 2, o.size[1] / 2, o.yaw)
                 for o in objects if cat.CATEGORY_BY_NAME[o.category].obstacle]
        grid = build_grid(size, config.grid_resolution, wall_rects, rects, cell_extent,
                          config.agent_radius)
    if not reachable_all(grid):
        raise RuntimeError("generated house has rooms unreachable from each other")
    return grid, objects, builder
