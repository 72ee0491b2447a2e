"""Genuine R2R-CE / RxR-CE files read onto our houses: habitat's y-up frame and quaternions,
scene ids, RxR-CE's instructions without tokens, unavailable scenes, single-point references.

The files are written here in VLN-CE's exact layout (`R2R_VLNCE_v1-3_preprocessed/{split}/
{split}.json.gz` and `{split}_gt.json.gz`; RxR-CE's `{split}_guide.json.gz`), plain gzip and JSON
as VLN-CE ships them, from the tiny dataset's episodes converted to habitat's frame.
"""

from __future__ import annotations

import gzip
import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from phinav_jax.data.dataset import load_split
from phinav_jax.data.r2r_ce import (
    habitat_quat_to_yaw,
    habitat_to_zup,
    read_r2r_ce,
    to_habitat_episode,
    to_habitat_positions,
    yaw_to_habitat_quat,
    zup_to_habitat,
)
from phinav_jax.data.r2r_format import (
    DatasetError,
    drop_repeats,
    per_action_locations,
    read_episodes,
    read_gt,
)
from phinav_jax.data.vocab import Vocab
from phinav_jax.evaluation.reference import dtw_np
from phinav_jax.sim.env import quat_xyzw_to_yaw
from tests.conftest import build_tiny

SPLIT = "val_seen"


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> Path:
    return build_tiny(tmp_path_factory.mktemp("r2r_ce") / "tiny")


def mp3d_id(scene_id: str) -> str:
    """A Matterport-style scene id naming one of our houses: mp3d/<name>/<name>.glb."""
    name = Path(scene_id).stem
    return f"mp3d/{name}/{name}.glb"


def _write(path: Path, obj) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    with gzip.open(path, "wt") as f:
        json.dump(obj, f)
    return path


def write_r2r_ce(data_dir: Path, root: Path, split: str = SPLIT, rxr: bool = False,
                 edit=None) -> Path:
    """Writes `data_dir`'s split as an R2R-CE (or RxR-CE) release under `root`; returns the
    episodes file. `edit(episodes, gt)` may change the habitat-frame objects before writing."""
    eps, vocab = read_episodes(data_dir, split)
    gt = read_gt(data_dir, split)
    h_eps = [to_habitat_episode(ep, mp3d_id(ep["scene_id"])) for ep in eps]
    h_gt = {k: {**g, "locations": to_habitat_positions(g["locations"])} for k, g in gt.items()}
    if rxr:  # RxR-CE: no tokens, no vocabulary, a language per instruction
        for k, ep in enumerate(h_eps):
            text = ep["instruction"]["instruction_text"]
            ep["instruction"] = {"instruction_id": k, "instruction_text": text,
                                 "language": ("en-US", "hi-IN")[k % 2], "annotator_id": 7,
                                 "edit_distance": 0.1, "timed_instruction": []}
        h_gt = {k: {"locations": g["locations"], "forward_steps": g["forward_steps"]}
                for k, g in h_gt.items()}
    if edit is not None:
        edit(h_eps, h_gt)
    if rxr:
        folder, name = root / "RxR_VLNCE_v0" / split, f"{split}_guide"
        blob = {"episodes": h_eps}
    else:
        folder, name = root / "R2R_VLNCE_v1-3_preprocessed" / split, split
        blob = {"episodes": h_eps, "instruction_vocab": vocab}
    _write(folder / f"{name}_gt.json.gz", h_gt)
    return _write(folder / f"{name}.json.gz", blob)


def _wrap(a):
    return np.angle(np.exp(1j * np.asarray(a, np.float64)))


