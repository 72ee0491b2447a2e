"""The agent's poses along an episode's ground-truth path, as the env moves it."""

from __future__ import annotations

import math

import numpy as np

from phinav_jax.data.dataset import SplitData
from phinav_jax.data.r2r_format import DatasetError, gt_file, per_action_locations
from phinav_jax.sim.env import TURN_LEFT, TURN_RIGHT, EnvConfig


def path_poses(split: SplitData, i: int) -> np.ndarray:
    """The (x, y, yaw) after every ground-truth action of episode i: [n, 3] f32.

    The positions are the ground truth's `locations`, one per action
    (`r2r_format.per_action_locations`); the headings are the start yaw turned by
    +-`EnvConfig().turn_deg` (the builder's expert env) per TURN_LEFT / TURN_RIGHT, which is how
    the env moves (FORWARD and STOP keep the heading).
    """
    ep = split.episodes[i]
    gt = split.gt.get(str(ep["episode_id"]))
    where = f"{gt_file(split.data_dir, split.split)}: episode {ep['episode_id']}: "
    if gt is None:
        raise DatasetError(f"{where}missing from the ground truth")
    loc = np.asarray(per_action_locations(gt, where), np.float64).reshape(-1, 3)  # [n + 1, 3]
    actions = np.asarray(gt["actions"], np.int64)
    return _poses(loc, actions, float(split.start_yaw[i]), EnvConfig().turn_deg)


def _poses(loc: np.ndarray, actions: np.ndarray, start_yaw: float,
           turn_deg: float) -> np.ndarray:
    turn = math.radians(turn_deg)
    delta = np.where(actions == TURN_LEFT, turn, np.where(actions == TURN_RIGHT, -turn, 0.0))
    yaw = start_yaw + np.concatenate([[0.0], np.cumsum(delta)])  # [n]
    yaw = np.arctan2(np.sin(yaw), np.cos(yaw))
    return np.concatenate([loc[:, :2], yaw[:, None]], 1).astype(np.float32)  # [n, 3]

