"""What is really along an expert path: rooms entered, turns at decision points, landmarks in view.

`describe_path` reads a house and the poses of a path and returns a `PathDescription`, the facts
that the annotator (`phinav_jax.data.annotator`) puts into words. Nothing here is random.
"""

from __future__ import annotations

import dataclasses
import math
from collections import Counter
from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np

from phinav_jax.scenes.house import House

VIEW_RANGE = 4.0  # metres from the agent to an object's centre
HALF_FOV = math.radians(45.0)  # half of the 90 degree horizontal field of view
DECISION_TURN = 45.0  # degrees of net heading change that make a decision point
SMALL_TURN = 20.0  # degrees; a smaller net change is no turn at all
TURN_MERGE_GAP = 0.5  # metres walked between turn steps of one sign that still make one turn
DOOR_MERGE_GAP = 0.75  # metres between a turn and a doorway crossing that make one decision
ANCHOR_RANGE = 2.0  # metres: a landmark this close to a decision point anchors it ("at the X")
STOP_RANGE = 3.0  # metres: the farthest landmark the stop may be described by
DOOR_PASS_RANGE = 1.5  # metres: doorways passed this close are counted ("the second door")
MERGE_SEGMENT = 0.3  # metres: decision points closer than this are one
MAX_LANDMARKS = 4  # kept per segment, at the start and at the stop, most salient first

TURNS = ("none", "left", "right", "slight left", "slight right", "around")
SIDES = ("ahead", "left", "right", "behind")
RELATIONS = ("next to", "in front of", "beside", "past")


@dataclasses.dataclass(frozen=True)
class Landmark:
    """One object as seen from the path."""

    category: str  # catalogue category, e.g. "armchair"
    colour: str  # catalogue colour word
    side: str  # ahead | left | right | behind, from the agent's heading when closest
    distance: float  # metres from the agent to the object's footprint when closest
    room: str  # type of the room the object stands in
    passed: bool  # the agent walked by it: it is behind the agent at the segment's end
    salience: float  # size x rarity in the house x closeness; larger is more noticeable
    object_index: int


@dataclasses.dataclass(frozen=True)
class Segment:
    """One leg of the path, from one decision point to the next."""

    turn: str  # one of TURNS: the turn that begins the segment
    turn_degrees: float  # signed net heading change of that turn, positive to the left
    length: float  # metres walked
    room: str  # type of the room the segment walks through
    room_entered: str | None  # room type entered through a doorway as the segment begins
    exits_room: bool  # the segment ends at a doorway: the next one enters another room
    landmarks: tuple[Landmark, ...]  # in view along the segment, most salient first
    anchor: Landmark | None  # a landmark by the decision point ("turn left at the plant")
    door_side: str | None  # where the doorway taken at the start was: ahead | left | right
    door_ordinal: int | None  # 1-based: the doorway taken is the k-th on door_side since the
    # previous decision point; None unless the segment turns left or right into a room
    start_step: int
    end_step: int


@dataclasses.dataclass(frozen=True)
class Stop:
    """Where the path ends."""

    room: str  # goal room type
    landmark: Landmark | None  # nearest visible landmark within STOP_RANGE that has a relation
    relation: str | None  # one of RELATIONS, the stop's relation to `landmark`
    landmarks: tuple[Landmark, ...]  # visible from the stop (all around), most salient first


