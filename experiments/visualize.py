"""Renders one episode: an RGB|depth video, a top-down map and the raw frames as .npz.

  python -m experiments.visualize --data_dir=data/small --split=val_seen --episode_id=1 \
      --out_dir=viz [--policy=expert|gt|random|forward] [--width=64 --height=64]
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
from absl import app, flags

from phinav_jax.data.dataset import load_split
from phinav_jax.data.r2r_format import DatasetError, episodes_file
from phinav_jax.evaluation import visualize as viz

_DATA = flags.DEFINE_string("data_dir", None, "Dataset folder (from experiments.build_dataset).")
_SPLIT = flags.DEFINE_string("split", "val_seen", "Split holding the episode.")
_EPISODE = flags.DEFINE_string("episode_id", None, "The episode's `episode_id`.")
_OUT = flags.DEFINE_string("out_dir", None, "Folder to write <id>.mp4|gif, <id>_map.png, <id>.npz.")
_POLICY = flags.DEFINE_enum("policy", "expert", list(viz.POLICIES), "Who drives the agent.")
_WIDTH = flags.DEFINE_integer("width", 64, "Camera width in pixels.")
_HEIGHT = flags.DEFINE_integer("height", 64, "Camera height in pixels.")
_FPS = flags.DEFINE_integer("fps", 6, "Video frames per second.")
_SEED = flags.DEFINE_integer("seed", 0, "Seed of the random policy.")


def find_episode(split, episode_id: str) -> int:
    """The index in `split.episodes` of `episode_id`; DatasetError naming it if absent."""
    for i, ep in enumerate(split.episodes):
        if str(ep["episode_id"]) == str(episode_id):
            return i
    ids = [str(ep["episode_id"]) for ep in split.episodes]
    known = ", ".join(ids[:10]) + (", ..." if len(ids) > 10 else "")
    raise DatasetError(f"{episodes_file(split.data_dir, split.split)}: episode {episode_id!r} "
                       f"not found (field 'episode_id'; {len(ids)} episodes: {known})")


def visualize_episode(data_dir: str, split_name: str, episode_id: str, out_dir: str,
                      policy: str = "expert", width: int = 64, height: int = 64, fps: int = 6,
                      seed: int = 0) -> dict[str, Path]:
    """Runs one episode and writes its video, map and frames.

    Args:
      data_dir: the dataset folder.
      split_name: the split holding the episode.
      episode_id: the episode's `episode_id`.
      out_dir: the folder to write into (created if needed).
      policy: one of `visualize.POLICIES`.
      width: camera width in pixels.
      height: camera height in pixels.
      fps: video frames per second.
      seed: seed of the random policy.

    Returns:
      {"video": .mp4 or .gif path, "map": png path, "npz": npz path}.

    Raises:
      DatasetError: the dataset, split or episode does not exist or is malformed.
    """
    data_dir = Path(data_dir)
    if not data_dir.is_dir():
        raise DatasetError(f"{data_dir}: dataset folder not found (flag --data_dir)")
    split = load_split(data_dir, split_name)
    index = find_episode(split, episode_id)
    ep = split.episodes[index]
    env = viz.render_env(split, width, height)
    frames = viz.episode_frames(env, split, index, policy, seed=seed)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    eid = str(ep["episode_id"])

    # VIDEO: RGB beside depth
    depth_rgb = viz.depth_to_rgb(frames["depth"], env.config.max_depth)
    panel = np.concatenate([frames["rgb"], depth_rgb], axis=2)  # [T, H, 2W, 3]
    video = viz.write_video(out / f"{eid}.mp4", panel, fps=fps)

    # MAP: reference and this rollout
    house = split.houses[split.scene_index[index]]
    reference = np.asarray(split.gt[eid]["locations"], np.float32) if eid in split.gt else None
    image = viz.top_down_map(
        house, reference=reference, agent_path=frames["positions"],
        goal=ep["goals"][0]["position"], start=ep["start_position"],
        start_yaw=float(split.start_yaw[index]),
        success_radius=float(ep["goals"][0].get("radius", viz.SUCCESS_RADIUS)),
        title=f"{split_name} episode {eid} ({policy}) in {ep['scene_id']}",
    )
    map_path = viz.write_png(out / f"{eid}_map.png", image)

    # FRAMES
    cam = env.config.camera
    npz = out / f"{eid}.npz"
    viz.write_npz(npz, rgb=frames["rgb"], depth=frames["depth"], pose=frames["pose"],
              actions=frames["actions"], positions=frames["positions"],
              hfov_deg=np.float32(cam.hfov_deg), camera_height=np.float32(cam.camera_height),
              instruction=np.asarray(ep["instruction"]["instruction_text"]),
              episode_id=np.asarray(eid), policy=np.asarray(policy))
    return {"video": video, "map": map_path, "npz": npz}


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {argv[1:]}")
    for name, flag in (("data_dir", _DATA), ("episode_id", _EPISODE), ("out_dir", _OUT)):
        if flag.value is None:
            raise app.UsageError(f"--{name} is required")
    try:
        paths = visualize_episode(_DATA.value, _SPLIT.value, _EPISODE.value, _OUT.value,
                                  _POLICY.value, _WIDTH.value, _HEIGHT.value, _FPS.value,
                                  _SEED.value)
    except DatasetError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(1)
    for kind, path in paths.items():
        print(f"wrote {kind}: {path}")


if __name__ == "__main__":
    app.run(main)
