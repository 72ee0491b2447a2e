"""Hand-made houses and paths, and synthetic path descriptions, for the annotator tests."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from phinav_jax.data.path_facts import Landmark, PathDescription, Segment, Stop
from phinav_jax.scenes import catalogue as cat
from phinav_jax.scenes.house import Door, Grid, House, Room, SceneObject

ROOM = 4.0  # metres per room cell
WALL = 0.1  # each room's own wall thickness
RES = 0.1  # grid resolution


def _mark(mask: np.ndarray, x0: float, y0: float, x1: float, y1: float) -> None:
    """Marks every cell whose square overlaps the axis-aligned box [x0, x1] x [y0, y1]."""
    h, w = mask.shape
    xs = (np.arange(w) + 0.5) * RES
    ys = (np.arange(h) + 0.5) * RES
    cols = (xs + RES / 2 > x0 + 1e-9) & (xs - RES / 2 < x1 - 1e-9)
    rows = (ys + RES / 2 > y0 + 1e-9) & (ys - RES / 2 < y1 - 1e-9)
    mask[np.ix_(rows, cols)] = True


def make_house(
    types: list[list[str]],
    doors: list[tuple[tuple[int, int], tuple[int, int], float]],
    objects: list[tuple[str, str, tuple[float, float], float, tuple[float, float, float]]],
) -> House:
    """A grid of ROOM x ROOM rooms with doorways and axis-aligned objects.

    Args:
      types: room types per (row, col); row r spans y in [r*ROOM, (r+1)*ROOM].
      doors: ((row, col), (row, col), offset along the shared wall from the cell's start).
      objects: (category, colour, (x, y), yaw, (L, D, H)); yaw a multiple of pi/2.
    """
    rows, cols = len(types), len(types[0])
    size = (cols * ROOM, rows * ROOM)
    shape = (round(size[1] / RES), round(size[0] / RES))
    occupied = np.zeros(shape, dtype=bool)
    room_index = np.full(shape, -1, dtype=np.int16)
    rooms, index_of = [], {}
    for r in range(rows):
        for c in range(cols):
            x0, y0 = c * ROOM, r * ROOM
            index_of[(r, c)] = len(rooms)
            rt = cat.ROOM_TYPE_BY_NAME[types[r][c]]
            rooms.append(Room(len(rooms), rt.name, (r, c),
                              (x0 + WALL, y0 + WALL, x0 + ROOM - WALL, y0 + ROOM - WALL),
                              rt.wall_colours[0], rt.floor_colour))
            room_index[round(y0 / RES): round((y0 + ROOM) / RES),
                       round(x0 / RES): round((x0 + ROOM) / RES)] = len(rooms) - 1
            _mark(occupied, x0, y0, x0 + ROOM, y0 + WALL)
            _mark(occupied, x0, y0 + ROOM - WALL, x0 + ROOM, y0 + ROOM)
            _mark(occupied, x0, y0, x0 + WALL, y0 + ROOM)
            _mark(occupied, x0 + ROOM - WALL, y0, x0 + ROOM, y0 + ROOM)
    door_list = []
    for a, b, offset in doors:
        if a[0] == b[0]:  # side by side: the wall runs along y
            centre, axis = (max(a[1], b[1]) * ROOM, a[0] * ROOM + offset), "y"
            gap = (centre[0] - WALL, centre[1] - 0.5, centre[0] + WALL, centre[1] + 0.5)
        else:
            centre, axis = (a[1] * ROOM + offset, max(a[0], b[0]) * ROOM), "x"
            gap = (centre[0] - 0.5, centre[1] - WALL, centre[0] + 0.5, centre[1] + WALL)
        door_list.append(Door((index_of[a], index_of[b]), centre, 1.0, axis))
        h, w = shape
        xs, ys = (np.arange(w) + 0.5) * RES, (np.arange(h) + 0.5) * RES
        occupied[np.ix_((ys > gap[1]) & (ys < gap[3]), (xs > gap[0]) & (xs < gap[2]))] = False
    objs = []
    for k, (category, colour, (x, y), yaw, dims) in enumerate(objects):
        assert colour in cat.CATEGORY_BY_NAME[category].colours, (category, colour)
        room = int(room_index[int(y / RES), int(x / RES)])
        objs.append(SceneObject(k, category, colour, room, (x, y, 0.0), yaw, dims, ()))
        if cat.CATEGORY_BY_NAME[category].obstacle:
            quarter = round(yaw / (math.pi / 2)) % 2
            hx, hy = (dims[0] / 2, dims[1] / 2) if quarter == 0 else (dims[1] / 2, dims[0] / 2)
            _mark(occupied, x - hx, y - hy, x + hx, y + hy)
    free = ~occupied
    navigable = free.copy()
    for dr in (-2, -1, 0, 1, 2):  # free with a two-cell margin
        for dc in (-2, -1, 0, 1, 2):
            navigable &= np.roll(np.roll(free, dr, 0), dc, 1)
    grid = Grid((0.0, 0.0), RES, occupied, navigable, room_index)
    return House("hand", 0, (rows, cols), size, tuple(rooms), tuple(door_list), tuple(objs), (),
                 grid, 2.6, 0.1)


def walk(start: tuple[float, float], heading: float, actions: list[int]):
    """Poses of an action sequence without collisions: ([T, 3] locations, [T] headings)."""
    x, y, h = start[0], start[1], heading
    locs, heads = [(x, y, 0.0)], [h]
    for a in actions:
        if a == 1:
            x, y = x + 0.25 * math.cos(h), y + 0.25 * math.sin(h)
        elif a == 2:
            h += math.radians(15.0)
        elif a == 3:
            h -= math.radians(15.0)
        locs.append((x, y, 0.0))
        heads.append(h)
    return np.array(locs), np.array(heads)


def two_room_house() -> House:
    """A living room (west) and a kitchen (east) joined by a doorway at (4.0, 2.0)."""
    pi = math.pi
    return make_house(
        [["living room", "kitchen"]],
        [((0, 0), (0, 1), 2.0)],
        [
            ("sofa", "red", (3.0, 3.43), pi, (1.8, 0.9, 0.9)),
            ("lamp", "white", (0.4, 1.5), 0.0, (0.4, 0.4, 1.6)),
            ("armchair", "orange", (2.5, 0.55), 0.0, (0.8, 0.8, 0.95)),
            ("cabinet", "grey", (4.6, 0.345), 0.0, (1.0, 0.45, 1.2)),  # behind the wall
            ("counter", "white", (7.58, 1.8), pi / 2, (2.0, 0.6, 0.9)),
            ("fridge", "silver", (6.4, 3.53), pi, (0.8, 0.7, 1.8)),
        ],
    )


# From (1.5, 2.0) facing +x: 16 steps east through the doorway, a left turn, 5 steps north.
TWO_ROOM_START = ((1.5, 2.0), 0.0)
TWO_ROOM_ACTIONS = [1] * 16 + [2] * 6 + [1] * 5 + [0]


def two_door_house() -> House:
    """A hallway (south) and a bedroom (north) joined by two doorways, at x = 1.0 and x = 3.0."""
    return make_house(
        [["hallway"], ["bedroom"]],
        [((0, 0), (1, 0), 1.0), ((0, 0), (1, 0), 3.0)],
        [("bed", "white", (2.0, 7.0), math.pi, (2.0, 1.5, 0.6)),
         ("plant", "green", (3.6, 0.45), 0.0, (0.6, 0.6, 1.2))],
    )


# From (0.4, 3.5) facing +x: past the first doorway (on the left), a left turn through the second.
TWO_DOOR_START = ((0.4, 3.5), 0.0)
TWO_DOOR_ACTIONS = [1] * 10 + [2] * 6 + [1] * 6 + [0]


def random_description(rng: np.random.Generator) -> PathDescription:
    """A plausible synthetic description (no house): 1 to 6 segments through furnished rooms.

    Each room gets its own objects (unique categories); a landmark may be seen again later from
    another side, as on a real path.
    """
    types = [r.name for r in cat.ROOM_TYPES]
    n_seg = int(rng.choice([1, 2, 3, 4, 5, 6], p=[0.08, 0.22, 0.3, 0.22, 0.12, 0.06]))
    pools: dict[str, list[tuple[str, str, int]]] = {}

    def pool(room: str) -> list[tuple[str, str, int]]:
        if room not in pools:
            rt = cat.ROOM_TYPE_BY_NAME[room]
            names = list(rt.required) + [str(c) for c in rng.permutation(rt.optional)]
            names = names[: int(rng.integers(2, 6))]
            base = 100 * len(pools)
            pools[room] = [(c, str(rng.choice(cat.CATEGORY_BY_NAME[c].colours)), base + k)
                           for k, c in enumerate(names)]
        return pools[room]

    def lms(room: str, n: int, passed: bool | None = None) -> tuple[Landmark, ...]:
        objs = pool(room)
        out = []
        for k in rng.permutation(len(objs))[: min(n, len(objs))]:
            c, colour, idx = objs[int(k)]
            out.append(Landmark(
                c, colour, str(rng.choice(["ahead", "left", "right", "behind"])),
                round(float(rng.uniform(0.2, 3.5)), 3), room,
                bool(rng.random() < 0.5) if passed is None else passed,
                round(float(rng.uniform(0.1, 1.5)), 4), idx))
        return tuple(sorted(out, key=lambda x: -x.salience))

    room = str(rng.choice(types))
    start_room, rooms = room, [room]
    start_lms = lms(room, int(rng.integers(0, 5)), False)
    segs = []
    for i in range(n_seg):
        entered = None
        if i > 0 and rng.random() < 0.55:
            entered = str(rng.choice([t for t in types if t != room]))
            room = entered
            rooms.append(room)
        turn = str(rng.choice(["left", "right", "slight left", "slight right", "around", "none"],
                              p=[0.3, 0.3, 0.07, 0.07, 0.06, 0.2]))
        if i > 0 and entered is None and turn == "none":
            turn = "left"
        deg = {"none": 0.0, "left": 90.0, "right": -90.0, "slight left": 45.0,
               "slight right": -45.0, "around": 180.0}[turn]
        door_side = None if entered is None else (turn if turn in ("left", "right") else "ahead")
        ordinal = int(rng.choice([1, 1, 2, 3])) if door_side in ("left", "right") else None
        anchor = lms(room, 1, False) if rng.random() < 0.4 else ()
        segs.append(Segment(turn, deg, round(float(rng.uniform(0.5, 7.0)), 3), room, entered,
                            False, lms(room, int(rng.integers(0, 5))),
                            anchor[0] if anchor else None, door_side, ordinal, 0, 0))
    segs = [dataclasses.replace(s, exits_room=j + 1 < len(segs) and
                                segs[j + 1].room_entered is not None)
            for j, s in enumerate(segs)]
    near = lms(room, 1, False) if rng.random() < 0.85 else ()
    relation = str(rng.choice(["next to", "in front of", "beside", "past"])) if near else None
    around = lms(room, int(rng.integers(0, 4)), False)
    stop = Stop(room, near[0] if near else None, relation, around)
    return PathDescription("synthetic", start_room, start_lms, tuple(segs), stop, tuple(rooms),
                           round(sum(s.length for s in segs), 3))