@dataclasses.dataclass(frozen=True)
class PathDescription:
    """The facts of one path that an annotator may describe."""

    scene_id: str
    start_room: str
    start_landmarks: tuple[Landmark, ...]  # visible all around the start pose, sides from it
    segments: tuple[Segment, ...]
    stop: Stop
    rooms: tuple[str, ...]  # room types in the order visited (start room first)
    path_length: float  # metres

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON types only (lists, dicts, str, float, int, bool, None)."""
        return _jsonable(dataclasses.asdict(self))

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PathDescription:
        """Inverse of `to_dict`."""

        def lm(x: dict[str, Any] | None) -> Landmark | None:
            return None if x is None else Landmark(**x)

        segments = tuple(
            Segment(**{**s, "landmarks": tuple(lm(x) for x in s["landmarks"]),
                       "anchor": lm(s["anchor"])})
            for s in d["segments"]
        )
        st = d["stop"]
        stop = Stop(st["room"], lm(st["landmark"]), st["relation"],
                    tuple(lm(x) for x in st["landmarks"]))
        return cls(d["scene_id"], d["start_room"], tuple(lm(x) for x in d["start_landmarks"]),
                   segments, stop, tuple(d["rooms"]), float(d["path_length"]))

    def all_landmarks(self) -> Iterator[Landmark]:
        """Every landmark of the description (with repeats): start, segments, anchors, stop."""
        yield from self.start_landmarks
        for seg in self.segments:
            yield from seg.landmarks
            if seg.anchor is not None:
                yield seg.anchor
        if self.stop.landmark is not None:
            yield self.stop.landmark
        yield from self.stop.landmarks


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    return x


def _wrap(a: np.ndarray | float) -> np.ndarray:
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def turn_word(degrees: float) -> str:
    """The turn word of a signed net heading change (positive to the left)."""
    a = abs(degrees)
    if a < SMALL_TURN:
        return "none"
    d = "left" if degrees > 0 else "right"
    if a < 60.0:
        return f"slight {d}"
    if a < 135.0:
        return d
    return "around"


def side_word(bearing: float) -> str:
    """ahead | left | right | behind for a bearing (radians, positive to the left of heading)."""
    a = abs(float(bearing))
    if a <= math.radians(45.0):
        return "ahead"
    if a >= math.radians(135.0):
        return "behind"
    return "left" if bearing > 0 else "right"


class _Sight:
    """Distances, bearings and line of sight from agent poses to every object of a house."""

    def __init__(self, house: House):
        self.house = house
        objs = house.objects
        self.centre = np.array([o.position[:2] for o in objs], dtype=np.float64).reshape(-1, 2)
        self.half = np.array([(o.size[0] / 2, o.size[1] / 2) for o in objs]).reshape(-1, 2)
        yaw = np.array([o.yaw for o in objs], dtype=np.float64)
        self.cos, self.sin = np.cos(yaw), np.sin(yaw)
        counts = Counter(o.category for o in objs)
        size = np.array([math.sqrt(max(o.size[0], o.size[1]) * max(o.size[2], 0.3)) for o in objs])
        rarity = np.array([1.0 / math.sqrt(counts[o.category]) for o in objs])
        self.static_salience = (size * rarity).reshape(-1)  # [N]

    def edge_distance(self, p: np.ndarray) -> np.ndarray:
        """[T, 2] points -> [T, N] distance to each object's footprint rectangle."""
        rel = p[:, None, :] - self.centre[None]  # [T, N, 2]
        u = self.cos * rel[..., 0] + self.sin * rel[..., 1]
        v = -self.sin * rel[..., 0] + self.cos * rel[..., 1]
        du = np.maximum(np.abs(u) - self.half[:, 0], 0.0)
        dv = np.maximum(np.abs(v) - self.half[:, 1], 0.0)
        return np.hypot(du, dv)

    def line_of_sight(self, p: np.ndarray, o: np.ndarray) -> np.ndarray:
        """[P, 2] agent points, [P] object ids -> [P] bool: nothing occupied but the object."""
        grid = self.house.grid
        res = grid.resolution
        if len(p) == 0:
            return np.zeros(0, dtype=bool)
        k = math.ceil(VIEW_RANGE / (0.5 * res)) + 2
        f = np.linspace(0.0, 1.0, k)  # [K]
        target = self.centre[o]  # [P, 2]
        pts = p[:, None, :] + (target - p)[:, None, :] * f[None, :, None]  # [P, K, 2]
        cells = grid.world_to_cell(pts)  # [P, K, 2]
        h, w = grid.occupied.shape
        inside = (cells[..., 0] >= 0) & (cells[..., 0] < h) & (cells[..., 1] >= 0)
        inside &= cells[..., 1] < w
        rc = np.clip(cells, 0, [h - 1, w - 1])
        occ = np.where(inside, grid.occupied[rc[..., 0], rc[..., 1]], True)  # [P, K]
        # The object's own cells: those whose square overlaps its footprint (as rasterised).
        centres = grid.cell_to_world(cells)
        rel = centres - target[:, None, :]
        c, s = self.cos[o][:, None], self.sin[o][:, None]
        u = c * rel[..., 0] + s * rel[..., 1]
        v = -s * rel[..., 0] + c * rel[..., 1]
        pad = 0.5 * res * (np.abs(c) + np.abs(s)) + 1e-6
        own = (np.abs(u) <= self.half[o, 0][:, None] + pad)
        own &= np.abs(v) <= self.half[o, 1][:, None] + pad
        near = np.linalg.norm(pts - p[:, None, :], axis=-1) < max(self.house.agent_radius, res)
        return ~np.any(occ & ~own & ~near, axis=1)

    def look(self, loc: np.ndarray, heading: np.ndarray) -> dict[str, np.ndarray]:
        """Per pose and object: centre distance, edge distance, bearing, and sight (in range, LOS).

        Args:
          loc: [T, 2] agent (x, y).
          heading: [T] yaw.

        Returns:
          dist, edge, bearing: [T, N] float; sight: [T, N] bool (within VIEW_RANGE, in line of
          sight, any direction); in_view: [T, N] bool (sight and inside the field of view).
        """
        rel = self.centre[None] - loc[:, None, :]  # [T, N, 2]
        dist = np.linalg.norm(rel, axis=-1)
        bearing = _wrap(np.arctan2(rel[..., 1], rel[..., 0]) - heading[:, None])
        sight = dist <= VIEW_RANGE
        ti, oi = np.nonzero(sight)
        sight[ti, oi] = self.line_of_sight(loc[ti], oi)
        return {
            "dist": dist,
            "edge": self.edge_distance(loc),
            "bearing": bearing,
            "sight": sight,
            "in_view": sight & (np.abs(bearing) <= HALF_FOV),
        }


