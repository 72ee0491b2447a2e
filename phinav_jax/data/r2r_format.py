"""VLN-CE's R2R-CE file format: `{split}/{split}.json.gz` episodes and `{split}/{split}_gt.json.gz`
ground truth, read and written.

Layout (format version 2, VLN-CE's): `dataset.json`, `scenes/`, and one folder per split holding
`{split}.json.gz` and `{split}_gt.json.gz`. Version 1 datasets kept the two files flat in the
dataset folder; `split_files` finds either (`python -m experiments.convert_dataset` rewrites an
old one). The gt `locations` hold no consecutive repeats (a turn or STOP does not move the
agent), as R2R-CE's reference paths; `per_action_locations` expands them back to one position per
action.

Writing is atomic (a temporary name, then rename) and byte-deterministic (sorted keys, gzip
mtime 0). Reading validates every field and names the file, the episode and the field on error.
"""

from __future__ import annotations

import gzip
import json
import math
import os
import zlib
from pathlib import Path
from typing import Any

from phinav_jax.files import atomic_write_bytes  # noqa: F401  (re-exported: its old home)

# test last: the builder draws its houses, paths and texts after the others' (issue 42)
SPLITS = ("train", "val_seen", "val_unseen", "test")
AUG_SPLIT = "train_aug"  # the augmentation pairs (`builder.build_augmentation`), EnvDrop's place
FORMAT_VERSION = 2  # dataset.json's `format_version`: 2 = VLN-CE's layout, habitat's vocabulary
READ_VERSIONS = (1, 2)  # versions `load_split` reads (1: flat files, upper-case special tokens)
CONVERT_COMMAND = "python -m experiments.convert_dataset --data_dir={src} --out_dir={dst}"
FORWARD_ACTION = 1  # VLN-CE's MOVE_FORWARD (phinav_jax.sim.env.FORWARD)


class DatasetError(ValueError):
    """A dataset file is missing, truncated, malformed or inconsistent."""


def dumps_json(obj: Any) -> bytes:
    return json.dumps(obj, sort_keys=True, separators=(",", ":")).encode()


def write_report(path: str | os.PathLike, obj: Any, sort_keys: bool = False,
                 ensure_ascii: bool = True) -> None:
    """Writes a human-read JSON report (indented, newline-terminated, UTF-8) atomically;
    `ensure_ascii=False` keeps symbols such as the paper's Φ and λ readable in the file."""
    text = json.dumps(obj, indent=1, sort_keys=sort_keys, ensure_ascii=ensure_ascii) + "\n"
    atomic_write_bytes(path, text.encode())


def write_json_gz(path: str | os.PathLike, obj: Any) -> None:
    atomic_write_bytes(path, gzip.compress(dumps_json(obj), compresslevel=6, mtime=0))


def read_json_gz(path: str | os.PathLike) -> Any:
    path = Path(path)
    if not path.exists():
        raise DatasetError(f"{path}: file not found")
    try:
        raw = gzip.decompress(path.read_bytes())
    except (EOFError, gzip.BadGzipFile, zlib.error, OSError) as e:
        raise DatasetError(f"{path}: not a complete gzip file ({e})") from e
    try:
        return json.loads(raw)
    except json.JSONDecodeError as e:
        raise DatasetError(
            f"{path}: malformed JSON at line {e.lineno} column {e.colno}: {e.msg}") from e


def split_files(data_dir: str | os.PathLike, split: str) -> tuple[Path, Path]:
    """The episodes and ground-truth files of `split`: VLN-CE's `{split}/{split}.json.gz` and
    `{split}/{split}_gt.json.gz`, or the flat `{split}.json.gz` and `{split}_gt.json.gz` of a
    format version 1 dataset when only those exist.

    Args:
      data_dir: the dataset folder.
      split: a split name.

    Returns:
      (episodes file, gt file); the new layout's paths when neither layout has the episodes.
    """
    root = Path(data_dir)
    nested = (root / split / f"{split}.json.gz", root / split / f"{split}_gt.json.gz")
    flat = (root / f"{split}.json.gz", root / f"{split}_gt.json.gz")
    if not nested[0].exists() and flat[0].exists():
        return flat
    return nested


def episodes_file(data_dir: str | os.PathLike, split: str) -> Path:
    """`split_files(data_dir, split)[0]`: the file a message about the split's episodes names."""
    return split_files(data_dir, split)[0]


def gt_file(data_dir: str | os.PathLike, split: str) -> Path:
    """`split_files(data_dir, split)[1]`: the split's ground-truth file."""
    return split_files(data_dir, split)[1]


