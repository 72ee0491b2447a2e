"""One DAgger epoch over the aggregated buffer (paper Eq. 1 on every visited state) run by the
epoch program on the device (`update.make_epoch`, `TrainerConfig.device_epochs=True`); without
it, training/loops.py runs the updates one by one, each batch assembled on the host
(`update.make_update`).

On the device path the host draws the epoch's batch rows (the same `Buffer.batches` orders as
the per-update path), brings the device mirror of the buffers up to date (`DeviceMirror.sync`:
the rows added since the last epoch), dispatches ceil(U / C) calls of the C-update program
(`TrainerConfig.epoch_chunk`; the last call's tail is padding that the program skips) without
waiting on any, and reads the U updates' metrics back once, at the end of the epoch. With a mesh
(data parallelism over several devices) the per-update path runs. The two paths agree to float
rounding, not to the bit (tests/test_epoch.py: XLA reassociates some sums inside the scan).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import jax
import numpy as np

from phinav_jax.training.buffer import Buffer, DeviceMirror
from phinav_jax.training.update import LossConfig, SceneTable, make_epoch


class DeviceEpochs:
    """What the device path keeps between epochs: the compiled program, the buffers' device
    mirror and the train split's scene table (put on the device once)."""

    def __init__(self, trainer, chunk: int):
        cfg = trainer.cfg
        if chunk < 1:
            raise ValueError(f"trainer.epoch_chunk must be >= 1, got {chunk}")
        self.chunk = chunk
        self.program = make_epoch(trainer.env, trainer.policy, trainer.optimizer,
                                  LossConfig(cfg.inflection_coef, cfg.progress_weight,
                                             cfg.render_chunk), seeds=True)
        self.mirror = DeviceMirror()
        self.table = jax.device_put(SceneTable(scenes=trainer.train.scenes,
                                               scene_index=trainer.train.scene_index))

    def rows(self, orders: list[list[np.ndarray]]) -> tuple[int, np.ndarray, np.ndarray]:
        """(U, rows [ceil(U / C) * C, S, B] i32, valid [same C-multiple] bool) of the seeds'
        batch `orders`; U is the shortest seed's count (as `zip` over the seeds' orders)."""
        u = min(len(o) for o in orders)
        padded = max(1, math.ceil(u / self.chunk)) * self.chunk
        batch = len(orders[0][0]) if u else 1
        rows = np.zeros((padded, len(orders), batch), np.int32)
        for k, order in enumerate(orders):
            if u:
                rows[:u, k] = np.stack(order[:u])
        return u, rows, np.arange(padded) < u

    def run(self, state, buffers: list[Buffer], orders: list[list[np.ndarray]]):
        """(state, metrics {name: [U, S] float64}, host seconds, device seconds) of one epoch."""
        t0 = time.perf_counter()
        u, rows, valid = self.rows(orders)
        device = self.mirror.sync(buffers)
        t1 = time.perf_counter()
        parts = []
        for c in range(0, len(rows), self.chunk):
            state, m = self.program(state, device, self.table,
                                    *jax.device_put((rows[c: c + self.chunk],
                                                     valid[c: c + self.chunk])))
            parts.append(m)
        metrics = {k: np.concatenate([np.asarray(p[k], np.float64) for p in parts])[:u]
                   for k in parts[0]}
        return state, metrics, t1 - t0, time.perf_counter() - t1


def run_epoch(trainer, state, buffers: list[Buffer], orders: list[list[np.ndarray]],
              at: tuple[int, int], progress: Callable | None, nan_error: type[Exception]):
    """Epoch `at` = (iteration, epoch) of `trainer` (a `trainer.Trainer` without a mesh, its
    `epoch_runner` a `DeviceEpochs`) on the device over the seeds' batch `orders` (one list of
    row arrays per seed): (state, metric sums {name: [S]}, updates).

    `progress(iteration, epoch, batch)` is called for each update in turn once the epoch has
    run; a non-finite loss raises `nan_error` naming the first update that had one, before any
    checkpoint of this epoch."""
    cfg = trainer.cfg
    it, epoch = at
    sums, count = {}, 0
    state, metrics, host_s, device_s = trainer.epoch_runner.run(state, buffers, orders)
    trainer.timings["host_s"] += host_s
    trainer.timings["update_s"] += device_s
    bad = np.flatnonzero(~np.isfinite(metrics["loss"]).all(axis=1)) if "loss" in metrics else []
    if len(bad):
        b = int(bad[0])
        loss = metrics["loss"][b]
        seeds = [s for s, v in zip(cfg.seeds, loss) if not math.isfinite(v)]
        raise nan_error(f"non-finite loss {loss.tolist()} at iteration {it}, epoch {epoch}, "
                        f"batch {b} (seed {', '.join(map(str, seeds))}); the last good "
                        f"checkpoint is kept in {trainer.files.ckpt.directory}")
    for b in range(len(metrics["loss"]) if metrics else 0):
        for k, v in metrics.items():
            sums[k] = sums.get(k, 0.0) + v[b]
        count += 1
        if progress:
            progress(it, epoch, b)
    return state, sums, count
