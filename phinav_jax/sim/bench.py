"""Throughput-benchmark helpers: random episodes over several houses, a jitted `lax.scan` rollout
of the batched env, compile/run timing, and MuJoCo's C `mj_multiRay` on the env's camera rays.
"""

from __future__ import annotations

import dataclasses
import os
import statistics
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from phinav_jax.scenes.generator import HouseConfig, generate_house
from phinav_jax.scenes.house import House
from phinav_jax.scenes.mjcf import AGENT_BODY, CameraConfig, GeomBudget, to_mjcf
from phinav_jax.scenes.occupancy import largest_component
from phinav_jax.sim import batch, render
from phinav_jax.sim.env import FORWARD, TURN_LEFT, TURN_RIGHT, Episode, NavEnv

# One cycle of the fixed action pattern: mostly FORWARD, a left and a right turn.
ACTION_CYCLE = (FORWARD, FORWARD, FORWARD, TURN_LEFT, FORWARD, FORWARD, FORWARD, TURN_RIGHT)


def bench_houses(config: HouseConfig, n: int, seed: int = 0) -> list[House]:
    """`n` generated houses of one configuration (seeds `seed`, `seed + 1`, ...)."""
    return [generate_house(f"scenes/bench_{i:03d}.xml", seed + i, config) for i in range(n)]


@dataclasses.dataclass
class EpisodePool:
    """Houses with their fitting budget, padded grids and one goal each, to draw episodes from."""

    houses: list[House]
    budget: GeomBudget
    grid_shape: tuple[int, int]
    scenes: list  # one env `Scene` (numpy leaves) per house
    free_cells: list[np.ndarray]  # [K, 2] navigable cells of each house's main component
    goals: np.ndarray  # [N, 2] one goal position per house
    fields: np.ndarray  # [N, Hg, Wg] geodesic field to each house's goal

    @staticmethod
    def of(houses: list[House], seed: int = 0) -> "EpisodePool":
        rng = np.random.default_rng(seed)
        shape = tuple(int(max(h.grid.navigable.shape[k] for h in houses)) for k in (0, 1))
        budget = GeomBudget.fitting(houses)
        cells = [np.argwhere(largest_component(h.grid.navigable)) for h in houses]
        goals = np.stack([h.grid.cell_to_world(c[rng.integers(len(c))])
                          for h, c in zip(houses, cells)])
        fields = np.stack([batch.goal_fields(h, g[None], shape)[0] for h, g in zip(houses, goals)])
        scenes = [batch.scene_from_house(h, budget, shape) for h in houses]
        return EpisodePool(houses, budget, shape, scenes, cells, goals, fields)

    def episodes(self, size: int, seed: int = 0) -> tuple[Episode, np.ndarray]:
        """`size` episodes cycling through the houses, from random navigable start poses.

        Returns the stacked `Episode` (numpy leaves, leading axis `size`) and the house index of
        each episode [size].
        """
        rng = np.random.default_rng(seed)
        which = np.arange(size) % len(self.houses)
        eps = []
        for i in which:
            cells = self.free_cells[i]
            start = self.houses[i].grid.cell_to_world(cells[rng.integers(len(cells))])
            eps.append(batch.make_episode(self.scenes[i], start, float(rng.uniform(-np.pi, np.pi)),
                                          self.goals[i], self.fields[i]))
        return batch.stack(eps), which


def action_pattern(steps: int, size: int) -> np.ndarray:
    """[steps, size] int32: `ACTION_CYCLE` repeated, each env shifted by its index."""
    cycle = np.asarray(ACTION_CYCLE, np.int32)
    t = np.arange(steps)[:, None] + np.arange(size)[None, :]
    return cycle[t % len(cycle)]


def make_rollout(env: NavEnv) -> Callable:
    """`rollout(states, actions [T, B]) -> states`: `lax.scan` over T steps of vmap(env.step)."""
    step = jax.vmap(env.step)

    def rollout(states, actions):
        return jax.lax.scan(lambda s, a: (step(s, a), None), states, actions)[0]

    return rollout


def make_cast_scan(cast: Callable, steps: int) -> Callable:
    """`run(scene, data) -> checksum`: `steps` calls of a batched `cast` in one `lax.scan`.

    Each call moves the cameras by a further micrometre, so XLA cannot hoist the loop-invariant
    cast out of the loop; the sum of distances and geom ids keeps both outputs alive.
    """

    def run(scene, data):
        def body(total, k):
            dist, geom = cast(scene, data.replace(cam_xpos=data.cam_xpos + 1e-6 * k))
            return total + dist.sum() + geom.sum().astype(jnp.float32), None

        shifts = jnp.arange(steps, dtype=jnp.float32)
        return jax.lax.scan(body, jnp.float32(0), shifts)[0]

    return run


