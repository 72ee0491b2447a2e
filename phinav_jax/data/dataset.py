"""Loading a built dataset split into env-ready arrays, each episode checked against its house.

`load_split` reads `{split}/{split}.json.gz`, `{split}/{split}_gt.json.gz` (or the flat files of a
format version 1 dataset: `r2r_format.split_files`) and the scenes they name, computes each
goal's geodesic field (its pockets filled: `sim.geodesic.fill_pockets`), and rejects starts inside
obstacles and unreachable goals with an error that names the file, the episode and the field.
`assemble_split` does the same for episodes read elsewhere (`data.r2r_ce`).
"""

from __future__ import annotations

import dataclasses
import json
import zipfile
from pathlib import Path

import numpy as np

from phinav_jax.data.r2r_format import (
    CONVERT_COMMAND,
    FORMAT_VERSION,
    READ_VERSIONS,
    DatasetError,
    drop_repeats,
    read_episodes,
    read_gt,
    split_files,
)
from phinav_jax.data.vocab import Vocab
from phinav_jax.scenes.house import House, house_from_metadata
from phinav_jax.scenes.mjcf import CameraConfig, GeomBudget
from phinav_jax.sim import batch, geodesic
from phinav_jax.sim.env import Episode, Scene, quat_xyzw_to_yaw


@dataclasses.dataclass(frozen=True)
class Manifest:
    preset: str
    style: str
    seed: int
    budget: GeomBudget
    grid_shape: tuple[int, int]
    grid_resolution: float
    agent_radius: float
    camera: CameraConfig
    stats: dict
    format_version: int = FORMAT_VERSION


def read_manifest(data_dir: str | Path) -> Manifest:
    """The `dataset.json` of a dataset folder, its `format_version` one that `READ_VERSIONS`
    holds.

    Args:
      data_dir: the dataset folder.

    Returns:
      The manifest.

    Raises:
      DatasetError: a missing or malformed manifest, or a format version this code cannot read
        (a newer one; an older one names `experiments.convert_dataset`).
    """
    path = Path(data_dir) / "dataset.json"
    if not path.exists():
        raise DatasetError(f"{path}: not found; is {data_dir} a dataset built by "
                           "`python -m experiments.build_dataset`?")
    try:
        m = json.loads(path.read_text())
        version = m["format_version"]
        if not isinstance(version, int) or isinstance(version, bool) or version < 1:
            raise DatasetError(f"{path}: field 'format_version': {version!r} is not a version "
                               f"number (this code writes {FORMAT_VERSION})")
        if version > FORMAT_VERSION:
            raise DatasetError(
                f"{path}: field 'format_version': {version} is newer than this code reads "
                f"({', '.join(map(str, READ_VERSIONS))}); update phinav_jax")
        if version not in READ_VERSIONS:
            raise DatasetError(
                f"{path}: field 'format_version': version {version} is no longer read; convert "
                f"it with `{CONVERT_COMMAND.format(src=data_dir, dst=str(data_dir) + '_v2')}`")
        return Manifest(
            preset=m["preset"], style=m["style"], seed=int(m["seed"]),
            budget=GeomBudget(**m["budget"]), grid_shape=tuple(m["grid_shape"]),
            grid_resolution=float(m["grid_resolution"]), agent_radius=float(m["agent_radius"]),
            camera=CameraConfig(**m["camera"]), stats=m, format_version=version,
        )
    except (json.JSONDecodeError, KeyError, TypeError) as e:
        raise DatasetError(f"{path}: malformed manifest ({type(e).__name__}: {e})") from e


def require_current(data_dir: str | Path, what: str) -> Manifest:
    """The manifest of `data_dir`, refusing a dataset of an older format version (which can be
    read but not written into): the error names the conversion command.

    Args:
      data_dir: the dataset folder.
      what: what would be written ("adding train_aug").

    Returns:
      The manifest (its format_version FORMAT_VERSION).
    """
    manifest = read_manifest(data_dir)
    if manifest.format_version != FORMAT_VERSION:
        cmd = CONVERT_COMMAND.format(src=data_dir, dst=f"{data_dir}_v{FORMAT_VERSION}")
        raise DatasetError(
            f"{Path(data_dir) / 'dataset.json'}: field 'format_version': {what} needs version "
            f"{FORMAT_VERSION}, this dataset is version {manifest.format_version}; convert it "
            f"first with `{cmd}`")
    return manifest


