"""The device epoch (training/update.py's `make_epoch`, training/buffer.py's `DeviceBuffer` and
`DeviceMirror`, training/epochs.py): it trains as the per-update path does, its mirror equals the
host buffers, and a DAgger run on it matches one with `device_epochs=False`.

Tiny CMA, 16x16 frames, the tiny dataset; the buffer entries are synthetic (poses near the
episodes' starts, random actions), so no rollout compiles for the program-level tests.
"""

from __future__ import annotations

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from phinav_jax.data.dataset import load_split
from phinav_jax.policy import cma
from phinav_jax.scenes.mjcf import CameraConfig
from phinav_jax.sim.env import EnvConfig, NavEnv
from phinav_jax.training.buffer import KIND_HINDSIGHT, Buffer, DeviceBuffer, DeviceMirror
from phinav_jax.training.rollout import Trajectory
from phinav_jax.training.trainer import Trainer, TrainerConfig, cma_policy, seed_slice
from phinav_jax.training.update import (
    Batch,
    LossConfig,
    SceneTable,
    init_train_state,
    make_epoch,
    make_update,
)
from tests.conftest import build_tiny

ENV_CONFIG = EnvConfig(camera=CameraConfig(width=16, height=16), semantic=False, max_steps=100)
STEPS, BATCH, ENTRIES = 12, 3, 10
LOSS = LossConfig(render_chunk=4)
MEASURED_PARAMS, MEASURED_METRICS = 1.2e-5, 1.5e-8  # see the first test


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("epoch")
    build_tiny(root / "data")
    train = load_split(root / "data", "train")
    env = NavEnv(train.manifest.budget, ENV_CONFIG, agent_radius=train.manifest.agent_radius)
    policy_cfg = cma.CMAConfig.tiny(vocab_size=len(train.vocab))
    return root, train, env, policy_cfg


def synthetic_buffer(train, rng: np.random.Generator, capacity: int = ENTRIES) -> Buffer:
    """ENTRIES entries of random poses near random episodes' starts, random actions and masks,
    every third of kind hindsight with a `lam` in (0, 1)."""
    buf = Buffer.empty(capacity, STEPS, train.instruction_tokens.shape[1])
    ep = rng.integers(0, len(train), ENTRIES).astype(np.int32)
    start = train.start_position[ep][:, None, :2]  # [N, 1, 2]
    xy = start + rng.uniform(-0.3, 0.3, (ENTRIES, STEPS, 2))
    yaw = rng.uniform(-np.pi, np.pi, (ENTRIES, STEPS, 1))
    length = rng.integers(3, STEPS + 1, ENTRIES)
    traj = Trajectory(
        pose=np.concatenate([xy, yaw], -1).astype(np.float32),
        action=rng.integers(0, 4, (ENTRIES, STEPS)).astype(np.int32),
        expert_action=rng.integers(0, 4, (ENTRIES, STEPS)).astype(np.int32),
        mask=np.arange(STEPS)[None] < length[:, None],
        progress=rng.uniform(0, 1, (ENTRIES, STEPS)).astype(np.float32))
    hind = np.arange(ENTRIES) % 3 == 2
    buf.add(ep[~hind], train.instruction_tokens[ep[~hind]],
            jax.tree.map(lambda x: x[~hind], traj))
    buf.add(ep[hind], train.instruction_tokens[ep[hind]], jax.tree.map(lambda x: x[hind], traj),
            lam=rng.uniform(0.2, 1.0, hind.sum()).astype(np.float32), kind=KIND_HINDSIGHT)
    return buf


def host_batch(train, buf: Buffer, rows: np.ndarray) -> Batch:
    e = buf.take(rows)
    return jax.device_put(Batch(
        episodes=train.episode_batch(e["episode_index"]), tokens=e["tokens"], pose=e["pose"],
        action=e["action"], expert_action=e["expert_action"], mask=e["mask"],
        progress=e["progress"], lam=e["lam"], kind=e["kind"]))


def fresh_state(policy_cfg, optimizer, seed: int = 0):
    params = cma.init(policy_cfg, jax.random.key(seed), (16, 16))
    return init_train_state(params, optimizer)