def drop_repeats(points: Any) -> list[list[float]]:
    """`points` [T, 3] without consecutive repeated positions (the first of each run kept).

    Args:
      points: positions, a list of [x, y, z] or an array.

    Returns:
      [K, 3] as lists, K >= 1 when T >= 1; a single point stays a single point.
    """
    out: list[list[float]] = []
    for p in points:
        p = [float(v) for v in p]
        if not out or p != out[-1]:
            out.append(p)
    return out


def per_action_locations(g: dict, where: str = "") -> list[list[float]]:
    """The position before each action and after the last, [len(actions) + 1, 3], of one gt
    record: `locations` as stored by format version 1 (already one per action), or without
    repeats (version 2, R2R-CE), where each FORWARD moves to the next location and every other
    action stays.

    Args:
      g: `{actions, forward_steps, locations}`.
      where: a prefix for the error ("file: episode 3: ").

    Returns:
      The positions as lists.

    Raises:
      DatasetError: when the locations do not fit the actions either way (a FORWARD that hit a
        wall and did not move leaves fewer locations than FORWARD steps).
    """
    if "actions" not in g:
        raise DatasetError(f"{where}the ground truth has no field 'actions' to place the "
                           "locations by")
    loc, actions = g["locations"], g["actions"]
    if len(loc) == len(actions) + 1:
        return [[float(v) for v in p] for p in loc]
    n_fwd = sum(a == FORWARD_ACTION for a in actions)
    if len(loc) != n_fwd + 1:
        raise DatasetError(
            f"{where}field 'locations' has {len(loc)} entries; expected one per action plus one "
            f"({len(actions) + 1}) or one per FORWARD plus the start ({n_fwd + 1})")
    out, k = [], 0
    out.append([float(v) for v in loc[0]])
    for a in actions:
        k += a == FORWARD_ACTION
        out.append([float(v) for v in loc[k]])
    return out


def _number(v: Any) -> bool:
    """A finite int or float (not a bool, NaN or infinity)."""
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _vec(path, eid, field, value, n) -> list[float]:
    if not isinstance(value, list) or len(value) != n or not all(map(_number, value)):
        raise DatasetError(
            f"{path}: episode {eid}: field {field!r} must be {n} finite numbers, got {value!r}")
    return [float(v) for v in value]


def check_reference_path(path, eid, ref) -> None:
    """A `reference_path` is a non-empty list of [x, y, z] finite numbers, else a DatasetError
    naming `path`, the episode `eid` and the field."""
    if not isinstance(ref, list) or not ref:
        raise DatasetError(
            f"{path}: episode {eid}: field 'reference_path' must be a non-empty list")
    for k, p in enumerate(ref):
        _vec(path, eid, f"reference_path[{k}]", p, 3)


def validate_episode(path: Path, ep: Any, index: int) -> dict[str, Any]:
    """Checks one episode's structure; returns it unchanged."""
    if not isinstance(ep, dict):
        raise DatasetError(f"{path}: episodes[{index}] is not an object")
    eid = ep.get("episode_id", f"#{index}")
    for field in ("episode_id", "trajectory_id", "scene_id", "start_position", "start_rotation",
                  "goals", "instruction", "reference_path", "info"):
        if field not in ep:
            raise DatasetError(f"{path}: episode {eid}: missing field {field!r}")
    if not isinstance(ep["episode_id"], (int, str)) or isinstance(ep["episode_id"], bool):
        raise DatasetError(f"{path}: episodes[{index}]: field 'episode_id' must be an integer or "
                           f"a string, got {ep['episode_id']!r}")
    if not isinstance(ep["scene_id"], str) or not ep["scene_id"]:
        raise DatasetError(
            f"{path}: episode {eid}: field 'scene_id' must be a path, got {ep['scene_id']!r}")
    _vec(path, eid, "start_position", ep["start_position"], 3)
    if not any(_vec(path, eid, "start_rotation", ep["start_rotation"], 4)):
        raise DatasetError(f"{path}: episode {eid}: field 'start_rotation' is the zero "
                           "quaternion (expected a unit quaternion x, y, z, w)")
    goals = ep["goals"]
    if not isinstance(goals, list) or not goals or not isinstance(goals[0], dict):
        raise DatasetError(f"{path}: episode {eid}: field 'goals' must be a non-empty list")
    _vec(path, eid, "goals[0].position", goals[0].get("position"), 3)
    radius = goals[0].get("radius")
    if not _number(radius) or radius <= 0:
        raise DatasetError(f"{path}: episode {eid}: field 'goals[0].radius' must be a positive "
                           f"number, got {radius!r}")
    ins = ep["instruction"]
    if not isinstance(ins, dict) or not isinstance(ins.get("instruction_text"), str):
        raise DatasetError(f"{path}: episode {eid}: field 'instruction.instruction_text' missing")
    if not ins["instruction_text"].strip():
        raise DatasetError(f"{path}: episode {eid}: field 'instruction.instruction_text' is empty")
    tokens = ins.get("instruction_tokens")
    if not isinstance(tokens, list):
        raise DatasetError(f"{path}: episode {eid}: field 'instruction.instruction_tokens' missing")
    if not tokens or not all(isinstance(t, int) and not isinstance(t, bool) and t >= 0
                             for t in tokens):
        raise DatasetError(f"{path}: episode {eid}: field 'instruction.instruction_tokens' must "
                           f"be a non-empty list of token ids >= 0, got {tokens[:8]!r}")
    check_reference_path(path, eid, ep["reference_path"])
    if (not isinstance(ep["info"], dict) or not _number(ep["info"].get("geodesic_distance"))
            or ep["info"]["geodesic_distance"] < 0):
        raise DatasetError(f"{path}: episode {eid}: field 'info.geodesic_distance' missing or "
                           "not a finite number >= 0")
    return ep


