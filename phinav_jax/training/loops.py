"""The on-policy imitation loops that both agents (CMA's `trainer.Trainer`, the panoramic
`etp_trainer.ETPTrainer`) run, and the run's files they write.

DAgger (`dagger_iteration`): iteration i collects episodes with beta = p^i (Stage 1, and with
Phi-Nav Stage 2) into the aggregated buffer, then trains `epochs` epochs over it (Stage 3, paper
Eq. 1 on every visited state, Eq. 7 with the hindsight pairs). Scheduled sampling
(`scheduled_update`): every update collects one batch with the teacher ratio 0.75^(k+1) (k =
update // decay_every, ETPNav's) and trains on it at once. Both checkpoint at every phase
boundary, and all randomness is derived from (seed, iteration, epoch) or (seed, update), so a
killed run resumes to the same parameters.

An `Agent` is what the loops drive: its state, buffers and checkpoints, its collection of a
batch, its update. `RunFiles` holds what a run writes besides checkpoints: metrics.jsonl (and
TensorBoard), hindsight.jsonl, the learning curve, and the faults' handling (docs/reliability.md):
a resumed run first cuts metrics.jsonl and hindsight.jsonl back to the records of the phases its
checkpoint holds; SIGTERM stops the loop at its next checkpoint with status 143
(`PREEMPTED_EXIT`); a non-finite loss stops it with `NaNLoss`, the last good checkpoint kept.
"""

from __future__ import annotations

import contextlib
import json
import math
import signal
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from tqdm.auto import tqdm

from phinav_jax.data.r2r_format import atomic_write_bytes
from phinav_jax.training.buffer import Buffer
from phinav_jax.training.checkpoint import Checkpointer, write_error
from phinav_jax.training.epochs import run_epoch
from phinav_jax.training.phinav import stage3_update, stats_summary


class NaNLoss(FloatingPointError):
    """A non-finite loss; the message names the iteration, the last good checkpoint is kept."""


PREEMPTED_EXIT = 143  # 128 + SIGTERM: the shell's status of a terminated job


class Preempted(SystemExit):
    """SIGTERM: the loop stopped right after a checkpoint; the process exits `PREEMPTED_EXIT`."""


# --- the run's files ---------------------------------------------------------------------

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


def phase_of(cfg, kind: str, rec: dict) -> int | None:
    """The checkpoint phase after which `rec` of metrics.jsonl (`kind` "metrics") or
    hindsight.jsonl ("hindsight") was written: DAgger's phase it * (epochs + 1) + (1 after the
    collection, epoch + 2 after an epoch), scheduled sampling's update + 1."""
    try:
        if cfg.algorithm == "dagger":
            per_it = cfg.epochs + 1
            if kind == "hindsight":
                return int(rec["step"][0]) * per_it + 1
            return int(rec["iteration"]) * per_it + (int(rec["epoch"]) + 2
                                                     if "epoch" in rec else 1)
        return (int(rec["step"][0]) if kind == "hindsight" else int(rec["update"])) + 1
    except (KeyError, TypeError, IndexError, ValueError):
        return None  # not a record of this loop: kept


class RunFiles:
    """metrics.jsonl (with TensorBoard where tensorboardX is installed), hindsight.jsonl, the
    checkpointer, SIGTERM and the learning curve of one run in `workdir`."""

    def __init__(self, cfg, workdir: str | Path, log: Callable[[str], None]):
        self.cfg, self.workdir, self.log = cfg, Path(workdir), log
        self.ckpt = Checkpointer(self.workdir)
        self.metrics_path = self.workdir / "metrics.jsonl"
        self._tb: Any = None
        self._sigterm = False
        # The learning curve (the sample-efficiency figure, paper Sec. 4.4): `curve(step,
        # state)` every `curve_every` DAgger iterations or scheduled-sampling updates, before
        # that point's checkpoint (a resumed run may repeat a point: readers keep the last).
        self.curve: Callable | None = None
        self.curve_every = 0
        self.stopped_by_time_budget = False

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

    def write_hindsight(self, name: str, seed: int, step: list[int], episodes: np.ndarray,
                        records: list[dict]) -> None:
        """Stage 2's records of one seed's paths (`phinav.Hindsight.records`) into `name`
        (hindsight.jsonl, or hindsight.p<i>.jsonl of process i)."""
        append_jsonl(self.workdir / name,
                     [{"seed": seed, "step": list(step), "episode_index": int(e), **rec}
                      for e, rec in zip(episodes, records)])

    def resume_logs(self, phase: int) -> None:
        """Cuts metrics.jsonl and hindsight*.jsonl back to the records of phases <= `phase`
        (the restored checkpoint's; 0 for a fresh start): a killed run may have written records
        of a phase it did not checkpoint, which this run writes again."""
        paths = [(self.metrics_path, "metrics")] + [
            (p, "hindsight") for p in sorted(self.workdir.glob("hindsight*.jsonl"))]
        for path, kind in paths:
            dropped = trim_jsonl(path, lambda r, kind=kind: phase_of(self.cfg, kind, r), phase)
            if dropped:
                self.log(f"resume: dropped {dropped} line(s) of {path.name} written after "
                         f"checkpoint {phase} (they are written again)")

    @contextlib.contextmanager
    def sigterm_stops(self) -> Iterator[None]:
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

    def close(self) -> None:
        self.ckpt.close()
        if self._tb:
            self._tb.close()


