"""Shared fixtures: one tiny house, its env and the compiled reset/step, built once per session."""

from __future__ import annotations

import atexit
import dataclasses
import fcntl
import logging
import os
import re
import shutil
import tempfile
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from phinav_jax.scenes.generator import HouseConfig, generate_house
from phinav_jax.scenes.mjcf import CameraConfig, GeomBudget
from phinav_jax.scenes.occupancy import largest_component
from phinav_jax.sim import batch
from phinav_jax.sim.env import EnvConfig, NavEnv

TINY_HOUSE = HouseConfig(rows=(1, 1), cols=(2, 2), room_size=(3.6, 4.0), objects_per_room=(2, 3))
TINY_CAMERA = CameraConfig(width=16, height=16)


@dataclasses.dataclass
class World:
    house: object
    budget: GeomBudget
    grid_shape: tuple[int, int]
    scene: object
    env: NavEnv
    reset: object  # jit(env.reset)
    step: object  # jit(env.step)
    expert: object  # jit(env.expert_action)
    free_cells: np.ndarray  # [K, 2] navigable cells of the main component

    def episode(self, start_xy, yaw, goal_xy):
        field = batch.goal_fields(self.house, np.asarray(goal_xy, np.float64)[None],
                                  self.grid_shape)
        return batch.make_episode(self.scene, start_xy, yaw, goal_xy, field[0])

    def random_pose(self, rng):
        s, g = self.free_cells[rng.integers(len(self.free_cells), size=2)]
        grid = self.house.grid
        return grid.cell_to_world(s), float(rng.uniform(-np.pi, np.pi)), grid.cell_to_world(g)


def make_world(config: EnvConfig, seed: int = 7) -> World:
    house = generate_house("scenes/tiny_000.xml", seed, TINY_HOUSE)
    budget = GeomBudget.fitting([house])
    shape = house.grid.navigable.shape
    env = NavEnv(budget, config, agent_radius=house.agent_radius)
    return World(
        house=house, budget=budget, grid_shape=shape,
        scene=batch.scene_from_house(house, budget, shape), env=env,
        reset=jax.jit(env.reset), step=jax.jit(env.step), expert=jax.jit(env.expert_action),
        free_cells=np.argwhere(largest_component(house.grid.navigable)),
    )


@pytest.fixture(scope="session")
def world() -> World:
    """Monocular 16x16 RGB-D-semantic env on a 1x2-room house."""
    return make_world(EnvConfig(camera=TINY_CAMERA))


def init_once(init):
    """`cma.init` with its result kept: it re-jits (and compiles, ~15 s here) at every call, and
    `Trainer.initial` calls it at every run and every restore. Hands out copies, since an update
    donates the parameters it is given."""
    memo = {}

    def cached(config, key, obs_shape=(64, 64)):
        k = (config, np.asarray(jax.random.key_data(key)).tobytes(), tuple(obs_shape))
        if k not in memo:
            memo[k] = init(config, key, obs_shape)
        return jax.tree.map(jnp.array, memo[k])

    return cached


def optimised_env() -> dict[str, str]:
    """os.environ for a subprocess that runs with XLA's default CPU optimisation, without the
    suite's compile-fast TEST_XLA_FLAGS (tests/__init__.py): for a test whose cost is running
    its programs (minutes of rollouts), not compiling them."""
    from tests import TEST_XLA_FLAGS

    flags = os.environ.get("XLA_FLAGS", "").replace(TEST_XLA_FLAGS, "").strip()
    return dict(os.environ, XLA_FLAGS=flags, PHINAV_TEST_XLA_OPT="1",
                PYTHONPATH=str(Path(__file__).resolve().parents[1]))


# The one shape set of the suite's end-to-end CMA jobs (train_and_evaluate in-process or
# `experiments.train` in a subprocess), as overrides of a config's "tiny" size: the same shapes
# (and config) are the same rollout, update and evaluation programs, which the persistent
# compilation cache (tests/__init__.py) then serves to every later test file and subprocess.
# A test sets other values only where it tests them.
TINY_RUN = {"trainer.update_size": 4, "trainer.batch_size": 2, "trainer.rollout_steps": 24,
            "trainer.collect_batch": 4, "trainer.progress_bar": False, "eval.batch_size": 4}


