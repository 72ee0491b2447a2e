"""Reading genuine R2R-CE / RxR-CE episode files (VLN-CE's, habitat's frame) into `SplitData`,
on this project's houses.

Frames. habitat is y-up: x right, y up, z backward (the agent at identity rotation faces -z), and
`start_rotation` is a quaternion [x, y, z, w] about +y. This env is z-up: x, y on the floor, z up,
yaw about +z measured from +x (`sim.env.yaw_to_quat_xyzw`: [0, 0, sin(yaw/2), cos(yaw/2)]). The
map is the rotation by +90 degrees about x (determinant +1, so headings keep their sense):

    (x, y, z)_ours = (x_h, -z_h, y_h)        (x_h, y_h, z_h) = (x, z, -y)_ours

habitat's forward -z_h becomes +y_ours, so a heading of theta about +y_h (forward
(-sin theta, 0, -cos theta) in habitat) faces (-sin theta, cos theta) here:

    yaw = theta + pi/2,    habitat [0, sin(theta/2), 0, cos(theta/2)] = [0, sin(yaw/2 - pi/4), 0,
                                                                          cos(yaw/2 - pi/4)]

`habitat_quat_to_yaw` takes the forward vector of any unit quaternion (not only one about +y)
and projects it on the floor.

Scenes. VLN-CE's `scene_id` names a Matterport mesh ("mp3d/<scan>/<scan>.glb"); this code renders
only its own MJCF houses, so each scene id must name one of the dataset folder's houses: either
its own path ("scenes/train_000.xml") or any path whose stem is a house's name
("mp3d/train_000/train_000.glb" -> `scenes/train_000.xml` with its `.json` and `.npz`).

RxR-CE. Its `instruction` holds `instruction_text` and `language` (and `timed_instruction`, ...)
but no `instruction_tokens`, and its files carry no `instruction_vocab`: the texts are then
encoded with the dataset's train vocabulary (`phinav_jax.data.vocab.tokenize`, made for English:
other scripts are split where their combining marks are). `languages` keeps some languages only.
A file without a gt file beside it (`{name}_gt.json.gz`) takes each episode's `reference_path` as
its reference.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path, PurePosixPath
from typing import Any

from phinav_jax.data.dataset import SplitData, assemble_split, read_manifest
from phinav_jax.data.r2r_format import (DatasetError, _vec, check_reference_path, read_episodes,
                                        read_json_gz)
from phinav_jax.data.vocab import Vocab
from phinav_jax.sim.env import quat_xyzw_to_yaw, yaw_to_quat_xyzw

INSTRUCTION_TOKENS = 200  # VLN-CE's padded length of `instruction_tokens`
SCENE_FILES = (".xml", ".json", ".npz")  # a house of this project: MJCF, metadata, grids


def habitat_to_zup(p: Sequence[float]) -> list[float]:
    """A habitat (y-up) position [x, y, z] in this env's z-up frame: [x, -z, y]."""
    x, y, z = (float(v) for v in p)
    return [x, -z, y]


def zup_to_habitat(p: Sequence[float]) -> list[float]:
    """Inverse of `habitat_to_zup`: [x, y, z] z-up -> [x, z, -y] habitat."""
    x, y, z = (float(v) for v in p)
    return [x, z, -y]


def habitat_quat_to_yaw(q: Sequence[float]) -> float:
    """The yaw (about +z from +x, this env's) of a habitat rotation [x, y, z, w].

    Args:
      q: a quaternion, scalar last; normalised here (q and -q give the same yaw).

    Returns:
      yaw in (-pi, pi]: the direction of the rotated forward axis -z_h on the floor.

    Raises:
      ValueError: a zero quaternion, or one that points the agent straight up or down.
    """
    x, y, z, w = (float(v) for v in q)
    n = math.sqrt(x * x + y * y + z * z + w * w)
    if not n > 1e-9:
        raise ValueError(f"rotation {list(q)} is not a quaternion (zero norm)")
    x, y, z, w = x / n, y / n, z / n, w / n
    # R(q) @ (0, 0, -1): minus the third column of the rotation matrix
    fx = -(2 * (x * z + w * y))
    fz = -(1 - 2 * (x * x + y * y))
    if math.hypot(fx, fz) < 1e-6:
        raise ValueError(f"rotation {list(q)} points the agent vertically: no heading")
    return math.atan2(-fz, fx)  # floor direction (fx, -fz) in the z-up frame


def yaw_to_habitat_quat(yaw: float) -> list[float]:
    """habitat's [x, y, z, w] rotation about +y of this env's `yaw` (inverse of
    `habitat_quat_to_yaw` for rotations about +y): theta = yaw - pi/2."""
    theta = yaw - math.pi / 2
    return [0.0, math.sin(theta / 2), 0.0, math.cos(theta / 2)]


