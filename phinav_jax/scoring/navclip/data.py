"""NavCLIP's training data: the landmark phrases the vocabulary can spell, and frames rendered
along a split's ground-truth paths (or in extra houses) with the phrases truly in view in each.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from phinav_jax.data.dataset import SplitData, group_paths
from phinav_jax.data.poses import path_poses
from phinav_jax.data.r2r_format import DatasetError, episodes_file
from phinav_jax.data.vocab import Vocab
from phinav_jax.scenes.catalogue import CATEGORIES, COLOURS, SEMANTIC_CLASSES, SEMANTIC_ID
from phinav_jax.scoring.navclip.model import PAD, PHRASE_LEN
from phinav_jax.sim.env import EnvConfig, NavEnv
from phinav_jax.sim.frames import render_frames

COLOUR_WORDS: tuple[str, ...] = tuple(COLOURS)  # colour index -> word


@dataclasses.dataclass(frozen=True)
class Phrases:
    """The landmark phrases that the dataset vocabulary can spell (P of them).

    The first `num_categories` are the bare category names ("armchair"), in catalogue order;
    the rest are colour + category ("orange armchair") for every colour of each category's
    palette.
    """

    texts: tuple[str, ...]  # [P]
    tokens: np.ndarray  # [P, PHRASE_LEN] i32
    semantic_id: np.ndarray  # [P] i32, catalogue.SEMANTIC_ID of the category
    colour: np.ndarray  # [P] i32, index into COLOUR_WORDS, -1 for a bare category
    num_categories: int
    skipped: tuple[str, ...]  # phrases left out: a word is not in the vocabulary

    def __len__(self) -> int:
        return len(self.texts)


def landmark_phrases(vocab: Vocab) -> Phrases:
    """The category and colour-category phrases of the catalogue whose words are all in `vocab`."""
    cats, coloured, skipped = [], [], []
    for cat in CATEGORIES:
        entries = [(cat.name, -1)] + [(f"{c} {cat.name}", COLOUR_WORDS.index(c))
                                      for c in cat.colours]
        for text, colour in entries:
            ids = vocab.encode(text, PHRASE_LEN)
            if Vocab.UNK in ids:
                skipped.append(text)
            else:
                (cats if colour < 0 else coloured).append((text, ids, SEMANTIC_ID[cat.name],
                                                           colour))
    rows = cats + coloured
    if not cats:
        raise ValueError(f"no landmark category name is in the vocabulary ({vocab!r})")
    return Phrases(
        texts=tuple(r[0] for r in rows),
        tokens=np.array([r[1] for r in rows], np.int32),
        semantic_id=np.array([r[2] for r in rows], np.int32),
        colour=np.array([r[3] for r in rows], np.int32),
        num_categories=len(cats),
        skipped=tuple(skipped),
    )


@dataclasses.dataclass
class FramePhraseData:
    """Frames along a split's ground-truth paths (F frames, K paths, N episodes) and what is in
    view in each; `path_start[k]: path_start[k] + path_len[k]` are path k's frames, in order."""

    split: str
    phrases: Phrases
    min_pixels: int
    rgb: np.ndarray  # [F, H, W, 3] u8
    semantic: np.ndarray  # [F, H, W] u8, catalogue.SEMANTIC_CLASSES id
    instance: np.ndarray  # [F, H, W] i16, object index in the frame's house, -1 for none
    visible: np.ndarray  # [F, P] bool, phrase p is truly in view in frame f
    pose: np.ndarray  # [F, 3] f32 (x, y, yaw)
    frame_scene: np.ndarray  # [F] i32, index into the split's houses (-1: an extra house)
    frame_path: np.ndarray  # [F] i32
    path_start: np.ndarray  # [K] i32
    path_len: np.ndarray  # [K] i32
    episode_path: np.ndarray  # [N] i32, the path of each episode (instruction)
    instruction_tokens: np.ndarray  # [N, L] i32, trimmed to the longest instruction

    @property
    def num_frames(self) -> int:
        return len(self.rgb)

    @property
    def num_paths(self) -> int:
        return len(self.path_start)