def read_episodes(data_dir: str | os.PathLike, split: str) -> tuple[list[dict], dict]:
    """The validated episodes and the `instruction_vocab` of a split's episodes file.

    Args:
      data_dir: the dataset folder (either layout: `split_files`).
      split: one of SPLITS or AUG_SPLIT.

    Returns:
      (episodes, the `instruction_vocab` object as stored).
    """
    if split not in SPLITS + (AUG_SPLIT,):
        raise DatasetError(f"unknown split {split!r}; expected one of {SPLITS + (AUG_SPLIT,)}")
    path = episodes_file(data_dir, split)
    if not path.exists():
        hint = (" (build it with `python -m experiments.build_dataset --augment_only "
                f"--out_dir={data_dir}`)" if split == AUG_SPLIT else "")
        raise DatasetError(f"{path}: split {split!r} is missing from dataset {data_dir}{hint}")
    blob = read_json_gz(path)
    if not isinstance(blob, dict) or "episodes" not in blob:
        raise DatasetError(f"{path}: top level must be an object with 'episodes'")
    if "instruction_vocab" not in blob:
        raise DatasetError(f"{path}: missing field 'instruction_vocab'")
    if not isinstance(blob["episodes"], list):
        raise DatasetError(f"{path}: field 'episodes' must be a list")
    eps = [validate_episode(path, ep, i) for i, ep in enumerate(blob["episodes"])]
    ids = [ep["episode_id"] for ep in eps]
    if len(set(map(str, ids))) != len(ids):
        raise DatasetError(f"{path}: duplicate episode_id values")
    return eps, blob["instruction_vocab"]


def read_gt(data_dir: str | os.PathLike, split: str) -> dict[str, dict]:
    """`{episode_id: {actions, forward_steps, locations}}` of a split, validated.

    Args:
      data_dir: the dataset folder (either layout: `split_files`).
      split: the split name.

    Returns:
      The records as stored (`locations` dense in version 1, without repeats in version 2).
    """
    return validate_gt(gt_file(data_dir, split))


def validate_gt(path: str | os.PathLike) -> dict[str, dict]:
    """Reads and checks a `{split}_gt.json.gz` file (see `read_gt`)."""
    path = Path(path)
    gt = read_json_gz(path)
    if not isinstance(gt, dict):
        raise DatasetError(f"{path}: top level must be an object keyed by episode_id")
    for eid, g in gt.items():
        for field in ("actions", "forward_steps", "locations"):
            if not isinstance(g, dict) or field not in g:
                raise DatasetError(f"{path}: episode {eid}: missing field {field!r}")
        if not isinstance(g["actions"], list) or not isinstance(g["locations"], list):
            raise DatasetError(f"{path}: episode {eid}: fields 'actions' and 'locations' must be "
                               "lists")
        bad = [a for a in g["actions"] if not isinstance(a, int) or not 0 <= a <= 3]
        if bad:
            raise DatasetError(
                f"{path}: episode {eid}: field 'actions' holds {bad[0]!r}, not one of 0..3 "
                "(STOP, FORWARD, TURN_LEFT, TURN_RIGHT)"
            )
        loc = g["locations"]
        if not isinstance(loc, list) or not loc:
            raise DatasetError(f"{path}: episode {eid}: field 'locations' must be a non-empty list")
        for k, p in enumerate(loc):
            _vec(path, eid, f"locations[{k}]", p, 3)
        if len(loc) > len(g["actions"]) + 1:
            raise DatasetError(
                f"{path}: episode {eid}: field 'locations' has {len(loc)} entries, more than "
                f"the {len(g['actions'])} actions can visit")
    return gt
