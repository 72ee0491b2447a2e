"""Training on the tiny dataset: expert mixing, buffer re-rendering, the losses, learning on a fixed
batch, compiling once, resuming a killed DAgger run, scheduled sampling, NaN stops, greedy eval.

One dataset, one env and one set of compiled rollout/update functions serve the whole module
(each compile costs 15-30 s on a CPU); every Trainer built here is handed those functions.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from phinav_jax.data.dataset import SplitData, load_split
from phinav_jax.data.r2r_format import per_action_locations
from phinav_jax.evaluation.rollouts import episode_records, evaluate_policy, evaluate_seeds
from phinav_jax.policy import cma
from phinav_jax.scenes.mjcf import CameraConfig
from phinav_jax.sim.env import STOP, EnvConfig
from phinav_jax.training import losses
from phinav_jax.training.buffer import KIND_EXPERT, KIND_HINDSIGHT, Buffer
from phinav_jax.training.loops import NaNLoss
from phinav_jax.training.rollout import PolicyFns, make_greedy_eval, make_rollout
from phinav_jax.training.trainer import Trainer, TrainerConfig, seed_slice
from phinav_jax.training.update import (
    Batch,
    LossConfig,
    batch_loss,
    init_train_state,
    make_update,
    render_batch,
    replay,
)
from tests.conftest import build_tiny, init_once

ENV_CONFIG = EnvConfig(camera=CameraConfig(width=16, height=16), semantic=False, max_steps=100)
# The DAgger run of the resume test; every trainer here shares its compiled shapes.
BASE = TrainerConfig(
    iterations=2,
    epochs=2,
    update_size=6,
    batch_size=3,
    rollout_steps=48,  # the longest tiny train path with the exact geodesic: 42 actions
    collect_batch=6,
    sample_policy=False,
    lr=3e-3,
    log_every=1,
    progress_bar=False,
    # The per-update path: these tests share, count and poison `Trainer.update`; the device
    # epochs are tests/test_epoch.py's (which checks they give this path's run).
    device_epochs=False,
)
# Fields that change what the shared rollout/update compute; a trainer must keep them.
COMPILED_FIELDS = (
    "rollout_steps",
    "collect_batch",
    "batch_size",
    "sample_policy",
    "lr",
    "inflection_coef",
    "progress_weight",
    "render_chunk",
)
EPISODES = np.arange(0, 18, 3)  # six train episodes on six different paths


class Killed(Exception):
    """Raised from a `progress` callback to kill a run mid-epoch."""


@dataclasses.dataclass
class TraceCount:
    n: int = 0


def counting(policy: PolicyFns, count: TraceCount) -> PolicyFns:
    """The same policy, counting the traces of `encode`: a rollout or an update calls it once
    per trace (under `vmap`), so this counts the traces of the function built around it."""

    def encode(params, tokens):
        count.n += 1
        return policy.encode(params, tokens)

    return dataclasses.replace(policy, encode=encode)


def host(tree):
    """A numpy copy (np.asarray of a CPU array may alias a buffer that a donation reuses)."""

    def copy(x):
        return x if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key) else np.array(x, copy=True)

    return jax.tree.map(copy, tree)


@dataclasses.dataclass
class Kit:
    root: Path
    train: SplitData
    val: SplitData  # val_unseen
    policy_cfg: cma.CMAConfig
    shared: Trainer  # never run; owns the env, the policy and the optimizer
    seeded_rollout: object  # make_rollout(seeds=True) over the shared env: greedy, BASE steps
    seeded_update: object  # make_update(seeds=True) over the shared env and optimizer
    rollout_traces: TraceCount
    update_traces: TraceCount
    params: dict  # initial parameters of BASE.seed (no seed axis)

    def rollout(self, params, episodes, tokens, beta, key):
        """The trainer's rollout for one seed (an axis of one added and taken off)."""
        one = lambda t: jax.tree.map(lambda x: x[None], t)  # noqa: E731
        return seed_slice(self.seeded_rollout(one(params), one(episodes), one(tokens), beta,
                                              key[None]), 0)

    def update(self, state, batch):
        """The trainer's update for one seed."""
        one = lambda t: jax.tree.map(lambda x: x[None], t)  # noqa: E731
        return seed_slice(self.seeded_update(one(state), one(batch)), 0)

    @property
    def env(self):
        return self.shared.env

    def trainer(self, name: str, log=None, rollout=None, update=None, **changes) -> Trainer:
        """A Trainer in `root/name` that runs the shared compiled functions (or `rollout`,
        `update` wrapped around them)."""
        cfg = dataclasses.replace(BASE, **changes)
        assert all(getattr(cfg, f) == getattr(BASE, f) for f in COMPILED_FIELDS)
        return Trainer(
            cfg,
            self.policy_cfg,
            ENV_CONFIG,
            self.train,
            self.root / name,
            log=log or (lambda s: None),
            rollout=rollout or self.seeded_rollout,
            update=update or self.seeded_update,
        )

    def restore(self, name: str):
        """(TrainState of the one seed, its Buffer, loop) of the latest checkpoint in
        `root/name`."""
        tr = self.trainer(name)
        try:
            state, buffers, phase = tr.restore()
        finally:
            tr.files.close()
        assert len(buffers) == 1
        return seed_slice(state, 0), buffers[0], phase

    def batch_of(self, traj, rows: np.ndarray):
        """A device Batch of EPISODES' trajectories `traj` (numpy), through a Buffer."""
        buf = Buffer.empty(
            len(EPISODES), BASE.rollout_steps, self.train.instruction_tokens.shape[1]
        )
        buf.add(EPISODES, self.train.instruction_tokens[EPISODES], traj)
        return seed_slice(self.shared.device_batch([buf.take(rows)]), 0)


@pytest.fixture(scope="module")
def kit(tmp_path_factory):
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(cma, "init", init_once(cma.init))
        kit = make_kit(tmp_path_factory.mktemp("training"))
        yield kit
        kit.shared.files.close()


def make_kit(root: Path) -> Kit:
    build_tiny(root / "data")
    train = load_split(root / "data", "train")
    val = load_split(root / "data", "val_unseen")
    policy_cfg = cma.CMAConfig.tiny(vocab_size=len(train.vocab))
    shared = Trainer(BASE, policy_cfg, ENV_CONFIG, train, root / "shared", log=lambda s: None)
    rollout_traces, update_traces = TraceCount(), TraceCount()
    # The trainer's own rollout and update, rebuilt around a trace-counting policy.
    rollout = make_rollout(
        shared.env,
        counting(shared.policy, rollout_traces),
        BASE.rollout_steps,
        greedy=not BASE.sample_policy,
        seeds=True,
    )
    update = make_update(
        shared.env,
        counting(shared.policy, update_traces),
        shared.optimizer,
        LossConfig(BASE.inflection_coef, BASE.progress_weight, BASE.render_chunk),
        seeds=True,
    )
    return Kit(
        root=root,
        train=train,
        val=val,
        policy_cfg=policy_cfg,
        shared=shared,
        seeded_rollout=rollout,
        seeded_update=update,
        rollout_traces=rollout_traces,
        update_traces=update_traces,
        params=seed_slice(shared.initial()[0].params, 0),
    )