def _turn_events(turning: np.ndarray, dh: np.ndarray, s: np.ndarray) -> list[tuple]:
    """Runs of same-sign turn steps, short walks allowed between them: (start, end, degrees).

    Args:
      turning: [T-1] bool, step t is a turn; dh: [T-1] its heading change; s: [T] metres walked.
    """
    events = []
    n = len(turning)
    t = 0
    while t < n:
        if not turning[t]:
            t += 1
            continue
        sign = np.sign(dh[t])
        start, last, total, u = t, t, 0.0, t
        while u < n:
            if turning[u]:
                if np.sign(dh[u]) != sign:
                    break
                total += dh[u]
                last, u = u, u + 1
                continue
            v = u
            while v < n and not turning[v] and s[v] - s[last + 1] <= TURN_MERGE_GAP:
                v += 1
            same = v < n and turning[v] and np.sign(dh[v]) == sign
            if same and s[v] - s[last + 1] <= TURN_MERGE_GAP:
                u = v
                continue
            break
        events.append((start, last + 1, math.degrees(total)))
        t = last + 1
    return events


def describe_path(
    house: House,
    locations: np.ndarray,
    headings: np.ndarray,
    actions: Sequence[int] | None = None,
) -> PathDescription:
    """Extracts the rooms, decision points, landmarks in view and the stop of a path.

    Args:
      house: the scene.
      locations: [T, 3] (or [T, 2]) agent positions, one per step of the path.
      headings: [T] agent yaws in radians (0 faces +x, positive turns left).
      actions: optional [T - 1] or [T] actions (0 STOP, 1 FORWARD, 2 TURN_LEFT, 3 TURN_RIGHT);
        when given they decide which steps are turns, otherwise heading changes do.

    Returns:
      The path's description, deterministic for the inputs.
    """
    loc = np.asarray(locations, dtype=np.float64)
    if loc.ndim != 2 or loc.shape[1] not in (2, 3) or len(loc) == 0:
        raise ValueError(f"locations must be [T, 3], got {loc.shape}")
    loc = loc[:, :2]
    head = np.asarray(headings, dtype=np.float64).reshape(-1)
    if head.shape[0] != loc.shape[0]:
        raise ValueError(f"headings {head.shape} do not match locations {loc.shape}")
    n_steps = len(loc)
    step = np.linalg.norm(np.diff(loc, axis=0), axis=1)  # [T-1]
    s = np.concatenate([[0.0], np.cumsum(step)])  # [T] metres walked
    dh = _wrap(np.diff(head))  # [T-1]
    if actions is not None:
        act = np.asarray(actions, dtype=np.int64).reshape(-1)
        if len(act) not in (n_steps - 1, n_steps) or np.any((act < 0) | (act > 3)):
            raise ValueError(f"actions must be [T-1] or [T] values in 0..3, got {act.shape}")
        turning = np.isin(act[: n_steps - 1], (2, 3))
    else:
        turning = np.abs(dh) > 1e-3
    dh = np.where(turning, dh, 0.0)

    sight = _Sight(house)
    view = sight.look(loc, head)
    room_type = [r.type for r in house.rooms]

    # ROOMS: the last valid room under the agent at each pose, and the entries into new ones.
    under = np.asarray(house.grid.room_at(loc)).reshape(-1)
    valid = np.nonzero(under >= 0)[0]
    current = int(under[valid[0]]) if len(valid) else -1
    room_now = np.empty(n_steps, dtype=np.int64)
    entries: list[tuple[int, int]] = []
    for t in range(n_steps):
        if under[t] >= 0 and under[t] != current:
            current = int(under[t])
            entries.append((t, current))
        room_now[t] = current
    if current < 0:
        raise ValueError("the path never stands in a room")

    # DECISION POINTS: big turns, doorway crossings (with any turn next to them), a first turn.
    events = _turn_events(turning, dh, s)
    used: set[int] = set()
    # [pose index, turn degrees, entered room, entry pose, pose where the walking starts]
    bounds: list[list[Any]] = []
    for t_e, room in entries:
        best, best_gap = None, DOOR_MERGE_GAP
        for k, (a, b, d) in enumerate(events):
            if k in used or abs(d) < SMALL_TURN:
                continue
            gap = max(0.0, s[a] - s[t_e], s[t_e] - s[b])
            if gap <= best_gap:
                best, best_gap = k, gap
        if best is None:
            bounds.append([t_e, 0.0, room, t_e, t_e])
        else:
            used.add(best)
            a, b, d = events[best]
            bounds.append([min(a, t_e), d, room, t_e, max(b, t_e)])
    for k, (a, b, d) in enumerate(events):
        if k not in used and (abs(d) >= DECISION_TURN or (s[a] == 0.0 and abs(d) >= SMALL_TURN)):
            bounds.append([a, d, None, None, b])
    bounds.sort(key=lambda b: b[0])
    merged: list[list[Any]] = [[0, 0.0, None, None, 0]]
    for b in bounds:
        prev = merged[-1]
        if s[b[0]] - s[prev[0]] < MERGE_SEGMENT:
            prev[1] += b[1]
            prev[4] = max(prev[4], b[4])
            if b[2] is not None:
                prev[2], prev[3] = b[2], b[3]
        else:
            merged.append(b)

    # SEGMENTS
    segments: list[Segment] = []
    taken_doors: list[int | None] = []
    for i, (a, deg, entered, t_e, walk) in enumerate(merged):
        end = merged[i + 1][0] if i + 1 < len(merged) else n_steps - 1
        walk = min(walk, end)
        door_side = door_ordinal = None
        door = None
        if entered is not None:
            door = _nearest_door(house, loc[t_e])
            if door is not None:
                bearing = _bearing(loc[a], head[a], np.array(house.doors[door].center))
                door_side = side_word(bearing) if side_word(bearing) != "behind" else "ahead"
            word = turn_word(deg)
            if door is not None and word in ("left", "right") and door_side == word and i > 0:
                prev_a = merged[i - 1][0]
                door_ordinal = 1 + _doors_passed(house, loc, head, prev_a, a, word, door)
        taken_doors.append(door)
        room = entered if entered is not None else int(room_now[a])
        segments.append(
            Segment(
                turn=turn_word(deg),
                turn_degrees=round(float(deg), 3),
                length=round(float(s[end] - s[a]), 3),
                room=room_type[room],
                room_entered=None if entered is None else room_type[entered],
                exits_room=i + 1 < len(merged) and merged[i + 1][2] is not None,
                landmarks=_along(house, sight, view, walk, end),
                anchor=_anchor(house, sight, view, a) if i > 0 or deg != 0.0 else None,
                door_side=door_side,
                door_ordinal=door_ordinal,
                start_step=int(a),
                end_step=int(end),
            )
        )

    # STOP
    last = n_steps - 1
    around = np.nonzero(view["sight"][last])[0]
    stop_lm, relation = None, None
    for o in sorted(around, key=lambda o: view["edge"][last, o]):
        rel = _relation(view, int(o), last)
        if rel is not None:
            stop_lm = _landmark(house, sight, view, int(o), last, passed=rel == "past")
            relation = rel
            break
    stop = Stop(
        room=room_type[int(room_now[last])],
        landmark=stop_lm,
        relation=relation,
        landmarks=_top(house, sight, view, around, last),
    )
    start_rooms = [room_type[int(room_now[0])]] + [room_type[r] for _, r in entries]
    return PathDescription(
        scene_id=house.scene_id,
        start_room=room_type[int(room_now[0])],
        start_landmarks=_top(house, sight, view, np.nonzero(view["sight"][0])[0], 0),
        segments=tuple(segments),
        stop=stop,
        rooms=tuple(start_rooms),
        path_length=round(float(s[-1]), 3),
    )


