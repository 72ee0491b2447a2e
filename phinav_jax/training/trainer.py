"""The CMA agent's trainer: DAgger (CMA-D, VLN-CE) and scheduled sampling (ETPNav's), with and
without the Phi-Nav cycle, on the loops of training/loops.py.

`TrainerConfig` holds every trainer setting and its default (experiments/configs/common.py reads
them from here). `Trainer` is the CMA `loops.Agent`: its Stage 1 (`phinav.stage1_rollout`) runs
in chunks of `collect_batch` episodes, and chunk c's host work (the buffer's expert entries,
with Phi-Nav Stage 2 and its hindsight pairs) overlaps the rollout of chunk c + 1
(`phinav.overlapped`); its Stage 3 draws batches from an aggregated buffer of poses (DAgger) or
trains on the batch just collected (scheduled sampling).

`num_seeds = K` trains the seeds seed, seed+1, ..., seed+K-1 side by side: the train state has a
leading seed axis [K, ...], each seed has its own buffer and episode draws, and the rollout and
the update are `vmap`ped over that axis, so the K runs are one compiled program. K = 1 is the
same code with an axis of one.

`mesh.devices = N` (training/sharding.py) splits the episode axis of the rollouts and of the
update batches over N devices, with the train state replicated; with several hosts each host's
hindsight speaker writes I_H for its own rows of every chunk (`sharding.process_rows`).
"""

from __future__ import annotations

import dataclasses
import functools
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

from phinav_jax.data.dataset import SplitData
from phinav_jax.policy import cma
from phinav_jax.sim.batch import padded_chunks
from phinav_jax.sim.env import EnvConfig, NavEnv
from phinav_jax.training import loops, sharding
from phinav_jax.training.buffer import KIND_HINDSIGHT, Buffer
from phinav_jax.training.epochs import DeviceEpochs
from phinav_jax.training.frame_cache import KEYS as FRAME_KEYS
from phinav_jax.training.frame_cache import FrameCache, check_fits
from phinav_jax.training.hindsight import PhiNavConfig, hindsight_targets
from phinav_jax.training.phinav import (
    add_stats,
    make_stage2,
    no_hindsight,
    overlapped,
    stage1_rollout,
    stage2_finish,
    stage2_prepare,
)
from phinav_jax.training.rollout import PolicyFns, Trajectory, chunk_keys, make_rollout
from phinav_jax.training.update import Batch, LossConfig, init_train_state, make_update