def quat_mul(a, b):
    """Hamilton product of [x, y, z, w] quaternions."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return [aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw, aw * bw - ax * bx - ay * by - az * bz]


# FRAMES


def test_position_round_trip_and_axes():
    rng = np.random.default_rng(0)
    for p in rng.normal(size=(20, 3)).tolist():
        np.testing.assert_allclose(habitat_to_zup(zup_to_habitat(p)), p, atol=1e-12)
        np.testing.assert_allclose(zup_to_habitat(habitat_to_zup(p)), p, atol=1e-12)
    assert habitat_to_zup([1.0, 0.2, 3.0]) == [1.0, -3.0, 0.2]  # y up -> z up, z back -> -y
    # a proper rotation: habitat's x cross y = z maps to ours' x cross y = z
    ex, ey = np.array(habitat_to_zup([1, 0, 0])), np.array(habitat_to_zup([0, 1, 0]))
    np.testing.assert_allclose(np.cross(ex, ey), habitat_to_zup([0, 0, 1]))


def test_known_headings():
    s = math.sqrt(0.5)
    assert habitat_quat_to_yaw([0, 0, 0, 1]) == pytest.approx(math.pi / 2)  # faces -z_h = +y
    assert abs(habitat_quat_to_yaw([0, s, 0, s])) == pytest.approx(math.pi)  # +90 about y: -x
    assert habitat_quat_to_yaw([0, -s, 0, s]) == pytest.approx(0.0, abs=1e-12)  # -90: +x
    assert habitat_quat_to_yaw([0, 1, 0, 0]) == pytest.approx(-math.pi / 2)  # 180: +z_h = -y
    for theta in np.linspace(-3, 3, 13):
        q = [0.0, math.sin(theta / 2), 0.0, math.cos(theta / 2)]
        yaw = habitat_quat_to_yaw(q)
        # habitat's forward (-sin, 0, -cos) here is the env's step direction (cos yaw, sin yaw)
        fwd = habitat_to_zup([-math.sin(theta), 0.0, -math.cos(theta)])
        np.testing.assert_allclose(fwd, [math.cos(yaw), math.sin(yaw), 0.0], atol=1e-12)
        assert _wrap(yaw - theta - math.pi / 2) == pytest.approx(0.0, abs=1e-12)


def test_quaternion_round_trip_sign_scale_and_tilt():
    for yaw in np.linspace(-math.pi + 1e-3, math.pi, 25):
        q = yaw_to_habitat_quat(float(yaw))
        assert q[0] == 0 and q[2] == 0 and abs(np.linalg.norm(q) - 1) < 1e-12
        assert _wrap(habitat_quat_to_yaw(q) - yaw) == pytest.approx(0.0, abs=1e-12)
        assert _wrap(habitat_quat_to_yaw([-v for v in q]) - yaw) == pytest.approx(0, abs=1e-12)
        assert _wrap(habitat_quat_to_yaw([3 * v for v in q]) - yaw) == pytest.approx(0, abs=1e-12)
        pitch = [math.sin(0.1), 0.0, 0.0, math.cos(0.1)]  # 11 degrees about the agent's x
        assert _wrap(habitat_quat_to_yaw(quat_mul(q, pitch)) - yaw) == pytest.approx(0, abs=1e-9)
    with pytest.raises(ValueError, match="zero norm"):
        habitat_quat_to_yaw([0, 0, 0, 0])
    with pytest.raises(ValueError, match="vertically"):
        habitat_quat_to_yaw([math.sqrt(0.5), 0, 0, math.sqrt(0.5)])  # looking straight up


# R2R-CE


def test_r2r_ce_file_reads_as_our_split(tiny, tmp_path):
    path = write_r2r_ce(tiny, tmp_path)
    raw = json.loads(gzip.decompress(path.read_bytes()))["episodes"][0]
    assert raw["scene_id"].startswith("mp3d/") and raw["start_rotation"][2] == 0  # about +y
    ours, got = load_split(tiny, SPLIT), read_r2r_ce(path, tiny)
    assert got.split == SPLIT and len(got) == len(ours) and got.vocab == ours.vocab
    for f in ("start_position", "goal_position", "reference", "geodesic_distance"):
        np.testing.assert_allclose(getattr(got, f), getattr(ours, f), atol=1e-5, err_msg=f)
    for f in ("reference_len", "instruction_tokens", "scene_index", "field_index"):
        np.testing.assert_array_equal(getattr(got, f), getattr(ours, f), err_msg=f)
    np.testing.assert_allclose(_wrap(got.start_yaw - ours.start_yaw), 0, atol=1e-5)
    np.testing.assert_array_equal(got.fields, ours.fields)
    ep = got.episodes[0]
    assert ep["scene_id"] == ours.episodes[0]["scene_id"] and ep["source_scene_id"] == raw[
        "scene_id"]
    assert ep["start_rotation"][:2] == [0.0, 0.0]  # our quaternion about +z
    eid = str(ep["episode_id"])
    assert got.gt[eid]["actions"] == ours.gt[eid]["actions"]
    np.testing.assert_allclose(per_action_locations(got.gt[eid]),
                               per_action_locations(ours.gt[eid]), atol=1e-6)


def test_the_file_vocabulary_or_another(tiny, tmp_path):
    """A vocabulary passed in re-encodes the texts; the file's tokens are checked."""
    path = write_r2r_ce(tiny, tmp_path)
    small = Vocab(["the", "left"])
    got = read_r2r_ce(path, tiny, vocab=small, split="mine")
    assert got.split == "mine" and got.vocab == small
    text = got.episodes[0]["instruction"]["instruction_text"]
    np.testing.assert_array_equal(got.instruction_tokens[0], small.encode(text, 200))

    def bad_token(eps, gt):
        eps[0]["instruction"]["instruction_tokens"][0] = 10**6

    path = write_r2r_ce(tiny, tmp_path / "bad", edit=bad_token)
    with pytest.raises(DatasetError, match="instruction_tokens': an id outside"):
        read_r2r_ce(path, tiny)


