"""The episode visualiser: files written, frame shapes against the gt path, the map, and errors."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from experiments import visualize as script
from phinav_jax.data.r2r_format import DatasetError, per_action_locations, read_episodes, read_gt
from phinav_jax.evaluation import visualize as viz
from phinav_jax.sim.env import quat_xyzw_to_yaw
from tests.conftest import build_tiny

ROOT = Path(__file__).resolve().parents[1]
SPLIT = "val_seen"
CAM = 32


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("viz") / "tiny"
    build_tiny(d)
    return d


@pytest.fixture(scope="module")
def episode(data_dir) -> tuple[dict, dict]:
    eps, _ = read_episodes(data_dir, SPLIT)
    ep = eps[0]
    return ep, read_gt(data_dir, SPLIT)[str(ep["episode_id"])]


@pytest.fixture(scope="module")
def outputs(data_dir, episode, tmp_path_factory) -> dict[str, Path]:
    ep, _ = episode
    out = tmp_path_factory.mktemp("viz_out")
    return script.visualize_episode(str(data_dir), SPLIT, str(ep["episode_id"]), str(out),
                                    policy="gt", width=CAM, height=CAM)


def test_files_written(outputs, episode):
    eid = str(episode[0]["episode_id"])
    assert outputs["video"].name in (f"{eid}.mp4", f"{eid}.gif")
    assert outputs["map"].name == f"{eid}_map.png" and outputs["npz"].name == f"{eid}.npz"
    for p in outputs.values():
        assert p.is_file() and p.stat().st_size > 0
    leftovers = [f for f in os.listdir(outputs["npz"].parent) if f.startswith(".")]
    assert not leftovers, f"temporary files left behind: {leftovers}"


def test_npz_follows_the_gt_path(outputs, episode):
    ep, gt = episode
    locations = np.asarray(per_action_locations(gt), np.float32)  # [T, 3] one per frame
    t = len(locations)
    with np.load(outputs["npz"]) as z:
        assert z["rgb"].shape == (t, CAM, CAM, 3) and z["rgb"].dtype == np.uint8
        assert z["depth"].shape == (t, CAM, CAM) and z["depth"].dtype == np.float32
        assert z["pose"].shape == (t, 3)
        np.testing.assert_array_equal(z["actions"], gt["actions"])
        np.testing.assert_allclose(z["pose"][0, :2], ep["start_position"][:2], atol=1e-4)
        yaw0 = quat_xyzw_to_yaw(ep["start_rotation"])
        assert abs(np.angle(np.exp(1j * (z["pose"][0, 2] - yaw0)))) < 1e-4
        np.testing.assert_allclose(z["pose"][:, :2], locations[:, :2], atol=2e-3)
        assert float(z["hfov_deg"]) > 0 and float(z["camera_height"]) > 0
        assert str(z["instruction"]) == ep["instruction"]["instruction_text"]
        assert z["rgb"].std() > 1.0 and np.isfinite(z["depth"]).all()


def test_map_png_is_a_drawing(outputs):
    img = np.asarray(Image.open(outputs["map"]).convert("RGB"))
    assert img.shape[1] == viz.MAP_WIDTH_PX and 200 < img.shape[0] < 2000
    assert len(np.unique(img.reshape(-1, 3), axis=0)) > 50
    green = (img[..., 1] > 120) & (img[..., 0] < 100) & (img[..., 2] < 100)
    assert green.sum() > 50, "the reference path is not drawn"


def test_video_frames(outputs, episode):
    t = len(per_action_locations(episode[1]))
    if outputs["video"].suffix == ".gif":
        with Image.open(outputs["video"]) as gif:  # pillow merges repeated frames (the STOP)
            assert min(gif.size) >= 256 and gif.n_frames <= t
            total = 0
            for k in range(gif.n_frames):
                gif.seek(k)
                total += gif.info["duration"]
        assert abs(total - t * 1000 / 6) <= 10 * t  # gif delays are whole centiseconds


def test_write_video_falls_back_to_gif(tmp_path):
    frames = np.random.default_rng(0).integers(0, 255, (3, 16, 20, 3), dtype=np.uint8)
    path = viz.write_video(tmp_path / "clip.mp4", frames, fps=4)
    assert path.suffix == (".mp4" if viz.has_ffmpeg() else ".gif") and path.exists()
    assert sorted(os.listdir(tmp_path)) == [path.name]


@pytest.mark.slow
def test_unknown_episode_split_and_dir(data_dir, tmp_path):
    with pytest.raises(DatasetError, match=r"episode '99999'.*episode_id"):
        script.visualize_episode(str(data_dir), SPLIT, "99999", str(tmp_path))
    with pytest.raises(DatasetError, match="nope"):
        script.visualize_episode(str(data_dir), "nope", "1", str(tmp_path))
    with pytest.raises(DatasetError, match="missing_dir"):
        script.visualize_episode(str(tmp_path / "missing_dir"), SPLIT, "1", str(tmp_path))
    proc = subprocess.run(
        [sys.executable, "-m", "experiments.visualize", f"--data_dir={data_dir}",
         f"--split={SPLIT}", "--episode_id=99999", f"--out_dir={tmp_path}"],
        cwd=ROOT, capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode != 0
    assert "99999" in proc.stderr and f"{SPLIT}.json.gz" in proc.stderr
    assert "Traceback" not in proc.stderr