# --- the agent the loops drive -------------------------------------------------------------

class Agent(Protocol):
    """What `dagger_iteration` and `scheduled_update` need of a trainer."""

    cfg: Any  # trainer.TrainerConfig
    files: RunFiles
    timings: dict  # wall seconds per stage (collect_s, host_s, update_s, ...)

    def restore(self) -> tuple[Any, list[Buffer], int]:
        """(TrainState [K, ...], a buffer per seed (none for an agent without), the phase) of
        the latest checkpoint, or of a fresh start (phase 0)."""

    def save(self, phase: int, state, buffers: list[Buffer]) -> None:
        """Checkpoints `phase`."""

    def collect(self, params, idx: np.ndarray, beta: float, step: tuple[int, ...],
                buffers: list[Buffer], totals: dict) -> dict:
        """DAgger: Stages 1 and 2 on train episodes `idx` [K, n] with expert share `beta`, each
        seed's entries into its buffer, Stage 2's stats into `totals` (`phinav.add_stats`);
        returns the collection's counters (`collected_steps`)."""

    def batch(self, buffers: list[Buffer], rows: list[np.ndarray]):
        """DAgger: Stage 3's device batch [K, B, ...] of each seed's buffer `rows`."""

    def collect_batch(self, params, idx: np.ndarray, ratio: float, u: int,
                      buffers: list[Buffer], totals: dict) -> tuple[Any, dict]:
        """Scheduled sampling: Stages 1 and 2 on train episodes `idx` [K, B] with teacher ratio
        `ratio`, Stage 2's stats into `totals`: (Stage 3's device batch [K, W, ...], the
        collection's counters). An agent that trains only with scheduled sampling (the ETP
        agent) needs neither `collect` nor `batch`."""

    def update(self, state, batch) -> tuple[Any, dict]:
        """The jitted update (`update.make_update(seeds=True)` or the ETP agent's)."""


def check_finite(loss: np.ndarray, seeds: list[int], where: str, files: RunFiles) -> None:
    """Raises `NaNLoss` where a seed's loss [K] is not finite."""
    bad = [s for s, v in zip(seeds, loss) if not math.isfinite(v)]
    if bad:
        raise NaNLoss(f"non-finite loss {loss.tolist()} at {where} (seed "
                      f"{', '.join(map(str, bad))}); the last good checkpoint is kept in "
                      f"{files.ckpt.directory}")


def train_step(agent: Agent, state, batch, where: str):
    """Stage 3 on one batch with the NaN stop: (state, metrics [K] numpy)."""
    t0 = time.perf_counter()
    state, metrics = stage3_update(agent.update, state, batch, agent.cfg.num_seeds)
    agent.timings["update_s"] += time.perf_counter() - t0
    check_finite(metrics["loss"], agent.cfg.seeds, where, agent.files)
    return state, metrics


def summarise(sums: dict, count: int, num_seeds: int) -> dict:
    """Means over updates and seeds, with the std over seeds where there are several."""
    rec = {}
    for k, v in sums.items():
        per_seed = v / count
        rec[k] = float(per_seed.mean())
        if num_seeds > 1:
            rec[f"{k}_std"] = float(per_seed.std())
    return rec