def _bearing(p: np.ndarray, heading: float, q: np.ndarray) -> float:
    d = q - p
    return float(_wrap(math.atan2(d[1], d[0]) - heading))


def _nearest_door(house: House, p: np.ndarray) -> int | None:
    if not house.doors:
        return None
    d = [np.hypot(*(np.array(door.center) - p)) for door in house.doors]
    return int(np.argmin(d))


def _doors_passed(house, loc, head, a: int, b: int, side: str, taken: int) -> int:
    """Doorways on `side` passed (not crossed) between poses a and b, other than `taken`."""
    n = 0
    for k, door in enumerate(house.doors):
        if k == taken:
            continue
        c = np.array(door.center)
        d = np.linalg.norm(loc[a : b + 1] - c, axis=1)
        t = a + int(np.argmin(d))
        if d.min() <= DOOR_PASS_RANGE and d.min() > 0.3 and t < b:
            n += side_word(_bearing(loc[t], head[t], c)) == side
    return n


def _landmark(house, sight, view, o: int, t: int, passed: bool) -> Landmark:
    obj = house.objects[o]
    edge = float(view["edge"][t, o])
    return Landmark(
        category=obj.category,
        colour=obj.colour,
        side=side_word(view["bearing"][t, o]),
        distance=round(edge, 3),
        room=house.rooms[obj.room].type,
        passed=bool(passed),
        salience=round(float(sight.static_salience[o] / (1.0 + 0.5 * edge)), 4),
        object_index=int(o),
    )