# RxR-CE


def test_rxr_ce_without_tokens_and_by_language(tiny, tmp_path):
    path = write_r2r_ce(tiny, tmp_path, rxr=True)
    assert path.name == f"{SPLIT}_guide.json.gz"
    ours = load_split(tiny, SPLIT)
    got = read_r2r_ce(path, tiny)  # the texts encoded with tiny's train vocabulary
    assert got.split == f"{SPLIT}_guide" and got.vocab == ours.vocab
    np.testing.assert_array_equal(got.instruction_tokens, ours.instruction_tokens)
    np.testing.assert_allclose(got.reference, ours.reference, atol=1e-5)
    g = next(iter(got.gt.values()))
    assert "actions" not in g  # kept as the file has it
    with pytest.raises(DatasetError, match="no field 'actions' to place the locations by"):
        per_action_locations(g)
    en = read_r2r_ce(path, tiny, languages=["en-US"])
    assert len(en) == (len(ours) + 1) // 2
    assert {e["instruction"]["language"] for e in en.episodes} == {"en-US"}
    with pytest.raises(DatasetError, match=r"no episodes in languages \['te-IN'\]"):
        read_r2r_ce(path, tiny, languages=["te-IN"])


# BAD INPUT


def test_unknown_scene(tiny, tmp_path):
    def elsewhere(eps, gt):
        eps[1]["scene_id"] = "mp3d/17DRP5sb8fy/17DRP5sb8fy.glb"

    path = write_r2r_ce(tiny, tmp_path, edit=elsewhere)
    with pytest.raises(DatasetError) as e:
        read_r2r_ce(path, tiny)
    msg = str(e.value)
    assert "\n" not in msg and "scene 'mp3d/17DRP5sb8fy/17DRP5sb8fy.glb' is not available" in msg
    assert "17DRP5sb8fy.xml, 17DRP5sb8fy.json, 17DRP5sb8fy.npz" in msg

    d = tmp_path / "partial"
    shutil.copytree(tiny, d)
    sid = read_episodes(d, SPLIT)[0][0]["scene_id"]
    (d / sid).with_suffix(".npz").unlink()
    with pytest.raises(DatasetError, match=rf"lacks {Path(sid).stem}\.npz \(only"):
        read_r2r_ce(write_r2r_ce(d, tmp_path / "p"), d)