def visible_phrases(phrases: Phrases, semantic: np.ndarray, instance: np.ndarray,
                    frame_scene: np.ndarray, houses, min_pixels: int) -> np.ndarray:
    """Which phrases are in view: [F, P] bool.

    A bare category is visible when its class covers at least `min_pixels` pixels of the frame
    (all its instances together); "colour category" when one object of that category and colour
    covers at least `min_pixels` pixels by itself.

    Args:
      phrases: from `landmark_phrases`.
      semantic: [F, H, W] class ids.
      instance: [F, H, W] object indices (-1 for none).
      frame_scene: [F] index into `houses` of each frame's house.
      houses: the split's houses (`SplitData.houses`), for the objects' categories and colours.
      min_pixels: the pixel threshold.
    """
    f = len(semantic)
    n_cls = len(SEMANTIC_CLASSES)
    sem = semantic.reshape(f, -1).astype(np.int64)  # [F, HW]
    cls_counts = _row_counts(sem, n_cls)  # [F, n_cls]
    visible = np.zeros((f, len(phrases)), bool)
    cat = np.arange(len(phrases)) < phrases.num_categories  # [P]
    visible[:, cat] = cls_counts[:, phrases.semantic_id[cat]] >= min_pixels
    inst = instance.reshape(f, -1).astype(np.int64)  # [F, HW]
    for s, house in enumerate(houses):
        rows = np.nonzero(frame_scene == s)[0]
        if rows.size == 0 or not house.objects:
            continue
        n_obj = max(o.index for o in house.objects) + 1
        counts = _row_counts(inst[rows] + 1, n_obj + 1)  # [R, O + 1], column 0: no object
        match = np.zeros((n_obj, len(phrases)), bool)  # object o is phrase p
        for o in house.objects:
            colour = COLOUR_WORDS.index(o.colour) if o.colour in COLOUR_WORDS else -2
            match[o.index] = (~cat & (phrases.semantic_id == SEMANTIC_ID[o.category])
                              & (phrases.colour == colour))
        seen = counts[:, 1:] >= min_pixels  # [R, O]
        visible[rows] |= (seen.astype(np.int64) @ match.astype(np.int64)) > 0
    return visible


def _row_counts(x: np.ndarray, n: int) -> np.ndarray:
    """Per-row counts of the values 0..n-1 of x [R, M]: [R, n]."""
    offset = np.arange(len(x))[:, None] * n  # [R, 1]
    return np.bincount((x + offset).ravel(), minlength=len(x) * n).reshape(len(x), n)


def frame_phrase_data(split: SplitData, env: NavEnv, vocab: Vocab | None = None, every: int = 2,
                      min_pixels: int = 12, chunk: int = 256) -> FramePhraseData:
    """Renders every `every`-th pose (and the last) of each ground-truth path of `split` and
    finds the landmark phrases in view.

    Episodes that share a `trajectory_id` share one path, rendered once; each of their
    instructions is paired with it.

    Args:
      split: a loaded split.
      env: a mono-camera env with `EnvConfig(semantic=True)`; its camera sets the frame size.
      vocab: the vocabulary the phrases are encoded with (the train split's); the split's own if
        None. It must be the split's (the instructions are already encoded with it).
      every: keep every `every`-th frame of a path.
      min_pixels: pixels a landmark must cover to count as visible.
      chunk: frames rendered at once.
    """
    if not env.config.semantic or env.config.views != "mono":
        raise ValueError("frame_phrase_data needs a mono-camera env with EnvConfig(semantic=True),"
                         f" got semantic={env.config.semantic}, views={env.config.views!r}")
    if every < 1 or min_pixels < 1:
        raise ValueError(f"every and min_pixels must be >= 1, got {every} and {min_pixels}")
    vocab = split.vocab if vocab is None else vocab
    if vocab != split.vocab:
        raise DatasetError(f"{episodes_file(split.data_dir, split.split)}: field "
                           "'instruction_vocab' differs from the vocabulary of the phrases")
    phrases = landmark_phrases(vocab)
    episode_path, first_episode = group_paths(split)  # [N], [K]
    poses, scene_of, frame_path, starts, lens = [], [], [], [], []
    total = 0
    for k, i in enumerate(first_episode):
        pose = path_poses(split, i)  # [n, 3]
        keep = np.unique(np.r_[np.arange(0, len(pose), every), len(pose) - 1])
        poses.append(pose[keep])
        scene_of.append(np.full(len(keep), split.scene_index[i], np.int32))
        frame_path.append(np.full(len(keep), k, np.int32))
        starts.append(total)
        lens.append(len(keep))
        total += len(keep)
    pose = np.concatenate(poses)  # [F, 3]
    frame_scene = np.concatenate(scene_of)  # [F]
    obs = render_frames(env, split.scenes, frame_scene, pose, chunk)
    visible = visible_phrases(phrases, obs["semantic"], obs["instance"], frame_scene,
                              split.houses, min_pixels)
    length = max(int(np.max(np.sum(split.instruction_tokens != PAD, 1), initial=1)), 1)
    return FramePhraseData(
        split=split.split, phrases=phrases, min_pixels=min_pixels, rgb=obs["rgb"],
        semantic=obs["semantic"], instance=obs["instance"], visible=visible, pose=pose,
        frame_scene=frame_scene, frame_path=np.concatenate(frame_path),
        path_start=np.asarray(starts, np.int32), path_len=np.asarray(lens, np.int32),
        episode_path=episode_path,
        instruction_tokens=np.ascontiguousarray(split.instruction_tokens[:, :length]),
    )