def load_house(data_dir: str | Path, scene_id: str, where: str = "") -> House:
    """The house metadata and grids of `scene_id` (a path relative to the dataset folder)."""
    xml = Path(data_dir) / scene_id
    base = xml.with_suffix("")
    for f in (xml, base.with_suffix(".json"), base.with_suffix(".npz")):
        if not f.exists():
            raise DatasetError(
                f"{where}field 'scene_id': unknown scene {scene_id!r} ({f} not found)")
    try:
        with np.load(base.with_suffix(".npz")) as arrays:
            return house_from_metadata(json.loads(base.with_suffix(".json").read_text()),
                                       dict(arrays))
    except (OSError, ValueError, KeyError, zipfile.BadZipFile) as e:  # JSONDecodeError: ValueError
        raise DatasetError(f"{where}field 'scene_id': scene {scene_id!r} is unreadable "
                           f"({type(e).__name__}: {e}); rebuild the dataset") from e


@dataclasses.dataclass
class SplitData:
    """One split as arrays (N episodes, S scenes); `episode_batch` builds env inputs."""

    data_dir: Path
    split: str
    manifest: Manifest
    episodes: list[dict]
    gt: dict[str, dict]
    vocab: Vocab
    houses: list[House]  # [S]
    scenes: Scene  # leaves [S, ...]
    scene_index: np.ndarray  # [N] i32
    start_position: np.ndarray  # [N, 3] f32
    start_yaw: np.ndarray  # [N] f32
    goal_position: np.ndarray  # [N, 3] f32
    fields: np.ndarray  # [U, Hg, Wg] f32 geodesic field of each distinct goal
    field_index: np.ndarray  # [N] i32 row of `fields` for each episode
    instruction_tokens: np.ndarray  # [N, L] i32
    reference: np.ndarray  # [N, R, 3] f32 gt locations without repeats, padded with the last
    reference_len: np.ndarray  # [N] i32
    geodesic_distance: np.ndarray  # [N] f32, start to goal

    def __len__(self) -> int:
        return len(self.episodes)

    def episode_batch(self, idx: np.ndarray) -> Episode:
        """Env input for episodes `idx` [B] (numpy leaves, leading axis B)."""
        idx = np.asarray(idx)
        scene = Scene(**{f.name: getattr(self.scenes, f.name)[self.scene_index[idx]]
                         for f in dataclasses.fields(Scene)})
        return Episode(scene=scene, start_position=self.start_position[idx],
                       start_yaw=self.start_yaw[idx], goal_position=self.goal_position[idx],
                       geodesic=self.fields[self.field_index[idx]])


def parse_vocab(vocab_json, path) -> Vocab:
    """The `instruction_vocab` of the episodes file `path`, or a DatasetError naming it."""
    try:
        return Vocab.from_json(vocab_json)
    except ValueError as e:
        raise DatasetError(f"{path}: field 'instruction_vocab': {e}") from e


def load_split(data_dir: str | Path, split: str) -> SplitData:
    """One split of a dataset built by `experiments.build_dataset` (format version 1 or 2).

    Args:
      data_dir: the dataset folder.
      split: one of `r2r_format.SPLITS` or `AUG_SPLIT`.

    Returns:
      The split's arrays, every episode checked against its house.
    """
    data_dir = Path(data_dir)
    manifest = read_manifest(data_dir)
    episodes, vocab_json = read_episodes(data_dir, split)
    path, gt_path = split_files(data_dir, split)
    vocab = parse_vocab(vocab_json, path)
    gt = read_gt(data_dir, split)
    return assemble_split(data_dir, split, manifest, episodes, gt, vocab, path, gt_path)