def _top(house, sight, view, candidates: np.ndarray, t: int) -> tuple[Landmark, ...]:
    """The most salient of `candidates` as seen from pose t."""
    lms = [_landmark(house, sight, view, int(o), t, passed=False) for o in candidates]
    lms.sort(key=lambda x: (-x.salience, x.object_index))
    return tuple(lms[:MAX_LANDMARKS])


def _along(house, sight, view, a: int, b: int) -> tuple[Landmark, ...]:
    """Landmarks in view along poses a..b, described where they come closest."""
    seen = np.nonzero(view["in_view"][a : b + 1].any(axis=0))[0]
    lms = []
    for o in seen:
        edge = np.where(view["sight"][a : b + 1, o], view["edge"][a : b + 1, o], np.inf)
        t = a + int(np.argmin(edge))
        passed = abs(view["bearing"][b, o]) > math.radians(100.0) and b > a
        lms.append(_landmark(house, sight, view, int(o), t, passed))
    lms.sort(key=lambda x: (-x.salience, x.object_index))
    return tuple(lms[:MAX_LANDMARKS])


def _anchor(house, sight, view, t: int) -> Landmark | None:
    near = np.nonzero(view["sight"][t] & (view["edge"][t] <= ANCHOR_RANGE))[0]
    top = _top(house, sight, view, near, t)
    return top[0] if top else None


def _relation(view, o: int, t: int) -> str | None:
    """The stop's relation to object o, or None if no relation word fits."""
    edge = float(view["edge"][t, o])
    bearing = abs(float(view["bearing"][t, o]))
    seen_before = bool(view["in_view"][:t, o].any())
    if edge > STOP_RANGE:
        return None
    if bearing <= math.radians(45.0):
        return "in front of"
    if edge <= 0.8:
        return "next to"
    if bearing >= math.radians(120.0):
        return "past" if seen_before else None
    return "beside"