@pytest.fixture(scope="module")
def learned(kit, rollouts_expert):
    """30 updates on one fixed batch of three expert trajectories: (losses, final params)."""
    traj, _ = rollouts_expert
    batch = kit.batch_of(traj, np.array([0, 2, 4]))
    state = init_train_state(jax.tree.map(jnp.array, kit.params), kit.shared.optimizer)
    history = []
    for _ in range(30):
        state, m = kit.update(state, batch)
        history.append(float(m["loss"]))
    assert int(state.step) == 30
    return history, host(state.params)


@pytest.fixture(scope="module")
def rollouts_expert(kit):
    """Numpy (Trajectory, final State) of EPISODES with beta = 1 and the initial parameters."""
    eps, tokens = kit.train.episode_batch(EPISODES), kit.train.instruction_tokens[EPISODES]
    return host(kit.rollout(kit.params, eps, tokens, 1.0, jax.random.key(1)))


@pytest.fixture(scope="module")
def rollouts(kit, rollouts_expert, learned):
    """Also with beta = 0 (greedy) and the learned parameters: unlike the initial policy (which
    stops at once or goes one way), its argmax changes with the state and the previous action."""
    eps, tokens = kit.train.episode_batch(EPISODES), kit.train.instruction_tokens[EPISODES]
    own = kit.rollout(learned[1], eps, tokens, 0.0, jax.random.key(2))
    return {"expert": rollouts_expert, "policy": host(own)}


@pytest.fixture(scope="module")
def probe(kit):
    """jit `(params, Batch) -> dict`: the env stepped from reset with the batch's actions (the
    poses and observations it shows before each action), `render_batch` of the batch's poses,
    and the teacher-forced `replay` logits on those re-rendered frames."""
    env, policy = kit.env, kit.shared.policy

    def through_env(ep, actions):
        def body(st, a):
            return env.step(st, a), (st.data.qpos, st.obs)

        _, out = jax.lax.scan(body, env.reset(jax.random.key(0), ep), actions)
        return out

    @jax.jit
    def run(params, batch):
        pose, seen = jax.vmap(through_env)(batch.episodes, batch.action)
        rendered = render_batch(env, batch, BASE.render_chunk)
        logits, _ = jax.vmap(lambda o, t, a: replay(policy, params, o, t, a))(
            rendered, batch.tokens, batch.action
        )
        return {"pose": pose, "seen": seen, "rendered": rendered, "logits": logits}

    return lambda params, batch: host(run(params, batch))


@pytest.fixture(scope="module")
def dagger(kit):
    """The BASE DAgger run uninterrupted, and killed at iteration 1, epoch 0, batch 1 then
    resumed by a new Trainer on the same workdir."""
    full = kit.trainer("full")
    full_state = host(seed_slice(full.run(), 0))
    killed = kit.trainer("killed")

    def kill(it, epoch, b):
        if (it, epoch, b) == (1, 0, 1):
            raise Killed

    with pytest.raises(Killed):
        killed.run(progress=kill)
    killed_at = killed.files.ckpt.latest_step()
    killed.files.close()
    log, calls = [], []
    resumed = kit.trainer("killed", log=log.append)
    resumed_state = host(seed_slice(resumed.run(progress=lambda *a: calls.append(a)), 0))
    return {
        "full": full_state,
        "resumed": resumed_state,
        "killed_at": killed_at,
        "log": log,
        "resumed_calls": calls,
    }


@pytest.fixture(scope="module")
def probed(kit, rollouts, learned, probe):
    """`probe` of each rollout's trajectories after a trip through the buffer."""
    out = {}
    for name, (traj, _) in rollouts.items():
        params = learned[1] if name == "policy" else kit.params
        out[name] = probe(params, kit.batch_of(traj, np.arange(len(EPISODES))))
    return out


def read_metrics(workdir: Path) -> list[dict]:
    return [json.loads(line) for line in (workdir / "metrics.jsonl").read_text().splitlines()]


def valid_lengths(mask: np.ndarray) -> np.ndarray:
    """Per row, the number of valid steps, after checking they form a prefix."""
    n = mask.sum(-1)
    np.testing.assert_array_equal(mask, np.arange(mask.shape[-1]) < n[..., None])
    return n


# 1. BETA MIXING


def test_beta_one_executes_the_expert_to_the_goal(kit, rollouts):
    traj, final = rollouts["expert"]
    n = valid_lengths(traj.mask)
    np.testing.assert_array_equal(traj.action[traj.mask], traj.expert_action[traj.mask])
    assert (traj.action[np.arange(len(n)), n - 1] == STOP).all() and final.stop_called.all()
    reached = final.geodesic_to_goal[np.arange(len(n)), final.path_len - 1]
    assert (reached <= kit.env.config.expert_stop_distance + 1e-6).all(), reached
    for i, e in enumerate(EPISODES):  # the dataset's ground truth is the same expert's path
        gt = kit.train.gt[str(kit.train.episodes[e]["episode_id"])]
        np.testing.assert_array_equal(traj.action[i, : n[i]], gt["actions"])
        np.testing.assert_allclose(
            traj.pose[i, : n[i], :2], np.asarray(per_action_locations(gt))[: n[i], :2], atol=2e-4
        )


def test_beta_zero_greedy_executes_the_policy_argmax(rollouts, probed):
    """The teacher-forced replay on re-rendered frames picks the executed action at every valid
    step, so rollout and replay see the same observations and carries."""
    traj, _ = rollouts["policy"]
    m = traj.mask
    assert (traj.action[m] != traj.expert_action[m]).any()  # not the expert's path
    # two of FORWARD / TURN_LEFT / TURN_RIGHT taken often (which two depends on the learned
    # params, which move with any change to the training's numerics)
    assert m.sum() > 100 and (np.bincount(traj.action[m], minlength=4)[1:] > 10).sum() >= 2
    assert (np.diff(traj.action, axis=-1)[m[:, 1:]] != 0).sum() > 30  # the argmax moves a lot
    # The executed action is the replay's argmax, to float rounding: the replay applies the
    # CNNs to all frames at once, the rollout one step at a time (a near-tie may flip).
    logits = probed["policy"]["logits"][m]  # [N, 4]
    picked = np.take_along_axis(logits, traj.action[m][:, None], -1)[:, 0]
    np.testing.assert_allclose(picked, logits.max(-1), rtol=0, atol=1e-4)
    assert (logits.argmax(-1) == traj.action[m]).mean() > 0.99


# 2. BUFFER RE-RENDERING


