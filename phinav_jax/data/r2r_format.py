"""VLN-CE's R2R-CE file format: `{split}.json.gz` episodes and `{split}_gt.json.gz`, read and
written.

Writing is atomic (a temporary name, then rename) and byte-deterministic (sorted keys, gzip
mtime 0). Reading validates every field and names the file, the episode and the field on error.
"""

from __future__ import annotations

import gzip
import json
import math
import os
import tempfile
import zlib
from pathlib import Path
from typing import Any

SPLITS = ("train", "val_seen", "val_unseen")
AUG_SPLIT = "train_aug"  # the augmentation pairs (`builder.build_augmentation`), EnvDrop's place


class DatasetError(ValueError):
    """A dataset file is missing, truncated, malformed or inconsistent."""


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Writes `data` to `path` through a temporary file in the same folder and a rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; give the usual file mode
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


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


def _number(v: Any) -> bool:
    """A finite int or float (not a bool, NaN or infinity)."""
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _vec(path, eid, field, value, n) -> list[float]:
    if not isinstance(value, list) or len(value) != n or not all(map(_number, value)):
        raise DatasetError(
            f"{path}: episode {eid}: field {field!r} must be {n} finite numbers, got {value!r}")
    return [float(v) for v in value]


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
    ref = ep["reference_path"]
    if not isinstance(ref, list) or not ref:
        raise DatasetError(
            f"{path}: episode {eid}: field 'reference_path' must be a non-empty list")
    for k, p in enumerate(ref):
        _vec(path, eid, f"reference_path[{k}]", p, 3)
    if (not isinstance(ep["info"], dict) or not _number(ep["info"].get("geodesic_distance"))
            or ep["info"]["geodesic_distance"] < 0):
        raise DatasetError(f"{path}: episode {eid}: field 'info.geodesic_distance' missing or "
                           "not a finite number >= 0")
    return ep


def read_episodes(data_dir: str | os.PathLike, split: str) -> tuple[list[dict], dict]:
    """The validated episodes and the `instruction_vocab` of `data_dir/{split}.json.gz`."""
    if split not in SPLITS + (AUG_SPLIT,):
        raise DatasetError(f"unknown split {split!r}; expected one of {SPLITS + (AUG_SPLIT,)}")
    path = Path(data_dir) / f"{split}.json.gz"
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
    """`{episode_id: {actions, forward_steps, locations}}`, validated."""
    path = Path(data_dir) / f"{split}_gt.json.gz"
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
        if (len(g["locations"]) != len(g["actions"]) + 1
                and len(g["locations"]) != len(g["actions"])):
            raise DatasetError(f"{path}: episode {eid}: 'locations' and 'actions' lengths disagree")
    return gt
