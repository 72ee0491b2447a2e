"""A trivial stand-in for `phinav_jax.sim.env.NavEnv`, for the fast tier's loop tests.

It has the interface the trainers and `sim.expert` use (`reset`, `step`, `expert_action`,
`progress`, `render_pose`, `config.camera`, `config.max_steps`; a state's pose `data.qpos`, its
`path`, `geodesic_to_goal` and counters), on an empty plane: no MJX model, no ray
casting, no geodesic grid. The agent's pose (x, y, yaw) moves by NavEnv's action model (FORWARD
`forward_step` metres along the heading, turns of `turn_deg`, STOP ends the episode); the expert
turns towards the goal, walks straight to it and stops within `stop_distance`; a frame is a few
arithmetic pixels of the pose and the episode's colour. Its programs compile in seconds, so the
training loop's logic (resume, the NaN stop, the time budget, vmapped seeds) is tested in seconds
rather than behind the MJX env's compiles, as brax tests its trainers on its `fast` env.

`FakeSplit` stands in for `data.dataset.SplitData` with what the trainer reads of it: `len`,
`instruction_tokens` and `episode_batch`.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from phinav_jax.scenes.mjcf import CameraConfig
from phinav_jax.sim.env import FORWARD, STOP, TURN_LEFT, TURN_RIGHT


@dataclasses.dataclass(frozen=True)
class FakeEnvConfig:
    camera: CameraConfig = CameraConfig(width=16, height=16)
    views: str = "mono"
    max_steps: int = 12
    forward_step: float = 0.25
    turn_deg: float = 15.0
    stop_distance: float = 0.2
    max_depth: float = 10.0


@struct.dataclass
class FakeScene:
    colour: jax.Array  # [3] f32 in [0, 1]: the "house" tints its frames


@struct.dataclass
class FakeEpisode:
    scene: FakeScene
    start_position: jax.Array  # [3] f32
    start_yaw: jax.Array  # [] f32
    goal_position: jax.Array  # [3] f32


@struct.dataclass
class FakeData:
    qpos: jax.Array  # [3] f32 (x, y, yaw), as mjx.Data's for NavEnv


@struct.dataclass
class FakeState:
    data: FakeData
    obs: dict[str, jax.Array]  # rgb [H, W, 3] u8, depth [H, W] f32
    episode: FakeEpisode
    step: jax.Array  # [] i32 actions taken
    done: jax.Array  # [] bool
    stop_called: jax.Array  # [] bool
    path: jax.Array  # [max_steps + 1, 3] f32 positions after each action (path[0] = start)
    path_len: jax.Array  # [] i32 valid entries of `path`
    geodesic_to_goal: jax.Array  # [max_steps + 1] f32 along `path` (straight lines: no walls)
    collisions: jax.Array  # [] i32, always 0 on the empty plane


class FakeEnv:
    """Pure functions over `FakeState`; the config is its only field."""

    def __init__(self, config: FakeEnvConfig = FakeEnvConfig()):
        self.config = config

    def render_pose(self, scene: FakeScene, pose: jax.Array) -> dict[str, jax.Array]:
        """The frame at `pose` [3]: each column's brightness follows the heading of its ray,
        depth the distance from the origin; no geometry."""
        cam = self.config.camera
        cols = jnp.linspace(-0.5, 0.5, cam.width)  # [W] ray angle offsets, radians
        shade = 0.5 + 0.5 * jnp.cos(pose[2] + cols)  # [W]
        rgb = scene.colour[None, None, :] * shade[None, :, None]  # [1, W, 3]
        rgb = jnp.broadcast_to(rgb, (cam.height, cam.width, 3))
        rows = jnp.linspace(0.0, 1.0, cam.height)[:, None]  # [H, 1]
        depth = jnp.broadcast_to(1.0 + jnp.abs(pose[0]) + rows * jnp.abs(pose[1]),
                                 (cam.height, cam.width))  # [H, W]
        return {"rgb": (255.0 * rgb).astype(jnp.uint8),
                "depth": jnp.minimum(depth, self.config.max_depth).astype(jnp.float32)}

    def _distance(self, state: FakeState) -> jax.Array:
        return jnp.linalg.norm(state.episode.goal_position[:2] - state.data.qpos[:2])

    @staticmethod
    def _position(qpos: jax.Array) -> jax.Array:
        return jnp.stack([qpos[0], qpos[1], jnp.float32(0.0)])

    def reset(self, key: jax.Array, episode: FakeEpisode) -> FakeState:
        del key  # deterministic, as NavEnv's reset
        t = self.config.max_steps
        qpos = jnp.concatenate([episode.start_position[:2],
                                episode.start_yaw[None]]).astype(jnp.float32)
        d0 = jnp.linalg.norm(episode.goal_position[:2] - qpos[:2])
        return FakeState(
            data=FakeData(qpos=qpos), obs=self.render_pose(episode.scene, qpos), episode=episode,
            step=jnp.int32(0), done=jnp.bool_(False), stop_called=jnp.bool_(False),
            path=jnp.zeros((t + 1, 3), jnp.float32).at[0].set(self._position(qpos)),
            path_len=jnp.int32(1),
            geodesic_to_goal=jnp.full((t + 1,), jnp.inf, jnp.float32).at[0].set(d0),
            collisions=jnp.int32(0))

    def step(self, state: FakeState, action: jax.Array) -> FakeState:
        """One action; a finished episode is left as it is."""
        cfg = self.config
        action = jnp.asarray(action, jnp.int32)
        x, y, yaw = state.data.qpos[0], state.data.qpos[1], state.data.qpos[2]
        turn = math.radians(cfg.turn_deg)
        new_yaw = yaw + jnp.where(action == TURN_LEFT, turn, 0.0) - jnp.where(
            action == TURN_RIGHT, turn, 0.0)
        new_yaw = jnp.arctan2(jnp.sin(new_yaw), jnp.cos(new_yaw))
        fwd = jnp.where(action == FORWARD, cfg.forward_step, 0.0)
        qpos = jnp.stack([x + fwd * jnp.cos(yaw), y + fwd * jnp.sin(yaw),
                          new_yaw]).astype(jnp.float32)
        n, i = state.step + 1, state.path_len
        stop = action == STOP
        moved = state.replace(data=FakeData(qpos=qpos))
        new = moved.replace(obs=self.render_pose(state.episode.scene, qpos), step=n,
                            stop_called=stop, done=stop | (n >= cfg.max_steps),
                            path=state.path.at[i].set(self._position(qpos)), path_len=i + 1,
                            geodesic_to_goal=state.geodesic_to_goal.at[i].set(
                                self._distance(moved)))
        return jax.tree.map(lambda old, nw: jnp.where(state.done, old, nw), state, new)

    def expert_action(self, state: FakeState) -> jax.Array:
        """Turn (the shorter way) until the goal is within half a turn of the heading, then
        FORWARD; STOP within `stop_distance`."""
        cfg = self.config
        to_goal = state.episode.goal_position[:2] - state.data.qpos[:2]  # [2]
        bearing = jnp.arctan2(to_goal[1], to_goal[0]) - state.data.qpos[2]
        bearing = jnp.arctan2(jnp.sin(bearing), jnp.cos(bearing))  # (-pi, pi]
        half = math.radians(cfg.turn_deg) / 2
        act = jnp.where(jnp.abs(bearing) <= half, FORWARD,
                        jnp.where(bearing > 0, TURN_LEFT, TURN_RIGHT))
        return jnp.where(self._distance(state) <= cfg.stop_distance, STOP,
                         act).astype(jnp.int32)

    def progress(self, state: FakeState) -> jax.Array:
        d0 = jnp.maximum(state.geodesic_to_goal[0], 1e-6)
        return jnp.clip(1.0 - self._distance(state) / d0, 0.0, 1.0)


@dataclasses.dataclass
class FakeSplit:
    """N episodes on S colours: what `Trainer` reads of a `SplitData`."""

    colours: np.ndarray  # [S, 3] f32
    scene_index: np.ndarray  # [N] i32
    start_position: np.ndarray  # [N, 3] f32
    start_yaw: np.ndarray  # [N] f32
    goal_position: np.ndarray  # [N, 3] f32
    instruction_tokens: np.ndarray  # [N, L] i32, PAD (0) after each instruction's words

    def __len__(self) -> int:
        return len(self.scene_index)

    def episode_batch(self, idx: np.ndarray) -> FakeEpisode:
        idx = np.asarray(idx)
        return FakeEpisode(scene=FakeScene(colour=self.colours[self.scene_index[idx]]),
                           start_position=self.start_position[idx],
                           start_yaw=self.start_yaw[idx], goal_position=self.goal_position[idx])


def make_split(n: int = 8, scenes: int = 3, tokens: int = 6, vocab: int = 20,
               seed: int = 0) -> FakeSplit:
    """`n` episodes with goals 0.5-1.5 m from their starts, random instructions of 2 to
    `tokens` words from a vocabulary of `vocab` (0 is PAD)."""
    rng = np.random.default_rng(seed)
    start = np.zeros((n, 3), np.float32)
    start[:, :2] = rng.uniform(-1.0, 1.0, (n, 2))
    angle, dist = rng.uniform(-np.pi, np.pi, n), rng.uniform(0.5, 1.5, n)
    goal = start.copy()
    goal[:, 0] += dist * np.cos(angle)
    goal[:, 1] += dist * np.sin(angle)
    words = rng.integers(1, vocab, (n, tokens))
    length = rng.integers(2, tokens + 1, n)
    toks = np.where(np.arange(tokens)[None] < length[:, None], words, 0).astype(np.int32)
    return FakeSplit(colours=rng.uniform(0.2, 1.0, (scenes, 3)).astype(np.float32),
                     scene_index=rng.integers(0, scenes, n).astype(np.int32),
                     start_position=start, start_yaw=rng.uniform(-np.pi, np.pi, n).astype(
                         np.float32), goal_position=goal.astype(np.float32),
                     instruction_tokens=toks)