@pytest.mark.slow  # 38-39 s of its own in a fresh clone's `make test` (both update programs)
def test_the_epoch_program_is_the_per_update_sequence(setup):
    """Five updates (one padding update after them) of the C = 6 program against five calls of
    `make_update` on the host-assembled batches of the same rows, from the same state.

    Not to the bit: the scan compiles the update in another context than the standalone
    program, and XLA reassociates some float32 sums differently. Measured on CPU (jax 0.10.2):
    the losses and accuracies equal to the bit, grad_norm within one float32 ulp (1.5e-8), the
    parameters and Adam moments within 9e-6 (1.2e-5 before the text keys moved out of the
    step), that on `attention/text_k/bias`, whose gradient is float rounding alone (a key bias
    adds the same logit to every key, which the softmax ignores) and which Adam scales up to
    steps of about lr; every other leaf within 3.5e-6. The
    tolerances are a few times those: a wrong row, entry or lam, or a skipped update, moves
    the parameters by about lr = 3e-3 per step and the loss by 1e-2 or more."""
    _, train, env, policy_cfg = setup
    policy, optimizer = cma_policy(policy_cfg), optax.adam(3e-3)
    buf = synthetic_buffer(train, np.random.default_rng(0))
    order = list(buf.batches(BATCH, np.random.default_rng(1)))[:4]
    order.append(order[0][::-1].copy())  # a repeated entry set in another order
    update = make_update(env, policy, optimizer, LOSS)
    state = fresh_state(policy_cfg, optimizer)
    per_update = []
    for rows in order:
        state, m = update(state, host_batch(train, buf, rows))
        per_update.append(jax.device_get(m))
    reference = jax.device_get(state)

    epoch = make_epoch(env, policy, optimizer, LOSS)
    rows = np.stack(order + [order[0]]).astype(np.int32)  # [6, B]: the last is padding
    valid = np.arange(6) < 5
    device = seed_slice(DeviceBuffer.of([buf]), 0)
    table = jax.device_put(SceneTable(scenes=train.scenes, scene_index=train.scene_index))
    state, metrics = epoch(fresh_state(policy_cfg, optimizer), device, table, rows, valid)
    state, metrics = jax.device_get((state, metrics))
    assert int(state.step) == 5
    gaps = [float(np.max(np.abs(np.asarray(a, np.float64) - b), initial=0.0))
            for a, b in zip(jax.tree.leaves(reference), jax.tree.leaves(state))]
    metric_gaps = {k: max(abs(float(metrics[k][u]) - float(m[k])) for u, m in
                   enumerate(per_update)) for k in per_update[0]}
    print(f"epoch vs per-update: params/opt max |diff| {max(gaps):.3g}, metrics {metric_gaps}")
    assert max(gaps) <= 4 * MEASURED_PARAMS, max(gaps)
    assert max(metric_gaps.values()) <= 100 * MEASURED_METRICS, metric_gaps
    assert all(float(v[5]) == 0.0 for v in metrics.values())  # the padding update's zeros


def test_the_mirror_sends_what_grew_and_equals_the_host_buffers(setup, monkeypatch):
    """Two seeds' buffers grown in steps (the mirror's block of 4 rows smaller than a step), then
    replaced (a restore), filled to their capacity (new rows only, not sent whole) and wrapped:
    the device copy equals the host arrays every time."""
    _, train, _, _ = setup
    rng = np.random.default_rng(2)
    src = [synthetic_buffer(train, rng) for _ in range(2)]
    bufs = [Buffer.empty(24, STEPS, train.instruction_tokens.shape[1]) for _ in range(2)]
    mirror = DeviceMirror(block=4)
    whole = []
    of = DeviceBuffer.of
    monkeypatch.setattr(DeviceBuffer, "of", classmethod(
        lambda cls, b: whole.append(1) or of(b)))

    def check():
        device = jax.device_get(mirror.sync(bufs))
        for k, b in enumerate(bufs):
            for name, v in b.take(np.arange(b.capacity)).items():
                np.testing.assert_array_equal(getattr(device, name)[k], v, err_msg=name)

    def grow(n, k_only=None):
        for k, (b, s) in enumerate(zip(bufs, src)):
            if k_only is None or k == k_only:
                e = s.take(rng.integers(0, s.size, n))
                b.add(e["episode_index"], e["tokens"], Trajectory(
                    pose=e["pose"], action=e["action"], expert_action=e["expert_action"],
                    mask=e["mask"], progress=e["progress"]), lam=e["lam"])

    check()
    for n in (5, 7, 1):
        grow(n)
        check()
    grow(3, k_only=1)  # the seeds' sizes differ (a dropped hindsight pass)
    check()
    bufs = [Buffer.from_state_dict(b.state_dict()) for b in bufs]  # new objects: sent whole
    check()
    assert len(whole) == 2
    grow(11, k_only=0)
    grow(8, k_only=1)  # both full: cursor 0, not a wrap
    assert [(b.size, b.cursor) for b in bufs] == [(24, 0), (24, 0)]
    check()
    assert len(whole) == 2
    grow(12)  # wraps: sent whole
    assert bufs[0].cursor != bufs[0].size
    check()
    assert len(whole) == 3