def resolve_scene(data_dir: Path, scene_id: str, where: str = "") -> str:
    """This project's scene path (relative to `data_dir`) that a genuine `scene_id` names.

    Args:
      data_dir: the dataset folder holding `scenes/`.
      scene_id: the episode's `scene_id` ("mp3d/<name>/<name>.glb" or "scenes/<name>.xml").
      where: a prefix for the error ("file: episode 3: ").

    Returns:
      "scenes/<name>.xml" (or `scene_id` itself when it is already one of ours).

    Raises:
      DatasetError: naming the scene id and the house files that are missing.
    """
    own = PurePosixPath(scene_id)
    candidates = [str(own)] if own.suffix == ".xml" else []
    candidates.append(f"scenes/{own.stem}.xml")
    for rel in candidates:
        base = (data_dir / rel).with_suffix("")
        if all(base.with_suffix(s).is_file() for s in SCENE_FILES):
            return rel
    base = (data_dir / candidates[-1]).with_suffix("")
    missing = [base.with_suffix(s).name for s in SCENE_FILES if not base.with_suffix(s).is_file()]
    raise DatasetError(
        f"{where}field 'scene_id': scene {scene_id!r} is not available: {base.parent} lacks "
        f"{', '.join(missing)} (only this project's MJCF houses can be loaded, not meshes)")


def _gt_beside(path: Path) -> Path:
    name = path.name[: -len(".json.gz")] if path.name.endswith(".json.gz") else path.stem
    return path.with_name(f"{name}_gt.json.gz")


def _check_raw(path: Path, ep: Any, index: int) -> None:
    """The fields every R2R-CE / RxR-CE episode has, checked in habitat's frame."""
    if not isinstance(ep, dict):
        raise DatasetError(f"{path}: episodes[{index}] is not an object")
    eid = ep.get("episode_id", f"#{index}")
    for field in ("episode_id", "scene_id", "start_position", "start_rotation", "goals",
                  "instruction", "reference_path"):
        if field not in ep:
            raise DatasetError(f"{path}: episode {eid}: missing field {field!r}")
    if not isinstance(ep["scene_id"], str) or not ep["scene_id"]:
        raise DatasetError(f"{path}: episode {eid}: field 'scene_id' must be a path, "
                           f"got {ep['scene_id']!r}")
    _vec(path, eid, "start_position", ep["start_position"], 3)
    _vec(path, eid, "start_rotation", ep["start_rotation"], 4)
    goals = ep["goals"]
    if not isinstance(goals, list) or not goals or not isinstance(goals[0], dict):
        raise DatasetError(f"{path}: episode {eid}: field 'goals' must be a non-empty list")
    _vec(path, eid, "goals[0].position", goals[0].get("position"), 3)
    ins = ep["instruction"]
    if not isinstance(ins, dict) or not isinstance(ins.get("instruction_text"), str):
        raise DatasetError(f"{path}: episode {eid}: field 'instruction.instruction_text' missing")
    check_reference_path(path, eid, ep["reference_path"])


def _read_gt(path: Path) -> dict[str, dict]:
    """A genuine gt file, `locations` converted to z-up; `actions` and `forward_steps` are kept
    when present (RxR-CE's may hold fewer fields)."""
    gt = read_json_gz(path)
    if not isinstance(gt, dict):
        raise DatasetError(f"{path}: top level must be an object keyed by episode_id")
    out = {}
    for eid, g in gt.items():
        if not isinstance(g, dict) or "locations" not in g:
            raise DatasetError(f"{path}: episode {eid}: missing field 'locations'")
        loc = g["locations"]
        if not isinstance(loc, list) or not loc:
            raise DatasetError(f"{path}: episode {eid}: field 'locations' must be a non-empty list")
        for k, p in enumerate(loc):
            _vec(path, eid, f"locations[{k}]", p, 3)
        actions = g.get("actions")
        if actions is not None and (not isinstance(actions, list) or any(
                not isinstance(a, int) or not 0 <= a <= 3 for a in actions)):
            raise DatasetError(f"{path}: episode {eid}: field 'actions' must be a list of 0..3 "
                               "(STOP, FORWARD, TURN_LEFT, TURN_RIGHT)")
        out[str(eid)] = {**g, "locations": [habitat_to_zup(p) for p in loc]}
    return out