@pytest.mark.parametrize("name", ["expert", "policy"])
def test_buffer_rerenders_what_the_env_showed(rollouts, probed, name):
    traj, _ = rollouts[name]
    out, m = probed[name], traj.mask
    np.testing.assert_array_equal(out["pose"][m], traj.pose[m])  # the env retraced the path
    seen, rendered = out["seen"], out["rendered"]
    assert set(seen) == set(rendered) == {"rgb", "depth"}
    assert rendered["rgb"].shape == m.shape + (16, 16, 3) and rendered["rgb"].dtype == np.uint8
    np.testing.assert_array_equal(rendered["rgb"][m], seen["rgb"][m])
    # Float32 rounding only: render_batch's map compiles differently from the env's step
    # (measured at most 4.3e-6 m with the default "house" caster).
    np.testing.assert_allclose(rendered["depth"][m], seen["depth"][m], rtol=0, atol=1e-5)
    longest = m.sum(-1).argmax()
    assert np.abs(np.diff(seen["depth"][longest, m[longest]], axis=0)).max() > 0.01  # they move


# 3. LOSSES


def test_inflection_weights_on_a_hand_example():
    a = jnp.array([1, 1, 2, 2, 2, 0])
    np.testing.assert_allclose(
        losses.inflection_weights(a, jnp.ones(6, bool)), [3.2, 1, 3.2, 1, 1, 3.2]
    )
    mask = jnp.array([1, 1, 1, 1, 0, 0], bool)
    np.testing.assert_allclose(losses.inflection_weights(a, mask), [3.2, 1, 3.2, 1, 0, 0])
    both = losses.inflection_weights(jnp.stack([a, a[::-1]]), jnp.ones((2, 6), bool), coef=2.0)
    np.testing.assert_allclose(both, [[2, 1, 2, 1, 1, 2], [2, 2, 1, 1, 2, 1]])


def numpy_loss(logits, targets, mask, coef=3.2):
    """Per-episode inflection-weighted cross-entropy, normalised by the episode's weight."""
    out = []
    for lg, tg, m in zip(np.asarray(logits, np.float64), np.asarray(targets), np.asarray(mask)):
        w = np.array([coef if t == 0 or tg[t] != tg[t - 1] else 1.0 for t in range(len(tg))]) * m
        logp = lg - lg.max(-1, keepdims=True)
        logp = logp - np.log(np.exp(logp).sum(-1, keepdims=True))
        ce = -logp[np.arange(len(tg)), tg]
        out.append((w * ce).sum() / w.sum() if w.sum() > 0 else 0.0)
    return np.array(out)


def test_expert_and_hindsight_losses_match_numpy():
    rng = np.random.default_rng(0)
    logits = rng.normal(size=(3, 7, 4)).astype(np.float32) * 2
    expert = rng.integers(0, 4, size=(3, 7))
    executed = rng.integers(0, 4, size=(3, 7))
    mask = np.arange(7) < np.array([7, 4, 0])[:, None]  # the last episode has no valid step
    e = losses.expert_loss(jnp.asarray(logits), jnp.asarray(expert), jnp.asarray(mask))
    h = losses.hindsight_loss(jnp.asarray(logits), jnp.asarray(executed), jnp.asarray(mask))
    np.testing.assert_allclose(e, numpy_loss(logits, expert, mask), rtol=1e-5)
    np.testing.assert_allclose(h, numpy_loss(logits, executed, mask), rtol=1e-5)
    assert e[2] == 0.0 and not np.allclose(e, h)
    uniform = losses.expert_loss(
        jnp.zeros((1, 7, 4)), jnp.asarray(expert[:1]), jnp.asarray(mask[:1])
    )
    np.testing.assert_allclose(uniform, [math.log(4)], rtol=1e-6)


def test_batch_loss_supervises_each_kind_with_its_own_targets(kit):
    """Eq. 7: expert entries on the oracle's actions, hindsight entries on their executed
    actions with lam = lambda; the loss is the mean of lam * per-entry loss."""
    rng = np.random.default_rng(1)
    b, t = 4, 6
    logits = rng.normal(size=(b, t, 4)).astype(np.float32)
    expert, executed = rng.integers(0, 4, size=(2, b, t))
    mask = np.arange(t) < np.array([6, 5, 6, 3])[:, None]
    kind = np.array([KIND_EXPERT, KIND_HINDSIGHT, KIND_EXPERT, KIND_HINDSIGHT], np.int8)
    lam = np.array([1.0, 0.5, 1.0, 0.5], np.float32)
    # A policy whose logits are the observation: the loss sees exactly `logits`.
    policy = PolicyFns(
        encode=lambda p, tok: None,
        init_carry=lambda: cma.initial_carry(kit.policy_cfg),
        step=lambda p, o, i, c: (o["logits"], c, {"progress": jnp.float32(0)}),
    )
    batch = Batch(
        episodes=None,
        tokens=jnp.zeros((b, 3), jnp.int32),
        pose=jnp.zeros((b, t, 3)),
        action=jnp.asarray(executed),
        expert_action=jnp.asarray(expert),
        mask=jnp.asarray(mask),
        progress=jnp.zeros((b, t)),
        lam=jnp.asarray(lam),
        kind=jnp.asarray(kind),
    )
    loss, metrics = batch_loss(policy, LossConfig(), None, {"logits": jnp.asarray(logits)}, batch)
    target = np.where(kind[:, None] == KIND_HINDSIGHT, executed, expert)
    per = numpy_loss(logits, target, mask)
    np.testing.assert_allclose(loss, np.mean(lam * per), rtol=1e-5)
    np.testing.assert_allclose(metrics["expert_loss"], per[[0, 2]].mean(), rtol=1e-5)
    np.testing.assert_allclose(metrics["hindsight_loss"], per[[1, 3]].mean(), rtol=1e-5)
    hits = (logits.argmax(-1) == target)[mask]
    np.testing.assert_allclose(metrics["accuracy"], hits.mean(), rtol=1e-6)


# 4. LEARNING


def test_updates_lower_the_loss_on_a_fixed_batch(learned):
    history, _ = learned
    assert np.isfinite(history).all()
    assert history[-1] < 0.7 * history[0], history


def test_the_update_moves_nothing_between_host_and_device_and_donates_its_state(
        kit, rollouts_expert, learned):
    """The hot loop's update under `jax.transfer_guard("disallow")`: any implicit host<->device
    copy (a numpy array or Python scalar slipping into the step) raises. Its state is donated:
    the buffers it was given are gone after the call."""
    traj, _ = rollouts_expert
    one = lambda t: jax.tree.map(lambda x: x[None], t)  # noqa: E731
    batch = one(kit.batch_of(traj, np.array([0, 2, 4])))
    state = one(init_train_state(jax.tree.map(jnp.array, kit.params), kit.shared.optimizer))
    given = jax.tree.leaves(state.params)
    with jax.transfer_guard("disallow"):
        new, metrics = kit.seeded_update(state, batch)
        jax.block_until_ready((new, metrics))
    assert all(x.is_deleted() for x in given)
    assert np.isfinite(float(metrics["loss"][0]))


