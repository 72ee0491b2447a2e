"""DAgger's aggregated buffer: poses, actions and instruction ids of visited states, not pixels.

Frames are re-rendered on the device when a batch is drawn (VLN-CE's LMDB of features grows to
terabytes; poses are 12 bytes a step). Each entry is one episode's trajectory with the
instruction it is supervised on and its factor `lam` in Eq. 7's sum (1 for expert supervision;
lambda for hindsight). A checkpoint stores `lam` under its earlier name `weight` (`ON_DISK`), so
the checkpoints of earlier runs resume.

`Buffer` is the host copy (what the collection writes and the checkpoint saves); `DeviceBuffer`
mirrors it on the device, with a leading seed axis, for the update's epoch program
(`update.make_epoch`), which reads its batches there. `DeviceMirror.sync` brings it up to date
with the host buffers in fixed-size blocks of rows, so its write compiles once.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import numpy as np
from flax import struct

KIND_EXPERT, KIND_HINDSIGHT = 0, 1
# A field's key in `Buffer.state_dict` where it is not the field's name: the checkpoints of runs
# from before `weight` was renamed `lam` hold it under `weight`, and restore by these keys.
ON_DISK = {"lam": "weight"}


@dataclasses.dataclass
class Buffer:
    """Fixed-capacity host arrays; `size` entries are valid. Oldest entries are overwritten."""

    episode_index: np.ndarray  # [N] i32 index into the train split (its house and goal)
    tokens: np.ndarray  # [N, L] i32 instruction supervising this entry
    pose: np.ndarray  # [N, T, 3] f32
    action: np.ndarray  # [N, T] i32 executed
    expert_action: np.ndarray  # [N, T] i32
    mask: np.ndarray  # [N, T] bool
    progress: np.ndarray  # [N, T] f32
    lam: np.ndarray  # [N] f32 Eq. 7's factor: 1 (expert), lambda (hindsight), 0 (padding)
    kind: np.ndarray  # [N] i8 KIND_EXPERT | KIND_HINDSIGHT
    size: int = 0
    cursor: int = 0

    @classmethod
    def empty(cls, capacity: int, steps: int, max_tokens: int) -> "Buffer":
        return cls(
            episode_index=np.zeros(capacity, np.int32),
            tokens=np.zeros((capacity, max_tokens), np.int32),
            pose=np.zeros((capacity, steps, 3), np.float32),
            action=np.zeros((capacity, steps), np.int32),
            expert_action=np.zeros((capacity, steps), np.int32),
            mask=np.zeros((capacity, steps), bool),
            progress=np.zeros((capacity, steps), np.float32),
            lam=np.zeros(capacity, np.float32),
            kind=np.zeros(capacity, np.int8),
        )

    @property
    def capacity(self) -> int:
        return len(self.episode_index)

    def add(self, episode_index, tokens, traj, lam=None, kind: int = KIND_EXPERT) -> None:
        """Appends a batch: `traj` has numpy `pose` [B, T, 3], `action`, `expert_action`, `mask`,
        `progress` [B, T]; `tokens` [B, L]; `lam` [B] (default 1)."""
        n = len(episode_index)
        idx = (self.cursor + np.arange(n)) % self.capacity
        self.episode_index[idx] = episode_index
        self.tokens[idx] = tokens
        for name in ("pose", "action", "expert_action", "mask", "progress"):
            getattr(self, name)[idx] = np.asarray(getattr(traj, name))
        self.lam[idx] = 1.0 if lam is None else lam
        self.kind[idx] = kind
        self.cursor = int((self.cursor + n) % self.capacity)
        self.size = int(min(self.size + n, self.capacity))

    def batches(self, batch_size: int, rng: np.random.Generator):
        """Index arrays of one shuffled epoch, each of exactly `batch_size` (the last is topped
        up from the start of the permutation so that every batch has the compiled shape)."""
        order = rng.permutation(self.size)
        n = max(1, int(np.ceil(self.size / batch_size)))
        order = np.concatenate([order, order[: n * batch_size - self.size]])
        for b in range(n):
            yield order[b * batch_size : (b + 1) * batch_size]

    def grown_from(self, size: int, cursor: int) -> int | None:
        """The first row added since this buffer stood at (`size`, `cursor`) where it has only
        grown since (rows [that, self.size) are new: none where it is unchanged), or None where
        entries may have been overwritten or it shrank (a copy must read it whole). A buffer
        that has never wrapped has its cursor at its size modulo its capacity (0 when full)."""
        if (self.size, self.cursor) == (size, cursor):
            return self.size
        fresh = self.cursor == self.size % self.capacity and cursor == size % self.capacity
        return size if fresh and self.size >= size else None

    def take(self, idx: np.ndarray) -> dict[str, np.ndarray]:
        return {f.name: getattr(self, f.name)[idx] for f in dataclasses.fields(self)
                if f.name not in ("size", "cursor")}

    def state_dict(self) -> dict:
        """The checkpoint's arrays, each field under its on-disk key (`ON_DISK`)."""
        d = {ON_DISK.get(f.name, f.name): getattr(self, f.name) for f in dataclasses.fields(self)}
        d["size"] = np.asarray(self.size)
        d["cursor"] = np.asarray(self.cursor)
        return d

    @classmethod
    def from_state_dict(cls, d: dict) -> "Buffer":
        """The Buffer of a `state_dict` (as a checkpoint restores it)."""
        kw = {f.name: np.asarray(d[ON_DISK.get(f.name, f.name)]) for f in dataclasses.fields(cls)}
        kw["size"] = int(kw["size"])
        kw["cursor"] = int(kw["cursor"])
        return cls(**kw)