def epoch_batches(buf: Buffer, batch_size: int, rng: np.random.Generator,
                  updates_per_epoch: int = 0, passes: int = 1) -> list[np.ndarray]:
    """One epoch's index arrays of `batch_size` into `buf`: one shuffled pass over the buffer
    (`Buffer.batches`); `passes` P > 1: P shuffled passes back to back, ceil(P * size / batch)
    batches (a baseline then makes the gradient steps of an arm whose buffer holds P times the
    entries, at the same entries per update: B1 against Phi-Nav); `updates_per_epoch` N > 0: N
    batches drawn from successive permutations."""
    if updates_per_epoch <= 0 and passes <= 1:
        return list(buf.batches(batch_size, rng))
    need = (updates_per_epoch * batch_size if updates_per_epoch > 0 else
            max(1, -(-passes * buf.size // batch_size)) * batch_size)
    order = np.concatenate([rng.permutation(buf.size)
                            for _ in range(-(-need // max(buf.size, 1)))])[:need]
    return [order[b * batch_size:(b + 1) * batch_size] for b in range(need // batch_size)]


# --- DAgger ------------------------------------------------------------------------------

def dagger_iteration(agent: Agent, state, buffers: list[Buffer], it: int, phase: int,
                     n_train: int, progress: Callable | None, bar) -> tuple[Any, int]:
    """DAgger iteration `it` from checkpoint `phase` (inside this iteration or before it): the
    collection with beta = p^it where not done yet, then the epochs left; returns (state,
    phase after it)."""
    cfg, files, timings = agent.cfg, agent.files, agent.timings
    per_it = cfg.epochs + 1  # phase = it * per_it + (0: collect, 1..epochs: epoch done)
    if phase <= it * per_it:
        beta = cfg.p**it
        idx = np.stack([np.random.default_rng([seed, it]).choice(
            n_train, cfg.update_size, replace=cfg.update_size > n_train) for seed in cfg.seeds])
        t0, host0 = time.time(), timings["host_s"]
        totals: dict = {}
        counts = agent.collect(state.params, idx, beta, (it,), buffers, totals)
        host_s = timings["host_s"] - host0
        record = {"iteration": it, "beta": beta, "collected_steps": counts["collected_steps"],
                  "collect_s": time.time() - t0, "host_s": host_s}
        timings["collect_s"] += record["collect_s"] - host_s
        if totals:
            h = stats_summary(totals)
            files.log(f"iteration {it}: hindsight {h['hindsight_pairs']} pairs, lambda "
                      f"{h['lambda_mean']:.3f}, {h['speaker_failures']} speaker failures; e.g. "
                      f"{h.pop('example_text')!r}")
            record.update(h)
        files.log(f"iteration {it}: beta={beta:.3f} collected {idx.size} episodes, "
                  f"{counts['collected_steps']} steps in {record['collect_s']:.1f} s; buffer "
                  f"{buffers[0].size}"
                  + (f" per seed x {cfg.num_seeds}" if cfg.num_seeds > 1 else ""))
        record.update(buffer=buffers[0].size, step=int(state.step[0]))
        files.write_metrics(record)
        phase = it * per_it + 1
        agent.save(phase, state, buffers)
    for epoch in range(phase - it * per_it - 1, cfg.epochs):
        orders = [epoch_batches(buf, cfg.batch_size, np.random.default_rng([seed, it, epoch]),
                                cfg.updates_per_epoch, cfg.epoch_passes)
                  for seed, buf in zip(cfg.seeds, buffers)]
        sums, count = {}, 0
        spent = dict(timings)
        if cfg.device_epochs and agent.mesh is None:
            # the epoch's updates in one device program, metrics read once (training/epochs.py)
            state, sums, count = run_epoch(agent, state, buffers, orders, (it, epoch), progress,
                                           NaNLoss)
        else:
            for b, rows in enumerate(zip(*orders)):
                state, m = train_step(agent, state, agent.batch(buffers, list(rows)),
                                      f"iteration {it}, epoch {epoch}, batch {b}")
                for k, v in m.items():
                    sums[k] = sums.get(k, 0.0) + v
                count += 1
                if progress:
                    progress(it, epoch, b)
        rec = summarise(sums, count, cfg.num_seeds)
        rec.update(iteration=it, epoch=epoch, step=int(state.step[0]),
                   update_s=timings["update_s"] - spent.get("update_s", 0.0),
                   host_s=timings["host_s"] - spent.get("host_s", 0.0))
        files.write_metrics(rec)
        files.log(f"iteration {it} epoch {epoch}: loss {rec['loss']:.4f} "
                  f"acc {rec['accuracy']:.3f} ({count} updates)")
        bar.update(1)
        bar.set_postfix(loss=f"{rec['loss']:.3f}", acc=f"{rec['accuracy']:.3f}")
        phase = it * per_it + epoch + 2
        if epoch == cfg.epochs - 1:
            files.curve_point(it + 1, state)
        agent.save(phase, state, buffers)
    return state, phase


def dagger(agent: Agent, state, buffers: list[Buffer], phase: int, n_train: int,
           progress: Callable | None):
    """The DAgger loop from checkpoint `phase` to `cfg.iterations`."""
    cfg = agent.cfg
    per_it = cfg.epochs + 1
    bar = tqdm(total=cfg.iterations * cfg.epochs, initial=max(0, phase - phase // per_it - 1),
               desc="dagger epochs", disable=not cfg.progress_bar, leave=False)
    for it in range(phase // per_it, cfg.iterations):
        state, phase = dagger_iteration(agent, state, buffers, it, phase, n_train, progress,
                                        bar)
    bar.close()
    return state


# --- scheduled sampling ------------------------------------------------------------------

def scheduled_update(agent: Agent, state, buffers: list[Buffer], u: int, n_train: int
                     ) -> tuple[Any, dict, dict, dict]:
    """Scheduled-sampling update `u`: a batch collected with the teacher ratio of `u` (Stages 1
    and 2), trained on at once (Stage 3); returns (state, metrics [K], the collection's
    counters, Stage 2's totals)."""
    cfg = agent.cfg
    ratio, idx = cfg.teacher_ratio(u), cfg.update_episodes(u, n_train)
    totals: dict = {}
    t1, host0 = time.perf_counter(), agent.timings["host_s"]
    batch, counts = agent.collect_batch(state.params, idx, ratio, u, buffers, totals)
    agent.timings["collect_s"] += (time.perf_counter() - t1
                                   - (agent.timings["host_s"] - host0))
    state, m = train_step(agent, state, batch, f"update {u}")
    return state, m, counts, totals


def scheduled(agent: Agent, state, buffers: list[Buffer], phase: int, n_train: int,
              progress: Callable | None, desc: str = "scheduled sampling"):
    """The scheduled-sampling loop from checkpoint `phase` (an update count) to `cfg.updates`,
    a metrics record and a checkpoint every `log_every` updates; it stops early (checkpointed)
    once `time_budget_s` is spent."""
    cfg, files = agent.cfg, agent.files
    sums, count, counters = {}, 0, {}
    bar = tqdm(total=cfg.updates, initial=phase, desc=desc, disable=not cfg.progress_bar,
               leave=False)
    t0 = time.time()
    for u in range(phase, cfg.updates):
        state, m, counts, totals = scheduled_update(agent, state, buffers, u, n_train)
        for key, v in counts.items():
            counters[key] = counters.get(key, 0) + v
        if totals:  # the three-stage cycle on this batch: its Stage 2 means, one per seed
            h = stats_summary(totals)
            h.pop("example_text", None)
            for key, v in h.items():
                sums[key] = sums.get(key, 0.0) + np.full(cfg.num_seeds, v, np.float64)
        for k, v in m.items():
            sums[k] = sums.get(k, 0.0) + v
        bar.update(1)
        if progress:
            progress(0, 0, u)
        stop = files.out_of_time(t0, u)
        files.curve_point(u + 1, state)
        count += 1
        if (u + 1) % cfg.log_every == 0 or u + 1 == cfg.updates or stop:
            ratio = cfg.teacher_ratio(u)
            rec = summarise(sums, count, cfg.num_seeds)
            rec.update(counters, update=u, teacher_ratio=ratio, step=int(state.step[0]))
            files.write_metrics(rec)
            files.log(f"update {u + 1}: ratio {ratio:.3f} loss {rec['loss']:.4f} "
                      f"acc {rec['accuracy']:.3f}"
                      + "".join(f" {k} {v}" for k, v in counters.items()))
            bar.set_postfix(loss=f"{rec['loss']:.3f}", ratio=f"{ratio:.3f}")
            sums, count, counters = {}, 0, {}
            agent.save(u + 1, state, buffers)
        if stop:
            break
    bar.close()
    return state


def run_loop(agent: Agent, n_train: int, progress: Callable | None = None):
    """Runs (or resumes) the agent's loop (`cfg.algorithm`) to its end under SIGTERM's handler;
    returns the final TrainState [K, ...]. `progress(iteration, epoch, batch)` is called after
    every update (tests kill runs there)."""
    cfg = agent.cfg
    if cfg.time_budget_s > 0 and cfg.algorithm != "scheduled_sampling":
        raise ValueError(f"trainer.time_budget_s={cfg.time_budget_s}: only the scheduled-"
                         "sampling loop stops on a time budget (set it to 0 for "
                         f"trainer.algorithm={cfg.algorithm!r})")
    with agent.files.sigterm_stops():
        state, buffers, phase = agent.restore()
        agent.files.resume_logs(phase)
        if cfg.algorithm == "dagger":
            state = dagger(agent, state, buffers, phase, n_train, progress)
        else:
            state = scheduled(agent, state, buffers, phase, n_train, progress)
    agent.files.close()
    return state