# 5. COMPILING ONCE


def test_rollout_and_update_trace_once_including_after_a_resume(kit, dagger):
    """The module's whole use of the shared functions (test runs, DAgger runs, a resume) traced
    each once; new data and a restored state trace nothing new."""
    assert kit.rollout_traces.n == 1 and kit.update_traces.n == 1
    state, buffer, phase = kit.restore("killed")
    assert phase == BASE.iterations * (BASE.epochs + 1)
    idx = np.arange(6, 12)
    traj, _ = kit.rollout(
        state.params,
        kit.train.episode_batch(idx),
        kit.train.instruction_tokens[idx],
        0.5,
        jax.random.key(9),
    )
    assert traj.mask[:, 0].all()
    for rows in (np.arange(3), np.arange(3, 6)):
        state, m = kit.update(state, seed_slice(kit.shared.device_batch([buffer.take(rows)]), 0))
        assert np.isfinite(float(m["loss"]))
    assert int(state.step) == dagger["resumed"].step + 2
    assert kit.rollout_traces.n == 1 and kit.update_traces.n == 1


# 6. RESUMING


def test_a_killed_dagger_run_resumes_to_the_same_result(kit, dagger):
    """Same parameters, optimizer state, buffer and metrics as the uninterrupted run."""
    per_it = BASE.epochs + 1
    assert dagger["killed_at"] == per_it + 1  # killed after iteration 1's collection
    assert any("resumed from" in line for line in dagger["log"])
    assert dagger["resumed_calls"][0] == (1, 0, 0)  # no collection again, epoch 0 from the top
    full, resumed = dagger["full"], dagger["resumed"]
    assert int(full.step) == int(resumed.step) == 2 * 2 + 2 * 4  # 6 then 12 entries, batches of 3
    for a, b in zip(jax.tree.leaves(full.params), jax.tree.leaves(resumed.params)):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-6)
    for a, b in zip(jax.tree.leaves(full.opt_state), jax.tree.leaves(resumed.opt_state)):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-6)
    buffers = []
    for name in ("full", "killed"):
        workdir = kit.root / name
        assert (workdir / "metrics.jsonl").is_file() and (workdir / "checkpoints").is_dir()
        state, buffer, phase = kit.restore(name)
        assert phase == BASE.iterations * per_it and int(state.step) == int(full.step)
        buffers.append(buffer.state_dict())
    assert buffers[0]["size"] == BASE.iterations * BASE.update_size
    for k in buffers[0]:
        np.testing.assert_array_equal(buffers[0][k], buffers[1][k], err_msg=k)
    untimed = [[{k: v for k, v in r.items() if not k.endswith("_s")} for r in read_metrics(
        kit.root / name)] for name in ("full", "killed")]  # wall times differ, nothing else
    assert untimed[0] == untimed[1]


# 7. SCHEDULED SAMPLING