def compile_timed(fn: Callable, *args) -> tuple[Callable, float]:
    """Ahead-of-time jit compile of `fn` for `args`; returns the executable and seconds taken."""
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    return compiled, time.perf_counter() - t0


def time_runs(fn: Callable, args: Sequence, repeats: int, warmup: int = 1) -> list[float]:
    """Seconds of each of `repeats` calls `fn(*args)` (blocked until ready), after `warmup`."""
    for _ in range(warmup):
        jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return times


def rates(work: float, times: Sequence[float]) -> dict[str, float]:
    """Median and min of `work / seconds` over the runs (min rate = the slowest run)."""
    r = [work / t for t in times]
    return {"median": statistics.median(r), "min": min(r)}


def is_out_of_memory(err: BaseException) -> bool:
    """Whether an exception is XLA's RESOURCE_EXHAUSTED (or a host MemoryError)."""
    return isinstance(err, MemoryError) or "RESOURCE_EXHAUSTED" in str(err)


class OtherLoad:
    """How many cores other processes kept busy since construction (Linux `/proc/stat`).

    Host busy CPU time (steal included) minus this process's own user + system time, over the
    wall time: a check that a timing on a shared machine had the cores to itself.
    """

    def __init__(self):
        self._start = self._read()

    @staticmethod
    def _read() -> tuple[float, float, float] | None:
        stat = Path("/proc/stat")
        if not stat.exists():
            return None
        ticks = [int(x) for x in stat.read_text().splitlines()[0].split()[1:9]]
        busy = (sum(ticks) - ticks[3] - ticks[4]) / os.sysconf("SC_CLK_TCK")  # less idle, iowait
        own = os.times()
        return time.perf_counter(), busy, own.user + own.system

    def cores(self) -> float | None:
        """Average cores used by other processes (and the hypervisor's steal) so far."""
        end = self._read()
        if self._start is None or end is None:
            return None
        wall, busy, own = (e - s for e, s in zip(end, self._start))
        return max(busy - own, 0.0) / max(wall, 1e-9)


class MujocoCaster:
    """MuJoCo's C `mj_multiRay` on the env's camera rays, one model per house.

    `prepare` runs forward kinematics at each env's pose (qpos) and turns the camera-frame pixel
    directions to world frame; `cast` then makes one `mj_multiRay` call per env and view.
    """

    def __init__(self, houses: list[House], budget: GeomBudget, camera: CameraConfig):
        self.models = [mujoco.MjModel.from_xml_string(to_mjcf(h, budget, camera)) for h in houses]
        self.datas = [mujoco.MjData(m) for m in self.models]
        self.agent = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, AGENT_BODY)
                      for m in self.models]
        self.pixel_dirs = render.pixel_directions(camera).astype(np.float64)  # [R, 3]

    def prepare(self, which: np.ndarray, qpos: np.ndarray, num_views: int):
        """Ray origins [B, V, 3] and world directions [B, V, R*3] at each env's pose."""
        origins, dirs = [], []
        for i, q in zip(which, np.asarray(qpos, np.float64)):
            m, d = self.models[i], self.datas[i]
            d.qpos[:] = q
            mujoco.mj_forward(m, d)
            origins.append(d.cam_xpos[:num_views].copy())
            dirs.append(np.stack([(self.pixel_dirs @ d.cam_xmat[v].reshape(3, 3).T).ravel()
                                  for v in range(num_views)]))
        return np.stack(origins), np.ascontiguousarray(np.stack(dirs))

    def cast(self, which: np.ndarray, origins: np.ndarray, dirs: np.ndarray):
        """dist [B, V, R] (-1 for none) and geom id [B, V, R] (-1 for none), as `NavEnv.cast`."""
        b, v, r3 = dirs.shape
        n = r3 // 3
        dist = np.empty((b, v, n))
        geom = np.empty((b, v, n), np.int32)
        for k, i in enumerate(which):
            m, d, agent = self.models[i], self.datas[i], self.agent[i]
            for j in range(v):
                mujoco.mj_multiRay(m, d, origins[k, j], dirs[k, j], None, 1, agent,
                                   geom[k, j], dist[k, j], None, n, 1e6)
        return dist, geom
