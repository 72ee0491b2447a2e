"""The on-policy imitation trainers: DAgger (CMA-D, VLN-CE) and scheduled sampling (ETPNav's).

DAgger: iteration i collects episodes with beta = p^i, adds them to the aggregated buffer, and
trains several epochs over the whole buffer (paper Eq. 1 on every visited state). Scheduled
sampling: every update collects one batch with the teacher ratio 0.75^(k+1)
(k = update // decay_every) and trains on it at once. Both checkpoint at every phase boundary, so
a killed run resumes to the same parameters: all randomness is derived from (seed, iteration,
epoch) or (seed, update).

`num_seeds = K` trains the seeds seed, seed+1, ..., seed+K-1 side by side: the train state has a
leading seed axis [K, ...], each seed has its own buffer and episode draws, and the rollout and
the update are `vmap`ped over that axis, so the K runs are one compiled program. K = 1 is the
same code with an axis of one.

`mesh.devices = N` (training/sharding.py) splits the episode axis of the rollouts and of the
update batches over N devices, with the train state replicated; with several hosts each host's
hindsight speaker writes I_H for its own rows of every chunk (`sharding.process_rows`).

Faults (docs/reliability.md): a resumed run first cuts metrics.jsonl and hindsight.jsonl back to the
records of the phases its checkpoint holds (a killed run wrote some past it), so no record is lost
or doubled; SIGTERM stops the loop at its next checkpoint and exits with status 143
(`PREEMPTED_EXIT`); a checkpoint that does not read back falls back to the one before
(`Checkpointer.restore_latest`); a full or read-only disk raises `WorkdirError`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import signal
import threading
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm.auto import tqdm

from phinav_jax.data.dataset import SplitData
from phinav_jax.data.r2r_format import atomic_write_bytes
from phinav_jax.policy import cma
from phinav_jax.sim.batch import padded_chunks
from phinav_jax.sim.env import EnvConfig, NavEnv
from phinav_jax.training import sharding
from phinav_jax.training.buffer import KIND_HINDSIGHT, Buffer
from phinav_jax.training.checkpoint import Checkpointer, write_error
from phinav_jax.training.hindsight import HindsightStage, PhiNavConfig, hindsight_targets
from phinav_jax.training.rollout import PolicyFns, Trajectory, chunk_keys, make_rollout
from phinav_jax.training.update import Batch, LossConfig, init_train_state, make_update

# Stage 2 stats that are counts (summed over chunks and seeds); the others are means.
COUNT_STATS = ("hindsight_pairs", "hindsight_kept", "speaker_failures", "hindsight_truncated",
               "clip_truncated", "lambda_nan")


class NaNLoss(FloatingPointError):
    """A non-finite loss; the message names the iteration, the last good checkpoint is kept."""


PREEMPTED_EXIT = 143  # 128 + SIGTERM: the shell's status of a terminated job


class Preempted(SystemExit):
    """SIGTERM: the loop stopped right after a checkpoint; the process exits `PREEMPTED_EXIT`."""


def append_jsonl(path: Path, records: list[dict], sort_keys: bool = False) -> None:
    """Appends `records` to a jsonl file in one write (a kill leaves at most one torn last line,
    which `trim_jsonl` drops on resume); a failed write raises `WorkdirError`."""
    text = "".join(json.dumps(r, sort_keys=sort_keys) + "\n" for r in records)
    try:
        with open(path, "a") as f:
            f.write(text)
    except OSError as e:
        raise write_error(path.name, path, e, "the checkpoints so far are kept") from e


def trim_jsonl(path: Path, phase_of: Callable[[dict], int | None], phase: int) -> int:
    """Keeps the records of `path` whose phase (`phase_of(record)`) is at most `phase` (and those
    it cannot place, `None`); drops the rest and torn lines. Rewrites the file atomically where
    anything is dropped; returns how many lines were dropped."""
    if not path.exists():
        return 0
    keep, dropped = [], 0
    for line in path.read_text().splitlines(keepends=True):
        try:
            rec = json.loads(line) if line.endswith("\n") else None
        except ValueError:
            rec = None
        at = phase_of(rec) if isinstance(rec, dict) else phase + 1
        if at is not None and at > phase:
            dropped += line.strip() != ""
            continue
        keep.append(line)
    if dropped:
        try:
            atomic_write_bytes(path, "".join(keep).encode())
        except OSError as e:
            raise write_error(path.name, path, e) from e
    return dropped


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
    # Scheduled sampling (ETPNav: ratio 0.75^(k+1), k stepping every decay_every updates)
    updates: int = 1000
    decay_every: int = 100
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
    progress_bar: bool = True
    phinav: PhiNavConfig = PhiNavConfig()  # the hindsight cycle (off: the plain baseline)
    mesh: sharding.MeshConfig = sharding.MeshConfig()  # data parallelism (1 device: none)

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


class RunLog:
    """What both trainers (CMA's `Trainer`, `etp_trainer.ETPTrainer`) log: metrics.jsonl and
    TensorBoard, the means over updates and seeds, and the Stage 2 stats of a collection.
    `setup` makes what both hold: the env, the optimizer, the checkpointer, the Phi-Nav stage
    and the log's files."""

    stopped_by_time_budget: bool = False
    # The learning curve (the sample-efficiency figure, paper Sec. 4.4): `curve(step, state)` is
    # called every `curve_every` DAgger iterations or scheduled-sampling updates, before that
    # point's checkpoint (so a resumed run may repeat a point: readers keep the last).
    curve: Callable | None = None
    curve_every: int = 0
    _sigterm: bool = False

    def setup(self, cfg: TrainerConfig, env_cfg: EnvConfig, train: SplitData,
              workdir: str | Path, log: Callable[[str], None], env=None) -> None:
        self.cfg, self.train, self.log = cfg, train, log
        self.workdir = Path(workdir)
        # `env`: another env of NavEnv's interface (tests/fake_env.py's, for the loop tests)
        self.env = env if env is not None else NavEnv(
            train.manifest.budget, env_cfg, agent_radius=train.manifest.agent_radius)
        self.optimizer = optax.adam(cfg.lr)
        self.ckpt = Checkpointer(self.workdir)
        self.hindsight = None
        if cfg.phinav.enabled:
            self.hindsight = HindsightStage(cfg.phinav, train, self.env,
                                            train.instruction_tokens.shape[1], log)
        self.metrics_path = self.workdir / "metrics.jsonl"
        self._tb = None

    # --- faults: logs cut back on resume, SIGTERM -----------------------------------------

    def phase_of(self, kind: str, rec: dict) -> int | None:
        """The checkpoint phase after which `rec` of metrics.jsonl (`kind` "metrics") or
        hindsight.jsonl ("hindsight") was written: DAgger's phase it * (epochs + 1) + (1 after
        the collection, epoch + 2 after an epoch), scheduled sampling's update + 1."""
        try:
            if self.cfg.algorithm == "dagger":
                per_it = self.cfg.epochs + 1
                if kind == "hindsight":
                    return int(rec["step"][0]) * per_it + 1
                return int(rec["iteration"]) * per_it + (int(rec["epoch"]) + 2
                                                         if "epoch" in rec else 1)
            return (int(rec["step"][0]) if kind == "hindsight" else int(rec["update"])) + 1
        except (KeyError, TypeError, IndexError, ValueError):
            return None  # not a record of this loop: kept

    def resume_logs(self, phase: int) -> None:
        """Cuts metrics.jsonl and hindsight*.jsonl back to the records of phases <= `phase`
        (the restored checkpoint's; 0 for a fresh start): a killed run may have written records
        of a phase it did not checkpoint, which this run writes again."""
        paths = [(self.metrics_path, "metrics")] + [
            (p, "hindsight") for p in sorted(self.workdir.glob("hindsight*.jsonl"))]
        for path, kind in paths:
            dropped = trim_jsonl(path, lambda r, kind=kind: self.phase_of(kind, r), phase)
            if dropped:
                self.log(f"resume: dropped {dropped} line(s) of {path.name} written after "
                         f"checkpoint {phase} (they are written again)")

    @contextlib.contextmanager
    def sigterm_stops(self):
        """While the loop runs, SIGTERM sets a flag that `checkpointed` acts on (a second
        SIGTERM ends the process at once); the previous handler is put back after."""
        if threading.current_thread() is not threading.main_thread():
            yield
            return

        def on_sigterm(signum, frame):
            self._sigterm = True
            signal.signal(signal.SIGTERM, signal.SIG_DFL)

        old = signal.signal(signal.SIGTERM, on_sigterm)
        try:
            yield
        finally:
            signal.signal(signal.SIGTERM, old)

    def checkpointed(self, phase: int) -> None:
        """After checkpoint `phase`: raises `Preempted` where a SIGTERM came."""
        if self._sigterm:
            self.log(f"SIGTERM: stopped after checkpoint {phase} in {self.ckpt.directory}; "
                     f"run the same command to resume (exit status {PREEMPTED_EXIT})")
            raise Preempted(PREEMPTED_EXIT)

    def curve_point(self, done: int, state) -> None:
        """After `done` iterations (DAgger) or updates (scheduled sampling)."""
        if self.curve is not None and self.curve_every > 0 and done % self.curve_every == 0:
            self.curve(done, state)

    def out_of_time(self, t0: float, u: int) -> bool:
        """After update `u` (0-based) of a scheduled-sampling loop started at `t0`: whether
        `time_budget_s` is spent with updates left (then logged, and the run stops there)."""
        budget = self.cfg.time_budget_s
        if budget <= 0 or u + 1 >= self.cfg.updates or time.time() - t0 < budget:
            return False
        self.stopped_by_time_budget = True
        self.log(f"trainer.time_budget_s={budget:g} spent after update {u + 1} of "
                 f"{self.cfg.updates}: checkpointed; running again resumes there")
        return True

    @staticmethod
    def add_stats(totals: dict, stats: dict, n: int) -> None:
        """Adds one Stage 2 call's `stats` over `n` episodes into `totals`: counts summed, means
        weighted by episodes (`hindsight_summary` turns them back into means)."""
        for key, v in stats.items():
            totals[key] = totals.get(key, 0) + v * (1 if key in COUNT_STATS else n)
        totals["_n"] = totals.get("_n", 0) + n

    @staticmethod
    def hindsight_summary(totals: dict) -> dict:
        n = max(totals.pop("_n", 1), 1)
        return {k: (v if k in COUNT_STATS or k == "example_text" else v / n)
                for k, v in totals.items()}

    def add_hindsight_sums(self, sums: dict, totals: dict) -> None:
        """Adds one batch's Stage 2 means (`totals`, filled by `add_stats`) into a scheduled-
        sampling loop's per-update `sums`, one value per seed (Phi-Nav only)."""
        if self.hindsight is None:
            return
        h = self.hindsight_summary(totals)
        h.pop("example_text", None)
        for key, v in h.items():
            sums[key] = sums.get(key, 0.0) + np.full(self.cfg.num_seeds, v, np.float64)

    def end_update(self, sums: dict, m: dict, u: int, t0: float, state, bar,
                   progress: Callable | None) -> bool:
        """After scheduled-sampling update `u`: its metrics `m` into `sums`, the progress bar and
        callback, the learning-curve point; returns whether the time budget stops the loop."""
        for k, v in m.items():
            sums[k] = sums.get(k, 0.0) + v
        bar.update(1)
        if progress:
            progress(0, 0, u)
        stop = self.out_of_time(t0, u)
        self.curve_point(u + 1, state)
        return stop

    def summarise(self, sums: dict, count: int) -> dict:
        """Means over updates and seeds, with the std over seeds where there are several."""
        rec = {}
        for k, v in sums.items():
            per_seed = v / count
            rec[k] = float(per_seed.mean())
            if self.cfg.num_seeds > 1:
                rec[f"{k}_std"] = float(per_seed.std())
        return rec

    def write_metrics(self, record: dict) -> None:
        append_jsonl(self.metrics_path, [record], sort_keys=True)
        if self._tb is None:
            try:
                from tensorboardX import SummaryWriter
            except ImportError:  # metrics.jsonl has it all; TensorBoard is a convenience
                self.log("tensorboardX is not installed: no TensorBoard events (metrics.jsonl "
                         "is written)")
                self._tb = False
            else:
                self._tb = SummaryWriter(str(self.workdir / "tb"))
        if self._tb is False:
            return
        for k, v in record.items():
            if isinstance(v, (int, float)) and k != "step":
                self._tb.add_scalar(k, v, record.get("step", 0))
        self._tb.flush()


class Trainer(RunLog):
    """Holds the static parts of a run (env, policy, compiled functions) and runs its loop."""

    def __init__(self, cfg: TrainerConfig, policy_cfg: cma.CMAConfig, env_cfg: EnvConfig,
                 train: SplitData, workdir: str | Path, log: Callable[[str], None] = print,
                 env=None):
        if cfg.num_seeds < 1:
            raise ValueError(f"num_seeds must be >= 1, got {cfg.num_seeds}")
        self.mesh = sharding.make_mesh(cfg.mesh)
        sharding.check_divisible(self.mesh, **{"trainer.collect_batch": cfg.collect_batch,
                                               "trainer.batch_size": cfg.batch_size})
        self.setup(cfg, env_cfg, train, workdir, log, env)
        self.policy_cfg, self.policy = policy_cfg, cma_policy(policy_cfg)
        # Both with a leading seed axis [K] (see the module docstring).
        self.rollout = make_rollout(self.env, self.policy, cfg.rollout_steps,
                                    greedy=not cfg.sample_policy, seeds=True, mesh=self.mesh)
        self.update = make_update(self.env, self.policy, self.optimizer,
                                  LossConfig(cfg.inflection_coef, cfg.progress_weight,
                                             cfg.render_chunk), seeds=True, mesh=self.mesh)
        # Wall seconds of this run's stages (each with its first call's compile): init,
        # collect (rollouts), host (Stage 2 and buffer adds, batch assembly), update,
        # checkpoint; also written per phase into metrics.jsonl (`*_s` keys).
        self.timings: Counter = Counter()

    # --- state --------------------------------------------------------------------------

    def initial(self):
        """(TrainState [K, ...], one Buffer per seed, loop counters) of a fresh run."""
        t0 = time.perf_counter()
        cam = self.env.config.camera
        params = [cma.init(self.policy_cfg, jax.random.key(seed), (cam.height, cam.width))
                  for seed in self.cfg.seeds]
        params = jax.tree.map(lambda *xs: jnp.stack(xs), *params)
        state = self.replicate(jax.vmap(lambda p: init_train_state(p, self.optimizer))(params))
        jax.block_until_ready(state)
        if hasattr(self, "timings"):
            self.timings["init_s"] += time.perf_counter() - t0
        capacity = (self.cfg.iterations * self.cfg.update_size if self.cfg.algorithm == "dagger"
                    else self.cfg.batch_size)
        if self.hindsight is not None:
            capacity *= 2  # one hindsight pair beside every expert-supervised entry
        tokens = self.train.instruction_tokens.shape[1]
        buffers = [Buffer.empty(capacity, self.cfg.rollout_steps, tokens)
                   for _ in self.cfg.seeds]
        return state, buffers, {"phase": 0}

    def restore(self):
        state, buffers, loop = self.initial()
        step, tree = self.ckpt.restore_latest({"state": state,
                                               "buffers": [b.state_dict() for b in buffers],
                                               "loop": {"phase": np.int64(0)}}, self.log)
        if step is None:
            return state, buffers, loop
        self.log(f"resumed from {self.ckpt.directory}/{step}")
        state = self.replicate(jax.tree.map(jnp.asarray, tree["state"]))
        buffers = [Buffer.from_state_dict(b) for b in tree["buffers"]]
        return state, buffers, {"phase": int(tree["loop"]["phase"])}

    def replicate(self, tree):
        """`tree` on every device of the mesh (unchanged without one)."""
        return tree if self.mesh is None else sharding.put(tree, sharding.replicated(self.mesh))

    def on_mesh(self, tree):
        """A [K, B, ...] tree with its B axis split over the mesh (unchanged without one)."""
        if self.mesh is None:
            return tree
        return sharding.put(tree, sharding.batch_sharding(self.mesh, 1))

    def save(self, phase: int, state, buffers: list[Buffer]) -> None:
        t0 = time.perf_counter()
        self.ckpt.save(phase, {"state": state, "buffers": [b.state_dict() for b in buffers],
                               "loop": {"phase": np.int64(phase)}})
        if hasattr(self, "timings"):
            self.timings["checkpoint_s"] += time.perf_counter() - t0
        self.checkpointed(phase)

    # --- stages -------------------------------------------------------------------------

    def collect(self, params, idx: np.ndarray, beta: float, keys,
                on_chunk: Callable | None = None) -> Trajectory:
        """Stage 1 on train episodes `idx` [K, n] (a row per seed) with the seeds' `params`
        [K, ...] and `keys` [K]: numpy trajectories [K, n, T, ...].

        The chunks of `collect_batch` episodes are dispatched one ahead: `on_chunk(rows, traj)`
        (the host's Stage 2 for chunk c, with its episode positions `rows` and its numpy
        trajectories [K, len(rows), T]) runs while the device rolls out chunk c + 1. With
        Phi-Nav, whose Stage 2 also runs device programs (the frames' re-render, the learned
        speaker, navclip) that the device would run behind that rollout, in order, chunk c + 1
        is dispatched once Stage 2 reaches its host-only part (`HindsightStage.host_phase`), so
        the rollout runs beside the host's work, not before Stage 2's first device call. With
        `overlap_host` off, chunk c is waited for and its Stage 2 run before chunk c + 1 is
        dispatched (the same results, the device idle during Stage 2).
        """
        chunks = list(padded_chunks(idx.shape[1], self.cfg.collect_batch))
        stage = getattr(self, "hindsight", None)
        at_host_phase = self.cfg.overlap_host and stage is not None
        parts = []

        def dispatch(pos, padded_pos):
            padded = idx[:, padded_pos]
            keys_c = self.replicate(chunk_keys(keys, np.int32(pos[0])))  # [K]
            episodes, tokens = self.on_mesh((self.train.episode_batch(padded),
                                             self.train.instruction_tokens[padded]))
            traj, _ = self.rollout(params, episodes, tokens, beta, keys_c)
            return pos, traj

        def finish(job):
            rows, traj = job
            traj = jax.tree.map(lambda x: sharding.to_host(x)[:, : len(rows)], traj)
            if on_chunk is not None:
                t0 = time.perf_counter()
                on_chunk(rows, traj)
                if hasattr(self, "timings"):
                    self.timings["host_s"] += time.perf_counter() - t0
            parts.append(traj)

        current = dispatch(*chunks[0])
        for c in range(len(chunks)):
            following = []

            def dispatch_next(c=c, following=following):  # at most once per chunk
                if not following and c + 1 < len(chunks):
                    following.append(dispatch(*chunks[c + 1]))

            if self.cfg.overlap_host and not at_host_phase:
                dispatch_next()  # on the device while the host runs chunk c's Stage 2
            if at_host_phase:
                stage.host_phase = dispatch_next
            try:
                finish(current)
            finally:
                if at_host_phase:
                    stage.host_phase = None
            dispatch_next()  # overlap off (or a Stage 2 that never reached its host part)
            current = following[0] if following else None
        return jax.tree.map(lambda *xs: np.concatenate(xs, axis=1), *parts)

    def device_batch(self, entries: list[dict]) -> Batch:
        """A Batch [K, B, ...] of one buffer draw per seed (`Buffer.take` dicts), put on the
        device in one explicit transfer (the update then moves nothing implicitly: tested under
        `jax.transfer_guard("disallow")`); with a mesh, its B axis split over the devices."""
        e = {k: np.stack([d[k] for d in entries]) for k in entries[0]}
        put = jax.device_put if self.mesh is None else self.on_mesh
        return put(Batch(
            episodes=self.train.episode_batch(e["episode_index"]), tokens=e["tokens"],
            pose=e["pose"], action=e["action"], expert_action=e["expert_action"], mask=e["mask"],
            progress=e["progress"], weight=e["weight"], kind=e["kind"]))

    def train_step(self, state, entries: list[dict], where: str):
        """One update of every seed; metrics as numpy arrays [K]."""
        t0 = time.perf_counter()
        batch = self.device_batch(entries)
        t1 = time.perf_counter()
        state, metrics = self.update(state, batch)
        metrics = {k: np.broadcast_to(np.asarray(v, np.float64), (self.cfg.num_seeds,))
                   for k, v in metrics.items()}
        self.timings["host_s"] += t1 - t0
        self.timings["update_s"] += time.perf_counter() - t1
        bad = [s for s, v in zip(self.cfg.seeds, metrics["loss"]) if not math.isfinite(v)]
        if bad:
            raise NaNLoss(f"non-finite loss {metrics['loss'].tolist()} at {where} (seed "
                          f"{', '.join(map(str, bad))}); the last good checkpoint is kept in "
                          f"{self.ckpt.directory}")
        return state, metrics

    def add_chunk(self, buffers: list[Buffer], idx: np.ndarray, totals: dict,
                  *path: int) -> Callable:
        """An `on_chunk` for `collect`: each seed's trajectories of the chunk into its buffer,
        supervised by the expert; with Phi-Nav also Stage 2 (I_H, lambda) as hindsight entries
        right after them, its stats summed into `totals` (see `hindsight_summary`).

        With several processes each one's speaker handles its `sharding.process_rows` of the
        chunk; I_H and lambda are then gathered, so every host adds the same entries (the stats,
        texts and hindsight.p<i>.jsonl are the host's own rows)."""
        count = jax.process_count()
        log_name = "hindsight.jsonl" if count == 1 else f"hindsight.p{jax.process_index()}.jsonl"

        def run(rows: np.ndarray, traj: Trajectory) -> None:
            for k, (seed, buf) in enumerate(zip(self.cfg.seeds, buffers)):
                one, ep = seed_slice(traj, k), idx[k, rows]
                buf.add(ep, self.train.instruction_tokens[ep], one)
                if self.hindsight is None:
                    continue
                own = sharding.process_rows(len(ep))  # all rows on one host
                rng = np.random.default_rng([seed, *path, int(rows[0]), 0x4D]
                                            + ([jax.process_index()] if count > 1 else []))
                tokens, weight, stats, texts = self.hindsight_rows(one, ep, own, rng)
                if count > 1:
                    tokens = sharding.allgather_rows(tokens, len(ep))
                    weight = sharding.allgather_rows(weight, len(ep))
                # lambda = 0 (a failed speaker, a NaN or a clipped lambda) costs the episode its
                # hindsight pass: no entry, so it neither dilutes the batches nor costs updates.
                keep = weight > 0
                stats = {**stats, "hindsight_kept": int(keep[own].sum())}
                if keep.any():
                    hind = hindsight_targets(one, self.cfg.phinav.stop_at_end)
                    buf.add(ep[keep], tokens[keep], jax.tree.map(lambda x: x[keep], hind),
                            weight=weight[keep], kind=KIND_HINDSIGHT)
                append_jsonl(self.workdir / log_name,  # what the speaker wrote
                             [{"seed": seed, "step": list(path), "episode_index": int(e), **rec}
                              for e, rec in zip(ep[own], self.hindsight.last)])
                self.add_stats(totals, stats, len(own))
                totals.setdefault("example_text", next((t for t in texts if t), ""))

        return run

    def hindsight_rows(self, traj: Trajectory, ep: np.ndarray, own: np.ndarray,
                       rng: np.random.Generator):
        """Stage 2 (`HindsightStage`) on rows `own` of one seed's chunk (`traj` [n, T], train
        episodes `ep` [n]): (tokens [len(own), L], weight, stats, texts)."""
        if len(own) == len(ep):
            return self.hindsight(traj, ep, rng)
        if len(own) == 0:  # a chunk with fewer rows than processes
            self.hindsight.last = []
            return (np.zeros((0, self.train.instruction_tokens.shape[1]), np.int32),
                    np.zeros(0, np.float32), {}, [])
        return self.hindsight(jax.tree.map(lambda x: x[own], traj), ep[own], rng)

    # --- loops --------------------------------------------------------------------------

    def run(self, progress: Callable | None = None):
        """Runs (or resumes) the loop to the end; returns the final TrainState [K, ...].

        `progress(iteration, epoch, batch)` is called after every update (tests kill runs there).
        """
        if self.cfg.time_budget_s > 0 and self.cfg.algorithm != "scheduled_sampling":
            raise ValueError(f"trainer.time_budget_s={self.cfg.time_budget_s}: only the "
                             "scheduled-sampling loop stops on a time budget (set it to 0 for "
                             f"trainer.algorithm={self.cfg.algorithm!r})")
        if self.cfg.algorithm not in ("dagger", "scheduled_sampling"):
            raise ValueError(f"unknown algorithm {self.cfg.algorithm!r}")
        with self.sigterm_stops():
            state, buffers, loop = self.restore()
            self.resume_logs(loop["phase"])
            loop_fn = self._dagger if self.cfg.algorithm == "dagger" else self._scheduled
            state = loop_fn(state, buffers, loop["phase"], progress)
        self.ckpt.close()
        if self._tb:
            self._tb.close()
        return state

    def _keys(self, *path: int):
        return jnp.stack([jax.random.fold_in(jax.random.key(seed), path[0])
                          for seed in self.cfg.seeds])

    def _dagger(self, state, buffers: list[Buffer], phase: int, progress):
        cfg = self.cfg
        per_it = cfg.epochs + 1  # phase = it * per_it + (0: collect, 1..epochs: epoch done)
        n = len(self.train)
        bar = tqdm(total=cfg.iterations * cfg.epochs, initial=max(0, phase - phase // per_it - 1),
                   desc="dagger epochs", disable=not cfg.progress_bar, leave=False)
        for it in range(phase // per_it, cfg.iterations):
            done_in_it = phase - it * per_it if phase >= it * per_it else 0
            if done_in_it == 0:
                beta = cfg.p**it
                idx = np.stack([np.random.default_rng([seed, it]).choice(
                    n, cfg.update_size, replace=cfg.update_size > n) for seed in cfg.seeds])
                t0 = time.time()
                host0 = self.timings["host_s"]
                totals: dict = {}
                spoken_s = self.hindsight.stats.seconds if self.hindsight is not None else 0.0
                traj = self.collect(state.params, idx, beta, self._keys(it),
                                    self.add_chunk(buffers, idx, totals, it))
                frames = int(traj.mask.sum())
                host_s = self.timings["host_s"] - host0
                record = {"iteration": it, "beta": beta, "collected_steps": frames,
                          "collect_s": time.time() - t0, "host_s": host_s}
                self.timings["collect_s"] += record["collect_s"] - host_s
                if self.hindsight is not None:
                    h = self.hindsight_summary(totals)
                    self.log(f"iteration {it}: hindsight {h['hindsight_pairs']} pairs, "
                             f"lambda {h['lambda_mean']:.3f}, {h['speaker_failures']} speaker "
                             f"failures; e.g. {h.pop('example_text')!r}")
                    record.update(h, speaker_s=self.hindsight.stats.seconds - spoken_s)
                self.log(f"iteration {it}: beta={beta:.3f} collected {idx.size} episodes, "
                         f"{frames} steps in {record['collect_s']:.1f} s; buffer "
                         f"{buffers[0].size}"
                         + (f" per seed x {cfg.num_seeds}" if cfg.num_seeds > 1 else ""))
                record.update(buffer=buffers[0].size, step=int(state.step[0]))
                self.write_metrics(record)
                phase = it * per_it + 1
                self.save(phase, state, buffers)
            for epoch in range(phase - it * per_it - 1, cfg.epochs):
                orders = [list(buf.batches(cfg.batch_size,
                                           np.random.default_rng([seed, it, epoch])))
                          for seed, buf in zip(cfg.seeds, buffers)]
                sums, count = {}, 0
                spent = dict(self.timings)
                t_take = 0.0
                for b, rows in enumerate(zip(*orders)):
                    t0 = time.perf_counter()
                    entries = [buf.take(r) for buf, r in zip(buffers, rows)]
                    t_take += time.perf_counter() - t0
                    state, m = self.train_step(
                        state, entries, f"iteration {it}, epoch {epoch}, batch {b}")
                    for k, v in m.items():
                        sums[k] = sums.get(k, 0.0) + v
                    count += 1
                    if progress:
                        progress(it, epoch, b)
                self.timings["host_s"] += t_take
                rec = self.summarise(sums, count)
                rec.update(iteration=it, epoch=epoch, step=int(state.step[0]),
                           update_s=self.timings["update_s"] - spent.get("update_s", 0.0),
                           host_s=self.timings["host_s"] - spent.get("host_s", 0.0))
                self.write_metrics(rec)
                self.log(f"iteration {it} epoch {epoch}: loss {rec['loss']:.4f} "
                         f"acc {rec['accuracy']:.3f} ({count} updates)")
                bar.update(1)
                bar.set_postfix(loss=f"{rec['loss']:.3f}", acc=f"{rec['accuracy']:.3f}")
                phase = it * per_it + epoch + 2
                if epoch == cfg.epochs - 1:
                    self.curve_point(it + 1, state)
                self.save(phase, state, buffers)
        bar.close()
        return state

    def whole_batch(self, buf: Buffer) -> dict:
        """A scheduled-sampling update's batch: all of `buf` (this batch's expert entries and,
        with Phi-Nav, the hindsight entries of lambda > 0), topped up to a fixed width with
        weight-0 copies so that every update has one compiled shape."""
        width = self.cfg.batch_size * (1 if self.hindsight is None else 2)
        entries = buf.take(np.arange(width) % buf.size)
        entries["weight"] = np.where(np.arange(width) < buf.size, entries["weight"],
                                     0.0).astype(np.float32)
        return entries

    def _scheduled(self, state, buffers: list[Buffer], phase: int, progress):
        cfg = self.cfg
        n = len(self.train)
        sums, count = {}, 0
        bar = tqdm(total=cfg.updates, initial=phase, desc="scheduled sampling",
                   disable=not cfg.progress_bar, leave=False)
        t0 = time.time()
        for u in range(phase, cfg.updates):
            ratio, idx = cfg.teacher_ratio(u), cfg.update_episodes(u, n)
            for buf in buffers:
                buf.size = buf.cursor = 0
            totals: dict = {}
            t1, host0 = time.perf_counter(), self.timings["host_s"]
            self.collect(state.params, idx, ratio, self._keys(u),
                         self.add_chunk(buffers, idx, totals, u))
            self.timings["collect_s"] += (time.perf_counter() - t1
                                          - (self.timings["host_s"] - host0))
            self.add_hindsight_sums(sums, totals)  # the three-stage cycle on this batch
            state, m = self.train_step(state, [self.whole_batch(buf) for buf in buffers],
                                       f"update {u}")
            stop = self.end_update(sums, m, u, t0, state, bar, progress)
            count += 1
            if (u + 1) % cfg.log_every == 0 or u + 1 == cfg.updates or stop:
                rec = self.summarise(sums, count)
                rec.update(update=u, teacher_ratio=ratio, step=int(state.step[0]))
                self.write_metrics(rec)
                self.log(f"update {u + 1}: ratio {ratio:.3f} loss {rec['loss']:.4f} "
                         f"acc {rec['accuracy']:.3f}")
                bar.set_postfix(loss=f"{rec['loss']:.3f}", ratio=f"{ratio:.3f}")
                sums, count = {}, 0
                self.save(u + 1, state, buffers)
            if stop:
                break
        bar.close()
        return state


def seed_slice(tree, k: int):
    """Seed k's part of a tree with a leading seed axis (e.g. `TrainState.params`)."""
    return jax.tree.map(lambda x: x[k], tree)
