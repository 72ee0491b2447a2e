"""The training loop's logic on the trivial env of tests/fake_env.py (the fast tier): a DAgger run
killed mid-epoch resumes to the same bits, a NaN loss stops at the last good checkpoint, the
scheduled-sampling time budget stops and resumes to the uninterrupted run's bits, and K seeds
vmapped in one program are K runs. The same `Trainer` code as on the MJX env
(tests/test_training.py), with the env given through its `env` argument; one compiled rollout
and update serve the module.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from phinav_jax.policy import cma
from phinav_jax.sim.env import STOP
from phinav_jax.sim.expert import expert_rollout
from phinav_jax.training.loops import NaNLoss
from phinav_jax.training.trainer import Trainer, TrainerConfig, seed_slice
from tests.conftest import init_once
from tests.fake_env import FakeEnv, FakeEnvConfig, make_split

pytestmark = pytest.mark.fast

ENV = FakeEnv(FakeEnvConfig(max_steps=24))
SPLIT = make_split(n=8, vocab=20)
BASE = TrainerConfig(iterations=2, epochs=2, update_size=4, batch_size=2, rollout_steps=24,
                     collect_batch=4, sample_policy=True, lr=3e-3, log_every=1,
                     progress_bar=False)


class Killed(Exception):
    """Raised from a `progress` callback to kill a run mid-epoch."""


def host(tree):
    """A numpy copy (an update donates the state it is given)."""
    return jax.tree.map(lambda x: np.array(x, copy=True), tree)


def read_metrics(workdir: Path) -> list[dict]:
    return [json.loads(line) for line in (workdir / "metrics.jsonl").read_text().splitlines()]


def untimed(records: list[dict]) -> list[dict]:
    return [{k: v for k, v in r.items() if not k.endswith("_s")} for r in records]


def assert_same_bits(a, b):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


@dataclasses.dataclass
class Loops:
    root: Path
    policy_cfg: cma.CMAConfig
    shared: Trainer  # never run: owns the compiled rollout and update of BASE's shapes

    def trainer(self, name: str, log=None, update=None, **changes) -> Trainer:
        cfg = dataclasses.replace(BASE, **changes)
        same = cfg.num_seeds == 1  # the same shapes: the shared compiled programs
        return Trainer(cfg, self.policy_cfg, None, SPLIT, self.root / name,
                       log=log or (lambda s: None), env=ENV,
                       # keep_frames: a rollout that hands over its frames
                       rollout=self.shared.rollout if same and not cfg.keep_frames else None,
                       update=update or (self.shared.update if same else None))

    def restore(self, name: str):
        tr = self.trainer(name)
        try:
            return tr.restore()
        finally:
            tr.files.close()


@pytest.fixture(scope="module")
def loops(tmp_path_factory):
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(cma, "init", init_once(cma.init))
        root = tmp_path_factory.mktemp("loops")
        policy_cfg = cma.CMAConfig.tiny(vocab_size=20)
        shared = Trainer(BASE, policy_cfg, None, SPLIT, root / "shared", log=lambda s: None,
                         env=ENV)
        yield Loops(root, policy_cfg, shared)
        shared.files.close()


def test_the_expert_rollout_reaches_every_goal_and_chunks_alike():
    """sim.expert on the fake env: every episode ends with the expert's STOP within
    `stop_distance` of its goal, its path one longer than its actions; chunks of 3 (the last
    padded) give what one chunk of 8 gives."""
    n = len(SPLIT)
    episodes = SPLIT.episode_batch(np.arange(n))
    out, whole = expert_rollout(ENV, episodes, chunk=3), expert_rollout(ENV, episodes, chunk=n)
    n_actions = (out["actions"] >= 0).sum(1)  # [N]
    for k in ("actions", "path_len", "stop_called", "collisions"):
        np.testing.assert_array_equal(out[k], whole[k], err_msg=k)
    for k in ("positions", "yaws", "geodesic_to_goal"):  # [N, T + 1]: equal up to each end
        for i, m in enumerate(n_actions + 1):
            np.testing.assert_array_equal(out[k][i, :m], whole[k][i, :m], err_msg=k)
    assert out["stop_called"].all() and not out["collisions"].any()
    np.testing.assert_array_equal(out["path_len"], n_actions + 1)
    assert (out["actions"][np.arange(n), n_actions - 1] == STOP).all()
    last = out["positions"][np.arange(n), out["path_len"] - 1, :2]  # [N, 2]
    gap = np.linalg.norm(last - SPLIT.goal_position[:, :2], axis=1)
    assert (gap <= ENV.config.stop_distance).all(), gap
    np.testing.assert_allclose(out["geodesic_to_goal"][np.arange(n), out["path_len"] - 1], gap,
                               atol=1e-5)


def test_the_trainers_rollout_with_beta_one_is_the_expert(loops):
    """With beta = 1 the trainer's rollout executes the expert's actions, to its STOP within
    `stop_distance` of each goal, inside the rollout's steps."""
    tr = loops.trainer("expert")
    state, _, _ = tr.initial()
    tr.files.close()
    idx = np.arange(4)[None]
    traj, final = tr.rollout(state.params, jax.tree.map(lambda x: x[None], SPLIT.episode_batch(
        idx[0])), SPLIT.instruction_tokens[idx], 1.0, jnp.stack([jax.random.key(0)]))
    final = seed_slice(final, 0)
    assert bool(final.stop_called.all()), np.asarray(final.step)
    gap = np.linalg.norm(np.asarray(final.data.qpos[:, :2]) - SPLIT.goal_position[:4, :2], axis=1)
    assert (gap <= ENV.config.stop_distance).all(), gap
    actions = np.asarray(traj.action[0])  # [4, T]
    assert (actions == np.asarray(traj.expert_action[0])).all()
    assert {STOP, 1}.issubset(set(actions.ravel().tolist()))


