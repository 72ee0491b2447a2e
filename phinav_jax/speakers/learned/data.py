"""The learned speaker's inputs: the steps of a path it reads (frames and the actions between
them), a split's ground-truth paths and instructions (`SpeakerData`), the expert example's tokens,
and the training batches (the example an instruction of another path in the target's length
bucket)."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from phinav_jax.data.dataset import SplitData, group_paths
from phinav_jax.data.poses import path_poses
from phinav_jax.data.r2r_format import DatasetError, episodes_file
from phinav_jax.data.vocab import Vocab
from phinav_jax.sim.env import NUM_ACTIONS, NavEnv
from phinav_jax.sim.frames import render_frames
from phinav_jax.speakers.learned.config import EOS, PAD, SpeakerConfig, length_bucket

# STEPS


def select_steps(n: int, config: SpeakerConfig) -> np.ndarray:
    """The steps of an n-step path that the encoder sees: every `frame_stride`-th and the last,
    evenly thinned to `max_frames` when there are more; [T] i64, increasing, T >= 1."""
    n = max(int(n), 1)
    keep = np.unique(np.r_[np.arange(0, n, config.frame_stride), n - 1])
    if len(keep) > config.max_frames:
        keep = keep[np.unique(np.round(np.linspace(0, len(keep) - 1, config.max_frames))
                              .astype(np.int64))]
    return keep


def action_counts(actions: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """How often each action was executed from kept step j up to (not including) kept step j + 1
    (to the end for the last): [T, NUM_ACTIONS] f32. Invalid action ids are not counted."""
    actions = np.asarray(actions, np.int64).reshape(-1)
    bounds = np.r_[keep, max(len(actions), int(keep[-1]) + 1)]
    out = np.zeros((len(keep), NUM_ACTIONS), np.float32)
    for j in range(len(keep)):
        window = actions[bounds[j]: bounds[j + 1]]
        window = window[(window >= 0) & (window < NUM_ACTIONS)]
        out[j] = np.bincount(window, minlength=NUM_ACTIONS)
    return out


def prepare_steps(frames: np.ndarray, actions: np.ndarray,
                  config: SpeakerConfig) -> tuple[np.ndarray, np.ndarray]:
    """A path's frames [n, (4,) H, W, 3] and actions [n] -> the encoder's inputs: the kept frames
    [T, (4,) H, W, 3] u8 and their action counts [T, NUM_ACTIONS] f32."""
    keep = select_steps(len(frames), config)
    return np.asarray(frames)[keep], action_counts(actions, keep)


def pad_steps(items: Sequence[tuple[np.ndarray, np.ndarray]],
              steps: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`prepare_steps` results of several paths padded to `steps`: frames [B, steps, ...] u8,
    actions [B, steps, NUM_ACTIONS] f32, step_mask [B, steps] bool (a prefix of each row)."""
    b = len(items)
    frame_shape = items[0][0].shape[1:]
    frames = np.zeros((b, steps, *frame_shape), np.uint8)
    acts = np.zeros((b, steps, NUM_ACTIONS), np.float32)
    mask = np.zeros((b, steps), bool)
    for i, (f, a) in enumerate(items):
        t = min(len(f), steps)
        frames[i, :t], acts[i, :t], mask[i, :t] = f[:t], a[:t], True
    return frames, acts, mask



# TRAINING DATA


@dataclasses.dataclass
class SpeakerData:
    """A split's ground-truth paths (K, padded to T encoder steps) and instructions (N)."""

    split: str
    frames: np.ndarray  # [K, T, (4,) H, W, 3] u8, zero at padding
    actions: np.ndarray  # [K, T, NUM_ACTIONS] f32 action counts
    step_mask: np.ndarray  # [K, T] bool
    episode_path: np.ndarray  # [N] i32, the path of each episode
    tokens: np.ndarray  # [N, max_len] i32, the instruction's ids, EOS, PAD
    examples: np.ndarray  # [N, example_len] i32, the instruction's first ids as an example, PAD
    num_words: np.ndarray  # [N] i32, the instruction's tokens (before any cut)
    texts: list[str]  # [N] the instructions

    @property
    def num_paths(self) -> int:
        return len(self.frames)

    def references(self) -> list[list[str]]:
        """The instructions of each path: [K] lists."""
        refs: list[list[str]] = [[] for _ in range(self.num_paths)]
        for p, t in zip(self.episode_path, self.texts):
            refs[int(p)].append(t)
        return refs


def example_ids(ids: np.ndarray, example_len: int) -> np.ndarray:
    """Rows of instruction ids [..., L] (PAD-padded) -> the expert example as the encoder reads
    it: the first `example_len` ids, PAD after them; [..., example_len] i32."""
    ids = np.asarray(ids, np.int32)
    out = np.full((*ids.shape[:-1], example_len), PAD, np.int32)
    k = min(example_len, ids.shape[-1])
    out[..., :k] = ids[..., :k]
    return out


def encode_example(vocab: Vocab, text: str | None, config: SpeakerConfig) -> np.ndarray:
    """An expert example instruction I* as the speaker reads it: [example_len] i32 (all PAD for
    None: no example)."""
    if text is None or config.example_len == 0:
        return np.full(config.example_len, PAD, np.int32)
    return np.asarray(vocab.encode(text, config.example_len), np.int32)