def read_r2r_ce(
    episodes_path: str | Path,
    data_dir: str | Path,
    gt_path: str | Path | None = None,
    split: str | None = None,
    vocab: Vocab | None = None,
    languages: Sequence[str] | None = None,
) -> SplitData:
    """A genuine R2R-CE or RxR-CE episodes file as a `SplitData` on `data_dir`'s houses.

    Args:
      episodes_path: a VLN-CE `{split}.json.gz` (R2R-CE) or `{split}_{role}.json.gz` (RxR-CE).
      data_dir: a dataset of this project whose `scenes/` holds the houses the episodes name
        (and whose `dataset.json` gives the geom budget and grid shape).
      gt_path: the ground truth; None: `{name}_gt.json.gz` beside the episodes if it exists,
        else none (each episode's `reference_path` is its reference).
      split: the SplitData's name; None: the file's name without `.json.gz`.
      vocab: encodes every `instruction_text` when given. None: the file's `instruction_vocab`
        and `instruction_tokens` when the file has both, else `data_dir`'s train vocabulary.
      languages: keep only the episodes whose `instruction.language` is one of these (RxR-CE).

    Returns:
      The split, in this env's z-up frame: each episode's `scene_id` is the house's path,
      `start_rotation` a quaternion about +z; the file's scene id is kept as `source_scene_id`.

    Raises:
      DatasetError: a missing, malformed or empty file, or a scene that is not available.
    """
    path, data_dir = Path(episodes_path), Path(data_dir)
    manifest = read_manifest(data_dir)
    blob = read_json_gz(path)
    if not isinstance(blob, dict) or not isinstance(blob.get("episodes"), list):
        raise DatasetError(f"{path}: top level must be an object with a list 'episodes'")
    raw = blob["episodes"]
    for i, ep in enumerate(raw):
        _check_raw(path, ep, i)
    if languages is not None:
        raw = [ep for ep in raw if ep["instruction"].get("language") in set(languages)]
    if not raw:
        kept = f" in languages {list(languages)}" if languages is not None else ""
        raise DatasetError(f"{path}: no episodes{kept}")
    ids = [str(ep["episode_id"]) for ep in raw]
    if len(set(ids)) != len(ids):
        raise DatasetError(f"{path}: duplicate episode_id values")

    has_tokens = all(isinstance(ep["instruction"].get("instruction_tokens"), list) for ep in raw)
    encode = True
    if vocab is None and "instruction_vocab" in blob and has_tokens:
        try:
            vocab = Vocab.from_json(blob["instruction_vocab"])
        except ValueError as e:
            raise DatasetError(f"{path}: field 'instruction_vocab': {e} (pass vocab= to encode "
                               "the instruction texts with another vocabulary)") from e
        encode = False
    elif vocab is None:
        vocab = Vocab.from_json(read_episodes(data_dir, "train")[1])

    episodes = []
    for ep in raw:
        where = f"{path}: episode {ep['episode_id']}: "
        try:
            yaw = habitat_quat_to_yaw(ep["start_rotation"])
        except ValueError as e:
            raise DatasetError(f"{where}field 'start_rotation': {e}") from e
        ins = dict(ep["instruction"])
        if encode:
            ins["instruction_tokens"] = vocab.encode(ins["instruction_text"], INSTRUCTION_TOKENS)
        elif any(not isinstance(t, int) or not 0 <= t < len(vocab)
                 for t in ins["instruction_tokens"]):
            raise DatasetError(f"{where}field 'instruction.instruction_tokens': an id outside "
                               f"the vocabulary's {len(vocab)} words")
        out = {
            "episode_id": ep["episode_id"],
            "scene_id": resolve_scene(data_dir, ep["scene_id"], where),
            "source_scene_id": ep["scene_id"],
            "start_position": habitat_to_zup(ep["start_position"]),
            "start_rotation": yaw_to_quat_xyzw(yaw),
            "goals": [{**g, "position": habitat_to_zup(g["position"])} if "position" in g else g
                      for g in ep["goals"]],
            "instruction": ins,
            "reference_path": [habitat_to_zup(p) for p in ep["reference_path"]],
        }
        for key in ("trajectory_id", "info"):
            if key in ep:
                out[key] = ep[key]
        episodes.append(out)

    if gt_path is None:
        beside = _gt_beside(path)
        gt_path = beside if beside.exists() else None
    gt = _read_gt(Path(gt_path)) if gt_path is not None else {}
    name = split or (path.name[: -len(".json.gz")] if path.name.endswith(".json.gz")
                     else path.stem)
    return assemble_split(data_dir, name, manifest, episodes, gt, vocab, path,
                          Path(gt_path) if gt_path is not None else None,
                          gt_required=gt_path is not None)


def to_habitat_episode(ep: dict, scene_id: str | None = None) -> dict:
    """One of this project's episodes in R2R-CE's habitat frame (the inverse of the reader's
    conversion): positions y-up, `start_rotation` about +y; `scene_id` replaces the house path
    when given. For writing R2R-CE-style files of our houses (tests, other toolkits).

    Args:
      ep: an episode of a dataset of this project.
      scene_id: the scene id to write (e.g. "mp3d/train_000/train_000.glb").

    Returns:
      A new episode object.
    """
    return {
        **ep,
        "scene_id": ep["scene_id"] if scene_id is None else scene_id,
        "start_position": zup_to_habitat(ep["start_position"]),
        "start_rotation": yaw_to_habitat_quat(quat_xyzw_to_yaw(ep["start_rotation"])),
        "goals": [{**g, "position": zup_to_habitat(g["position"])} for g in ep["goals"]],
        "reference_path": [zup_to_habitat(p) for p in ep["reference_path"]],
    }


def to_habitat_positions(points: Sequence[Sequence[float]]) -> list[list[float]]:
    """[T, 3] z-up positions as habitat's y-up ones."""
    return [zup_to_habitat(p) for p in points]