def test_malformed_episode(tiny, tmp_path):
    def no_rotation(eps, gt):
        eps[0]["start_rotation"] = [0, 0, 0]

    with pytest.raises(DatasetError, match="field 'start_rotation' must be 4 finite numbers"):
        read_r2r_ce(write_r2r_ce(tiny, tmp_path, edit=no_rotation), tiny)

    def vertical(eps, gt):
        eps[0]["start_rotation"] = [math.sqrt(0.5), 0, 0, math.sqrt(0.5)]

    with pytest.raises(DatasetError, match="field 'start_rotation': rotation .* vertically"):
        read_r2r_ce(write_r2r_ce(tiny, tmp_path / "v", edit=vertical), tiny)


# A REFERENCE OF ONE POINT


def test_reference_path_of_a_single_point(tiny, tmp_path):
    """An episode whose reference is its start (no gt file: the reference_path is used), and a
    gt record of a STOP at the start: references of one point, DTW against them finite."""
    assert drop_repeats([[1.0, 2.0, 0.0]]) == [[1.0, 2.0, 0.0]]
    assert drop_repeats([[1, 2, 0], [1, 2, 0], [1, 2, 0]]) == [[1.0, 2.0, 0.0]]

    def one_point(eps, gt):
        eps[0]["reference_path"] = [eps[0]["start_position"]]
        eps[1]["reference_path"] = [eps[1]["start_position"]] * 3  # repeats: one place

    path = write_r2r_ce(tiny, tmp_path, edit=one_point)
    path.with_name(f"{SPLIT}_gt.json.gz").unlink()
    got = read_r2r_ce(path, tiny)
    assert got.gt == {} and got.reference_len[:2].tolist() == [1, 1]
    np.testing.assert_allclose(got.reference[0], np.repeat(got.start_position[:1], len(
        got.reference[0]), 0), atol=1e-6)  # padded with its only point
    assert (got.reference_len[2:] > 1).all()
    walk = np.concatenate([got.start_position[:1], got.start_position[:1] + [0.25, 0, 0]])
    assert np.isfinite(dtw_np(walk, got.reference[0, :1])) and dtw_np(
        walk[:1], got.reference[0, :1]) == pytest.approx(0.0, abs=1e-6)

    def stop_at_start(eps, gt):
        eid = str(eps[0]["episode_id"])
        gt[eid] = {"actions": [0], "forward_steps": 0, "locations": [eps[0]["start_position"]]}

    got = read_r2r_ce(write_r2r_ce(tiny, tmp_path / "g", edit=stop_at_start), tiny)
    g = got.gt[str(got.episodes[0]["episode_id"])]
    assert got.reference_len[0] == 1 and len(per_action_locations(g)) == 2
    np.testing.assert_allclose(per_action_locations(g)[1], got.start_position[0], atol=1e-6)


def test_missing_gt_record_and_missing_file(tiny, tmp_path):
    def drop(eps, gt):
        del gt[str(eps[2]["episode_id"])]

    path = write_r2r_ce(tiny, tmp_path, edit=drop)
    with pytest.raises(DatasetError, match=r"_gt\.json\.gz: episode \S+: missing from the ground"):
        read_r2r_ce(path, tiny)
    with pytest.raises(DatasetError, match="file not found"):
        read_r2r_ce(tmp_path / "nope.json.gz", tiny)
    with pytest.raises(DatasetError, match="file not found"):
        read_r2r_ce(path, tiny, gt_path=tmp_path / "nope_gt.json.gz")
    assert quat_xyzw_to_yaw([0, 0, 0, 1]) == 0.0  # our frame's identity faces +x
