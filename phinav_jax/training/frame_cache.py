"""DAgger's frame cache (`trainer.keep_frames`): every buffer entry's frames kept once, when the
entry enters the buffer, and read back by each update instead of re-rendered.

Without it an update re-renders all B x T poses of its batch (update.render_poses), so an entry
is rendered once per epoch that draws it: `epochs` times in each later DAgger iteration. On a
CPU the render is about a third of an update of the `small` config (docs/benchmarks.md), and
the buffer of that config fits in host memory (900 entries x 100 steps of 32x32 RGB-D: 0.6 GB a
seed); on a GPU the render is cheap beside the update and an r2r buffer's frames would take
hundreds of GB, so the cache is off by default and the buffer keeps poses only.

The frames come from the rollout that visited the poses (`make_rollout(frame_keys=KEYS)`: the
env rendered them to act on them; `added`), and a buffer's rows no rollout handed over (a
restored buffer's) are rendered with the update's own render (`update.render_poses`, at the
same poses; `sync`). So the cache is a function of the buffer and is not checkpointed.
On the fake env of tests/test_loops_fast.py whole runs with the cache on and off end at the same
bits. On the MJX env the update compiled with its render inside (off) and the one reading
frames (on) round differently in the last bits, so a run's numbers move as for any
float-rounding change: a `small` CMA-DAgger run printed the same losses to four decimals
through DAgger iteration 2, then its collections drifted apart (docs/benchmarks.md).
"""

from __future__ import annotations

import dataclasses
import functools
import os

import jax
import numpy as np

from phinav_jax.training.buffer import Buffer, same_buffers
from phinav_jax.training.update import render_poses

KEYS = ("rgb", "depth")  # what the policy reads of a frame (`cma.observe`)


def check_fits(need: int, what: str = "trainer.keep_frames") -> None:
    """Refuses a cache over half this machine's memory (one line naming the setting)."""
    total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    if need > total // 2:
        raise ValueError(f"{what}=True: the frame cache needs {need / 2**30:.1f} GiB, over half "
                         f"of this machine's {total / 2**30:.1f} GiB; set {what}=False (the "
                         "update then re-renders its batches) or train fewer seeds or entries")


@dataclasses.dataclass
class FrameCache:
    """Host arrays [N, T, ...] of each seed's buffer entries' frames (`KEYS`), kept up to date
    with the buffers: `added` stores the frames of the rows a `Buffer.add` just wrote, and
    `sync` renders the rows changed since the last sync that no `added` call covered, in
    blocks of `block` entries (the last block padded, so the render compiles once). A buffer
    that only grew needs its new rows (`Buffer.grown_from`), an unchanged one nothing; a
    different list of buffers (a restore) or one that wrapped (entries overwritten) or shrank
    needs them all."""

    env: object  # the trainer's env (`render_pose`)
    scenes_of: object  # episode indices [B] -> their scenes (leaves [B, ...])
    chunk: int  # time steps rendered at once (`LossConfig.render_chunk`)
    block: int  # entries rendered per call
    frames: list = dataclasses.field(default_factory=list)  # per seed {key: [N, T, ...]}
    sources: list = dataclasses.field(default_factory=list)  # the buffers last synced
    rows: list = dataclasses.field(default_factory=list)  # their sizes then: rows rendered
    cursors: list = dataclasses.field(default_factory=list)  # and their cursors
    fresh: list = dataclasses.field(default_factory=list)  # per seed [N] bool: `added` since

    @functools.cached_property
    def render(self):
        """jit (scenes [b], pose [b, T, 3]) -> {key: [b, T, ...]}: the update's own render."""
        return jax.jit(lambda scene, pose: {k: v for k, v in render_poses(
            self.env, scene, pose, self.chunk).items() if k in KEYS})

    def frame_bytes(self) -> int:
        """Bytes of one cached frame (`KEYS`), from the render's output shapes (traced only)."""
        out = jax.eval_shape(self.render, self.scenes_of(np.zeros(1, np.int32)),
                             np.zeros((1, 1, 3), np.float32))
        return sum(v.size * v.dtype.itemsize for v in out.values())

    def _follow(self, buffers: list[Buffer]) -> None:
        """Starts over (nothing cached) where `buffers` are not the buffers it follows."""
        if same_buffers(buffers, self.sources):
            return
        n = len(buffers)
        self.frames, self.rows, self.cursors = [None] * n, [0] * n, [0] * n
        self.fresh = [np.zeros(b.capacity, bool) for b in buffers]
        self.sources = list(buffers)

    def _store(self, k: int, capacity: int, rows: np.ndarray, frames: dict) -> None:
        if self.frames[k] is None:  # zeros: pages are taken only as they are written
            self.frames[k] = {key: np.zeros((capacity, *np.shape(v)[1:]), np.asarray(v).dtype)
                              for key, v in frames.items()}
        for key, v in frames.items():
            self.frames[k][key][rows] = np.asarray(v)[: len(rows)]

    def added(self, buffers: list[Buffer], k: int, frames: dict) -> None:
        """The frames {key: [n, T, ...]} of the n rows that `buffers[k].add` just wrote (the
        rollout's `Trajectory.frames` of those entries)."""
        self._follow(buffers)
        buf = buffers[k]
        n = len(next(iter(frames.values())))
        rows = (buf.cursor - n + np.arange(n)) % buf.capacity
        self._store(k, buf.capacity, rows, {key: frames[key] for key in KEYS})
        self.fresh[k][rows] = True

    def sync(self, buffers: list[Buffer]) -> None:
        """Renders the entries of `buffers` (one per seed) that are not cached yet."""
        self._follow(buffers)
        for k, buf in enumerate(buffers):
            start = buf.grown_from(self.rows[k], self.cursors[k])
            todo = np.arange(0 if start is None else start, buf.size)
            todo = todo[~self.fresh[k][todo]]
            for lo in range(0, len(todo), self.block):
                rows = todo[lo: lo + self.block]
                padded = np.concatenate([rows, np.repeat(rows[:1], self.block - len(rows))])
                out = self.render(self.scenes_of(buf.episode_index[padded]), buf.pose[padded])
                self._store(k, buf.capacity, rows, out)
            self.fresh[k][:] = False
        self.rows, self.cursors = [b.size for b in buffers], [b.cursor for b in buffers]

    def take(self, rows: list[np.ndarray]) -> dict[str, np.ndarray]:
        """The frames [K, B, T, ...] of each seed's buffer `rows` [B] (after `sync`)."""
        return {key: np.stack([f[key][r] for f, r in zip(self.frames, rows)]) for key in KEYS}