def tiny_run(config):
    """`config` (an ml_collections ConfigDict of experiments/configs) with `TINY_RUN` set."""
    for key, value in TINY_RUN.items():
        section, name = key.split(".")
        config[section][name] = value
    return config


def tiny_run_flags() -> list[str]:
    """`TINY_RUN` as `experiments.train` flags."""
    return [f"--config.{key}={value}" for key, value in TINY_RUN.items()]


# Where the built datasets are kept for the whole run: made by the first pytest process
# (pytest_configure; with xdist, the controller, before it starts the workers, which inherit the
# variable) and removed by it at the end, so that the workers share each build.
DATA_CACHE_ENV = "PHINAV_TEST_DATA_CACHE"


def build_tiny(dest: Path, seed: int = 0, preset: str = "tiny") -> Path:
    """Dataset preset `preset` built with `seed` at `dest`: built once per test run (a build is
    about 5-10 s of expert rollouts even with its compile cached, and a dozen files use one),
    by the first process that asks under a file lock, then copied. Each caller gets its own
    copy, which it may write into (train_aug, edits)."""
    cache = Path(os.environ.get(DATA_CACHE_ENV) or _own_data_cache())
    built = cache / f"{preset}_seed{seed}"
    with open(cache / f"{built.name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # the other worker waits for the build, then copies
        if not built.is_dir():
            from phinav_jax.data.builder import build_dataset
            from phinav_jax.data.presets import get_preset

            partial = cache / f"{built.name}.partial"
            shutil.rmtree(partial, ignore_errors=True)
            build_dataset(get_preset(preset), partial, seed=seed, log=lambda s: None)
            partial.rename(built)
    shutil.copytree(built, dest)
    return Path(dest)


def _own_data_cache() -> str:
    """A data cache of this process alone (a run whose pytest_configure made none)."""
    os.environ[DATA_CACHE_ENV] = tempfile.mkdtemp(prefix="phinav_data_")
    atexit.register(shutil.rmtree, os.environ[DATA_CACHE_ENV], True)
    return os.environ[DATA_CACHE_ENV]


def pytest_configure(config):
    if not os.environ.get(DATA_CACHE_ENV):
        config._phinav_data_cache = _own_data_cache()


def pytest_unconfigure(config):
    made = getattr(config, "_phinav_data_cache", None)
    if made:
        shutil.rmtree(made, ignore_errors=True)
        os.environ.pop(DATA_CACHE_ENV, None)


# How much the persistent compilation cache (tests/__init__.py) saved in the pytest processes
# (the subprocesses' hits are not counted): each xdist worker sends its totals to the
# controller, which prints them under the durations.
_CACHE_STATS = {"hits": 0, "saved_s": 0.0}


def _on_cache_hit(event, duration, **kwargs):
    if event == "/jax/compilation_cache/compile_time_saved_sec":
        _CACHE_STATS["hits"] += 1
        _CACHE_STATS["saved_s"] += duration


jax.monitoring.register_event_duration_secs_listener(_on_cache_hit)


class _CompileLog(logging.Handler):
    """With PHINAV_COMPILE_LOG=DIR, each pytest process appends one line per XLA compile to
    DIR/<pid>.tsv: the test, the jitted function, the seconds, and whether the persistent cache
    served it. What tells which programs are compiled again in other files (a different shape or
    config), the suite's main cost: `sort -t$'\\t' -k2` the files and compare."""

    def __init__(self, path: Path):
        super().__init__(logging.WARNING)
        self.path, self.hits = path, 0

    def emit(self, record):
        found = re.match(r"Finished XLA compilation of (.+) in ([0-9.]+) sec", record.getMessage())
        if found:
            hit, self.hits = _CACHE_STATS["hits"] != self.hits, _CACHE_STATS["hits"]
            test = os.environ.get("PYTEST_CURRENT_TEST", "-").rsplit(" ", 1)[0]
            with self.path.open("a") as f:
                f.write(f"{test}\t{found[1]}\t{float(found[2]):.2f}\t{int(hit)}\n")


if os.environ.get("PHINAV_COMPILE_LOG"):
    _log_dir = Path(os.environ["PHINAV_COMPILE_LOG"])
    _log_dir.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_log_compiles", True)
    logging.getLogger("jax._src.dispatch").addHandler(_CompileLog(_log_dir / f"{os.getpid()}.tsv"))


# The test tiers (docs/design.md, "Test tiers and their times"; the Makefile's targets):
#   make test-fast   -m fast: the unit tests of every module and the loop logic on the fake env
#   make test        -m "not slow and not faults"
#   make test-slow   -m "slow and not faults": subprocesses, notebooks, benchmarks, profiles,
#                    whole jobs and any test over ~20 s of its own
# A test is `fast` unless it is `slow` or `faults`, needs one of these fixtures (each builds the
# tiny dataset, compiles the MJX env or trains before its first test) or is in OUT_OF_FAST; or
# where it carries the `fast` mark itself (tests/test_loops_fast.py: its fixtures run on the
# fake env). tests/test_tiers.py checks that the tier still imports every module.
HEAVY_FIXTURES = frozenset({
    "world", "caster_world", "kit", "tiny", "tiny_v1", "tiny_data", "tiny_split", "data",
    "data_dir", "trained", "jobs", "two_runs", "teacher_runs", "profiled", "work", "dagger",
    "learned", "rollouts", "rollouts_expert", "probe", "probed", "episode", "outputs", "paths"})
# Tests of 10-20 s of their own (measured): in `make test`, left out of the fast tier, which has
# cheaper tests of the same modules.
OUT_OF_FAST = frozenset({
    "tests/test_annotator.py::test_grounded",
    "tests/test_lvlm.py::test_backend_generates_reproducibly",
    "tests/test_cma.py::test_step_is_think_of_observe",
    "tests/test_house_caster.py::test_wall_mask_is_only_a_hint",
    "tests/test_house_caster.py::test_parity_with_mj_multiray_and_fast",
    "tests/test_learned_speaker.py::test_loss_decreases",
    "tests/test_tiers.py::test_every_module_has_a_test_in_the_fast_tier",  # collects the suite
})


# The files of the most time in `make test`, costliest first (a fresh clone's run, 2026-12-23,
# docs/design.md): the collection puts them first and the Makefile's `--no-loadscope-reorder`
# keeps that order, so that the two xdist workers start on the longest files and the short ones
# fill in at the end (xdist's own order, by the number of tests in a file, left the costliest
# file, test_training.py, to start last). The other files follow in their usual order.
COSTLIEST_FIRST = ("tests/test_training.py", "tests/test_etp_agent.py", "tests/test_dataset.py",
                   "tests/test_env.py", "tests/test_epoch.py", "tests/test_loops_fast.py",
                   "tests/test_waypoints.py", "tests/test_navclip.py", "tests/test_render.py")


@pytest.hookimpl(tryfirst=True)  # before -m deselects by the marks
def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.get_closest_marker("fast") is not None:
            continue
        if (item.get_closest_marker("slow") is None and item.get_closest_marker("faults") is None
                and not HEAVY_FIXTURES.intersection(item.fixturenames)
                and item.nodeid.split("[")[0] not in OUT_OF_FAST):
            item.add_marker(pytest.mark.fast)
    rank = {name: i for i, name in enumerate(COSTLIEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.nodeid.split("::")[0], len(rank)))  # stable


def pytest_sessionfinish(session):
    worker_output = getattr(session.config, "workeroutput", None)
    if worker_output is not None:  # an xdist worker
        worker_output["jax_cache"] = dict(_CACHE_STATS)


@pytest.hookimpl(optionalhook=True)
def pytest_testnodedown(node, error):  # the xdist controller, as each worker ends
    stats = getattr(node, "workeroutput", {}).get("jax_cache")
    if stats:
        _CACHE_STATS["hits"] += stats["hits"]
        _CACHE_STATS["saved_s"] += stats["saved_s"]


def pytest_terminal_summary(terminalreporter):
    terminalreporter.write_line(
        f"JAX persistent compilation cache ({os.environ['JAX_COMPILATION_CACHE_DIR']}): "
        f"{_CACHE_STATS['hits']} hits, {_CACHE_STATS['saved_s']:.0f} s of compiling saved "
        "in the pytest processes")