def cma_policy(config: cma.CMAConfig) -> PolicyFns:
    return PolicyFns(
        encode=lambda p, t: cma.encode_instruction(p, config, t),
        init_carry=lambda: cma.initial_carry(config),
        step=lambda p, o, i, c: cma.step(p, config, o, i, c),
        observe=lambda p, o: cma.observe(p, config, o),
        think=lambda p, f, i, c: cma.think(p, config, f, i, c),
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
    # Stage 2 of chunk c on the host while the device rolls out chunk c + 1 (off: one after the
    # other, the same trajectories and buffers; experiments/profile_phinav.py compares the two)
    overlap_host: bool = True
    # DAgger (VLN-CE defaults: 10 iterations, 4 epochs, p = 0.75, 5000 episodes per iteration)
    iterations: int = 10
    epochs: int = 4
    p: float = 0.75
    update_size: int = 5000
    # DAgger: batches per epoch; 0: one pass over the buffer; N: N batches drawn from successive
    # permutations of the buffer (a baseline then makes as many gradient steps as Phi-Nav,
    # whose buffer also holds the hindsight pairs)
    updates_per_epoch: int = 0
    # DAgger: shuffled passes over the buffer per epoch (B1, the compute-matched baseline of
    # issue 42: 2 makes the batches of Phi-Nav, whose buffer holds a hindsight entry beside each
    # rollout's expert entry, at the same batch size)
    epoch_passes: int = 1
    # Scheduled sampling (ETPNav: ratio 0.75^(k+1), k stepping every decay_every updates)
    updates: int = 200
    decay_every: int = 50
    ratio_base: float = 0.75
    sample_policy: bool = True  # the non-expert action is a sample (else the argmax)
    inflection_coef: float = 3.2
    progress_weight: float = 0.0
    render_chunk: int = 16
    log_every: int = 10
    # Scheduled sampling only: wall-clock seconds of training in this process after which the
    # loop checkpoints and returns early (0: none); a later run resumes it to `updates`.
    # run.json records the updates made and `stopped_by_time_budget`.
    time_budget_s: float = 0.0
    num_seeds: int = 1  # K seeds trained in one program (vmap over a leading seed axis)
    # DAgger's epochs on the device (training/epochs.py): the buffer mirrored there, the epoch's
    # updates `epoch_chunk` to a program call, metrics read once an epoch. Off (the default until
    # its GPU speed is measured; it agrees with the per-update path to float rounding, not to
    # the bit, so turning it on moves every published number's last digits): one update per
    # call, each batch assembled on the host; a mesh always runs that way.
    device_epochs: bool = False
    epoch_chunk: int = 64
    # DAgger: every buffer entry's frames rendered once, when it enters the buffer, and read
    # by the updates instead of re-rendered (training/frame_cache.py: host memory of capacity x
    # rollout_steps frames a seed; re-rendering's frames, float rounding apart). For CPU runs of
    # small buffers.
    keep_frames: bool = False
    progress_bar: bool = True
    phinav: PhiNavConfig = PhiNavConfig()  # the hindsight cycle (off: the plain baseline)
    mesh: sharding.MeshConfig = sharding.MeshConfig()  # data parallelism (1 device: none)

    def __post_init__(self):
        if self.algorithm not in ("dagger", "scheduled_sampling"):
            raise ValueError(f"trainer.algorithm: unknown value {self.algorithm!r}; expected "
                             "'dagger' or 'scheduled_sampling'")
        if self.num_seeds < 1:
            raise ValueError(f"num_seeds must be >= 1, got {self.num_seeds}")
        if self.updates_per_epoch < 0 or (self.updates_per_epoch and
                                          self.algorithm != "dagger"):
            raise ValueError(f"trainer.updates_per_epoch={self.updates_per_epoch}: a count "
                             ">= 0 of the DAgger loop's batches per epoch (set it to 0 for "
                             f"trainer.algorithm={self.algorithm!r})")
        if self.epoch_passes < 1 or (self.epoch_passes > 1 and (
                self.algorithm != "dagger" or self.updates_per_epoch)):
            raise ValueError(f"trainer.epoch_passes={self.epoch_passes}: a count >= 1 of the "
                             "DAgger loop's passes over the buffer per epoch, with "
                             "trainer.updates_per_epoch 0 (set it to 1 otherwise)")
        if self.keep_frames and (self.algorithm != "dagger" or self.device_epochs):
            raise ValueError("trainer.keep_frames=True: a cache of DAgger's buffer for the "
                             "per-update path; set it False with trainer.algorithm="
                             f"{self.algorithm!r} or trainer.device_epochs=True")

    @property
    def seeds(self) -> list[int]:
        return [self.seed + k for k in range(self.num_seeds)]

    def teacher_ratio(self, update: int) -> float:
        """Scheduled sampling's share of teacher actions at `update`: ratio_base^(k + 1), k =
        update // decay_every (ETPNav's decay)."""
        return self.ratio_base ** (update // self.decay_every + 1)

    def update_episodes(self, update: int, n: int) -> np.ndarray:
        """Scheduled sampling's episodes of `update`, [K, batch_size] indices into the n train
        episodes: each seed's own draw, a pure function of (seed, update), so a resumed run
        draws what the uninterrupted one would have."""
        return np.stack([np.random.default_rng([seed, update]).choice(
            n, self.batch_size, replace=self.batch_size > n) for seed in self.seeds])



class Trainer:
    """The CMA agent (`loops.Agent`): the env, the policy, the compiled rollout and update, the
    run's files; `run()` trains or resumes.

    `rollout` and `update`: the compiled functions to run (`make_rollout(seeds=True)`'s and
    `make_update(seeds=True)`'s of this env and policy; built here where None), e.g. one pair
    shared by several trainers of the same shapes. `env`: the env to train in (None: the
    dataset's NavEnv)."""

    def __init__(self, cfg: TrainerConfig, policy_cfg: cma.CMAConfig, env_cfg: EnvConfig,
                 train: SplitData, workdir: str | Path, log: Callable[[str], None] = print,
                 rollout: Callable | None = None, update: Callable | None = None, env=None):
        self.mesh = sharding.make_mesh(cfg.mesh)
        sharding.check_divisible(self.mesh, **{"trainer.collect_batch": cfg.collect_batch,
                                               "trainer.batch_size": cfg.batch_size})
        self.cfg, self.train, self.log = cfg, train, log
        # `env`: another env of NavEnv's interface (tests/fake_env.py's), else the dataset's
        self.env = env if env is not None else NavEnv(
            train.manifest.budget, env_cfg, agent_radius=train.manifest.agent_radius)
        self.optimizer = optax.adam(cfg.lr)
        self.files = loops.RunFiles(cfg, workdir, log)
        self.stage2 = (make_stage2(cfg.phinav, train, self.env, train.instruction_tokens.shape[1])
                       if cfg.phinav.enabled else None)
        self.policy_cfg, self.policy = policy_cfg, cma_policy(policy_cfg)
        # Both with a leading seed axis [K] (see the module docstring).
        # Under keep_frames the rollout hands the cache the frames it rendered anyway.
        self.rollout = rollout or make_rollout(self.env, self.policy, cfg.rollout_steps,
                                               greedy=not cfg.sample_policy, seeds=True,
                                               mesh=self.mesh,
                                               frame_keys=FRAME_KEYS if cfg.keep_frames else ())
        self.update = update or make_update(self.env, self.policy, self.optimizer,
                                            LossConfig(cfg.inflection_coef, cfg.progress_weight,
                                                       cfg.render_chunk),
                                            seeds=True, mesh=self.mesh)
        # Wall seconds of this run's stages (each with its first call's compile): init,
        # collect (rollouts), host (Stage 2 and buffer adds, batch assembly), update,
        # checkpoint, also written per phase into metrics.jsonl (`*_s` keys); and frames (the
        # frame cache's renders, run.json only).
        self.timings: Counter = Counter()
        self.frames = None
        if cfg.keep_frames:
            self.frames = FrameCache(self.env, lambda ep: train.episode_batch(ep).scene,
                                     cfg.render_chunk, max(cfg.batch_size, cfg.collect_batch))
            check_fits(self.frames.frame_bytes() * self.capacity * cfg.rollout_steps
                       * cfg.num_seeds)

    # --- state --------------------------------------------------------------------------

    def initial(self):
        """(TrainState [K, ...], one Buffer per seed, phase 0) of a fresh run."""
        t0 = time.perf_counter()
        cam = self.env.config.camera
        params = [cma.init(self.policy_cfg, jax.random.key(seed), (cam.height, cam.width))
                  for seed in self.cfg.seeds]
        params = jax.tree.map(lambda *xs: jnp.stack(xs), *params)
        state = self.replicate(jax.vmap(lambda p: init_train_state(p, self.optimizer))(params))
        jax.block_until_ready(state)
        self.timings["init_s"] += time.perf_counter() - t0
        tokens = self.train.instruction_tokens.shape[1]
        buffers = [Buffer.empty(self.capacity, self.cfg.rollout_steps, tokens)
                   for _ in self.cfg.seeds]
        return state, buffers, 0

    @property
    def capacity(self) -> int:
        """Entries of a seed's buffer: all of DAgger's, or one scheduled-sampling batch; twice
        that with Phi-Nav (one hindsight pair beside every expert-supervised entry)."""
        n = (self.cfg.iterations * self.cfg.update_size if self.cfg.algorithm == "dagger"
             else self.cfg.batch_size)
        return n * (2 if self.stage2 is not None else 1)

    def restore(self):
        """(TrainState [K, ...], the seeds' Buffers, phase) of the latest checkpoint (of a fresh
        run where there is none)."""
        state, buffers, phase = self.initial()
        step, tree = self.files.ckpt.restore_latest(
            {"state": state, "buffers": [b.state_dict() for b in buffers],
             "loop": {"phase": np.int64(0)}}, self.log)
        if step is None:
            return state, buffers, phase
        self.log(f"resumed from {self.files.ckpt.directory}/{step}")
        state = self.replicate(jax.tree.map(jnp.asarray, tree["state"]))
        buffers = [Buffer.from_state_dict(b) for b in tree["buffers"]]
        return state, buffers, int(tree["loop"]["phase"])

    def replicate(self, tree):
        """`tree` on every device of the mesh (unchanged without one)."""
        return tree if self.mesh is None else sharding.put(tree, sharding.replicated(self.mesh))

    def on_mesh(self, tree):
        """A [K, B, ...] tree with its B axis split over the mesh (unchanged without one)."""
        if self.mesh is None:
            return tree
        return sharding.put(tree, sharding.batch_sharding(self.mesh, 1))

    @functools.cached_property
    def epoch_runner(self) -> DeviceEpochs:
        """The device epochs' program, buffer mirror and scene table (`trainer.device_epochs`),
        built at the first epoch that needs them and kept for the rest of the run."""
        return DeviceEpochs(self, self.cfg.epoch_chunk)

    def save(self, phase: int, state, buffers: list[Buffer]) -> None:
        t0 = time.perf_counter()
        self.files.ckpt.save(phase, {"state": state, "buffers": [b.state_dict() for b in buffers],
                                     "loop": {"phase": np.int64(phase)}})
        self.timings["checkpoint_s"] += time.perf_counter() - t0
        self.files.checkpointed(phase)

    def keys(self, step: int):
        """The seeds' rollout keys [K] of DAgger iteration or scheduled-sampling update `step`."""
        return jnp.stack([jax.random.fold_in(jax.random.key(seed), step)
                          for seed in self.cfg.seeds])

    # --- Stages 1 and 2 -----------------------------------------------------------------

    def trajectories(self, params, idx: np.ndarray, beta: float, keys: jax.Array,
                     host: Callable[[np.ndarray, Trajectory], object] | None = None,
                     finish: Callable[[object], None] | None = None) -> Trajectory:
        """Stage 1 (`phinav.stage1_rollout`) on train episodes `idx` [K, n] (a row per seed)
        with the seeds' `params` [K, ...], expert share `beta` and `keys` [K], in chunks of
        `collect_batch`: numpy trajectories [K, n, T, ...].

        The host work of chunk c, `host(rows, traj)` on its episode positions `rows` and numpy
        trajectories [K, len(rows), T] (it may run device programs: Stage 2's device part)
        then `finish(host's value)`, overlaps the rollout of chunk c + 1 (`phinav.overlapped`;
        with `overlap_host` off, one after the other: the same results)."""
        chunks = list(padded_chunks(idx.shape[1], self.cfg.collect_batch))
        parts = []

        def dispatch(c: int):
            pos, padded_pos = chunks[c]
            padded = idx[:, padded_pos]
            keys_c = self.replicate(chunk_keys(keys, np.int32(pos[0])))  # [K]
            episodes, tokens = self.on_mesh((self.train.episode_batch(padded),
                                             self.train.instruction_tokens[padded]))
            return pos, stage1_rollout(self.rollout, params, episodes, tokens, beta, keys_c)

        def prepare(c: int, job):
            rows, traj = job
            traj = jax.tree.map(lambda x: sharding.to_host(x)[:, : len(rows)], traj)
            parts.append(traj)
            t0 = time.perf_counter()
            out = host(rows, traj) if host is not None else None
            self.timings["host_s"] += time.perf_counter() - t0
            return out

        def finished(pending) -> None:
            if finish is not None:
                t0 = time.perf_counter()
                finish(pending)
                self.timings["host_s"] += time.perf_counter() - t0

        overlapped(len(chunks), dispatch, prepare, finished, self.cfg.overlap_host,
                   self.stage2 is not None and host is not None)
        return jax.tree.map(lambda *xs: np.concatenate(xs, axis=1), *parts)

    def collect(self, params, idx: np.ndarray, beta: float, step: tuple[int, ...],
                buffers: list[Buffer], totals: dict) -> dict:
        """Stages 1 and 2 on train episodes `idx` [K, n] with expert share `beta` (DAgger
        iteration or scheduled-sampling update `step`): each chunk's trajectories into the
        seeds' buffers, supervised by the expert, and with Phi-Nav its Stage 2's hindsight pairs
        (lambda > 0) right after them, their stats into `totals`. Returns {"collected_steps":
        the valid steps}."""
        traj = self.trajectories(
            params, idx, beta, self.keys(step[0]),
            host=lambda rows, traj: (rows, self.add_expert(buffers, idx, rows, traj, step)),
            finish=lambda job: self.add_hindsight(buffers, *job, step, totals))
        return {"collected_steps": int(traj.mask.sum())}

    def add_expert(self, buffers: list[Buffer], idx: np.ndarray, rows: np.ndarray, traj,
                   step: tuple[int, ...]) -> list:
        """Chunk `rows` of the seeds' numpy trajectories `traj` [K, len(rows), T] into their
        buffers as expert entries; with Phi-Nav, Stage 2's device part on each seed's rows
        (`stage2_prepare`). Returns per seed (its trajectories, episodes, own rows, rng,
        pending Stage 2 or None)."""
        count = jax.process_count()
        out = []
        for k, (seed, buf) in enumerate(zip(self.cfg.seeds, buffers)):
            one, ep = seed_slice(traj, k), idx[k, rows]
            buf.add(ep, self.train.instruction_tokens[ep], one)
            if self.frames is not None and one.frames is not None:
                self.frames.added(buffers, k, one.frames)
            if self.stage2 is None:
                continue
            # With several processes each one's speaker handles its own rows of the chunk.
            own = sharding.process_rows(len(ep))  # all rows on one host
            rng = np.random.default_rng([seed, *step, int(rows[0]), 0x4D]
                                        + ([jax.process_index()] if count > 1 else []))
            part = one if len(own) == len(ep) else jax.tree.map(lambda x: x[own], one)
            pending = stage2_prepare(self.stage2, part, ep[own], rng) if len(own) else None
            out.append((seed, buf, one, ep, own, rng, pending))
        return out

    def add_hindsight(self, buffers: list[Buffer], rows: np.ndarray, pending: list,
                      step: tuple[int, ...], totals: dict) -> None:
        """Stage 2's host part (`stage2_finish`) of each seed's chunk: the hindsight pairs of
        lambda > 0 into its buffer, the records into hindsight.jsonl, the stats into `totals`.
        With several processes I_H and lambda are gathered, so every host adds the same entries
        (the stats, texts and hindsight.p<i>.jsonl are the host's own rows)."""
        count = jax.process_count()
        log_name = "hindsight.jsonl" if count == 1 else f"hindsight.p{jax.process_index()}.jsonl"
        for k, (seed, buf, one, ep, own, rng, p) in enumerate(pending):  # k: the seed's place
            h = (stage2_finish(self.stage2, p, rng) if p is not None
                 else no_hindsight(self.train.instruction_tokens.shape[1]))
            tokens, lam = h.tokens, h.lam
            if count > 1:
                tokens = sharding.allgather_rows(tokens, len(ep))
                lam = sharding.allgather_rows(lam, len(ep))
            # lambda = 0 (a failed speaker, a NaN or a clipped lambda) costs the episode its
            # hindsight pass: no entry, so it neither dilutes the batches nor costs updates.
            keep = lam > 0
            if keep.any():
                hind = jax.tree.map(lambda x: x[keep],
                                    hindsight_targets(one, self.cfg.phinav.stop_at_end))
                buf.add(ep[keep], tokens[keep], hind, lam=lam[keep], kind=KIND_HINDSIGHT)
                if self.frames is not None and hind.frames is not None:
                    self.frames.added(buffers, k, hind.frames)
            self.files.write_hindsight(log_name, seed, list(step), ep[own], h.records)
            add_stats(totals, {**h.stats, "hindsight_kept": int(keep[own].sum())}, len(own))
            totals.setdefault("example_text", next((r["text"] for r in h.records if r["text"]),
                                                   ""))

    # --- Stage 3 ------------------------------------------------------------------------

    def device_batch(self, entries: list[dict], obs: dict | None = None) -> Batch:
        """A Batch [K, B, ...] of one buffer draw per seed (`Buffer.take` dicts) and, where
        given, their frames `obs` [K, B, T, ...], put on the device in one explicit transfer
        (the update then moves nothing implicitly: tested under `jax.transfer_guard
        ("disallow")`); with a mesh, its B axis split over the devices."""
        e = {k: np.stack([d[k] for d in entries]) for k in entries[0]}
        put = jax.device_put if self.mesh is None else self.on_mesh
        return put(Batch(
            episodes=self.train.episode_batch(e["episode_index"]), tokens=e["tokens"],
            pose=e["pose"], action=e["action"], expert_action=e["expert_action"], mask=e["mask"],
            progress=e["progress"], lam=e["lam"], kind=e["kind"], obs=obs))

    def batch(self, buffers: list[Buffer], rows: list[np.ndarray]) -> Batch:
        """DAgger's batch: each seed's buffer `rows`, on the device (with their cached frames
        under `trainer.keep_frames`)."""
        if self.frames is not None:
            t0 = time.perf_counter()
            self.frames.sync(buffers)
            self.timings["frames_s"] += time.perf_counter() - t0
        t0 = time.perf_counter()
        obs = self.frames.take(rows) if self.frames is not None else None
        batch = self.device_batch([buf.take(r) for buf, r in zip(buffers, rows)], obs)
        self.timings["host_s"] += time.perf_counter() - t0
        return batch

    def whole_batch(self, buf: Buffer) -> dict:
        """A scheduled-sampling update's batch: all of `buf` (this batch's expert entries and,
        with Phi-Nav, the hindsight entries of lambda > 0), topped up to a fixed width with
        lam-0 copies so that every update has one compiled shape."""
        width = self.cfg.batch_size * (1 if self.stage2 is None else 2)
        entries = buf.take(np.arange(width) % buf.size)
        entries["lam"] = np.where(np.arange(width) < buf.size, entries["lam"],
                                  0.0).astype(np.float32)
        return entries

    def collect_batch(self, params, idx: np.ndarray, ratio: float, u: int,
                      buffers: list[Buffer], totals: dict) -> tuple[Batch, dict]:
        """Scheduled sampling's update `u`: the batch `idx` [K, B] collected into emptied
        buffers with teacher ratio `ratio` (Stages 1 and 2), all of it as Stage 3's batch."""
        for buf in buffers:
            buf.size = buf.cursor = 0
        self.collect(params, idx, ratio, (u,), buffers, totals)
        t0 = time.perf_counter()
        batch = self.device_batch([self.whole_batch(buf) for buf in buffers])
        self.timings["host_s"] += time.perf_counter() - t0
        return batch, {}

    def run(self, progress: Callable | None = None):
        """Runs (or resumes) the loop to the end; returns the final TrainState [K, ...].

        `progress(iteration, epoch, batch)` is called after every update (tests kill runs there).
        """
        return loops.run_loop(self, len(self.train), progress)


def seed_slice(tree, k: int):
    """Seed k's part of a tree with a leading seed axis (e.g. `TrainState.params`)."""
    return jax.tree.map(lambda x: x[k], tree)
