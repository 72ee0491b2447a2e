"""The panoramic topological agent (ETPNav setting) trained with scheduled sampling, with and
without the Phi-Nav cycle, and its greedy evaluation.

Every update collects one batch of `batch_size` episodes with the teacher ratio 0.75^(k+1)
(k = update // decay_every, ETPNav's schedule) and trains on it at once: the expert entries are
supervised by the teacher's choice at every decision. With Phi-Nav (paper Secs. 3.3-3.4) the
same batch also goes through Stage 2 on the host: the hindsight speaker describes each executed
path, whose video is the 4-view panorama at every decision (paper Appendix A, the ETPNav
parsing), TIAW scores it on those panoramas, and a hindsight entry per episode (I_H, its own
executed choices, weight lambda) joins the update (Eq. 7). As in `trainer.py`, `num_seeds = K`
trains K seeds in one program (a leading seed axis, rollout and update vmapped), randomness is
derived from (seed, update), and the run checkpoints every `log_every` updates and resumes.

The agent walks between nodes with the env's low-level actions in evaluation; training may
teleport (`etp.teleport`, ETPNav's `back_algo`), which `run.json` and the config record.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from tqdm.auto import tqdm

from phinav_jax.data.dataset import SplitData
from phinav_jax.policy import etp
from phinav_jax.policy import waypoints
from phinav_jax.sim.env import FORWARD, STOP, TURN_LEFT, TURN_RIGHT, EnvConfig
from phinav_jax.training.etp_rollout import (
    Decisions,
    ETPAgent,
    ETPAgentConfig,
    ETPBatch,
    make_rollout,
    make_update,
)
from phinav_jax.training.trainer import NaNLoss, RunLog, TrainerConfig, append_jsonl, seed_slice
from phinav_jax.training.update import init_train_state


@struct.dataclass
class HindsightPath:
    """A decision-level path in the shape `HindsightStage` reads (numpy, [B, D + 1, ...])."""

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


class ETPTrainer(RunLog):
    """Scheduled sampling of the ETP agent (and its Phi-Nav cycle); `run()` trains or resumes."""

    def __init__(self, cfg: TrainerConfig, policy_cfg: etp.ETPConfig, agent_cfg: ETPAgentConfig,
                 env_cfg: EnvConfig, train: SplitData, workdir: str | Path,
                 waypoint_dir: str = "", log: Callable[[str], None] = print):
        if cfg.algorithm != "scheduled_sampling":
            raise ValueError(f"the ETP agent trains with trainer.algorithm='scheduled_sampling', "
                             f"got {cfg.algorithm!r}")
        if cfg.mesh.devices not in (1,):
            raise ValueError(f"mesh.devices={cfg.mesh.devices}: the ETP trainer runs on one "
                             "device (data parallelism is the CMA trainer's)")
        self.setup(cfg, env_cfg, train, workdir, log)
        self.policy_cfg, self.agent_cfg = policy_cfg, agent_cfg
        wp_params, wp_cfg = load_waypoints(agent_cfg, waypoint_dir)
        self.agent = ETPAgent(self.env, policy_cfg, agent_cfg, wp_params, wp_cfg)
        self.rollout = make_rollout(self.agent, greedy=not cfg.sample_policy, seeds=True)
        self.update = make_update(self.agent, self.optimizer, seeds=True)

    def initial(self):
        cam = self.env.config.camera
        params = [etp.init(self.policy_cfg, jax.random.key(seed), (cam.height, cam.width),
                           self.agent_cfg.max_decisions) for seed in self.cfg.seeds]
        params = jax.tree.map(lambda *xs: jnp.stack(xs), *params)
        return jax.vmap(lambda p: init_train_state(p, self.optimizer))(params), 0

    def restore(self):
        state, phase = self.initial()
        step, tree = self.ckpt.restore_latest({"state": state, "loop": {"phase": np.int64(0)}},
                                              self.log)
        if step is None:
            return state, phase
        self.log(f"resumed from {self.ckpt.directory}/{step}")
        return jax.tree.map(jnp.asarray, tree["state"]), int(tree["loop"]["phase"])

    def collect(self, params, idx: np.ndarray, ratio: float, u: int):
        """Stage 1 on train episodes `idx` [K, B]: numpy Decisions [K, B, ...] and the final
        states' path lengths."""
        t = self.train
        keys = jnp.stack([jax.random.fold_in(jax.random.key(s), u) for s in self.cfg.seeds])
        dec, final = self.rollout(params, t.episode_batch(idx), t.instruction_tokens[idx],
                                  t.reference[idx], t.reference_len[idx], ratio, keys)
        return jax.tree.map(np.asarray, dec), np.asarray(final.path_len)

    def batch(self, dec: Decisions, idx: np.ndarray, u: int, totals: dict) -> ETPBatch:
        """The update batch [K, W, ...] of every seed: W = B expert entries, plus B hindsight
        entries (weight lambda, 0 where Stage 2 failed) with Phi-Nav."""
        parts = []
        for k, seed in enumerate(self.cfg.seeds):
            one, ep = seed_slice(dec, k), idx[k]
            tokens = [self.train.instruction_tokens[ep]]
            targets, weights = [one.teacher], [np.ones(len(ep), np.float32)]
            hind = [np.zeros(len(ep), bool)]
            if self.hindsight is not None:
                rng = np.random.default_rng([seed, u, 0x4D])
                path = hindsight_path(one)
                h_tokens, weight, stats, texts = self.hindsight(path, ep, rng)
                tokens.append(h_tokens)
                targets.append(one.action)
                weights.append(weight.astype(np.float32))
                hind.append(np.ones(len(ep), bool))
                append_jsonl(self.workdir / "hindsight.jsonl",
                             [{"seed": seed, "step": [u], "episode_index": int(e), **rec}
                              for e, rec in zip(ep, self.hindsight.last)])
                self.add_stats(totals, {**stats, "hindsight_kept": int((weight > 0).sum())},
                               len(ep))
            reps = len(tokens)
            dec_rep = jax.tree.map(lambda x: np.concatenate([x] * reps), one)
            parts.append(dict(episodes=np.concatenate([ep] * reps), tokens=np.concatenate(tokens),
                              decisions=dec_rep, target=np.concatenate(targets),
                              weight=np.concatenate(weights), hindsight=np.concatenate(hind)))
        stacked = jax.tree.map(lambda *xs: np.stack(xs), *parts)
        return jax.device_put(ETPBatch(
            episodes=self.train.episode_batch(stacked["episodes"]), tokens=stacked["tokens"],
            decisions=stacked["decisions"], target=stacked["target"].astype(np.int32),
            weight=stacked["weight"], hindsight=stacked["hindsight"]))

    def run(self, progress: Callable | None = None):
        """Trains (or resumes) to `trainer.updates`; returns the final TrainState [K, ...]."""
        with self.sigterm_stops():
            return self._run(progress)

    def _run(self, progress: Callable | None):
        cfg = self.cfg
        state, phase = self.restore()
        self.resume_logs(phase)
        n = len(self.train)
        sums, count, counts = {}, 0, {}
        bar = tqdm(total=cfg.updates, initial=phase, desc="etp scheduled sampling",
                   disable=not cfg.progress_bar, leave=False)
        t0 = time.time()
        for u in range(phase, cfg.updates):
            ratio, idx = cfg.teacher_ratio(u), cfg.update_episodes(u, n)
            dec, path_len = self.collect(state.params, idx, ratio, u)
            for key, v in (("no_candidate_decisions", dec.no_candidates.sum()),
                           ("forced_stops", dec.forced_stop.sum()),
                           ("dropped_nodes", dec.dropped.sum()),
                           ("decisions", dec.mask.sum()), ("env_steps", path_len.sum() - 1)):
                counts[key] = counts.get(key, 0) + int(v)
            totals: dict = {}
            batch = self.batch(dec, idx, u, totals)
            self.add_hindsight_sums(sums, totals)
            state, m = self.update(state, batch)
            m = {k: np.broadcast_to(np.asarray(v, np.float64), (cfg.num_seeds,))
                 for k, v in m.items()}
            if not np.all(np.isfinite(m["loss"])):
                raise NaNLoss(f"non-finite loss {m['loss'].tolist()} at update {u}; the last "
                              f"good checkpoint is kept in {self.ckpt.directory}")
            stop = self.end_update(sums, m, u, t0, state, bar, progress)
            count += 1
            if (u + 1) % cfg.log_every == 0 or u + 1 == cfg.updates or stop:
                rec = self.summarise(sums, count)
                rec.update(counts, update=u, teacher_ratio=ratio, step=int(state.step[0]))
                self.write_metrics(rec)
                self.log(f"update {u + 1}: ratio {ratio:.3f} loss {rec['loss']:.4f} "
                         f"acc {rec['accuracy']:.3f} decisions {counts['decisions']} "
                         f"(no candidate {counts['no_candidate_decisions']}, forced stops "
                         f"{counts['forced_stops']}, dropped nodes {counts['dropped_nodes']})")
                bar.set_postfix(loss=f"{rec['loss']:.3f}", ratio=f"{ratio:.3f}")
                sums, count, counts = {}, 0, {}
                self.ckpt.save(u + 1, {"state": state, "loop": {"phase": np.int64(u + 1)}})
                self.checkpointed(u + 1)
            if stop:
                break
        bar.close()
        self.ckpt.close()
        if self._tb:
            self._tb.close()
        return state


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
