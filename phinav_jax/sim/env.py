"""The functional MJX navigation env: `reset(key, episode) -> State`,
`step(state, action) -> State`.

VLN-CE's discrete action space (STOP, FORWARD 0.25 m, TURN_LEFT 15 deg, TURN_RIGHT 15 deg) on a
sphere agent with slide-x, slide-y and yaw joints. As in Habitat, an action moves the agent
kinematically: FORWARD advances in sub-steps over the house's navigable grid and slides along a
blocking wall (VLN-CE's ALLOW_SLIDING); MJX then runs kinematics and the camera, and the ray-cast
camera renders. A scene is data over the template's fixed geom budget, so `jax.vmap` over a batch
of episodes in different houses is one program.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx

from phinav_jax.scenes.mjcf import AGENT_BODY, CameraConfig, GeomBudget, to_mjcf
from phinav_jax.sim import geodesic, house_caster, render

STOP, FORWARD, TURN_LEFT, TURN_RIGHT = 0, 1, 2, 3
NUM_ACTIONS = 4
ACTION_NAMES = ("STOP", "FORWARD", "TURN_LEFT", "TURN_RIGHT")


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """Static configuration of the env (hashable; changing it recompiles)."""

    camera: CameraConfig = CameraConfig()
    views: str = "mono"  # "mono": the front camera; "pano": 4 views at 0/90/180/270 deg
    render: bool = True  # False: poses only (dataset building, expert rollouts)
    semantic: bool = True  # also return per-pixel semantic class and object instance
    caster: str = "house"  # "fast" (dense ray x primitive), "house" (level camera) or "mjx"
    max_steps: int = 500
    forward_step: float = 0.25
    turn_deg: float = 15.0
    substeps: int = 5  # forward motion sub-steps (0.05 m each), for sliding and no tunnelling
    max_depth: float = 10.0
    grid_resolution: float = 0.1
    expert_stop_distance: float = 0.2  # the expert calls STOP this close to the goal (geodesic)

    def __post_init__(self):
        if self.views not in ("mono", "pano"):
            raise ValueError(f"EnvConfig.views must be 'mono' or 'pano', got {self.views!r}")
        if self.caster not in ("fast", "house", "mjx"):
            raise ValueError(f"EnvConfig.caster must be 'fast', 'house' or 'mjx', got "
                             f"{self.caster!r}")

    @property
    def num_views(self) -> int:
        return 1 if self.views == "mono" else 4


@struct.dataclass
class Scene:
    """One house over the template budget (G slots); leading batch axes allowed."""

    geom_pos: jax.Array  # [G, 3] f32
    geom_quat: jax.Array  # [G, 4] f32
    geom_size: jax.Array  # [G, 3] f32
    geom_rgba: jax.Array  # [G, 4] f32
    geom_semantic: jax.Array  # [G] i32, catalogue.SEMANTIC_ID
    geom_instance: jax.Array  # [G] i32, object index or -1
    navigable: jax.Array  # [Hg, Wg] bool, padded with False
    origin: jax.Array  # [2] f32, world (x, y) of grid cell (0, 0)'s corner


@struct.dataclass
class Episode:
    """Everything the env needs about one episode (leading batch axes allowed)."""

    scene: Scene
    start_position: jax.Array  # [3] f32
    start_yaw: jax.Array  # [] f32, radians about z
    goal_position: jax.Array  # [3] f32
    geodesic: jax.Array  # [Hg, Wg] f32, distance field to the goal (geodesic.UNREACHABLE)


@struct.dataclass
class State:
    data: mjx.Data  # qpos = (x, y, yaw)
    obs: dict[str, jax.Array]  # rgb [V?, H, W, 3] u8, depth [V?, H, W] f32, semantic, instance
    episode: Episode
    step: jax.Array  # [] i32, actions taken
    done: jax.Array  # [] bool
    stop_called: jax.Array  # [] bool
    path: jax.Array  # [max_steps + 1, 3] f32, positions after each action (path[0] = start)
    path_len: jax.Array  # [] i32, valid entries of `path`
    geodesic_to_goal: jax.Array  # [max_steps + 1] f32, along `path`
    collisions: jax.Array  # [] i32, FORWARD actions that hit something (slid or stopped)
    invalid_actions: jax.Array  # [] i32, actions outside the four (ignored, counted)
    info: dict[str, Any]  # "rng": the env's key


def yaw_to_quat_xyzw(yaw: float) -> list[float]:
    """R2R-CE's `start_rotation` (x, y, z, w) for a rotation of `yaw` about z."""
    return [0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)]


