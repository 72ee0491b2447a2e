"""The on-policy imitation trainers: DAgger (CMA-D, VLN-CE) and scheduled sampling (ETPNav's).

DAgger: iteration i collects episodes with beta = p^i, adds them to the aggregated buffer, and
trains several epochs over the whole buffer. Scheduled sampling: every update collects one batch
with the teacher ratio 0.75^(k+1) (k = update // decay_every) and trains on it at once. Both
checkpoint at every phase boundary, so a killed run resumes to the same parameters: all
randomness is derived from (seed, iteration, epoch) or (seed, update).
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Callable
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

from phinav_jax.data.dataset import SplitData
from phinav_jax.data.r2r_format import atomic_write_bytes
from phinav_jax.policy import cma
from phinav_jax.sim.batch import padded_chunks
from phinav_jax.sim.env import EnvConfig, NavEnv
from phinav_jax.training.buffer import Buffer
from phinav_jax.training.checkpoint import Checkpointer
from phinav_jax.training.rollout import PolicyFns, make_rollout
from phinav_jax.training.update import Batch, LossConfig, init_train_state, make_update


class NaNLoss(FloatingPointError):
    """A non-finite loss; the message names the iteration, the last good checkpoint is kept."""


def cma_policy(config: cma.CMAConfig) -> PolicyFns:
    return PolicyFns(
        encode=lambda p, t: cma.encode_instruction(p, config, t),
        init_carry=lambda: cma.initial_carry(config),
        step=lambda p, o, i, c: cma.step(p, config, o, i, c),
    )


@dataclasses.dataclass(frozen=True)
class TrainerConfig:
    """Everything the loops read (experiments/configs/*.py build it from a ConfigDict)."""

    algorithm: str = "dagger"  # dagger | scheduled_sampling
    seed: int = 0
    lr: float = 2.5e-4
    batch_size: int = 5  # episodes per update (VLN-CE: 5)
    rollout_steps: int = 500  # longest training rollout (an episode is cut there)
    collect_batch: int = 32  # episodes rolled out at once
    # DAgger (VLN-CE defaults: 10 iterations, 4 epochs, p = 0.75, 5000 episodes per iteration)
    iterations: int = 10
    epochs: int = 4
    p: float = 0.75
    update_size: int = 5000
    # Scheduled sampling (ETPNav: ratio 0.75^(k+1), k stepping every decay_every updates)
    updates: int = 1000
    decay_every: int = 100
    ratio_base: float = 0.75
    sample_policy: bool = True  # the non-expert action is a sample (else the argmax)
    inflection_coef: float = 3.2
    progress_weight: float = 0.0
    render_chunk: int = 16
    log_every: int = 10


class Trainer:
    """Holds the static parts of a run (env, policy, compiled functions) and runs its loop."""

    def __init__(self, cfg: TrainerConfig, policy_cfg: cma.CMAConfig, env_cfg: EnvConfig,
                 train: SplitData, workdir: str | Path, log: Callable[[str], None] = print):
        self.cfg, self.policy_cfg, self.train = cfg, policy_cfg, train
        self.workdir = Path(workdir)
        m = train.manifest
        self.env = NavEnv(m.budget, env_cfg, agent_radius=m.agent_radius)
        self.policy = cma_policy(policy_cfg)
        self.optimizer = optax.adam(cfg.lr)
        self.rollout = make_rollout(self.env, self.policy, cfg.rollout_steps,
                                    greedy=not cfg.sample_policy)
        self.update = make_update(self.env, self.policy, self.optimizer,
                                  LossConfig(cfg.inflection_coef, cfg.progress_weight,
                                             cfg.render_chunk))
        self.ckpt = Checkpointer(self.workdir)
        self.log = log
        self.metrics_path = self.workdir / "metrics.jsonl"
        self._tb = None

    # --- state --------------------------------------------------------------------------

    def initial(self):
        cam = self.env.config.camera
        params = cma.init(self.policy_cfg, jax.random.key(self.cfg.seed), (cam.height, cam.width))
        capacity = (self.cfg.iterations * self.cfg.update_size if self.cfg.algorithm == "dagger"
                    else self.cfg.batch_size)
        buffer = Buffer.empty(capacity, self.cfg.rollout_steps, self.train.instruction_tokens.shape[1])
        return init_train_state(params, self.optimizer), buffer, {"phase": 0}

    def restore(self):
        state, buffer, loop = self.initial()
        step = self.ckpt.latest_step()
        if step is None:
            return state, buffer, loop
        tree = self.ckpt.restore(step, {"state": state, "buffer": buffer.state_dict(),
                                        "loop": {"phase": np.int64(0)}})
        self.log(f"resumed from {self.ckpt.directory}/{step}")
        state = jax.tree.map(jnp.asarray, tree["state"])
        return state, Buffer.from_state_dict(tree["buffer"]), {"phase": int(tree["loop"]["phase"])}

    def save(self, phase: int, state, buffer: Buffer) -> None:
        self.ckpt.save(phase, {"state": state, "buffer": buffer.state_dict(),
                               "loop": {"phase": np.int64(phase)}})

    # --- stages -------------------------------------------------------------------------

    def collect(self, params, idx: np.ndarray, beta: float, key) -> tuple[dict, np.ndarray]:
        """Stage 1 on train episodes `idx`: numpy trajectories [len(idx), T, ...]."""
        parts = []
        for pos, padded_pos in padded_chunks(len(idx), self.cfg.collect_batch):
            padded = idx[padded_pos]
            traj, _ = self.rollout(params, self.train.episode_batch(padded),
                                   self.train.instruction_tokens[padded], beta,
                                   jax.random.fold_in(key, int(pos[0])))
            parts.append(jax.tree.map(lambda x: np.asarray(x)[: len(pos)], traj))
        return jax.tree.map(lambda *xs: np.concatenate(xs), *parts)

    def device_batch(self, entries: dict) -> Batch:
        return Batch(
            episodes=self.train.episode_batch(entries["episode_index"]), tokens=entries["tokens"],
            pose=entries["pose"], action=entries["action"],
            expert_action=entries["expert_action"], mask=entries["mask"],
            progress=entries["progress"], weight=entries["weight"], kind=entries["kind"])

    def train_step(self, state, entries: dict, where: str):
        state, metrics = self.update(state, self.device_batch(entries))
        metrics = {k: float(v) for k, v in metrics.items()}
        if not math.isfinite(metrics["loss"]):
            raise NaNLoss(f"non-finite loss {metrics['loss']} at {where}; the last good "
                          f"checkpoint is kept in {self.ckpt.directory}")
        return state, metrics

    def write_metrics(self, record: dict) -> None:
        with open(self.metrics_path, "a") as f:
            f.write(json.dumps(record, sort_keys=True) + "\n")
        if self._tb is None:
            from tensorboardX import SummaryWriter

            self._tb = SummaryWriter(str(self.workdir / "tb"))
        for k, v in record.items():
            if isinstance(v, (int, float)) and k != "step":
                self._tb.add_scalar(k, v, record.get("step", 0))
        self._tb.flush()

    # --- loops --------------------------------------------------------------------------

    def run(self, progress: Callable | None = None):
        """Runs (or resumes) the loop to the end; returns the final TrainState."""
        state, buffer, loop = self.restore()
        if self.cfg.algorithm == "dagger":
            state = self._dagger(state, buffer, loop["phase"], progress)
        elif self.cfg.algorithm == "scheduled_sampling":
            state = self._scheduled(state, buffer, loop["phase"], progress)
        else:
            raise ValueError(f"unknown algorithm {self.cfg.algorithm!r}")
        self.ckpt.close()
        if self._tb:
            self._tb.close()
        return state

    def _dagger(self, state, buffer: Buffer, phase: int, progress):
        cfg = self.cfg
        per_it = cfg.epochs + 1  # phase = it * per_it + (0: collect, 1..epochs: epoch done)
        n = len(self.train)
        for it in range(phase // per_it, cfg.iterations):
            done_in_it = phase - it * per_it if phase >= it * per_it else 0
            if done_in_it == 0:
                beta = cfg.p**it
                rng = np.random.default_rng([cfg.seed, it])
                idx = rng.choice(n, cfg.update_size, replace=cfg.update_size > n)
                t0 = time.time()
                traj = self.collect(state.params, idx, beta,
                                    jax.random.fold_in(jax.random.key(cfg.seed), it))
                buffer.add(idx, self.train.instruction_tokens[idx], traj)
                frames = int(traj.mask.sum())
                self.log(f"iteration {it}: beta={beta:.3f} collected {len(idx)} episodes, "
                         f"{frames} steps in {time.time() - t0:.1f} s; buffer {buffer.size}")
                self.write_metrics({"iteration": it, "beta": beta, "collected_steps": frames,
                                    "buffer": buffer.size, "step": int(state.step)})
                phase = it * per_it + 1
                self.save(phase, state, buffer)
            for epoch in range(phase - it * per_it - 1, cfg.epochs):
                rng = np.random.default_rng([cfg.seed, it, epoch])
                sums, count = {}, 0
                for b, idx in enumerate(buffer.batches(cfg.batch_size, rng)):
                    state, m = self.train_step(state, buffer.take(idx),
                                               f"iteration {it}, epoch {epoch}, batch {b}")
                    for k, v in m.items():
                        sums[k] = sums.get(k, 0.0) + v
                    count += 1
                    if progress:
                        progress(it, epoch, b)
                rec = {k: v / count for k, v in sums.items()}
                rec.update(iteration=it, epoch=epoch, step=int(state.step))
                self.write_metrics(rec)
                self.log(f"iteration {it} epoch {epoch}: loss {rec['loss']:.4f} "
                         f"acc {rec['accuracy']:.3f} ({count} updates)")
                phase = it * per_it + epoch + 2
                self.save(phase, state, buffer)
        return state

    def _scheduled(self, state, buffer: Buffer, phase: int, progress):
        cfg = self.cfg
        n = len(self.train)
        sums, count = {}, 0
        for u in range(phase, cfg.updates):
            ratio = cfg.ratio_base ** (u // cfg.decay_every + 1)
            rng = np.random.default_rng([cfg.seed, u])
            idx = rng.choice(n, cfg.batch_size, replace=cfg.batch_size > n)
            traj = self.collect(state.params, idx, ratio,
                                jax.random.fold_in(jax.random.key(cfg.seed), u))
            buffer.size = buffer.cursor = 0
            buffer.add(idx, self.train.instruction_tokens[idx], traj)
            state, m = self.train_step(state, buffer.take(np.arange(len(idx))), f"update {u}")
            for k, v in m.items():
                sums[k] = sums.get(k, 0.0) + v
            count += 1
            if progress:
                progress(0, 0, u)
            if (u + 1) % cfg.log_every == 0 or u + 1 == cfg.updates:
                rec = {k: v / count for k, v in sums.items()}
                rec.update(update=u, teacher_ratio=ratio, step=int(state.step))
                self.write_metrics(rec)
                self.log(f"update {u + 1}: ratio {ratio:.3f} loss {rec['loss']:.4f} "
                         f"acc {rec['accuracy']:.3f}")
                sums, count = {}, 0
                self.save(u + 1, state, buffer)
        return state


def write_json(path: str | Path, obj) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=1, sort_keys=True) + "\n").encode())