@pytest.fixture(scope="module")
def dagger(loops):
    """An uninterrupted 2 x 2 DAgger run, and one killed in iteration 1's first epoch, then run
    again on its workdir."""
    full = host(loops.trainer("full").run())

    def kill(it, epoch, batch):
        if (it, epoch, batch) == (1, 0, 1):
            raise Killed

    with pytest.raises(Killed):
        tr = loops.trainer("killed")
        try:
            tr.run(progress=kill)
        finally:
            tr.files.close()
    log: list[str] = []
    resumed = host(loops.trainer("killed", log=log.append).run())
    return {"full": full, "resumed": resumed, "log": log}


def test_a_killed_dagger_run_resumes_to_the_same_bits(loops, dagger):
    full, resumed = dagger["full"], dagger["resumed"]
    assert any("resumed from" in line for line in dagger["log"])
    assert int(full.step[0]) == int(resumed.step[0]) == 2 * (4 + 8) // BASE.batch_size
    assert_same_bits(full.params, resumed.params)
    assert_same_bits(full.opt_state, resumed.opt_state)
    (_, buf_full, loop_full), (_, buf_killed, loop_killed) = (loops.restore(n)
                                                               for n in ("full", "killed"))
    assert loop_full == loop_killed == BASE.iterations * (BASE.epochs + 1)
    assert buf_full[0].size == BASE.iterations * BASE.update_size
    for k, v in buf_full[0].state_dict().items():
        np.testing.assert_array_equal(v, buf_killed[0].state_dict()[k], err_msg=k)
    assert untimed(read_metrics(loops.root / "full")) == untimed(
        read_metrics(loops.root / "killed"))


def test_a_nan_loss_stops_and_keeps_the_last_good_checkpoint(loops):
    returned, update = [], loops.shared.update

    def poisoned(state, batch):
        state, metrics = update(state, batch)
        returned.append(host(state.params))
        if len(returned) == 3:  # iteration 0, epoch 1, batch 0
            metrics = dict(metrics, loss=jnp.full_like(metrics["loss"], jnp.nan))
        return state, metrics

    tr = loops.trainer("nan", iterations=1, update=poisoned)
    with pytest.raises(NaNLoss, match=r"iteration 0, epoch 1, batch 0 \(seed 0\)"):
        tr.run()
    tr.files.close()
    assert not any(r.get("epoch") == 1 for r in read_metrics(loops.root / "nan"))
    again = loops.trainer("nan", iterations=1)
    state, _, loop = again.restore()
    assert loop == 2 and int(state.step[0]) == 2  # epoch 0 done
    assert_same_bits(returned[1], state.params)
    assert int(again.run().step[0]) == 4  # and it trains on from there