def quat_xyzw_to_yaw(q) -> float:
    x, y, z, w = (float(v) for v in q)
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def check_action(action: Any, where: str = "step") -> None:
    """Raises ValueError unless every (concrete) action is one of the four."""
    a = np.asarray(action).ravel()
    if not np.issubdtype(a.dtype, np.integer):
        bad = [v for v in a if float(v) != int(v) or not 0 <= int(v) < NUM_ACTIONS]
    else:
        bad = [v for v in a if not 0 <= int(v) < NUM_ACTIONS]
    if bad:
        names = ", ".join(f"{i}={n}" for i, n in enumerate(ACTION_NAMES))
        raise ValueError(f"{where}: action {bad[0].item()!r} is not one of 0..3 ({names})")


class NavEnv:
    """Holds the static template and config; all state lives in `State`."""

    def __init__(self, budget: GeomBudget, config: EnvConfig = EnvConfig(),
                 agent_radius: float = 0.1):
        self.budget = budget
        self.config = config
        self.agent_radius = agent_radius
        self.mj_model = mujoco.MjModel.from_xml_string(
            to_mjcf(None, budget, config.camera, agent_radius=agent_radius)
        )
        self.model = mjx.put_model(self.mj_model)
        self.agent_body = mujoco.mj_name2id(self.mj_model, mujoco.mjtObj.mjOBJ_BODY, AGENT_BODY)
        self._dirs = jnp.asarray(render.pixel_directions(config.camera))  # [H*W, 3] camera frame
        self._cos = -self._dirs[:, 2]

    # --- pure functions -------------------------------------------------------------------

    def reset(self, key: jax.Array, episode: Episode) -> State:
        cfg = self.config
        xy = episode.start_position[:2]
        data = mjx.make_data(self.model).replace(
            qpos=jnp.array([xy[0], xy[1], episode.start_yaw], jnp.float32)
        )
        data = self._forward(episode.scene, data)
        path = jnp.zeros((cfg.max_steps + 1, 3), jnp.float32).at[0].set(self._position(data))
        g0 = self._geodesic(episode, xy)
        geo = jnp.full((cfg.max_steps + 1,), geodesic.UNREACHABLE, jnp.float32).at[0].set(g0)
        return State(
            data=data,
            obs=self._observe(episode.scene, data),
            episode=episode,
            step=jnp.int32(0),
            done=jnp.bool_(False),
            stop_called=jnp.bool_(False),
            path=path,
            path_len=jnp.int32(1),
            geodesic_to_goal=geo,
            collisions=jnp.int32(0),
            invalid_actions=jnp.int32(0),
            info={"rng": key},
        )

    def step(self, state: State, action: jax.Array) -> State:
        """One action; a finished episode is left as it is."""
        if not isinstance(action, jax.core.Tracer):
            check_action(action)
        cfg = self.config
        action = jnp.asarray(action, jnp.int32)
        valid = (action >= 0) & (action < NUM_ACTIONS)
        x, y, yaw = state.data.qpos[0], state.data.qpos[1], state.data.qpos[2]
        turn = math.radians(cfg.turn_deg)
        new_yaw = yaw + jnp.where(action == TURN_LEFT, turn, 0.0) - jnp.where(
            action == TURN_RIGHT, turn, 0.0)
        new_yaw = jnp.arctan2(jnp.sin(new_yaw), jnp.cos(new_yaw))
        scene = state.episode.scene
        delta = cfg.forward_step * jnp.stack([jnp.cos(yaw), jnp.sin(yaw)])
        moved, blocked = self.slide(scene, jnp.stack([x, y]), delta)
        is_fwd = (action == FORWARD) & valid
        xy = jnp.where(is_fwd, moved, jnp.stack([x, y]))
        new_yaw = jnp.where(valid, new_yaw, yaw)
        data = state.data.replace(qpos=jnp.stack([xy[0], xy[1], new_yaw]).astype(jnp.float32))
        data = self._forward(scene, data)
        stop = (action == STOP) & valid
        n = state.step + 1
        i = state.path_len
        pos = self._position(data)
        new = state.replace(
            data=data,
            obs=self._observe(scene, data),
            step=n,
            stop_called=stop,
            done=stop | (n >= cfg.max_steps),
            path=state.path.at[i].set(pos),
            path_len=i + 1,
            geodesic_to_goal=state.geodesic_to_goal.at[i].set(self._geodesic(state.episode, xy)),
            collisions=state.collisions + (is_fwd & blocked).astype(jnp.int32),
            invalid_actions=state.invalid_actions + (~valid).astype(jnp.int32),
        )
        return jax.tree.map(lambda old, nw: jnp.where(state.done, old, nw), state, new)

    def teleport(self, state: State, xy: jax.Array, yaw: jax.Array) -> State:
        """Puts the agent at `xy` [2] facing `yaw` as one step, without the motion model: ETPNav's
        training-time "teleport" between graph nodes (its `back_algo`). For training rollouts
        only; evaluation walks with `step`. A finished episode is left as it is."""
        xy = jnp.asarray(xy, jnp.float32)
        data = state.data.replace(qpos=jnp.stack([xy[0], xy[1], jnp.asarray(yaw, jnp.float32)]))
        data = self._forward(state.episode.scene, data)
        n, i = state.step + 1, state.path_len
        new = state.replace(
            data=data, obs=self._observe(state.episode.scene, data), step=n,
            done=n >= self.config.max_steps, path=state.path.at[i].set(self._position(data)),
            path_len=i + 1,
            geodesic_to_goal=state.geodesic_to_goal.at[i].set(self._geodesic(state.episode, xy)))
        return jax.tree.map(lambda old, nw: jnp.where(state.done, old, nw), state, new)

    def expert_action(self, state: State) -> jax.Array:
        """The oracle's action (VLN-CE's ShortestPathFollower role) at the current pose.

        Of the 24 headings reachable by turning, pick the one whose FORWARD move (with sliding)
        lowers the geodesic distance the most; turn towards it (the shorter way), step when
        facing it, and STOP within `expert_stop_distance` of the goal or when no move helps.
        """
        cfg = self.config
        ep = state.episode
        xy = state.data.qpos[:2]
        yaw = state.data.qpos[2]
        n = int(round(360 / cfg.turn_deg))
        k = jnp.arange(n)
        headings = yaw + k * math.radians(cfg.turn_deg)
        deltas = cfg.forward_step * jnp.stack([jnp.cos(headings), jnp.sin(headings)], -1)
        moved, _ = jax.vmap(lambda d: self.slide(ep.scene, xy, d))(deltas)
        after = self._geodesic(ep, moved)  # [n]
        turns = jnp.minimum(k, n - k)
        best = jnp.argmin(after + 1e-4 * turns)
        here = self._geodesic(ep, xy)
        stop = (here <= cfg.expert_stop_distance) | (after[best] > here - 0.01)
        act = jnp.where(best == 0, FORWARD, jnp.where(best <= n // 2, TURN_LEFT, TURN_RIGHT))
        return jnp.where(stop, STOP, act).astype(jnp.int32)

    def geodesic_distance(self, state: State) -> jax.Array:
        """Geodesic distance (m) from the agent's current position to the goal."""
        return state.geodesic_to_goal[state.path_len - 1]

    def progress(self, state: State) -> jax.Array:
        """Fraction of the start's geodesic distance covered, in [0, 1] (the progress monitor's
        target: 1 - d_now / d_start)."""
        d0 = jnp.maximum(state.geodesic_to_goal[0], 1e-6)
        return jnp.clip(1.0 - self.geodesic_distance(state) / d0, 0.0, 1.0)

    def slide(self, scene: Scene, xy: jax.Array, delta: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Moves by `delta` [2] in sub-steps over the navigable grid, sliding along walls.

        Returns the new (x, y) and whether any sub-step was blocked.
        """
        cfg = self.config
        sub = delta / cfg.substeps
        zero = jnp.zeros((), sub.dtype)
        # Slide along the axis with the larger component first, as a wall-parallel glide.
        ax_first = jnp.where(jnp.abs(sub[0]) >= jnp.abs(sub[1]),
                             jnp.stack([sub[0], zero]), jnp.stack([zero, sub[1]]))
        ax_second = sub - ax_first
        blocked = jnp.bool_(False)
        for _ in range(cfg.substeps):
            full, a, b = xy + sub, xy + ax_first, xy + ax_second
            ok_full = self._free(scene, full)
            ok_a = self._free(scene, a) & (jnp.abs(ax_first).sum() > 1e-9)
            ok_b = self._free(scene, b) & (jnp.abs(ax_second).sum() > 1e-9)
            xy = jnp.where(ok_full, full, jnp.where(ok_a, a, jnp.where(ok_b, b, xy)))
            blocked = blocked | ~ok_full
        return xy, blocked

    def render(self, scene: Scene, data: mjx.Data) -> dict[str, jax.Array]:
        return self._observe(scene, data, force=True)

    def render_pose(self, scene: Scene, pose: jax.Array) -> dict[str, jax.Array]:
        """Observation at `pose` [3] = (x, y, yaw): what `step` shows there (buffer
        re-rendering)."""
        data = mjx.make_data(self.model).replace(qpos=pose.astype(jnp.float32))
        return self._observe(scene, self._forward(scene, data), force=True)

    def cast(self, scene: Scene, data: mjx.Data) -> tuple[jax.Array, jax.Array]:
        """Raw cast of every camera view: dist [V, H*W] (-1 for none) and geom slot [V, H*W]."""
        m = self._scene_model(scene)
        outs = []
        for v in range(self.config.num_views):
            origin = data.cam_xpos[v]
            dirs = self._dirs @ data.cam_xmat[v].T  # [H*W, 3] world
            if self.config.caster == "fast":
                dist, geom = render.cast_fast(origin, dirs, data.geom_xpos[: self.budget.total],
                                              data.geom_xmat[: self.budget.total],
                                              m.geom_size[: self.budget.total],
                                              self.budget.counts())
            elif self.config.caster == "house":
                g, cam = self.budget.total, self.config.camera
                dist, geom = house_caster.cast_house(
                    origin, dirs, (cam.height, cam.width), data.geom_xpos[:g], data.geom_xmat[:g],
                    m.geom_size[:g], self.budget.counts(), *house_caster.masks(scene.geom_semantic))
            else:
                dist, geom = render.cast_mjx(m, data, origin, dirs, self.agent_body)
                geom = jnp.where(geom >= self.budget.total, -1, geom)
            outs.append((dist, geom))
        return jnp.stack([o[0] for o in outs]), jnp.stack([o[1] for o in outs])

    # --- helpers ----------------------------------------------------------------------------

    def _scene_model(self, scene: Scene) -> mjx.Model:
        g = self.budget.total
        m = self.model
        return m.replace(
            geom_pos=jnp.concatenate([scene.geom_pos, m.geom_pos[g:]]),
            geom_quat=jnp.concatenate([scene.geom_quat, m.geom_quat[g:]]),
            geom_size=jnp.concatenate([scene.geom_size, m.geom_size[g:]]),
            geom_rgba=jnp.concatenate([scene.geom_rgba, m.geom_rgba[g:]]),
        )

    def _forward(self, scene: Scene, data: mjx.Data) -> mjx.Data:
        m = self._scene_model(scene)
        data = mjx.kinematics(m, data)
        return mjx.camlight(m, data)

    def _position(self, data: mjx.Data) -> jax.Array:
        return jnp.stack([data.qpos[0], data.qpos[1], jnp.zeros((), jnp.float32)])

    def _free(self, scene: Scene, xy: jax.Array) -> jax.Array:
        res = self.config.grid_resolution
        h, w = scene.navigable.shape
        c = jnp.floor((xy[0] - scene.origin[0]) / res).astype(jnp.int32)
        r = jnp.floor((xy[1] - scene.origin[1]) / res).astype(jnp.int32)
        inside = (r >= 0) & (r < h) & (c >= 0) & (c < w)
        return inside & scene.navigable[jnp.clip(r, 0, h - 1), jnp.clip(c, 0, w - 1)]

    def _geodesic(self, episode: Episode, xy: jax.Array) -> jax.Array:
        return geodesic.lookup(episode.geodesic, episode.scene.origin,
                               self.config.grid_resolution, xy)

    def _observe(self, scene: Scene, data: mjx.Data, force: bool = False) -> dict[str, jax.Array]:
        cfg = self.config
        if not (cfg.render or force):
            return {}
        cam = cfg.camera
        dist, geom = self.cast(scene, data)  # [V, H*W]
        g = self.budget.total
        size = self._scene_model(scene).geom_size[:g]

        def one_view(v, d_, id_):
            dirs = self._dirs @ data.cam_xmat[v].T
            nrm = render.surface_normals(data.cam_xpos[v], dirs, d_, id_, data.geom_xpos[:g],
                                         data.geom_xmat[:g], size, self.budget.counts())
            return render.shade(d_, id_, nrm, dirs, scene.geom_rgba, self._cos, cfg.max_depth)

        rgb, depth = jax.vmap(one_view)(jnp.arange(cfg.num_views), dist, geom)
        shape = (cfg.num_views, cam.height, cam.width)
        obs = {"rgb": rgb.reshape(shape + (3,)), "depth": depth.reshape(shape)}
        if cfg.semantic:
            safe = jnp.maximum(geom, 0)
            obs["semantic"] = jnp.where(geom >= 0, scene.geom_semantic[safe], 0).reshape(shape)
            obs["instance"] = jnp.where(geom >= 0, scene.geom_instance[safe], -1).reshape(shape)
        if cfg.views == "mono":
            obs = {k: v[0] for k, v in obs.items()}
        return obs
