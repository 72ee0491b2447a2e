"""MJCF export of a house over a fixed geom budget, and the per-scene arrays the MJX env reads.

Every scene of a dataset is the same template (the same number of boxes, spheres, capsules and
ellipsoids, then the agent), so a batch of different houses is one `vmap` over model fields.
Unused slots are parked far below the floor. The agent is a sphere on slide-x, slide-y and yaw
joints carrying the monocular camera and the four panorama cameras.
"""

from __future__ import annotations

import dataclasses
import math
from xml.sax.saxutils import quoteattr

import numpy as np

from phinav_jax.scenes import catalogue as cat
from phinav_jax.scenes.house import House

PARK_Z = -50.0
AGENT_BODY = "agent"
PANORAMA_HEADINGS_DEG = (0, 90, 180, 270)  # front, left, back, right (yaw is counter-clockwise)


@dataclasses.dataclass(frozen=True)
class GeomBudget:
    """How many slots of each geom type the template has."""

    box: int
    sphere: int
    capsule: int
    ellipsoid: int

    def counts(self) -> tuple[int, int, int, int]:
        return (self.box, self.sphere, self.capsule, self.ellipsoid)

    @property
    def total(self) -> int:
        return sum(self.counts())

    @staticmethod
    def fitting(houses: list[House], slack: float = 0.0) -> "GeomBudget":
        """The smallest budget that holds every house (plus a relative slack)."""
        need = np.zeros(4, dtype=np.int64)
        for h in houses:
            need = np.maximum(need, _type_counts(h))
        need = np.ceil(need * (1.0 + slack)).astype(np.int64)
        return GeomBudget(*(max(int(n), 1) for n in need))


@dataclasses.dataclass(frozen=True)
class CameraConfig:
    """Pinhole camera on the agent: square pixels, HFOV in degrees, height above the floor."""

    width: int = 64
    height: int = 64
    hfov_deg: float = 90.0
    camera_height: float = 1.25  # VLN-CE's sensor height (metres)

    @property
    def vfov_deg(self) -> float:
        half = math.radians(self.hfov_deg) / 2
        return math.degrees(2 * math.atan(math.tan(half) * self.height / self.width))

    @property
    def focal_px(self) -> float:
        return (self.width / 2) / math.tan(math.radians(self.hfov_deg) / 2)


def _type_counts(house: House) -> np.ndarray:
    return np.array([sum(g.type == t for g in house.geoms) for t in cat.GEOM_TYPES])


def template_slots(house: House, budget: GeomBudget) -> np.ndarray:
    """[len(house.geoms)] slot of each house geom in the template (types laid out in order)."""
    counts = _type_counts(house)
    if np.any(counts > np.array(budget.counts())):
        raise ValueError(
            f"scene {house.scene_id}: geoms per type {counts.tolist()} exceed the budget "
            f"{list(budget.counts())} (box, sphere, capsule, ellipsoid)"
        )
    starts = np.concatenate([[0], np.cumsum(budget.counts())[:-1]])
    used = np.zeros(4, dtype=np.int64)
    slots = np.zeros(len(house.geoms), dtype=np.int64)
    for i, g in enumerate(house.geoms):
        k = cat.GEOM_TYPES.index(g.type)
        slots[i] = starts[k] + used[k]
        used[k] += 1
    return slots


def _fmt(v) -> str:
    return " ".join(f"{float(x):.5g}" for x in v)


def _yaw_quat(yaw: float) -> tuple[float, float, float, float]:
    return (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))


def _mj_size(g_type: str, size) -> tuple[float, ...]:
    if g_type == cat.SPHERE:
        return (size[0],)
    if g_type == cat.CAPSULE:
        return (size[0], size[1])
    return tuple(size)