def extra_house_data(vocab: Vocab, house_config, num_houses: int, frames_per_house: int,
                     camera, seed: int = 0, min_pixels: int = 12, grid_resolution: float = 0.1,
                     agent_radius: float = 0.18, chunk: int = 256) -> FramePhraseData:
    """Frames in `num_houses` extra procedural houses, for pretraining the frame<->phrase part.

    A dataset's train split has few houses (10 in `small`), and a frame encoder trained on their
    frames alone learns those houses more than the categories (val_seen frame->landmark top-1
    0.77 against val_unseen 0.38). These houses come from the same generator with their own seed
    stream (`SeedSequence([seed, 0xE47A])`, apart from the dataset builder's `[seed, 0x5EED]`),
    so no val_unseen house is among them. Each frame stands at a random navigable cell; half of
    them face a random object of the house (yaw jittered by up to 30 deg), half a random heading.
    They carry no path and no instruction: `merge_frames` adds them to the frame<->phrase pool.
    """
    from phinav_jax.scenes.generator import generate_house
    from phinav_jax.scenes.mjcf import GeomBudget
    from phinav_jax.sim import batch

    if num_houses < 1 or frames_per_house < 1:
        raise ValueError(f"num_houses and frames_per_house must be >= 1, got {num_houses} and "
                         f"{frames_per_house}")
    seeds = np.random.SeedSequence([seed, 0xE47A]).generate_state(num_houses)
    houses = [generate_house(f"extra_{k:04d}", int(s), house_config) for k, s in enumerate(seeds)]
    budget = GeomBudget.fitting(houses)
    grid_shape = tuple(int(v) for v in np.max([h.grid.navigable.shape for h in houses], axis=0))
    scenes = batch.stack([batch.scene_from_house(h, budget, grid_shape) for h in houses])
    env = NavEnv(budget, EnvConfig(camera=camera, semantic=True, grid_resolution=grid_resolution),
                 agent_radius=agent_radius)
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0xE47B]))
    poses, scene_of = [], []
    for k, h in enumerate(houses):
        cells = np.argwhere(h.grid.navigable)  # [C, 2] (row, col)
        xy = h.grid.cell_to_world(cells[rng.integers(len(cells), size=frames_per_house)])
        yaw = rng.uniform(-np.pi, np.pi, frames_per_house)
        if h.objects:
            obj = np.array([h.objects[i].position[:2]
                            for i in rng.integers(len(h.objects), size=frames_per_house)])
            to_obj = np.arctan2(obj[:, 1] - xy[:, 1], obj[:, 0] - xy[:, 0])
            aim = rng.random(frames_per_house) < 0.5
            yaw = np.where(aim, to_obj + rng.uniform(-0.5, 0.5, frames_per_house), yaw)
        poses.append(np.concatenate([xy, yaw[:, None]], 1))
        scene_of.append(np.full(frames_per_house, k, np.int32))
    pose = np.concatenate(poses).astype(np.float32)  # [F, 3]
    frame_scene = np.concatenate(scene_of)  # [F]
    obs = render_frames(env, scenes, frame_scene, pose, chunk)
    phrases = landmark_phrases(vocab)
    visible = visible_phrases(phrases, obs["semantic"], obs["instance"], frame_scene, houses,
                              min_pixels)
    empty = np.zeros(0, np.int32)
    return FramePhraseData(
        split="extra_houses", phrases=phrases, min_pixels=min_pixels, rgb=obs["rgb"],
        semantic=obs["semantic"], instance=obs["instance"], visible=visible, pose=pose,
        frame_scene=frame_scene, frame_path=np.full(len(pose), -1, np.int32),
        path_start=empty, path_len=empty, episode_path=empty,
        instruction_tokens=np.zeros((0, 1), np.int32))


def merge_frames(data: FramePhraseData, extra: FramePhraseData) -> FramePhraseData:
    """`data` with `extra`'s frames appended to its frame<->phrase pool (paths unchanged: they
    index the first frames). The phrases must be the same (one vocabulary)."""
    if data.phrases.texts != extra.phrases.texts:
        raise ValueError("merge_frames: the two frame sets were built with different phrases")
    if data.rgb.shape[1:] != extra.rgb.shape[1:]:
        raise ValueError(f"merge_frames: frame shapes differ: {data.rgb.shape[1:]} and "
                         f"{extra.rgb.shape[1:]}")
    cat = lambda a, b: np.concatenate([a, b])  # noqa: E731
    return dataclasses.replace(
        data, rgb=cat(data.rgb, extra.rgb), semantic=cat(data.semantic, extra.semantic),
        instance=cat(data.instance, extra.instance), visible=cat(data.visible, extra.visible),
        pose=cat(data.pose, extra.pose),
        frame_scene=cat(data.frame_scene, np.full(extra.num_frames, -1, np.int32)),
        frame_path=cat(data.frame_path, np.full(extra.num_frames, -1, np.int32)))


# LOSS AND TRAINING