def target_tokens(ids: np.ndarray, max_len: int) -> np.ndarray:
    """A row of instruction ids (PAD-padded) -> the decoder's target: the ids cut to max_len - 1,
    EOS, PAD; [max_len] i32."""
    ids = np.asarray(ids)[np.asarray(ids) != PAD][: max_len - 1]
    out = np.zeros(max_len, np.int32)
    out[: len(ids)] = ids
    out[len(ids)] = EOS
    return out


def speaker_data(split: SplitData, env: NavEnv, config: SpeakerConfig, vocab: Vocab | None = None,
                 chunk: int = 256) -> SpeakerData:
    """Renders the kept steps (`select_steps`) of each ground-truth path of `split`, once per
    path, and pairs each of its instructions with it.

    Args:
      split: a loaded split.
      env: an env with `EnvConfig(semantic=True)` (what `sim.frames.render_frames` reads), of the
        config's views and image size.
      config: the speaker's sizes.
      vocab: the speaker's vocabulary (the train split's); the split's must be the same.
      chunk: frames rendered at once.
    """
    cam = env.config.camera
    if env.config.views != config.views or (cam.height, cam.width) != tuple(config.image_shape):
        raise ValueError(f"speaker_data: the env renders {env.config.views} {cam.height}x"
                         f"{cam.width} frames, the speaker takes {config.views} "
                         f"{config.image_shape[0]}x{config.image_shape[1]}")
    if not env.config.semantic:
        raise ValueError("speaker_data needs an env with EnvConfig(semantic=True)")
    vocab = split.vocab if vocab is None else vocab
    if vocab != split.vocab:
        raise DatasetError(f"{episodes_file(split.data_dir, split.split)}: field "
                           "'instruction_vocab' differs from the speaker's vocabulary")
    episode_path, first = group_paths(split)
    poses, scene_of, counts, lens = [], [], [], []
    for i in first:
        pose = path_poses(split, i)  # [n + 1, 3]; checks the ground truth
        actions = np.asarray(split.gt[str(split.episodes[i]["episode_id"])]["actions"], np.int64)
        pose = pose[: max(len(actions), 1)]  # the pose each action starts from
        keep = select_steps(len(pose), config)
        poses.append(pose[keep])
        scene_of.append(np.full(len(keep), split.scene_index[i], np.int32))
        counts.append(action_counts(actions, keep))
        lens.append(len(keep))
    rgb = render_frames(env, split.scenes, np.concatenate(scene_of), np.concatenate(poses),
                        chunk)["rgb"]
    t = max(lens)
    k = len(first)
    frames = np.zeros((k, t, *rgb.shape[1:]), np.uint8)
    acts = np.zeros((k, t, NUM_ACTIONS), np.float32)
    mask = np.zeros((k, t), bool)
    start = 0
    for p, n in enumerate(lens):
        frames[p, :n], acts[p, :n], mask[p, :n] = rgb[start: start + n], counts[p], True
        start += n
    ids = split.instruction_tokens
    return SpeakerData(
        split=split.split, frames=frames, actions=acts, step_mask=mask,
        episode_path=episode_path,
        tokens=np.stack([target_tokens(row, config.max_len) for row in ids]),
        num_words=np.sum(ids != PAD, 1).astype(np.int32),
        examples=example_ids(ids, config.example_len),
        texts=[ep["instruction"]["instruction_text"] for ep in split.episodes],
    )


def training_examples(data: SpeakerData, idx: np.ndarray, rng: np.random.Generator,
                      config: SpeakerConfig) -> tuple[np.ndarray, np.ndarray]:
    """The expert example of each training instruction `idx` [B], as the hindsight cycle gives
    one: an instruction of another path (so its content cannot be copied) in the target's length
    bucket (so its length and wording are the target's style), or, with probability
    `config.no_example_prob` or where there is none, no example. Returns (bucket [B] i32,
    example [B, example_len] i32)."""
    buckets = length_bucket(data.num_words, config)  # [N]
    bucket = np.full(len(idx), config.no_example_bucket, np.int32)
    example = np.full((len(idx), config.example_len), PAD, np.int32)
    none = rng.random(len(idx)) < config.no_example_prob
    for i, j in enumerate(idx):
        if none[i]:
            continue
        pool = np.nonzero((buckets == buckets[j]) & (data.episode_path != data.episode_path[j]))[0]
        if len(pool):
            k = pool[int(rng.integers(len(pool)))]
            bucket[i], example[i] = buckets[k], data.examples[k]
    return bucket, example


def make_batch(data: SpeakerData, rng: np.random.Generator, batch_size: int,
               config: SpeakerConfig) -> dict[str, np.ndarray]:
    """A training batch of `batch_size` instructions drawn uniformly, each with its path and
    its expert example (`training_examples`)."""
    idx = rng.integers(len(data.episode_path), size=batch_size)
    path = data.episode_path[idx]
    bucket, example = training_examples(data, idx, rng, config)
    return {"frames": data.frames[path], "actions": data.actions[path],
            "step_mask": data.step_mask[path], "bucket": bucket, "example": example,
            "tokens": data.tokens[idx]}
