"""The 4-device parity checks of tests/test_sharding.py, in their own process (the device count is
fixed when jax is imported): on 4 forced CPU devices, a Trainer with `mesh.devices=4` against one
on a single device, on the tiny dataset and the tiny CMA policy: the same trajectories from
`collect`, the seeds' greedy evaluation in one program, the same update of the same global
batch, and a checkpointed one-update run.

  XLA_FLAGS=--xla_force_host_platform_device_count=4 python tests/sharded_check.py WORKDIR

Prints one JSON line of the measured differences; exits non-zero on a failed check.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

from phinav_jax.data.builder import build_dataset
from phinav_jax.data.dataset import load_split
from phinav_jax.data.presets import get_preset
from phinav_jax.policy import cma
from phinav_jax.scenes.mjcf import CameraConfig
from phinav_jax.sim.env import EnvConfig
from phinav_jax.training.buffer import Buffer
from phinav_jax.training.rollout import make_greedy_eval
from phinav_jax.training.sharding import MeshConfig
from phinav_jax.training.trainer import Trainer, TrainerConfig, seed_slice
from phinav_jax.training.update import LossConfig, make_update
from tests.conftest import init_once

DEVICES = 4
ENV_CONFIG = EnvConfig(camera=CameraConfig(width=16, height=16), semantic=False, max_steps=30)
BASE = TrainerConfig(algorithm="scheduled_sampling", batch_size=4, collect_batch=4,
                     rollout_steps=24, updates=1, log_every=1, lr=3e-3, sample_policy=True,
                     num_seeds=2, progress_bar=False)
RTOL = 1e-5


def max_rel(a, b, floor: float = 1e-6) -> float:
    """The largest elementwise |a - b| / (|b| + floor) over two trees."""
    def one(x, y):
        x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
        return float(np.max(np.abs(x - y) / (np.abs(y) + floor), initial=0.0))

    return max(jax.tree.leaves(jax.tree.map(one, a, b)))


def tree_rel(a, b) -> float:
    """max |a - b| / max |b| over all the elements of two trees (an error relative to the
    tree's scale: a leaf whose exact value is 0, like the gradient of an attention key's bias,
    holds only float noise)."""
    diff = max(float(np.max(np.abs(np.asarray(x, np.float64) - y), initial=0.0))
               for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))
    return diff / max(float(np.max(np.abs(y), initial=0.0)) for y in jax.tree.leaves(b))


def sgd_update(tr: Trainer):
    """The trainer's update with plain SGD: new params = params - lr * grad, so the parameters'
    parity is the gradients' (Adam's first step, lr * g / (|g| + eps), turns float noise in a
    near-zero gradient into a change of up to 2 lr)."""
    c = tr.cfg
    return make_update(tr.env, tr.policy, optax.sgd(c.lr),
                       LossConfig(c.inflection_coef, c.progress_weight, c.render_chunk),
                       seeds=True, mesh=tr.mesh)


def lap(name: str, t: list) -> None:
    now = time.perf_counter()
    print(f"{name}: {now - t[0]:.1f} s", file=sys.stderr, flush=True)
    t[0] = now


def host(tree):
    return jax.tree.map(lambda x: np.array(x, copy=True), tree)


def main(root: Path) -> dict:
    assert jax.device_count() == DEVICES, jax.devices()
    cma.init = init_once(cma.init)
    build_dataset(get_preset("tiny"), root / "data", seed=0, log=lambda s: None)
    train = load_split(root / "data", "train")
    policy_cfg = cma.CMAConfig.tiny(vocab_size=len(train.vocab))
    quiet = dict(log=lambda s: None)
    single = Trainer(BASE, policy_cfg, ENV_CONFIG, train, root / "single", **quiet)
    sharded = Trainer(dataclasses.replace(BASE, mesh=MeshConfig(devices=DEVICES)), policy_cfg,
                      ENV_CONFIG, train, root / "sharded", **quiet)
    out = {"mesh": str(sharded.mesh.shape)}
    t = [time.perf_counter()]

    # A batch size the devices do not divide is refused, naming the field.
    try:
        Trainer(dataclasses.replace(BASE, collect_batch=6, mesh=MeshConfig(devices=DEVICES)),
                policy_cfg, ENV_CONFIG, train, root / "bad", **quiet)
        raise AssertionError("collect_batch=6 on 4 devices was accepted")
    except ValueError as e:
        assert "trainer.collect_batch = 6" in str(e), e
        out["divisible_error"] = str(e)

    # STAGE 1: the same episodes, keys and beta through both trainers' collect.
    state, _, _ = single.initial()
    lap("init", t)
    state_s = sharded.replicate(jax.tree.map(jnp.array, state))
    idx = np.stack([np.arange(0, 8, 2), np.arange(1, 9, 2)])  # [K=2, 4] train episodes
    keys = single.keys(3)
    traj = single.trajectories(state.params, idx, 0.5, keys)
    traj_s = sharded.trajectories(state_s.params, idx, 0.5, keys)
    out["rollout_action_mismatch"] = int(sum(
        np.sum(a != b) for a, b in [(traj.action, traj_s.action), (traj.mask, traj_s.mask),
                                    (traj.expert_action, traj_s.expert_action)]))
    out["rollout_pose_max_abs"] = float(np.max(np.abs(traj.pose - traj_s.pose)))
    out["rollout_visited_steps"] = int(traj.mask.sum())
    lap("rollouts", t)

    # The seeds' greedy evaluation in one program: on the mesh (episodes split 4 ways) as on one
    # device.
    eps, toks = train.episode_batch(idx[0]), train.instruction_tokens[idx[0]]
    ev = make_greedy_eval(single.env, single.policy, seeds=True)
    ev_s = make_greedy_eval(sharded.env, sharded.policy, sharded.mesh, seeds=True)
    fin, fin_s = ev(state.params, eps, toks, keys[0]), ev_s(state_s.params, eps, toks, keys[0])
    out["eval_sharding"] = str(fin_s.path.sharding.spec)
    out["eval_path_len_mismatch"] = int(np.sum(np.asarray(fin.path_len)
                                               != np.asarray(fin_s.path_len)))
    out["eval_path_max_abs"] = float(np.max(np.abs(np.asarray(fin.path)
                                                   - np.asarray(fin_s.path))))
    lap("evaluation", t)

    # STAGE 3: the same global batch through both updates (the sharded batch split 4 ways).
    entries = []
    for k in range(BASE.num_seeds):
        buf = Buffer.empty(4, BASE.rollout_steps, train.instruction_tokens.shape[1])
        buf.add(idx[k], train.instruction_tokens[idx[k]], seed_slice(traj, k))
        entries.append(buf.take(np.arange(4)))
    batch_s = sharded.device_batch(entries)
    out["batch_sharding"] = str(batch_s.pose.sharding.spec)
    assert len(batch_s.pose.sharding.device_set) == DEVICES
    sgd, sgd_s = sgd_update(single), sgd_update(sharded)
    new, m = sgd(jax.tree.map(jnp.array, state), single.device_batch(entries))
    new_s, m_s = sgd_s(state_s, batch_s)
    lap("updates", t)
    out["params_sharding"] = str(jax.tree.leaves(new_s.params)[0].sharding.spec)
    assert all(x.sharding.is_fully_replicated for x in jax.tree.leaves(new_s.params))
    out["update_params_max_rel"] = max_rel(host(new_s.params), host(new.params))
    delta = jax.tree.map(lambda a, b: np.asarray(a) - b, host(new.params), host(state.params))
    delta_s = jax.tree.map(lambda a, b: np.asarray(a) - b, host(new_s.params),
                           host(state.params))
    out["update_change_rel"] = tree_rel(delta_s, delta)  # lr * the gradients: their parity
    out["update_metrics_max_rel"] = max_rel(host(m_s), host(m))
    out["update_param_change"] = tree_rel(host(new.params), host(state.params))

    # A whole (one-update) run on the mesh with the SGD update, checkpointed and restored.
    sharded.files.close()
    sharded = Trainer(sharded.cfg, policy_cfg, ENV_CONFIG, train, root / "sharded_run",
                      rollout=sharded.rollout, update=sgd_s, **quiet)
    final = sharded.run()
    restored, _, phase = sharded.restore()
    out["run_restored_phase"] = phase
    out["run_restored_max_rel"] = max_rel(host(restored.params), host(final.params))
    sharded.files.close()
    single.files.close()
    lap("run", t)
    return out


def check(out: dict) -> list[str]:
    bad = []
    if out["rollout_action_mismatch"] or out["rollout_pose_max_abs"] > 1e-5:
        bad.append("sharded rollout differs")
    if out["eval_path_len_mismatch"] or out["eval_path_max_abs"] > 1e-5:
        bad.append("sharded evaluation of the seeds differs")
    for k, tol in (("update_params_max_rel", RTOL), ("update_metrics_max_rel", RTOL),
                   ("update_change_rel", 1e-4)):
        if not out[k] <= tol:
            bad.append(f"{k} = {out[k]:.3g} > {tol}")
    if not out["update_param_change"] > 10 * RTOL:
        bad.append("the update did not move the parameters (the comparison means nothing)")
    if out["run_restored_phase"] != 1 or out["run_restored_max_rel"] > 0:
        bad.append("the sharded run's checkpoint does not restore")
    return bad


if __name__ == "__main__":
    result = main(Path(sys.argv[1]))
    failures = check(result)
    print(json.dumps({**result, "failures": failures}))
    sys.exit(1 if failures else 0)