@pytest.mark.slow
def test_a_dagger_run_on_device_epochs_is_the_per_update_run(setup):
    """Two seeds, two iterations of two epochs, with Phi-Nav off: the device epochs (chunks of
    3 updates, so one epoch spans two calls and pads) give the per-update path's parameters,
    optimizer state and metrics (all but the timings), to float rounding (see the first
    test), with the same `progress` calls."""
    root, train, _, policy_cfg = setup
    cfg = TrainerConfig(iterations=2, epochs=2, update_size=5, batch_size=2, rollout_steps=STEPS,
                        collect_batch=5, sample_policy=False, lr=3e-3, log_every=1,
                        progress_bar=False, num_seeds=2, epoch_chunk=3, render_chunk=4)
    runs = {}
    for on in (False, True):
        tr = Trainer(dataclasses.replace(cfg, device_epochs=on), policy_cfg, ENV_CONFIG, train,
                     root / f"dagger_{on}", log=lambda s: None)
        calls = []
        state = jax.device_get(tr.run(progress=lambda *a: calls.append(a)))
        metrics = [{k: v for k, v in r.items() if not k.endswith("_s")}
                   for r in map(json.loads, (root / f"dagger_{on}" / "metrics.jsonl")
                                .read_text().splitlines())]
        runs[on] = state, metrics, calls, vars(tr).get("epoch_runner")  # built if it ran
    (ref, ref_m, ref_calls, none), (dev, dev_m, dev_calls, runner) = runs[False], runs[True]
    assert none is None and runner is not None  # the device path ran on the device
    assert ref_calls == dev_calls and len(ref_calls) == 2 * 3 + 2 * 5  # 5, then 10 entries
    gap = max(float(np.max(np.abs(np.asarray(a, np.float64) - b), initial=0.0))
              for a, b in zip(jax.tree.leaves(ref), jax.tree.leaves(dev)))
    print(f"device vs per-update DAgger: params/opt max |diff| {gap:.3g}")
    # Float rounding through 16 Adam steps (measured 1.5e-4 on CPU, on a key bias as in the
    # first test); test_training's two-seed run allows the same.
    assert gap <= 3e-4, gap
    assert [r.keys() for r in ref_m] == [r.keys() for r in dev_m]
    for r, d in zip(ref_m, dev_m):
        assert d == pytest.approx(r, rel=1e-5, abs=1e-6), (r, d)


@pytest.mark.slow
def test_a_non_finite_loss_on_the_device_path_names_its_update(setup, monkeypatch):
    """The epoch's metrics are read once, at its end; a NaN loss still raises `NaNLoss` naming
    the iteration, epoch and batch where it first appeared."""
    from phinav_jax.training import epochs
    from phinav_jax.training.loops import NaNLoss

    root, train, _, policy_cfg = setup
    real = epochs.DeviceEpochs.run

    def poisoned(self, state, buffers, orders):
        state, metrics, host_s, device_s = real(self, state, buffers, orders)
        metrics["loss"][1, 1] = np.nan  # batch 1, seed 1
        return state, metrics, host_s, device_s

    monkeypatch.setattr(epochs.DeviceEpochs, "run", poisoned)
    cfg = TrainerConfig(iterations=1, epochs=1, update_size=5, batch_size=2, rollout_steps=STEPS,
                        collect_batch=5, sample_policy=False, lr=3e-3, progress_bar=False,
                        num_seeds=2, epoch_chunk=3, render_chunk=4, device_epochs=True)
    tr = Trainer(cfg, policy_cfg, ENV_CONFIG, train, root / "nan", log=lambda s: None)
    with pytest.raises(NaNLoss, match=r"iteration 0, epoch 0, batch 1 \(seed 1\)"):
        tr.run()
    tr.files.ckpt.close()


def test_a_bad_epoch_chunk_is_refused(setup):
    from phinav_jax.training.epochs import DeviceEpochs

    root, train, _, policy_cfg = setup
    tr = Trainer(TrainerConfig(epoch_chunk=0, rollout_steps=STEPS), policy_cfg, ENV_CONFIG,
                 train, root / "chunk0", log=lambda s: None)
    with pytest.raises(ValueError, match="trainer.epoch_chunk must be >= 1, got 0"):
        DeviceEpochs(tr, tr.cfg.epoch_chunk)
    tr.files.ckpt.close()


def test_device_buffer_take_is_the_host_take(setup):
    _, train, _, _ = setup
    buf = synthetic_buffer(train, np.random.default_rng(3))
    rows = np.array([4, 0, 4, 9])
    got = jax.device_get(seed_slice(DeviceBuffer.of([buf]), 0).take(jnp.asarray(rows)))
    for k, v in buf.take(rows).items():
        np.testing.assert_array_equal(getattr(got, k), v, err_msg=k)
