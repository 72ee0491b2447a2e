"""The panoramic topological agent (ETPNav setting) trained with scheduled sampling, with and
without the Phi-Nav cycle, and its greedy evaluation.

Every update collects one batch of `batch_size` episodes with the teacher ratio 0.75^(k+1)
(k = update // decay_every, ETPNav's schedule) and trains on it at once: the expert entries are
supervised by the teacher's choice at every decision. With Phi-Nav (paper Secs. 3.3-3.4) the
same batch also goes through Stage 2 on the host: the hindsight speaker describes each executed
path, whose video is the 4-view panorama at every decision (paper Appendix A, the ETPNav
parsing), TIAW scores it on those panoramas, and a hindsight entry per episode (I_H, its own
executed choices, weight lambda) joins the update (Eq. 7). The loop is training/loops.py's
`scheduled` (the CMA trainer's too), of which `ETPTrainer` is the `loops.Agent`. As in
`trainer.py`, `num_seeds = K` trains K seeds in one program (a leading seed axis, rollout and
update vmapped), randomness is derived from (seed, update), and the run checkpoints every
`log_every` updates and resumes.

The agent walks between nodes with the env's low-level actions in evaluation; training may
teleport (`etp.teleport`, ETPNav's `back_algo`), which `run.json` and the config record.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from phinav_jax.data.dataset import SplitData
from phinav_jax.policy import etp
from phinav_jax.policy import waypoints
from phinav_jax.sim.env import FORWARD, STOP, TURN_LEFT, TURN_RIGHT, EnvConfig, NavEnv
from phinav_jax.training import loops
from phinav_jax.training.etp_rollout import (
    Decisions,
    ETPAgent,
    ETPAgentConfig,
    ETPBatch,
    make_rollout,
    make_update,
)
from phinav_jax.training.phinav import add_stats, make_stage2, stage2_hindsight
from phinav_jax.training.trainer import TrainerConfig, seed_slice
from phinav_jax.training.update import init_train_state


@struct.dataclass
class HindsightPath:
    """A decision-level path in the shape Stage 2 reads (numpy, [B, D + 1, ...])."""

    pose: np.ndarray  # [B, D + 1, 3] the pose at each decision, then where the episode ended
    action: np.ndarray  # [B, D + 1] i32 TURN where the heading changed by > 30 deg, else FORWARD
    mask: np.ndarray  # [B, D + 1] bool


def hindsight_path(dec: Decisions) -> HindsightPath:
    """The executed path of numpy `Decisions` [B, D] as the panoramic video's poses: every
    decision the episode was still running at, and its end pose."""
    active = np.asarray(dec.mask | dec.no_candidates)  # [B, D], a prefix of each row
    n = active.sum(-1)  # [B]
    b, d = active.shape
    pose = np.concatenate([np.asarray(dec.pose), np.asarray(dec.end_pose)[:, None]], 1)
    rows = np.arange(b)
    pose[rows, n] = np.asarray(dec.end_pose)  # the end right after the last decision
    mask = np.arange(d + 1)[None] <= n[:, None]
    pose = np.where(mask[..., None], pose, pose[rows, n][:, None])
    dyaw = np.angle(np.exp(1j * np.diff(pose[..., 2], axis=1)))  # [B, D]
    action = np.where(dyaw > math.radians(30), TURN_LEFT,
                      np.where(dyaw < -math.radians(30), TURN_RIGHT, FORWARD))
    action = np.concatenate([action, np.full((b, 1), STOP)], 1).astype(np.int32)
    action[rows, n] = STOP
    return HindsightPath(pose=pose.astype(np.float32), action=action, mask=mask)


def load_waypoints(agent_cfg: ETPAgentConfig, directory: str):
    """The trained waypoint predictor (params, config) for `waypoints='learned'`, else (None,
    None)."""
    if agent_cfg.waypoints != "learned":
        return None, None
    if not directory:
        raise ValueError("etp.waypoints='learned' needs etp.waypoint_dir (a directory written by "
                         "experiments/train_waypoints.py)")
    return waypoints.load(directory)


class ETPTrainer:
    """Scheduled sampling of the ETP agent (and its Phi-Nav cycle), a `loops.Agent` (with no
    buffers: every update trains on the batch just collected); `run()` trains or resumes.

    `rollout` and `update`: the compiled functions to run (`etp_rollout.make_rollout(seeds=True)`
    and `make_update(seeds=True)` of this agent; built here where None)."""

    def __init__(self, cfg: TrainerConfig, policy_cfg: etp.ETPConfig, agent_cfg: ETPAgentConfig,
                 env_cfg: EnvConfig, train: SplitData, workdir: str | Path,
                 waypoint_dir: str = "", log: Callable[[str], None] = print,
                 rollout: Callable | None = None, update: Callable | None = None):
        if cfg.algorithm != "scheduled_sampling":
            raise ValueError(f"the ETP agent trains with trainer.algorithm='scheduled_sampling', "
                             f"got {cfg.algorithm!r}")
        if cfg.mesh.devices not in (1,):
            raise ValueError(f"mesh.devices={cfg.mesh.devices}: the ETP trainer runs on one "
                             "device (data parallelism is the CMA trainer's)")
        self.cfg, self.train, self.log = cfg, train, log
        m = train.manifest
        self.env = NavEnv(m.budget, env_cfg, agent_radius=m.agent_radius)
        self.optimizer = optax.adam(cfg.lr)
        self.files = loops.RunFiles(cfg, workdir, log)
        self.stage2 = (make_stage2(cfg.phinav, train, self.env, train.instruction_tokens.shape[1])
                       if cfg.phinav.enabled else None)
        self.policy_cfg, self.agent_cfg = policy_cfg, agent_cfg
        wp_params, wp_cfg = load_waypoints(agent_cfg, waypoint_dir)
        self.agent = ETPAgent(self.env, policy_cfg, agent_cfg, wp_params, wp_cfg)
        self.rollout = rollout or make_rollout(self.agent, greedy=not cfg.sample_policy,
                                               seeds=True)
        self.update = update or make_update(self.agent, self.optimizer, seeds=True)
        self.timings: Counter = Counter()

    def initial(self):
        """(TrainState [K, ...], no buffers, phase 0) of a fresh run."""
        cam = self.env.config.camera
        params = [etp.init(self.policy_cfg, jax.random.key(seed), (cam.height, cam.width),
                           self.agent_cfg.max_decisions) for seed in self.cfg.seeds]
        params = jax.tree.map(lambda *xs: jnp.stack(xs), *params)
        return jax.vmap(lambda p: init_train_state(p, self.optimizer))(params), [], 0

    def restore(self):
        """(TrainState [K, ...], no buffers, phase) of the latest checkpoint (or a fresh run)."""
        state, buffers, phase = self.initial()
        step, tree = self.files.ckpt.restore_latest(
            {"state": state, "loop": {"phase": np.int64(0)}}, self.log)
        if step is None:
            return state, buffers, phase
        self.log(f"resumed from {self.files.ckpt.directory}/{step}")
        return jax.tree.map(jnp.asarray, tree["state"]), buffers, int(tree["loop"]["phase"])

    def save(self, phase: int, state, buffers) -> None:
        self.files.ckpt.save(phase, {"state": state, "loop": {"phase": np.int64(phase)}})
        self.files.checkpointed(phase)

    def decisions(self, params, idx: np.ndarray, ratio: float, u: int):
        """Stage 1 on train episodes `idx` [K, B]: numpy Decisions [K, B, ...] and the final
        states' path lengths [K, B]."""
        t = self.train
        keys = jnp.stack([jax.random.fold_in(jax.random.key(s), u) for s in self.cfg.seeds])
        dec, final = self.rollout(params, t.episode_batch(idx), t.instruction_tokens[idx],
                                  t.reference[idx], t.reference_len[idx], ratio, keys)
        return jax.tree.map(np.asarray, dec), np.asarray(final.path_len)

    def update_batch(self, dec: Decisions, idx: np.ndarray, u: int, totals: dict) -> ETPBatch:
        """The update batch [K, W, ...] of every seed: W = B expert entries, plus B hindsight
        entries (`lam` lambda, 0 where Stage 2 failed) with Phi-Nav (Stage 2 on the
        panoramic paths of `hindsight_path`, its stats into `totals`)."""
        parts = []
        for k, seed in enumerate(self.cfg.seeds):
            one, ep = seed_slice(dec, k), idx[k]
            tokens = [self.train.instruction_tokens[ep]]
            targets, lams = [one.teacher], [np.ones(len(ep), np.float32)]
            hind = [np.zeros(len(ep), bool)]
            if self.stage2 is not None:
                rng = np.random.default_rng([seed, u, 0x4D])
                h = stage2_hindsight(self.stage2, hindsight_path(one), ep, rng)
                tokens.append(h.tokens)
                targets.append(one.action)
                lams.append(h.lam)
                hind.append(np.ones(len(ep), bool))
                self.files.write_hindsight("hindsight.jsonl", seed, [u], ep, h.records)
                add_stats(totals, {**h.stats, "hindsight_kept": int((h.lam > 0).sum())},
                          len(ep))
            reps = len(tokens)
            dec_rep = jax.tree.map(lambda x: np.concatenate([x] * reps), one)
            parts.append(dict(episodes=np.concatenate([ep] * reps), tokens=np.concatenate(tokens),
                              decisions=dec_rep, target=np.concatenate(targets),
                              lam=np.concatenate(lams), hindsight=np.concatenate(hind)))
        stacked = jax.tree.map(lambda *xs: np.stack(xs), *parts)
        return jax.device_put(ETPBatch(
            episodes=self.train.episode_batch(stacked["episodes"]), tokens=stacked["tokens"],
            decisions=stacked["decisions"], target=stacked["target"].astype(np.int32),
            lam=stacked["lam"], hindsight=stacked["hindsight"]))

    def collect_batch(self, params, idx: np.ndarray, ratio: float, u: int, buffers,
                      totals: dict) -> tuple[ETPBatch, dict]:
        """Scheduled sampling's update `u` (`loops.scheduled_update`): Stage 1 on `idx` [K, B]
        with teacher ratio `ratio`, Stage 2 with Phi-Nav: (the batch, the decision counters)."""
        dec, path_len = self.decisions(params, idx, ratio, u)
        counts = {"no_candidate_decisions": int(dec.no_candidates.sum()),
                  "forced_stops": int(dec.forced_stop.sum()),
                  "dropped_nodes": int(dec.dropped.sum()), "decisions": int(dec.mask.sum()),
                  "env_steps": int(path_len.sum() - 1)}
        return self.update_batch(dec, idx, u, totals), counts

    def run(self, progress: Callable | None = None):
        """Trains (or resumes) to `trainer.updates`; returns the final TrainState [K, ...]."""
        return loops.run_loop(self, len(self.train), progress)


def make_greedy_eval(agent: ETPAgent):
    """`evaluate(params, episodes, tokens, key) -> final State` (batched), the policy's argmax
    at every decision and the low-level walk between nodes (never teleporting)."""
    rollout = make_rollout(agent, greedy=True, teleport=False)

    def run(params, episodes, tokens, key):
        b = tokens.shape[0]
        ref = jnp.zeros((b, 1, 3), jnp.float32)  # the teacher's output is unused at ratio 0
        _, final = rollout(params, episodes, tokens, ref, jnp.ones((b,), jnp.int32), 0.0, key)
        return final

    return run