def test_the_time_budget_stops_then_resumes_to_the_uninterrupted_bits(loops):
    ss = dict(algorithm="scheduled_sampling", updates=3, decay_every=2)
    full = host(loops.trainer("budget_full", **ss).run())
    log: list[str] = []
    tr = loops.trainer("budget", log=log.append, time_budget_s=1e-9, **ss)
    assert int(tr.run().step[0]) == 1 and tr.files.stopped_by_time_budget  # spent after update 1
    assert any("time_budget_s=1e-09 spent after update 1 of 3" in line for line in log)
    assert loops.restore("budget")[2] == 1  # checkpointed where it stopped
    again = loops.trainer("budget", **ss)
    resumed = host(again.run())
    assert int(resumed.step[0]) == 3 and not again.files.stopped_by_time_budget
    assert_same_bits(full.params, resumed.params)
    assert untimed(read_metrics(loops.root / "budget")) == untimed(
        read_metrics(loops.root / "budget_full"))
    with pytest.raises(ValueError, match="time_budget_s=5.*'dagger'"):
        loops.trainer("budget_dagger", time_budget_s=5.0).run()


def test_seeds_vmapped_in_one_program_are_independent_runs(loops, dagger):
    """num_seeds=2: seed 0 of the run is the single-seed run of seed 0, seed 1 that of seed 1."""
    two = host(loops.trainer("two_seeds", num_seeds=2).run())
    assert two.step.tolist() == [12, 12]
    alone = host(loops.trainer("seed_1", seed=1).run())
    # Batching over seeds may change float rounding (see tests/test_training.py's twin test).
    for k, single in enumerate([dagger["full"], alone]):
        for a, b in zip(jax.tree.leaves(seed_slice(two.params, k)),
                        jax.tree.leaves(seed_slice(single.params, 0)), strict=True):
            np.testing.assert_allclose(a, b, rtol=0, atol=3e-4)
    gaps = [float(np.abs(a[0] - a[1]).max()) for a in jax.tree.leaves(two.params)]
    assert np.median(gaps) > 1e-2  # the two seeds are different runs
    epochs = [r for r in read_metrics(loops.root / "two_seeds") if "epoch" in r]
    assert epochs and all(r["loss_std"] > 0 for r in epochs)


def test_kept_frames_train_to_the_same_bits_and_resume(loops, dagger):
    """`trainer.keep_frames`: each entry's frames kept in the cache from the rollout that
    visited it, the updates reading them there, give the re-rendering run's bits on this env
    (on the MJX env the two update programs round differently); a run killed mid-epoch renders
    its restored buffer again and resumes to them too. The cache holds what the update
    renders."""
    from phinav_jax.training.update import render_poses

    def count_renders(tr):
        calls, render = [], tr.frames.render
        tr.frames.render = lambda *a: calls.append(len(a[1])) or render(*a)
        return calls

    tr = loops.trainer("frames", keep_frames=True)
    renders = count_renders(tr)
    kept = host(tr.run())
    assert renders == []  # every entry's frames came with its rollout
    assert_same_bits(dagger["full"].params, kept.params)
    assert_same_bits(dagger["full"].opt_state, kept.opt_state)

    def kill(it, epoch, batch):
        if (it, epoch, batch) == (1, 0, 1):
            raise Killed

    tr = loops.trainer("frames_killed", keep_frames=True)
    with pytest.raises(Killed):
        try:
            tr.run(progress=kill)
        finally:
            tr.files.close()
    cache = tr.frames
    buf = cache.sources[0]
    rows = np.arange(buf.size)
    want = render_poses(ENV, SPLIT.episode_batch(buf.episode_index[rows]).scene,
                        jnp.asarray(buf.pose[rows]), 16)
    for key in ("rgb", "depth"):
        np.testing.assert_array_equal(cache.frames[0][key][rows], np.asarray(want[key]))
    resumed = loops.trainer("frames_killed", keep_frames=True)
    renders = count_renders(resumed)
    out = host(resumed.run())
    assert resumed.frames.rows == [BASE.iterations * BASE.update_size]
    assert renders  # the restored buffer's rows, which no rollout of this process handed over
    assert_same_bits(dagger["full"].params, out.params)
    # the updates do read the cache: blank frames there train other parameters
    blank = loops.trainer("frames_blank", keep_frames=True)
    take = blank.frames.take
    blank.frames.take = lambda rows: jax.tree.map(np.zeros_like, take(rows))
    other = host(blank.run())
    assert any(not np.array_equal(a, b) for a, b in zip(jax.tree.leaves(other.params),
                                                        jax.tree.leaves(kept.params)))