def to_mjcf(house: House | None, budget: GeomBudget, camera: CameraConfig = CameraConfig(),
            agent_radius: float | None = None) -> str:
    """The house as standalone MJCF text over `budget`; deterministic.

    With `house=None` every slot is parked: the template that the MJX env compiles once.
    """
    by_slot: dict[int, int] = {}
    if house is not None:
        by_slot = {int(s): i for i, s in enumerate(template_slots(house, budget))}
        agent_radius = house.agent_radius
    if agent_radius is None:
        raise ValueError("to_mjcf needs a house or an agent_radius")
    name = house.scene_id if house is not None else "template"
    lines = [
        f"<mujoco model={quoteattr('phinav ' + name)}>",
        '  <compiler angle="radian"/>',
        '  <option timestep="0.02" gravity="0 0 0"/>',
        '  <visual><headlight ambient="0.4 0.4 0.4" diffuse="0.6 0.6 0.6"/></visual>',
        '  <asset><material name="matte" specular="0" shininess="0"/></asset>',
        '  <default><geom material="matte" contype="1" conaffinity="1"/></default>',
        "  <worldbody>",
    ]
    slot = 0
    for k, g_type in enumerate(cat.GEOM_TYPES):
        for _ in range(budget.counts()[k]):
            i = by_slot.get(slot)
            if i is None or house.geoms[i].pos[2] <= PARK_Z + 1:
                size = {cat.SPHERE: (0.01,), cat.CAPSULE: (0.01, 0.01)}.get(g_type, (0.01,) * 3)
                lines.append(
                    f'    <geom name="slot{slot}" type="{g_type}" pos="0 0 {PARK_Z:g}" '
                    f'size="{_fmt(size)}" rgba="0 0 0 1" contype="0" conaffinity="0"/>'
                )
            else:
                g = house.geoms[i]
                lines.append(
                    f'    <geom name="slot{slot}" type="{g_type}" pos="{_fmt(g.pos)}" '
                    f'quat="{_fmt(_yaw_quat(g.yaw))}" size="{_fmt(_mj_size(g_type, g.size))}" '
                    f'rgba="{_fmt(g.rgba)}"/>'
                )
            slot += 1
    r = agent_radius
    cam_z = camera.camera_height - r
    lines += [
        f'    <body name="{AGENT_BODY}" pos="0 0 {r:g}">',
        '      <joint name="slide_x" type="slide" axis="1 0 0"/>',
        '      <joint name="slide_y" type="slide" axis="0 1 0"/>',
        '      <joint name="yaw" type="hinge" axis="0 0 1"/>',
        f'      <geom name="agent" type="sphere" size="{r:g}" rgba="0.9 0.9 0.9 1" mass="1"/>',
    ]
    for deg in PANORAMA_HEADINGS_DEG:
        a = math.radians(deg)
        # Looking along body (cos a, sin a, 0): camera x (right) = (sin a, -cos a, 0), y = up.
        cam = "front" if deg == 0 else f"pano{deg}"
        lines.append(
            f'      <camera name="{cam}" pos="0 0 {cam_z:g}" '
            f'xyaxes="{_fmt((math.sin(a), -math.cos(a), 0))} 0 0 1" fovy="{camera.vfov_deg:.6g}"/>'
        )
    lines += ["    </body>", "  </worldbody>", "</mujoco>", ""]
    return "\n".join(lines)


def scene_arrays(house: House, budget: GeomBudget) -> dict[str, np.ndarray]:
    """Per-slot arrays of one house in template order (the data a batch of scenes vmaps over).

    Geometry is read back from the compiled MJCF, so it is exactly what MuJoCo itself holds.

    Returns:
      geom_pos [G, 3] f32, geom_quat [G, 4] f32, geom_size [G, 3] f32, geom_rgba [G, 4] f32
      (G = budget.total, the scene slots only, not the agent), geom_semantic [G] i32
      (catalogue.SEMANTIC_ID, 0 for parked), geom_instance [G] i32 (object index or -1),
      geom_room [G] i32 (room index or -1).
    """
    import mujoco  # local: the scene generator itself needs no simulator

    model = mujoco.MjModel.from_xml_string(to_mjcf(house, budget))
    n = budget.total
    semantic = np.zeros(n, np.int32)
    instance = np.full(n, -1, np.int32)
    room = np.full(n, -1, np.int32)
    for i, s in enumerate(template_slots(house, budget)):
        g = house.geoms[i]
        if g.pos[2] > PARK_Z + 1:
            semantic[s], instance[s], room[s] = g.semantic, g.instance, g.room
    return dict(
        geom_pos=model.geom_pos[:n].astype(np.float32),
        geom_quat=model.geom_quat[:n].astype(np.float32),
        geom_size=model.geom_size[:n].astype(np.float32),
        geom_rgba=model.geom_rgba[:n].astype(np.float32),
        geom_semantic=semantic,
        geom_instance=instance,
        geom_room=room,
    )