def assemble_split(data_dir: Path, split: str, manifest: Manifest, episodes: list[dict],
                   gt: dict[str, dict], vocab: Vocab, path: Path, gt_path: Path | None,
                   gt_required: bool = True) -> SplitData:
    """SplitData of validated episodes in this env's frame whose `scene_id`s are scene files of
    `data_dir`.

    Args:
      data_dir: the folder the scene ids are relative to (with its `dataset.json`).
      split: the split's name.
      manifest: `data_dir`'s manifest (geom budget, grid shape).
      episodes: R2R-CE episode objects (z-up positions, yaw quaternions about z); an episode
        without `info.geodesic_distance` gets the one of its goal's geodesic field.
      gt: `{episode_id: {actions, forward_steps, locations}}`.
      vocab: the vocabulary of the instruction tokens.
      path: the episodes file, for messages.
      gt_path: the gt file, for messages.
      gt_required: False: an episode missing from `gt` takes its `reference_path` as reference.

    Returns:
      The split.
    """
    if not episodes:
        raise DatasetError(f"{path}: holds no episodes")
    for ep in episodes:  # ids into the vocabulary's embedding (a larger one would be clipped)
        bad = [t for t in ep["instruction"]["instruction_tokens"] if t >= len(vocab)]
        if bad:
            raise DatasetError(f"{path}: episode {ep['episode_id']}: field "
                               f"'instruction.instruction_tokens' holds {bad[0]}, past the "
                               f"vocabulary of {len(vocab)} tokens")
    scene_ids = sorted({ep["scene_id"] for ep in episodes})
    houses, scene_of = [], {}
    for sid in scene_ids:
        first = next(ep for ep in episodes if ep["scene_id"] == sid)
        houses.append(load_house(data_dir, sid, f"{path}: episode {first['episode_id']}: "))
        scene_of[sid] = len(houses) - 1
    gs = manifest.grid_shape
    scenes = batch.stack([batch.scene_from_house(h, manifest.budget, gs) for h in houses])
    n = len(episodes)
    scene_index = np.array([scene_of[ep["scene_id"]] for ep in episodes], np.int32)
    start = np.array([ep["start_position"] for ep in episodes], np.float32).reshape(n, 3)
    yaw = np.array([quat_xyzw_to_yaw(ep["start_rotation"]) for ep in episodes], np.float32)
    goal = np.array([ep["goals"][0]["position"] for ep in episodes], np.float32).reshape(n, 3)
    fields_parts, field_index, n_fields = [], np.zeros(n, np.int32), 0
    start_geo = np.zeros(n, np.float32)  # [N] the goal field at each start
    for s, house in enumerate(houses):
        members = np.nonzero(scene_index == s)[0]
        if members.size == 0:
            continue
        grid = house.grid
        for i in members:  # starts and goals must be where the agent can stand
            for field, xy in (("start_position", start[i, :2]), ("goals[0].position", goal[i, :2])):
                r, c = grid.world_to_cell(xy)
                h_, w_ = grid.navigable.shape
                if not (0 <= r < h_ and 0 <= c < w_ and grid.navigable[r, c]):
                    raise DatasetError(
                        f"{path}: episode {episodes[i]['episode_id']}: field {field!r} "
                        f"{np.round(xy, 3).tolist()} is inside a wall or obstacle of "
                        f"{house.scene_id} (or outside the house)"
                    )
        uniq, inv = np.unique(goal[members, :2], axis=0, return_inverse=True)
        part = batch.goal_fields(house, uniq, gs, fill=False)  # the graph's own reach, checked
        fields_parts.append(geodesic.fill_pockets(part, grid.navigable, grid.resolution))
        field_index[members] = n_fields + inv.ravel()
        n_fields += len(uniq)
        for i, u in zip(members, inv.ravel()):
            r, c = grid.world_to_cell(start[i, :2])
            if part[u, r, c] >= geodesic.UNREACHABLE:
                raise DatasetError(
                    f"{path}: episode {episodes[i]['episode_id']}: field 'goals[0].position': "
                    f"goal {goal[i, :2].round(3).tolist()} is unreachable from the start"
                )
            start_geo[i] = part[u, r, c]
    tokens = [ep["instruction"]["instruction_tokens"] for ep in episodes]
    max_len = max([len(t) for t in tokens] + [1])
    instruction_tokens = np.zeros((n, max_len), np.int32)
    for i, t in enumerate(tokens):
        instruction_tokens[i, : len(t)] = t
    refs = []
    for ep in episodes:
        g = gt.get(str(ep["episode_id"]))
        if g is not None:
            points = g["locations"]
        elif not gt_required:
            points = ep["reference_path"]
        else:
            raise DatasetError(f"{gt_path}: episode {ep['episode_id']}: "
                               "missing from the ground truth")
        if not isinstance(points, list) or not points or not all(
                isinstance(p, list) and len(p) == 3 and all(
                    isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v)
                    for v in p) for p in points):
            field = "locations" if g is not None else "reference_path"
            raise DatasetError(f"{gt_path if g is not None else path}: episode "
                               f"{ep['episode_id']}: field '{field}' must be a non-empty list "
                               "of [x, y, z] finite numbers")
        # version 1 stored a position per action: the reference keeps each place once
        refs.append(np.asarray(drop_repeats(points), np.float32).reshape(-1, 3))
    r_max = max(len(r) for r in refs)
    reference = np.stack([np.concatenate([r, np.repeat(r[-1:], r_max - len(r), 0)]) for r in refs])
    geo = np.array([ep.get("info", {}).get("geodesic_distance", start_geo[i])
                    for i, ep in enumerate(episodes)], np.float32)
    return SplitData(
        data_dir=data_dir, split=split, manifest=manifest, episodes=episodes, gt=gt, vocab=vocab,
        houses=houses, scenes=scenes, scene_index=scene_index, start_position=start,
        start_yaw=yaw, goal_position=goal, fields=np.concatenate(fields_parts),
        field_index=field_index, instruction_tokens=instruction_tokens,
        reference=reference, reference_len=np.array([len(r) for r in refs], np.int32),
        geodesic_distance=geo,
    )