@pytest.mark.parametrize("changes", [dict(algorithm="scheduled_sampling"),
                                     dict(device_epochs=True)])
def test_kept_frames_refuse_what_they_cannot_serve(changes):
    with pytest.raises(ValueError, match=r"^trainer.keep_frames=True: .*set it False"):
        dataclasses.replace(BASE, keep_frames=True, **changes)


def test_a_frame_cache_over_half_the_memory_is_refused():
    from phinav_jax.training.frame_cache import check_fits

    check_fits(2**20)
    with pytest.raises(ValueError, match=r"^trainer.keep_frames=True: the frame cache needs "
                                         r".* GiB, over half"):
        check_fits(2**62)


def test_the_frame_cache_renders_only_new_entries():
    """`FrameCache.sync` renders the rows added since its last sync (a buffer filled to its
    capacity included), nothing when none were, and the whole buffer after a wrap or for
    another list of buffers (a restore), but for the rows whose frames `added` stored."""
    from phinav_jax.training.buffer import Buffer
    from phinav_jax.training.frame_cache import FrameCache
    from phinav_jax.training.rollout import Trajectory

    rng = np.random.default_rng(0)
    cache = FrameCache(ENV, lambda ep: SPLIT.episode_batch(ep).scene, chunk=4, block=2)
    rendered = []
    render = cache.render
    cache.render = lambda scene, pose: rendered.append(len(pose)) or render(scene, pose)

    def add(buf, n):
        ep = rng.integers(0, len(SPLIT), n)
        buf.add(ep, SPLIT.instruction_tokens[ep], Trajectory(
            pose=rng.normal(size=(n, 5, 3)).astype(np.float32), action=np.zeros((n, 5), np.int32),
            expert_action=np.zeros((n, 5), np.int32), mask=np.ones((n, 5), bool),
            progress=np.zeros((n, 5), np.float32)))

    def renders(buf):
        rendered.clear()
        cache.sync([buf])
        return len(rendered)  # calls of 2 entries each

    buf = Buffer.empty(6, 5, SPLIT.instruction_tokens.shape[1])
    add(buf, 3)
    assert renders(buf) == 2  # rows 0-2 (the second call padded)
    add(buf, 3)
    assert (buf.size, buf.cursor) == (6, 0) and renders(buf) == 2  # rows 3-5 only
    assert renders(buf) == 0
    add(buf, 2)  # wraps: rows 0 and 1 overwritten
    assert renders(buf) == 3
    assert renders(buf) == 0
    restored = Buffer.from_state_dict(buf.state_dict())
    assert renders(restored) == 3
    want = ENV.render_pose(SPLIT.episode_batch(restored.episode_index[0]).scene,
                           jnp.asarray(restored.pose[0, 2]))  # entry 0, step 2
    np.testing.assert_array_equal(cache.take([np.array([0])])["depth"][0, 0, 2],
                                  np.asarray(want["depth"]))
    # rows whose frames the rollout handed over (`added`) are not rendered; the others are
    frames = {k: np.full((2, 5, *v.shape[2:]), 7, v.dtype) for k, v in cache.frames[0].items()}
    buf = Buffer.empty(6, 5, SPLIT.instruction_tokens.shape[1])
    add(buf, 2)
    cache.added([buf], 0, frames)
    assert renders(buf) == 0 and (cache.take([np.array([0, 1])])["depth"] == 7).all()
    add(buf, 2)  # not handed over: rendered
    assert renders(buf) == 1 and not (cache.take([np.array([2, 3])])["depth"] == 7).any()
    add(buf, 2)
    cache.added([buf], 0, frames)
    assert renders(buf) == 0 and (cache.take([np.array([4, 5])])["depth"] == 7).all()
    add(buf, 2)  # wraps onto rows 0 and 1: handed over; the rest is rendered again
    cache.added([buf], 0, frames)
    assert renders(buf) == 2 and (cache.take([np.array([0, 1])])["depth"] == 7).all()
    assert not (cache.take([np.array([4, 5])])["depth"] == 7).any()