def test_scheduled_sampling_teacher_ratio_decays(kit):
    betas = []

    def recording(params, episodes, tokens, beta, key):
        betas.append(beta)
        return kit.seeded_rollout(params, episodes, tokens, beta, key)

    tr = kit.trainer("scheduled", rollout=recording, algorithm="scheduled_sampling", updates=4,
                     decay_every=2)
    state = tr.run()
    assert int(state.step[0]) == 4
    expected = [0.75 ** (u // 2 + 1) for u in range(4)]  # 0.75, 0.75, 0.5625, 0.5625
    records = [r for r in read_metrics(kit.root / "scheduled") if "teacher_ratio" in r]
    assert [r["update"] for r in records] == [0, 1, 2, 3]
    np.testing.assert_allclose([r["teacher_ratio"] for r in records], expected, rtol=1e-12)
    np.testing.assert_allclose(betas, expected, rtol=1e-12)  # what the rollouts were given


def test_scheduled_sampling_stops_on_its_time_budget_then_resumes(kit):
    log: list[str] = []
    tr = kit.trainer("budget", log=log.append, algorithm="scheduled_sampling", updates=3,
                     decay_every=2, time_budget_s=1e-9)
    assert int(tr.run().step[0]) == 1 and tr.files.stopped_by_time_budget  # spent after update 1
    assert any("time_budget_s=1e-09 spent after update 1 of 3" in line for line in log)
    assert kit.restore("budget")[2] == 1  # checkpointed where it stopped
    again = kit.trainer("budget", algorithm="scheduled_sampling", updates=3, decay_every=2)
    assert int(again.run().step[0]) == 3 and not again.files.stopped_by_time_budget
    assert [r["update"] for r in read_metrics(kit.root / "budget")] == [0, 1, 2]
    with pytest.raises(ValueError, match="time_budget_s=5.*'dagger'"):
        kit.trainer("budget_dagger", time_budget_s=5.0).run()


def test_updates_per_epoch_draws_that_many_batches_from_successive_permutations(kit):
    from phinav_jax.training.loops import epoch_batches

    buf = Buffer.empty(7, 2, 3)
    buf.size = 7
    one_pass = epoch_batches(buf, 3, np.random.default_rng(0))
    assert len(one_pass) == 3 and all(len(b) == 3 for b in one_pass)  # 7 topped up to 9
    rows = epoch_batches(buf, 3, np.random.default_rng(0), updates_per_epoch=5)  # 15 of 7
    assert len(rows) == 5 and all(len(b) == 3 for b in rows)
    flat = np.concatenate(rows)
    assert sorted(flat[:7]) == list(range(7)) and sorted(flat[7:14]) == list(range(7))
    tr = kit.trainer("per_epoch", iterations=1, epochs=2, updates_per_epoch=3)
    assert int(tr.run().step[0]) == 2 * 3  # not 2 * ceil(6 / 3)
    assert [r["step"] for r in read_metrics(kit.root / "per_epoch") if "epoch" in r] == [3, 6]
    with pytest.raises(ValueError, match="updates_per_epoch=2: .*'scheduled_sampling'"):
        dataclasses.replace(BASE, algorithm="scheduled_sampling", updates_per_epoch=2)


# 8. NAN LOSS


def test_scheduled_sampling_with_phinav_runs_the_three_stages_on_every_batch(kit):
    from phinav_jax.training.hindsight import PhiNavConfig

    phinav = PhiNavConfig(enabled=True, scorer="none", lambda_mode="fixed", fixed_lambda=0.5)
    tr = kit.trainer("scheduled_phinav", algorithm="scheduled_sampling", updates=2,
                     decay_every=1, phinav=phinav)
    calls = []
    speaker = tr.stage2.speaker
    tr.stage2 = dataclasses.replace(
        tr.stage2, speaker=lambda reqs, rng: calls.append(len(reqs)) or speaker(reqs, rng))
    state = seed_slice(tr.run(), 0)
    b = BASE.batch_size
    assert calls == [b, b] and int(state.step) == 2  # a speaker call per batch, then its update
    _, buffer, _ = kit.restore("scheduled_phinav")  # holds the last batch: both kinds
    entries = buffer.take(np.arange(buffer.size))
    assert buffer.size == 2 * b
    assert entries["kind"].tolist() == [KIND_EXPERT] * b + [KIND_HINDSIGHT] * b
    np.testing.assert_array_equal(entries["lam"], [1.0] * b + [0.5] * b)
    batch = tr.whole_batch(buffer)  # the fixed width; with a lambda = 0 pair it is topped up
    assert len(batch["lam"]) == 2 * b
    buffer.size -= 1
    topped = tr.whole_batch(buffer)
    assert len(topped["lam"]) == 2 * b and topped["lam"][-1] == 0.0
    records = [r for r in read_metrics(kit.root / "scheduled_phinav") if "teacher_ratio" in r]
    assert records and all(r["hindsight_pairs"] == b for r in records)
    assert all(r["hindsight_loss"] > 0 for r in records)


def test_a_nan_loss_stops_and_keeps_the_last_good_checkpoint(kit):
    returned = []

    def poisoned(state, batch):
        state, metrics = kit.seeded_update(state, batch)
        returned.append(host(seed_slice(state.params, 0)))
        if len(returned) == 3:  # iteration 0, epoch 1, batch 0
            metrics = dict(metrics, loss=jnp.float32(jnp.nan))
        return state, metrics

    tr = kit.trainer("nan", update=poisoned, iterations=1)
    with pytest.raises(NaNLoss, match="iteration 0, epoch 1, batch 0"):
        tr.run()
    tr.files.close()
    assert not any(r.get("epoch") == 1 for r in read_metrics(kit.root / "nan"))
    again = kit.trainer("nan", iterations=1)
    state, _, phase = again.restore()
    assert phase == 2 and int(state.step[0]) == 2  # epoch 0 done
    for a, b in zip(jax.tree.leaves(returned[1]), jax.tree.leaves(seed_slice(state.params, 0))):
        np.testing.assert_array_equal(a, b)
    assert int(again.run().step[0]) == 4  # and it trains on from there


# 9. GREEDY EVALUATION


@pytest.mark.slow  # 28 s of its own in a fresh clone's `make test` (the evaluation compiles)
def test_greedy_evaluation_on_val_unseen(kit, learned):
    params = jax.tree.map(jnp.asarray, learned[1])
    evaluate = make_greedy_eval(kit.env, kit.shared.policy)
    agg, per, run = evaluate_policy(kit.env, kit.val, evaluate, params, batch_size=len(kit.val))
    assert agg and all(math.isfinite(v) for v in agg.values()), agg
    assert all(v.shape == (len(kit.val),) for v in per.values())
    records = episode_records(kit.val, run, per)
    assert [r["episode_id"] for r in records] == [ep["episode_id"] for ep in kit.val.episodes]
    for r, n in zip(records, run["path_len"]):
        assert {
            "episode_id",
            "positions",
            "stop_called",
            "final_geodesic_distance",
            "start_geodesic_distance",
        } <= set(r)
        assert len(r["positions"]) == n and math.isfinite(r["final_geodesic_distance"])
    np.testing.assert_allclose(
        [r["start_geodesic_distance"] for r in records], kit.val.geodesic_distance, atol=1e-3
    )
    # The same argmax policy through the training rollout (beta = 0) walks the same path.
    _, final = kit.rollout(
        params,
        kit.val.episode_batch(np.arange(len(kit.val))),
        kit.val.instruction_tokens,
        0.0,
        jax.random.key(3),
    )
    for i, n in enumerate(np.asarray(final.path_len)):
        np.testing.assert_allclose(run["path"][i, :n], np.asarray(final.path)[i, :n], atol=1e-6)


@pytest.mark.slow  # 20 s of its own in .ci/run: two evaluation programs compile
def test_the_seeds_of_a_run_evaluated_in_one_program_walk_as_each_alone(kit, learned):
    """`make_greedy_eval(seeds=True)` (run.make_evaluator's for num_seeds > 1) evaluates K
    policies on the same episodes in one program: each seed's rollout is its own evaluation."""
    one = jax.tree.map(jnp.asarray, learned[1])
    policies = [one, jax.tree.map(lambda x: 0.5 * x, one)]  # two different policies
    stacked = jax.tree.map(lambda *xs: jnp.stack(xs), *policies)
    together = evaluate_seeds(kit.val, make_greedy_eval(kit.env, kit.shared.policy, seeds=True),
                              stacked, num_seeds=2, batch_size=4)
    alone = make_greedy_eval(kit.env, kit.shared.policy)
    for params, (agg, per, run) in zip(policies, together):
        agg1, per1, run1 = evaluate_policy(kit.env, kit.val, alone, params, batch_size=4)
        np.testing.assert_array_equal(run["path_len"], run1["path_len"])
        np.testing.assert_allclose(run["path"], run1["path"], atol=1e-5)
        np.testing.assert_array_equal(per["sr"], per1["sr"])
        assert agg == pytest.approx(agg1, abs=1e-5)
    assert not np.array_equal(together[0][2]["path"], together[1][2]["path"])  # two policies


# 10. SEEDS IN ONE PROGRAM


# `slow`: 74 s of its own (a two-seed trainer compiles its programs again); make test runs the
# same loop's seed axis on the fake env (tests/test_loops_fast.py).
@pytest.mark.slow
def test_two_seeds_in_one_program_are_two_independent_runs(kit, dagger):
    """num_seeds=2 vmaps the rollout and the update over a seed axis: seed 0 of that run is the
    uninterrupted BASE run (seed 0), seed 1 is a BASE run with seed=1."""
    two = Trainer(dataclasses.replace(BASE, num_seeds=2), kit.policy_cfg, ENV_CONFIG, kit.train,
                  kit.root / "two_seeds", log=lambda s: None)
    state = host(two.run())
    assert state.step.tolist() == [12, 12]
    alone = host(seed_slice(kit.trainer("seed_1", seed=1).run(), 0))
    # Batching over seeds changes float rounding; Adam turns that into differences up to about
    # 7e-5 (measured) on near-zero biases, while the two seeds differ by 1e-2 to 5 per leaf.
    for k, single in enumerate([dagger["full"], alone]):
        for a, b in zip(jax.tree.leaves(seed_slice(state.params, k)),
                        jax.tree.leaves(single.params)):
            np.testing.assert_allclose(a, b, rtol=0, atol=3e-4)
    gaps = [float(np.abs(a[0] - a[1]).max()) for a in jax.tree.leaves(state.params)]
    assert max(gaps) > 1.0 and np.median(gaps) > 1e-2  # the two seeds are different runs
    epochs = [r for r in read_metrics(kit.root / "two_seeds") if "epoch" in r]
    assert epochs and all(r["loss_std"] > 0 for r in epochs)


# 11. AUGMENTATION PAIRS


def test_augmentation_pairs_join_the_training_pool(kit):
    from phinav_jax.data.builder import build_augmentation
    from phinav_jax.data.dataset import merge_splits

    root = kit.root / "data"
    stats = build_augmentation(root, 1.0, seed=5, log=lambda s: None)
    with pytest.raises(FileExistsError):
        build_augmentation(root, 1.0, seed=5, log=lambda s: None)
    aug = load_split(root, "train_aug")
    assert len(aug) == stats["episodes"] == len({e["trajectory_id"] for e in kit.train.episodes})
    assert {e["scene_id"] for e in aug.episodes} <= {e["scene_id"] for e in kit.train.episodes}
    train_texts = {e["instruction"]["instruction_text"] for e in kit.train.episodes}
    assert not train_texts & {e["instruction"]["instruction_text"] for e in aug.episodes}
    pool = merge_splits(kit.train, aug)
    assert len(pool) == len(kit.train) + len(aug)
    # Both splits number their paths from 1: the pool keeps them apart.
    from phinav_jax.data.dataset import group_paths
    assert {e["trajectory_id"] for e in aug.episodes} & {e["trajectory_id"]
                                                         for e in kit.train.episodes}
    assert len(group_paths(pool)[1]) == len(group_paths(kit.train)[1]) + len(group_paths(aug)[1])
    n = len(kit.train)
    for own, idx in ((kit.train, np.arange(3)), (aug, np.arange(len(aug)))):
        offset = n if own is aug else 0
        a, b = own.episode_batch(idx), pool.episode_batch(idx + offset)
        for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
            np.testing.assert_array_equal(x, y)
        width = own.instruction_tokens.shape[1]
        np.testing.assert_array_equal(pool.instruction_tokens[idx + offset, :width],
                                      own.instruction_tokens[idx])
        assert not pool.instruction_tokens[idx + offset, width:].any()


# 12. THE HINDSIGHT CYCLE (narrator speaker, fixed lambda)


def test_phinav_adds_a_hindsight_pair_per_rollout(kit):
    from phinav_jax.training.hindsight import PhiNavConfig

    phinav = PhiNavConfig(enabled=True, scorer="none", lambda_mode="fixed", fixed_lambda=0.5)
    tr = kit.trainer("phinav", iterations=1, epochs=1, phinav=phinav)
    state = seed_slice(tr.run(), 0)
    _, buffer, _ = kit.restore("phinav")
    n = BASE.update_size
    assert buffer.size == 2 * n and int(state.step) == 2 * n // BASE.batch_size
    expert, hind = buffer.take(np.arange(n)), buffer.take(np.arange(n, 2 * n))
    assert (expert["kind"] == KIND_EXPERT).all() and (hind["kind"] == KIND_HINDSIGHT).all()
    np.testing.assert_array_equal(hind["lam"], np.full(n, 0.5, np.float32))
    for name in ("episode_index", "pose", "mask"):  # the same executed paths
        np.testing.assert_array_equal(hind[name], expert[name])
    # their executed actions, with STOP at the last visited step: where I_H's path ends
    last = expert["mask"].sum(1) - 1
    rows = np.arange(n)
    assert (hind["action"][rows, last] == STOP).all()
    action = expert["action"].copy()
    action[rows, last] = STOP
    np.testing.assert_array_equal(hind["action"], action)
    vocab = kit.train.vocab
    texts = [vocab.decode(t) for t in hind["tokens"]]
    originals = [vocab.decode(t) for t in expert["tokens"]]
    assert all(len(t.split()) > 3 for t in texts) and texts != originals
    records = read_metrics(kit.root / "phinav")
    collect = next(r for r in records if "beta" in r)
    assert collect["hindsight_pairs"] == n and collect["speaker_failures"] == 0
    epoch = next(r for r in records if "epoch" in r)
    assert epoch["hindsight_loss"] > 0 and epoch["expert_loss"] > 0


@pytest.mark.slow  # 24 s of its own in .ci/run: a rollout that keeps its frames compiles
def test_phinav_hindsight_entries_get_their_paths_frames_from_the_rollout(kit):
    """Under `trainer.keep_frames` the frame cache takes every entry's frames from the rollout
    (none rendered), and a hindsight pair's frames are its executed path's."""
    from phinav_jax.training.hindsight import PhiNavConfig

    phinav = PhiNavConfig(enabled=True, scorer="none", lambda_mode="fixed", fixed_lambda=0.5)
    cfg = dataclasses.replace(BASE, iterations=1, epochs=1, phinav=phinav, keep_frames=True)
    tr = Trainer(cfg, kit.policy_cfg, ENV_CONFIG, kit.train, kit.root / "phinav_frames",
                 log=lambda s: None, update=kit.seeded_update)
    calls, render = [], tr.frames.render
    tr.frames.render = lambda *a: calls.append(1) or render(*a)
    tr.run()
    n = BASE.update_size
    assert calls == [] and tr.frames.rows == [2 * n]
    frames = tr.frames.frames[0]
    for key in ("rgb", "depth"):
        np.testing.assert_array_equal(frames[key][n: 2 * n], frames[key][:n])
    buf = tr.frames.sources[0]
    want = render(tr.frames.scenes_of(buf.episode_index[:2]), buf.pose[:2])  # the update's
    mask = buf.mask[:2]
    np.testing.assert_allclose(frames["depth"][:2][mask], np.asarray(want["depth"])[mask],
                               atol=1e-5)


def test_hindsight_targets_stop_where_the_described_path_ends():
    from phinav_jax.training.hindsight import hindsight_targets
    from phinav_jax.training.rollout import Trajectory

    mask = np.array([[1, 1, 1, 0], [1, 1, 1, 1]], bool)  # stopped at step 2; cut after step 3
    action = np.array([[1, 2, STOP, 0], [1, 1, 3, 1]], np.int32)
    traj = Trajectory(pose=np.zeros((2, 4, 3), np.float32), action=action,
                      expert_action=np.zeros((2, 4), np.int32), mask=mask,
                      progress=np.zeros((2, 4), np.float32))
    out = hindsight_targets(traj, stop_at_end=True)
    np.testing.assert_array_equal(out.action, [[1, 2, STOP, 0], [1, 1, 3, STOP]])
    np.testing.assert_array_equal(traj.action[1], [1, 1, 3, 1])  # the input is not changed
    assert hindsight_targets(traj, stop_at_end=False) is traj


def test_a_failing_speaker_costs_only_the_hindsight_pass(kit):
    from phinav_jax.training.hindsight import PhiNavConfig

    phinav = PhiNavConfig(enabled=True, scorer="none", lambda_mode="fixed")
    tr = kit.trainer("phinav_fail", iterations=1, epochs=1, phinav=phinav)
    calls = []

    def flaky(requests, rng):
        calls.append(len(requests))
        if len(calls) == 1:
            raise RuntimeError("speaker crashed")
        return ["" for _ in requests]

    tr.stage2 = dataclasses.replace(tr.stage2, speaker=flaky)
    tr.run()
    _, buffer, _ = kit.restore("phinav_fail")
    # lambda = 0 for every episode: no hindsight entry, the expert entries as without Phi-Nav
    assert buffer.size == BASE.update_size
    assert (buffer.take(np.arange(buffer.size))["kind"] == KIND_EXPERT).all()
    collect = next(r for r in read_metrics(kit.root / "phinav_fail") if "beta" in r)
    assert collect["speaker_failures"] == BASE.update_size and calls == [BASE.update_size]


def test_phinav_tiaw_lambda_is_eqs_2_to_5_on_the_executed_frames(kit, tmp_path):
    """With navclip and tiaw_landmark, each hindsight entry's lam is TIAW of the re-rendered
    frames of its executed path, its I_H and I_H's spaCy landmarks (clipped at 0)."""
    from phinav_jax.scoring import navclip
    from phinav_jax.scoring.landmarks import LandmarkExtractor
    from phinav_jax.scoring.tiaw import tiaw
    from phinav_jax.training.hindsight import PhiNavConfig

    clip_cfg = navclip.NavCLIPConfig.tiny(len(kit.train.vocab))
    navclip.save(tmp_path / "clip", navclip.init(clip_cfg, jax.random.key(0), (16, 16)), clip_cfg)
    phinav = PhiNavConfig(enabled=True, navclip_dir=str(tmp_path / "clip"))
    tr = kit.trainer("phinav_tiaw", iterations=1, epochs=1, phinav=phinav)
    tr.run()
    _, buffer, _ = kit.restore("phinav_tiaw")
    n = BASE.update_size
    expert = buffer.take(np.arange(n))  # the executed paths, in the order of hindsight.jsonl
    params, cfg = navclip.load(tmp_path / "clip")
    extractor = LandmarkExtractor()
    vocab = kit.train.vocab
    written = [json.loads(x) for x in (kit.root / "phinav_tiaw" / "hindsight.jsonl").read_text()
               .splitlines()]
    assert [w["episode_index"] for w in written] == expert["episode_index"].tolist()
    width = expert["tokens"].shape[1]

    @jax.jit  # one shape for every episode: the path's frames and the landmarks under masks
    def lambda_of(scene_idx, poses, steps, text_tokens, mark_tokens, n_marks):
        scene = jax.tree.map(lambda x: jnp.asarray(x)[scene_idx], kit.train.scenes)
        frames = jax.vmap(lambda p: kit.env.render_pose(scene, p)["rgb"])(poses)  # [T, H, W, 3]
        marks = jnp.arange(phinav.max_landmarks) < n_marks
        return tiaw(navclip.embed_frames(params, cfg, frames), jnp.arange(len(poses)) < steps,
                    navclip.embed_text(params, cfg, text_tokens),
                    navclip.embed_text(params, cfg, mark_tokens), marks)[0]

    for i in range(n):
        steps = max(int(expert["mask"][i].sum()), 1)
        text = written[i]["text"]
        # the executed path I_H describes, as hindsight.jsonl records it (rounded to 1 cm)
        np.testing.assert_allclose(written[i]["path"], expert["pose"][i, :steps, :2], atol=6e-3)
        marks = extractor.landmarks(text)[: phinav.max_landmarks]
        assert list(marks) == written[i]["landmarks"]
        mark_tokens = np.zeros((phinav.max_landmarks, phinav.landmark_tokens), np.int32)
        for j, m in enumerate(marks):
            mark_tokens[j] = vocab.encode(m, phinav.landmark_tokens)
        lam = lambda_of(kit.train.scene_index[expert["episode_index"][i]], expert["pose"][i],
                        steps, np.asarray(vocab.encode(text, width), np.int32), mark_tokens,
                        len(marks))
        np.testing.assert_allclose(written[i]["tiaw"], float(lam), atol=1e-4)
        np.testing.assert_allclose(written[i]["lambda"], max(float(lam), 0.0), atol=1e-4)
    # lambda > 0: a hindsight entry with that lam and I_H's tokens; lambda = 0: none
    kept = [i for i in range(n) if written[i]["lambda"] > 0]
    assert buffer.size == n + len(kept) and 0 < len(kept)
    assert len({written[i]["lambda"] for i in range(n)}) > 1
    hind = buffer.take(np.arange(n, buffer.size))
    assert (hind["kind"] == KIND_HINDSIGHT).all()
    np.testing.assert_allclose(hind["lam"], [written[i]["lambda"] for i in kept], rtol=1e-6)
    np.testing.assert_array_equal(hind["episode_index"], expert["episode_index"][kept])
    np.testing.assert_array_equal(hind["pose"], expert["pose"][kept])
    assert hind["tokens"].tolist() == [vocab.encode(written[i]["text"], width) for i in kept]
    collect = next(r for r in read_metrics(kit.root / "phinav_tiaw") if "beta" in r)
    assert collect["lambda_nan"] == 0 and collect["landmarks_mean"] > 0


# The learned backend is `slow`: 28-32 s of its own (its encoder and decoder compile).
@pytest.mark.parametrize("backend", [pytest.param("learned", marks=pytest.mark.slow), "lvlm"])
def test_one_phinav_iteration_with_each_speaker_backend(kit, rollouts_expert, tmp_path, backend):
    """The whole cycle on tiny with a real backend: Stage 1 rollouts, the executed paths'
    frames re-rendered for the speaker (and the sampled expert example's for its context), text
    decoded, TIAW scored (navclip for learned; transformers' CLIP for lvlm, on the host), and
    the hindsight entries trained on. (The narrator's cycle is the tests above.)"""
    from phinav_jax.scoring import navclip
    from phinav_jax.speakers import learned, lvlm
    from phinav_jax.speakers.base import SpeakerNeeds
    from phinav_jax.training import phinav as cycle
    from phinav_jax.training.hindsight import PhiNavConfig

    vocab = kit.train.vocab
    if backend == "learned":
        cfg = learned.SpeakerConfig.preset("tiny", len(vocab))
        learned.save(tmp_path / "speaker", learned.init(cfg, jax.random.key(0)), cfg, vocab)
        clip_cfg = navclip.NavCLIPConfig.tiny(len(vocab))
        navclip.save(tmp_path / "clip", navclip.init(clip_cfg, jax.random.key(0), (16, 16)),
                     clip_cfg)
        phinav = PhiNavConfig(enabled=True, speaker="learned",
                              speaker_dir=str(tmp_path / "speaker"),
                              navclip_dir=str(tmp_path / "clip"), speaker_batch=4)
        with pytest.raises(ValueError, match="phinav.speaker_batch must be >= 1, got 0"):
            dataclasses.replace(phinav, speaker_batch=0)
    else:
        from tests.tiny_clip import make_tiny_clip
        from tests.tiny_qwen import make_tiny_qwen

        phinav = PhiNavConfig(enabled=True, speaker="lvlm", lvlm_max_new_tokens=8,
                              lvlm_model=make_tiny_qwen(tmp_path / "qwen"), scorer="hf_clip",
                              hf_clip_dir=make_tiny_clip(tmp_path / "clip"))
    name = f"phinav_{backend}"
    tr = kit.trainer(name, iterations=1, epochs=1, phinav=phinav)
    seen = []
    if backend == "learned":  # its requests: the path's frames, not the example's (unread)
        assert tr.stage2.speaker.batch_size == 4  # phinav.speaker_batch: chunks of 4
        assert tr.stage2.speaker_needs == SpeakerNeeds(frames=True, frame_steps=True,
                                                       on_device=True)
        real = tr.stage2.speaker

        class SpyLearned:  # the learned speaker, its requests recorded
            needs = tr.stage2.speaker_needs
            frame_steps = staticmethod(real.frame_steps)

            def __call__(self, requests, rng):
                seen.extend(requests)
                return real(requests, rng)

        tr.stage2 = dataclasses.replace(tr.stage2, speaker=SpyLearned())
    if backend == "lvlm":  # what the LVLM is shown: the prompt and the parsed videos
        assert tr.stage2.speaker_needs == SpeakerNeeds(frames=True, example_frames=True)
        original = tr.stage2.speaker.prompt

        def spy(req):
            text, videos = original(req)
            seen.append((req, text, videos))
            return text, videos

        tr.stage2.speaker.prompt = spy
    tr.run()
    n = BASE.update_size
    written = [json.loads(x) for x in (kit.root / name / "hindsight.jsonl").read_text()
               .splitlines()]
    assert len(written) == n and all(isinstance(w["text"], str) and w["text"] for w in written)
    assert all(np.isfinite(w["tiaw"]) and w["lambda"] == max(w["tiaw"], 0.0) for w in written)
    _, buffer, _ = kit.restore(name)
    kept = [w for w in written if w["lambda"] > 0]
    assert buffer.size == n + len(kept)
    hind = buffer.take(np.arange(n, buffer.size))
    assert (hind["kind"] == KIND_HINDSIGHT).all()
    np.testing.assert_allclose(hind["lam"], [w["lambda"] for w in kept], rtol=1e-6)
    assert [vocab.decode(t) for t in hind["tokens"]] == [
        vocab.decode(vocab.encode(w["text"], hind["tokens"].shape[1])) for w in kept]
    collect = next(r for r in read_metrics(kit.root / name) if "beta" in r)
    assert collect["hindsight_pairs"] == n and collect["speaker_failures"] == 0
    epoch = next(r for r in read_metrics(kit.root / name) if "epoch" in r)
    assert epoch["expert_loss"] > 0 and (epoch["hindsight_loss"] > 0) == bool(kept)
    if backend == "learned":
        assert len(seen) == n and all(r.example for r in seen)  # in context
        # only the steps its encoder reads are rendered: every 2nd and the last
        assert all(np.array_equal(r.frame_steps, learned.select_steps(len(r.pose), cfg))
                   and r.frames.shape == (len(r.frame_steps), 16, 16, 3) for r in seen)
        assert all(r.example_frames is None for r in seen)
        traj, _ = rollouts_expert  # those steps' frames are the full render's at those steps
        frames, steps = cycle.path_frames(tr.stage2, traj, EPISODES)
        full = cycle.render_frames(tr.stage2, EPISODES, traj.pose)
        assert len(steps) == len(EPISODES) and frames.shape[1] == max(map(len, steps))
        for i, s in enumerate(steps):
            np.testing.assert_array_equal(frames[i, :len(s)], full[i, s])
    if backend == "lvlm":
        assert len(seen) == n
        for req, text, videos in seen:
            steps = len(req.pose)
            assert req.frames.shape == (steps, 16, 16, 3) and req.frames.dtype == np.uint8
            assert req.example in text and "Expert-In-Context Example:" in text
            example, main = videos  # example first, then the on-policy path
            assert len(main) == len(range(0, steps, 2)) + (steps % 2 == 0)  # every 2nd + last
            assert len(example) == len(lvlm.parse_video(req.example_frames, "mono"))
            assert all(im.size == (300, 300) for im in example + main)


def test_a_workdir_of_another_config_is_refused_naming_only_the_real_differences(tmp_path):
    from phinav_jax.training.checkpoint import ConfigMismatch, save_config

    config = {"seed": 0, "policy": {"rgb_channels": (8, 16)}, "eval": {"splits": ("val",)}}
    save_config(tmp_path, config)
    save_config(tmp_path, config)  # the same config again (tuples read back as lists): accepted
    with pytest.raises(ConfigMismatch, match=r"differs in: seed\)"):
        save_config(tmp_path, {**config, "seed": 1})
    # how a run is carried out may change on a resume; a key added since, at its default, is
    # what the saved run used; at another value it is a different run
    save_config(tmp_path, {**config, "trainer": {"time_budget_s": 600.0, "progress_bar": False}})
    save_config(tmp_path, {**config, "expert": {"fraction": 1.0, "subset_seed": 0}})
    with pytest.raises(ConfigMismatch, match=r"differs in: expert.fraction\)"):
        save_config(tmp_path, {**config, "expert": {"fraction": 0.5, "subset_seed": 0}})
    save_config(tmp_path, {**config, "trainer": {"updates_per_epoch": 0}})  # added since
    with pytest.raises(ConfigMismatch, match=r"differs in: trainer.updates_per_epoch\)"):
        save_config(tmp_path, {**config, "trainer": {"updates_per_epoch": 4}})


@pytest.mark.parametrize("override, words", [
    ({"agent": "gru"}, "agent: unknown value 'gru'"),
    ({"phinav": {"enabled": True, "speaker": "gpt"}}, "phinav.speaker: unknown value 'gpt'"),
])
def test_a_bad_config_name_fails_before_any_dataset_work(tmp_path, override, words):
    """The names are checked before the config is saved (a corrected rerun in the same workdir
    is not refused as another config) and before the train split is read (here there is none:
    a later check would fail on the dataset instead) or its augmentation pairs are built."""
    from phinav_jax.training.run import train_and_evaluate

    config = {"seed": 0, "data_dir": str(tmp_path / "no_such_dataset"),
              "augment": {"enabled": True}, "eval": {"splits": ("val_unseen",)}, **override}
    with pytest.raises(ValueError, match=words):
        train_and_evaluate(config, tmp_path / "w")
    assert not (tmp_path / "no_such_dataset").exists() and not (tmp_path / "w").exists()