def path_key(ep: dict) -> str | int:
    """The path an episode follows: its `trajectory_id`, or "episode <episode_id>" without one
    (a path of its own)."""
    return ep.get("trajectory_id", f"episode {ep['episode_id']}")


def group_paths(split: SplitData) -> tuple[np.ndarray, list[int]]:
    """Episodes that share a `trajectory_id` (R2R's several instructions of one path) share one
    path: (episode_path [N] i32, the path of each episode; the first episode of each path [K], in
    the order the paths first appear). An episode without a trajectory_id is a path of its own."""
    path_of: dict = {}
    episode_path = np.zeros(len(split), np.int32)
    first: list[int] = []
    for i, ep in enumerate(split.episodes):
        key = path_key(ep)
        if key not in path_of:
            path_of[key] = len(first)
            first.append(i)
        episode_path[i] = path_of[key]
    return episode_path, first


def subset_split(split: SplitData, idx: np.ndarray, name: str) -> SplitData:
    """Episodes `idx` [n] of `split` (scenes, houses and geodesic fields kept whole, so that the
    episodes' indices into them stay valid), named `name`."""
    idx = np.asarray(idx, np.int64)
    if idx.ndim != 1 or (idx.size and (idx.min() < 0 or idx.max() >= len(split))):
        raise ValueError(f"subset of {split.split}: indices must be in [0, {len(split)})")
    per_episode = ("scene_index", "start_position", "start_yaw", "goal_position", "field_index",
                   "instruction_tokens", "reference", "reference_len", "geodesic_distance")
    return dataclasses.replace(split, split=name,
                               episodes=[split.episodes[int(i)] for i in idx],
                               **{f: getattr(split, f)[idx] for f in per_episode})


def merge_splits(a: SplitData, b: SplitData) -> SplitData:
    """One training pool of two splits of the same dataset (e.g. train and train_aug): episode
    i < len(a) is a's, the rest b's. The vocabularies must be the same; b's ground-truth keys
    become "<b.split>/<episode_id>", and so do b's trajectory ids ("<b.split>/<trajectory_id>"),
    since each split numbers its paths from 1 and `group_paths` must not join a path of a with
    one of b."""
    if a.vocab.itos != b.vocab.itos:
        raise DatasetError(f"{split_files(b.data_dir, b.split)[0]}: field 'instruction_vocab' "
                           f"differs from {a.split}'s; the pairs must share one vocabulary")
    if a.manifest.budget != b.manifest.budget or a.manifest.grid_shape != b.manifest.grid_shape:
        raise DatasetError(f"{a.split} and {b.split} come from different datasets")

    def pad(x: np.ndarray, n: int, edge: bool) -> np.ndarray:
        widths = [(0, 0), (0, n - x.shape[1])] + [(0, 0)] * (x.ndim - 2)
        return np.pad(x, widths, mode="edge" if edge else "constant")

    length = max(a.instruction_tokens.shape[1], b.instruction_tokens.shape[1])
    refs = max(a.reference.shape[1], b.reference.shape[1])
    cat = np.concatenate
    return SplitData(
        data_dir=a.data_dir, split=f"{a.split}+{b.split}", manifest=a.manifest,
        episodes=a.episodes + [{**ep, "trajectory_id": f"{b.split}/{path_key(ep)}"}
                               for ep in b.episodes],
        gt=a.gt | {f"{b.split}/{k}": v for k, v in b.gt.items()}, vocab=a.vocab,
        houses=a.houses + b.houses,
        scenes=concat_scenes(a.scenes, b.scenes),
        scene_index=cat([a.scene_index, b.scene_index + len(a.houses)]),
        start_position=cat([a.start_position, b.start_position]),
        start_yaw=cat([a.start_yaw, b.start_yaw]),
        goal_position=cat([a.goal_position, b.goal_position]),
        fields=cat([a.fields, b.fields]),
        field_index=cat([a.field_index, b.field_index + len(a.fields)]),
        instruction_tokens=cat([pad(a.instruction_tokens, length, False),
                                pad(b.instruction_tokens, length, False)]),
        reference=cat([pad(a.reference, refs, True), pad(b.reference, refs, True)]),
        reference_len=cat([a.reference_len, b.reference_len]),
        geodesic_distance=cat([a.geodesic_distance, b.geodesic_distance]),
    )


def concat_scenes(a: Scene, b: Scene) -> Scene:
    """Two stacked Scenes [Sa] and [Sb] as one [Sa + Sb] (numpy leaves)."""
    return Scene(**{f.name: np.concatenate([getattr(a, f.name), getattr(b, f.name)])
                    for f in dataclasses.fields(Scene)})
