"""DAgger's aggregated buffer: poses, actions and instruction ids of visited states, not pixels.

Frames are re-rendered on the device when a batch is drawn (VLN-CE's LMDB of features grows to
terabytes; poses are 12 bytes a step). Each entry is one episode's trajectory with the
instruction it is supervised on and a weight (1 for expert supervision; lambda for hindsight).
"""

from __future__ import annotations

import dataclasses

import numpy as np

KIND_EXPERT, KIND_HINDSIGHT = 0, 1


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
    weight: np.ndarray  # [N] f32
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
            weight=np.zeros(capacity, np.float32),
            kind=np.zeros(capacity, np.int8),
        )

    @property
    def capacity(self) -> int:
        return len(self.episode_index)

    def add(self, episode_index, tokens, traj, weight=None, kind: int = KIND_EXPERT) -> None:
        """Appends a batch: `traj` has numpy `pose` [B, T, 3], `action`, `expert_action`, `mask`,
        `progress` [B, T]; `tokens` [B, L]; `weight` [B] (default 1)."""
        n = len(episode_index)
        idx = (self.cursor + np.arange(n)) % self.capacity
        self.episode_index[idx] = episode_index
        self.tokens[idx] = tokens
        for name in ("pose", "action", "expert_action", "mask", "progress"):
            getattr(self, name)[idx] = np.asarray(getattr(traj, name))
        self.weight[idx] = 1.0 if weight is None else weight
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

    def take(self, idx: np.ndarray) -> dict[str, np.ndarray]:
        return {f.name: getattr(self, f.name)[idx] for f in dataclasses.fields(self)
                if f.name not in ("size", "cursor")}

    def state_dict(self) -> dict:
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        d["size"] = np.asarray(self.size)
        d["cursor"] = np.asarray(self.cursor)
        return d

    @classmethod
    def from_state_dict(cls, d: dict) -> "Buffer":
        kw = {f.name: np.asarray(d[f.name]) for f in dataclasses.fields(cls)}
        kw["size"] = int(kw["size"])
        kw["cursor"] = int(kw["cursor"])
        return cls(**kw)