def same_buffers(buffers: list[Buffer], sources: list[Buffer]) -> bool:
    """Whether `buffers` are the very objects `sources` (a copy's record of what it follows): a
    restore builds new ones, which a copy must read whole."""
    return len(buffers) == len(sources) and all(b is s for b, s in zip(buffers, sources))


ENTRY_FIELDS = ("episode_index", "tokens", "pose", "action", "expert_action", "mask", "progress",
                "lam", "kind")  # a Buffer's per-entry arrays, the fields of a DeviceBuffer


@struct.dataclass
class DeviceBuffer:
    """Buffer entries on the device, the same dtypes as `Buffer`'s; every leaf has a leading
    entry axis N of the buffer's capacity (and a seed axis S before it as the trainer holds it).
    Which rows are valid is the host's business: the epoch program reads the rows it is told."""

    episode_index: jax.Array  # [S?, N] i32
    tokens: jax.Array  # [S?, N, L] i32
    pose: jax.Array  # [S?, N, T, 3] f32
    action: jax.Array  # [S?, N, T] i32
    expert_action: jax.Array  # [S?, N, T] i32
    mask: jax.Array  # [S?, N, T] bool
    progress: jax.Array  # [S?, N, T] f32
    lam: jax.Array  # [S?, N] f32
    kind: jax.Array  # [S?, N] i8

    @classmethod
    def of(cls, buffers: list[Buffer]) -> "DeviceBuffer":
        """All rows of the seeds' host `buffers` (one per seed, equal capacities), stacked
        [S, N, ...] and put on the device in one transfer."""
        return cls(**jax.device_put({k: np.stack([getattr(b, k) for b in buffers])
                                     for k in ENTRY_FIELDS}))

    def take(self, rows: jax.Array) -> "DeviceBuffer":
        """Entries `rows` [B] of an unbatched buffer (leaves [N, ...]): leaves [B, ...]."""
        return self.replace(**{k: getattr(self, k)[rows] for k in ENTRY_FIELDS})


@functools.partial(jax.jit, donate_argnums=(0,))
def _write_rows(buffer: DeviceBuffer, rows: dict, start: jax.Array) -> DeviceBuffer:
    """`rows` (leaves [S, block, ...]) written into `buffer` from entry `start`."""
    return buffer.replace(**{k: jax.lax.dynamic_update_slice_in_dim(
        getattr(buffer, k), rows[k], start, axis=1) for k in ENTRY_FIELDS})


@dataclasses.dataclass
class DeviceMirror:
    """A `DeviceBuffer` [S, N, ...] kept equal to the seeds' host buffers by `sync`, which sends
    only what changed: the rows added since the last sync to a buffer that only grew
    (`Buffer.grown_from`) travel, in blocks of `block` rows (the last block's start moved back
    to fit, so every write has one shape and compiles once). A different list of buffers (a
    restore), a shrunk buffer or a wrapped one is sent whole."""

    block: int = 1024
    device: DeviceBuffer | None = None
    sources: list = dataclasses.field(default_factory=list)  # the host buffers last synced
    rows: list = dataclasses.field(default_factory=list)  # their sizes then: rows held
    cursors: list = dataclasses.field(default_factory=list)  # and their cursors

    def sync(self, buffers: list[Buffer]) -> DeviceBuffer:
        """The device copy of `buffers` (the previous copy is donated)."""
        same = same_buffers(buffers, self.sources)
        starts = [b.grown_from(n, c) for b, n, c in zip(buffers, self.rows, self.cursors)]
        if self.device is None or not same or None in starts:
            self.device = DeviceBuffer.of(buffers)
        else:
            lo, hi = min(starts), max(b.size for b in buffers)
            capacity = buffers[0].capacity
            block = min(self.block, capacity)
            for start in range(lo - lo % block, hi, block):
                start = min(start, capacity - block)
                rows = {k: np.stack([getattr(b, k)[start: start + block] for b in buffers])
                        for k in ENTRY_FIELDS}
                self.device = _write_rows(self.device, jax.device_put(rows), np.int32(start))
        self.sources = list(buffers)
        self.rows, self.cursors = [b.size for b in buffers], [b.cursor for b in buffers]
        return self.device
