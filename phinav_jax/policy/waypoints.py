"""The waypoint predictor of the panoramic topological agent (ETPNav's, An et al. 2024, "ETPNav:
Evolving Topological Planning for Vision-Language Navigation in Continuous Environments", TPAMI,
Sec. 3.1; after Hong et al. 2022, "Bridging the Gap between Learning in Discrete and Continuous
Environments for Vision-and-Language Navigation", CVPR).

From the depth of the 4-view panorama it predicts a heatmap over NUM_ANGLES x NUM_DISTANCES
polar cells around the agent (angle bin i at yaw + 2 pi i / 120, counter-clockwise, bin 0 straight
ahead; distance bin j at (j + 1) * 0.25 m) and keeps up to MAX_CANDIDATES candidate waypoints by
non-maximum suppression. Everything here is a pure function of arrays (fixed shapes, masks), so it
`jax.jit`s and `jax.vmap`s over episodes in different houses:

* `free_distances`: the straight-line free distance along each angle on the navigable grid;
* `target_heatmap` / `target_waypoints`: the training target and the discrete truth, the open
  directions of the free distances (the rule is in `target_waypoints`' docstring);
* `panorama_features`: a fixed resampling of the 4 views' depth into [120, F] columns;
* `WaypointConfig`, `init`, `apply`: a small circular 1-D CNN over the angles, features to logits;
* `candidates`, `to_world`: NMS of a heatmap into candidates, and their world positions;
* `recall`, `precision`: the evaluation; `depth_free_distances` / `heuristic_heatmap`: the
  depth-only (non-learned) baseline;
* `render_pool`, `train`, `save`, `load`: training on random navigable poses of a split.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from pathlib import Path
from typing import Any, Callable

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from phinav_jax.data.dataset import SplitData
from phinav_jax.serialization import (
    config_from_json,
    config_to_json,
    load_model,
    save_model,
)

NUM_ANGLES = 120
NUM_DISTANCES = 12
DISTANCE_STEP = 0.25  # metres between distance bins; bin j is at (j + 1) * DISTANCE_STEP
MAX_CANDIDATES = 5
MAX_DEPTH = 10.0  # the env's far clip (EnvConfig.max_depth): features are depth / MAX_DEPTH
MAX_RANGE = NUM_DISTANCES * DISTANCE_STEP  # 3.0 m
MARCH_STEP = 0.05  # metres between the samples of `free_distances`
NUM_VIEWS = 4
BIN_RAD = 2 * math.pi / NUM_ANGLES

# The target rule (see `target_waypoints`).
SMOOTH_HALF = 2  # circular mean over +-2 angle bins (+-6 deg) before the peak test
PEAK_HALF = 7  # a peak is a maximum over +-7 bins (+-21 deg)
WIDE_HALF = 15  # the tie-break: mean free distance over +-15 bins (+-45 deg)
TARGET_SEPARATION = 10  # targets lie more than 10 bins (30 deg) apart
MIN_OPENING = 0.75  # metres of free distance that make a real opening
TARGET_MARGIN = 0.25  # a target sits this much short of the free distance
SIGMA_ANGLE = 2.0  # the target's Gaussian blur, in angle bins (6 deg)
SIGMA_DISTANCE = 1.0  # ... and in distance bins (0.25 m)

PARAMS_FILE = "waypoints.msgpack"
CONFIG_FILE = "waypoints_config.json"

Params = Any


class WaypointFileError(ValueError):
    """A saved waypoint predictor is malformed or does not match its config's architecture."""


# GEOMETRY


def angles(yaw: jax.Array | float = 0.0) -> jax.Array:
    """World heading of every angle bin: yaw + 2 pi i / 120. [120] f32."""
    return yaw + BIN_RAD * jnp.arange(NUM_ANGLES, dtype=jnp.float32)


def _is_free(navigable: jax.Array, origin: jax.Array, resolution, xy: jax.Array) -> jax.Array:
    """`NavEnv._free` for points xy [..., 2]: inside the grid and on a navigable cell."""
    h, w = navigable.shape
    c = jnp.floor((xy[..., 0] - origin[0]) / resolution).astype(jnp.int32)
    r = jnp.floor((xy[..., 1] - origin[1]) / resolution).astype(jnp.int32)
    inside = (r >= 0) & (r < h) & (c >= 0) & (c < w)
    return inside & navigable[jnp.clip(r, 0, h - 1), jnp.clip(c, 0, w - 1)]


def free_distances(navigable: jax.Array, origin: jax.Array, resolution, xy: jax.Array,
                   yaw: jax.Array) -> jax.Array:
    """Straight-line free distance (m) along each angle bin, in [0, MAX_RANGE]. [120] f32.

    Samples every MARCH_STEP metres out to MAX_RANGE (MARCH_STEP, 2 MARCH_STEP, ...); the first
    sample off the navigable grid (or outside it) ends the ray, and the free distance is the last
    free sample's distance (0 when the first one is blocked, MAX_RANGE when none is).

    Args:
      navigable: [Hg, Wg] bool, rows = y, cols = x.
      origin: [2] f32, world (x, y) of cell (0, 0)'s lower-left corner.
      resolution: cell size (m).
      xy: [2] f32, the agent's position; yaw: [] f32, its heading.
    """
    n = int(round(MAX_RANGE / MARCH_STEP))
    s = MARCH_STEP * jnp.arange(1, n + 1, dtype=jnp.float32)  # [n]
    th = angles(yaw)
    d = jnp.stack([jnp.cos(th), jnp.sin(th)], -1)  # [120, 2]
    pts = xy[None, None, :] + s[None, :, None] * d[:, None, :]  # [120, n, 2]
    blocked = ~_is_free(navigable, origin, resolution, pts)  # [120, n]
    first = jnp.where(blocked.any(-1), jnp.argmax(blocked, -1), n)  # [120] i32
    return first.astype(jnp.float32) * MARCH_STEP


def _circular_offsets(half: int) -> np.ndarray:
    """[120, 120] bool: |i - j| (circularly) <= half."""
    i = np.arange(NUM_ANGLES)
    diff = np.abs(i[:, None] - i[None, :])
    return np.minimum(diff, NUM_ANGLES - diff) <= half


def _circular_mean(x: jax.Array, half: int) -> jax.Array:
    """[120] -> [120]: mean over +-half bins."""
    m = _circular_offsets(half).astype(np.float32)
    return jnp.asarray(m / m.sum(1, keepdims=True)) @ x


def _circular_max(x: jax.Array, half: int) -> jax.Array:
    return jnp.max(jnp.where(jnp.asarray(_circular_offsets(half)), x[None, :], -jnp.inf), -1)


def _angle_gap(a: jax.Array, b: jax.Array) -> jax.Array:
    """Circular distance between angle bins (any broadcastable shapes), in bins."""
    d = jnp.abs(a - b) % NUM_ANGLES
    return jnp.minimum(d, NUM_ANGLES - d)


# TARGETS


def target_waypoints(free: jax.Array, k: int = MAX_CANDIDATES
                     ) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The discrete true waypoints of a pose, from its free distances `free` [120].

    The rule (deterministic):
      1. s = the circular mean of `free` over +-SMOOTH_HALF bins;
      2. an angle bin is an open direction when s is a maximum over +-PEAK_HALF bins (plateaus
         count: every bin of a flat maximum passes), s >= MIN_OPENING and free >= MIN_OPENING;
      3. the open directions are taken greedily, up to `k`, by s + 1e-3 * (the mean free distance
         over +-WIDE_HALF bins), which prefers the middle of a wide opening (ties: the lower
         bin), each pick removing the bins within TARGET_SEPARATION of it;
      4. a waypoint's distance is min(free - TARGET_MARGIN, MAX_RANGE) rounded down to a
         distance bin, so its straight segment is free.

    Returns:
      angle_bin [k] i32, dist_bin [k] i32, mask [k] bool (the valid ones first; the invalid
      ones are 0).
    """
    free = jnp.asarray(free, jnp.float32)
    s = _circular_mean(free, SMOOTH_HALF)
    score = s + 1e-3 * _circular_mean(free, WIDE_HALF)
    open_ = (s >= _circular_max(s, PEAK_HALF) - 1e-5) & (s >= MIN_OPENING) & (free >= MIN_OPENING)
    bins = jnp.arange(NUM_ANGLES)
    out_a, out_m = [], []
    avail = open_
    for _ in range(k):
        i = jnp.argmax(jnp.where(avail, score, -jnp.inf))
        ok = avail[i]
        out_a.append(jnp.where(ok, i, 0))
        out_m.append(ok)
        avail = avail & (_angle_gap(bins, i) > TARGET_SEPARATION)
    a = jnp.stack(out_a).astype(jnp.int32)
    m = jnp.stack(out_m)
    dist = jnp.minimum(free[a] - TARGET_MARGIN, MAX_RANGE)
    j = jnp.clip(jnp.floor(dist / DISTANCE_STEP + 1e-4).astype(jnp.int32) - 1, 0,
                 NUM_DISTANCES - 1)
    return a, jnp.where(m, j, 0), m


def waypoint_heatmap(angle_bin: jax.Array, dist_bin: jax.Array, mask: jax.Array) -> jax.Array:
    """Gaussian blobs (SIGMA_ANGLE bins, circular; SIGMA_DISTANCE bins) at the waypoints, their
    max: [120, 12] f32 in [0, 1], exactly 1 at each waypoint."""
    a = jnp.arange(NUM_ANGLES)[:, None, None]
    j = jnp.arange(NUM_DISTANCES)[None, :, None]
    da = _angle_gap(a, angle_bin[None, None, :]).astype(jnp.float32)
    dj = (j - dist_bin[None, None, :]).astype(jnp.float32)
    g = jnp.exp(-0.5 * (da / SIGMA_ANGLE) ** 2 - 0.5 * (dj / SIGMA_DISTANCE) ** 2)
    return jnp.max(jnp.where(mask[None, None, :], g, 0.0), -1)


def target_heatmap(free: jax.Array) -> jax.Array:
    """The training target of a pose: `waypoint_heatmap` of `target_waypoints(free)`.
    free [120] f32 -> [120, 12] f32 in [0, 1]."""
    return waypoint_heatmap(*target_waypoints(free))


# FEATURES


def feature_rows(height: int) -> np.ndarray:
    """The F = min(H, 16) image rows that `panorama_features` keeps (evenly spaced)."""
    f = min(height, 16)
    return np.floor((np.arange(f) + 0.5) * height / f).astype(np.int32)


def _column_map(width: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For each angle bin: the nearest view (0..3, its heading 90 v deg; a 45 deg tie goes to
    the next view counter-clockwise), the pinhole column and its horizontal offset x/z."""
    theta = np.arange(NUM_ANGLES) * 360.0 / NUM_ANGLES  # deg, counter-clockwise
    view = np.floor(theta / 90.0 + 0.5).astype(np.int32) % NUM_VIEWS
    phi = np.radians(theta - 90.0 * view)
    phi = (phi + np.pi) % (2 * np.pi) - np.pi  # to the left of the view's heading
    focal = (width / 2) / math.tan(math.radians(45.0))
    col = np.clip(np.round(width / 2 - 0.5 - focal * np.tan(phi)), 0, width - 1).astype(np.int32)
    x_over_z = (width / 2 - col - 0.5) / focal
    return view, col, x_over_z.astype(np.float32)


def panorama_features(depth: jax.Array) -> jax.Array:
    """The depth column of every angle bin: depth [..., 4, H, W] f32 (views at 0, 90, 180,
    270 deg) -> [..., 120, F] f32, F = min(H, 16) rows, divided by MAX_DEPTH (so in [0, 1])."""
    depth = jnp.asarray(depth, jnp.float32)
    if depth.ndim < 3 or depth.shape[-3] != NUM_VIEWS:
        raise ValueError(f"panorama_features: depth must be [..., 4, H, W], got shape "
                         f"{depth.shape}")
    view, col, _ = _column_map(depth.shape[-1])
    rows = feature_rows(depth.shape[-2])
    return depth[..., view[:, None], rows[None, :], col[:, None]] / MAX_DEPTH


def depth_free_distances(depth: jax.Array, camera_height: float = 1.25,
                         margin: float = 0.24) -> jax.Array:
    """The depth-only estimate of `free_distances`: depth [4, H, W] -> [120] f32.

    In every angle's column, each pixel's hit is lifted to 3-D with the pinhole model (planar
    depth D, height camera_height + D y/f, horizontal range D sqrt(1 + (x/f)^2)); hits between
    0.1 m and 2 m above the floor are obstacles, and the estimate is the nearest one's range less
    `margin` (the navigable grid's clearance: agent radius + a cell diagonal), in [0, MAX_RANGE].
    """
    depth = jnp.asarray(depth, jnp.float32)
    _, h, w = depth.shape[-3:]
    view, col, x_over_z = _column_map(w)
    focal = (w / 2) / math.tan(math.radians(45.0))
    y_over_z = (h / 2 - np.arange(h) - 0.5) / focal  # [H], up is positive
    d = depth[..., view[:, None], np.arange(h)[None, :], col[:, None]]  # [..., 120, H]
    height = camera_height + d * y_over_z[None, :]
    rng = d * np.sqrt(1.0 + x_over_z[:, None] ** 2)
    obstacle = (height > 0.1) & (height < 2.0) & (d < MAX_DEPTH - 1e-3)
    near = jnp.min(jnp.where(obstacle, rng, jnp.inf), -1)
    return jnp.clip(near - margin, 0.0, MAX_RANGE)


def heuristic_heatmap(depth: jax.Array, camera_height: float = 1.25) -> jax.Array:
    """The depth-only baseline: `target_heatmap` of `depth_free_distances`. [120, 12] f32."""
    return target_heatmap(depth_free_distances(depth, camera_height))


# THE PREDICTOR


@dataclasses.dataclass(frozen=True)
class WaypointConfig:
    """Sizes of the circular 1-D CNN over the angle bins (hashable: static under `jit`).

    Each layer is a `kernel_size` convolution over the 120 angles with wrap padding, dilated by
    its entry of `dilations`, then ReLU; a 1x1 convolution gives the 12 distance logits.
    """

    channels: tuple[int, ...] = (32, 32, 32, 32)
    dilations: tuple[int, ...] = (1, 2, 4, 8)
    kernel_size: int = 5
    rows: int = 16  # F, the feature rows: min(H, 16) of the depth it is applied to
    output_bias: float = -3.0  # initial logit (a prior of about 5% waypoint cells)

    def __post_init__(self):
        if not self.channels or len(self.channels) != len(self.dilations):
            raise ValueError(f"WaypointConfig.channels {self.channels} and dilations "
                             f"{self.dilations} must be non-empty and of the same length")
        if any(c < 1 for c in self.channels) or any(d < 1 for d in self.dilations):
            raise ValueError(f"WaypointConfig.channels {self.channels} and dilations "
                             f"{self.dilations} must be >= 1")
        if self.kernel_size < 1 or self.kernel_size % 2 == 0:
            raise ValueError(f"WaypointConfig.kernel_size must be odd and >= 1, got "
                             f"{self.kernel_size}")
        if not 1 <= self.rows <= 16:
            raise ValueError(f"WaypointConfig.rows must be in 1..16, got {self.rows}")

    def to_json(self) -> dict[str, Any]:
        return config_to_json(self)

    @classmethod
    def from_json(cls, d: Any) -> WaypointConfig:
        """Inverse of `to_json`; raises WaypointFileError naming an unknown or bad field."""
        return config_from_json(cls, d, WaypointFileError, required=())


class WaypointNet(nn.Module):
    config: WaypointConfig

    @nn.compact
    def __call__(self, feats: jax.Array) -> jax.Array:  # [B, 120, F] -> [B, 120, 12]
        c = self.config
        x = feats
        for ch, dil in zip(c.channels, c.dilations):
            pad = dil * (c.kernel_size - 1) // 2
            x = jnp.concatenate([x[:, -pad:], x, x[:, :pad]], 1) if pad else x  # wrap
            x = nn.relu(nn.Conv(ch, (c.kernel_size,), kernel_dilation=(dil,),
                                padding="VALID")(x))
        return nn.Conv(NUM_DISTANCES, (1,),
                       bias_init=nn.initializers.constant(c.output_bias))(x)


def init(config: WaypointConfig, key: jax.Array) -> Params:
    feats = jnp.zeros((1, NUM_ANGLES, config.rows), jnp.float32)
    return WaypointNet(config).init(key, feats)["params"]


def apply_features(params: Params, config: WaypointConfig, feats: jax.Array) -> jax.Array:
    """Logits from `panorama_features`: [..., 120, F] -> [..., 120, 12] f32."""
    if feats.shape[-2:] != (NUM_ANGLES, config.rows):
        raise ValueError(f"waypoints: features must be [..., {NUM_ANGLES}, {config.rows}] "
                         f"(WaypointConfig.rows={config.rows}), got shape {feats.shape}")
    lead = feats.shape[:-2]
    out = WaypointNet(config).apply({"params": params}, feats.reshape((-1,) + feats.shape[-2:]))
    return out.reshape(lead + (NUM_ANGLES, NUM_DISTANCES))


def apply(params: Params, config: WaypointConfig, depth: jax.Array) -> jax.Array:
    """Waypoint logits of a panorama: depth [..., 4, H, W] f32 (metres) -> [..., 120, 12] f32
    (`jax.nn.sigmoid` gives the heatmap)."""
    if min(depth.shape[-2], 16) != config.rows:
        raise ValueError(f"waypoints.apply: depth height {depth.shape[-2]} gives "
                         f"{min(depth.shape[-2], 16)} feature rows, but WaypointConfig.rows="
                         f"{config.rows}")
    return apply_features(params, config, panorama_features(depth))


def num_params(params: Params) -> int:
    return int(sum(np.prod(x.shape) for x in jax.tree.leaves(params)))


# CANDIDATES AND METRICS


def candidates(heatmap: jax.Array, threshold: float = 0.5, nms_angles: int = 7,
               nms_dists: int = 2, k: int = MAX_CANDIDATES
               ) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Greedy non-maximum suppression of a heatmap [120, 12] of probabilities.

    Takes the best cell, removes the cells within +-nms_angles angle bins (circularly) and
    +-nms_dists distance bins of it, and repeats `k` times; cells below `threshold` never count.

    Returns:
      angle [k] f32 (radians relative to the agent's heading, counter-clockwise, in [-pi, pi)),
      distance [k] f32 (metres), mask [k] bool; in order of score, the invalid ones 0.
    """
    heatmap = jnp.asarray(heatmap, jnp.float32)
    if heatmap.shape != (NUM_ANGLES, NUM_DISTANCES):
        raise ValueError(f"candidates: heatmap must be [{NUM_ANGLES}, {NUM_DISTANCES}], got "
                         f"shape {heatmap.shape}")
    a_grid = jnp.arange(NUM_ANGLES)[:, None]
    j_grid = jnp.arange(NUM_DISTANCES)[None, :]
    avail = heatmap >= threshold
    out = []
    for _ in range(k):
        flat = jnp.argmax(jnp.where(avail, heatmap, -jnp.inf).ravel())
        a, j = flat // NUM_DISTANCES, flat % NUM_DISTANCES
        out.append((a, j, avail[a, j]))
        avail = avail & ~((_angle_gap(a_grid, a) <= nms_angles)
                          & (jnp.abs(j_grid - j) <= nms_dists))
    a = jnp.stack([o[0] for o in out])
    j = jnp.stack([o[1] for o in out])
    m = jnp.stack([o[2] for o in out])
    ang = (a.astype(jnp.float32) * BIN_RAD + jnp.pi) % (2 * jnp.pi) - jnp.pi
    dist = (j + 1).astype(jnp.float32) * DISTANCE_STEP
    return jnp.where(m, ang, 0.0), jnp.where(m, dist, 0.0), m


def to_world(xy: jax.Array, yaw: jax.Array, angle: jax.Array, distance: jax.Array) -> jax.Array:
    """World (x, y) of candidates at `angle` [k] (relative to `yaw`) and `distance` [k]. [k, 2]."""
    th = yaw + angle
    return xy[None, :] + distance[:, None] * jnp.stack([jnp.cos(th), jnp.sin(th)], -1)


def _angle_to_bin(angle: jax.Array) -> jax.Array:
    return jnp.round(angle / BIN_RAD).astype(jnp.int32) % NUM_ANGLES


def recall(pred_angle, pred_dist, pred_mask, true_angle_bin, true_dist_bin, true_mask,
           angle_tol_deg: float = 15.0, dist_tol: float = 0.5) -> jax.Array:
    """Fraction of the true waypoints that some valid candidate matches (within `angle_tol_deg`
    degrees, circularly, and `dist_tol` metres). Leading batch axes allowed: the fraction is
    over all the true waypoints of the batch (1.0 when there are none). [] f32."""
    true_angle = jnp.asarray(true_angle_bin, jnp.float32) * BIN_RAD
    true_dist = (jnp.asarray(true_dist_bin, jnp.float32) + 1) * DISTANCE_STEP
    da = jnp.abs(pred_angle[..., None, :] - true_angle[..., :, None]) % (2 * jnp.pi)
    da = jnp.minimum(da, 2 * jnp.pi - da)  # [..., Kt, Kp]
    dd = jnp.abs(pred_dist[..., None, :] - true_dist[..., :, None])
    hit = (da <= math.radians(angle_tol_deg) + 1e-6) & (dd <= dist_tol + 1e-6) & pred_mask[
        ..., None, :]
    matched = hit.any(-1) & true_mask
    n = jnp.sum(true_mask)
    return jnp.where(n > 0, jnp.sum(matched) / jnp.maximum(n, 1), 1.0)


def precision(pred_angle, pred_dist, pred_mask, free, tol: float = 0.1) -> jax.Array:
    """Fraction of the valid candidates whose straight segment from the agent is free: their
    distance <= `free` (`free_distances` [..., 120]) at their angle bin + `tol`. Leading batch
    axes allowed, pooled over the batch (1.0 when no candidate is valid). [] f32."""
    b = _angle_to_bin(pred_angle)
    f = jnp.take_along_axis(free, b, -1)
    ok = (pred_dist <= f + tol) & pred_mask
    n = jnp.sum(pred_mask)
    return jnp.where(n > 0, jnp.sum(ok) / jnp.maximum(n, 1), 1.0)


@functools.partial(jax.jit, static_argnames=("threshold",))
def heatmap_metrics(heatmap: jax.Array, free: jax.Array, threshold: float = 0.5
                    ) -> dict[str, jax.Array]:
    """Recall and precision of the candidates of heatmaps [N, 120, 12] against the targets of
    free distances [N, 120], with the mean number of candidates and of true waypoints."""
    ang, dist, m = jax.vmap(lambda h: candidates(h, threshold))(heatmap)
    ta, td, tm = jax.vmap(target_waypoints)(free)
    return {"recall": recall(ang, dist, m, ta, td, tm),
            "precision": precision(ang, dist, m, free),
            "candidates": jnp.mean(jnp.sum(m, -1).astype(jnp.float32)),
            "targets": jnp.mean(jnp.sum(tm, -1).astype(jnp.float32))}


# TRAINING DATA


@struct.dataclass
class PosePool:
    """Rendered random poses (leading axis N)."""

    scene_index: jax.Array  # [N] i32, into the split's scenes
    pose: jax.Array  # [N, 3] f32, (x, y, yaw)
    features: jax.Array  # [N, 120, F] f32, panorama_features
    free: jax.Array  # [N, 120] f32, free_distances (the truth)
    depth_free: jax.Array  # [N, 120] f32, depth_free_distances (the baseline)
    depth: jax.Array | None = None  # [N, 4, H, W] f32, the panoramas (`keep_depth` only)


def sample_poses(split: SplitData, n: int, rng: np.random.Generator
                 ) -> tuple[np.ndarray, np.ndarray]:
    """`n` poses uniform over the navigable cells of the split's houses (uniform inside the cell)
    with uniform yaw: scene_index [n] i32, pose [n, 3] f32."""
    nav = np.asarray(split.scenes.navigable)  # [S, Hg, Wg]
    cells = np.argwhere(nav)  # [C, 3] (scene, row, col)
    if len(cells) == 0:
        raise ValueError(f"{split.split}: no navigable cell in its {len(nav)} houses")
    res = float(split.manifest.grid_resolution)
    pick = cells[rng.integers(len(cells), size=n)]
    origin = np.asarray(split.scenes.origin)[pick[:, 0]]  # [n, 2]
    jitter = rng.uniform(0.0, 1.0, size=(n, 2))
    x = origin[:, 0] + (pick[:, 2] + jitter[:, 0]) * res
    y = origin[:, 1] + (pick[:, 1] + jitter[:, 1]) * res
    yaw = rng.uniform(-np.pi, np.pi, size=n)
    return pick[:, 0].astype(np.int32), np.stack([x, y, yaw], -1).astype(np.float32)


@functools.lru_cache(maxsize=8)
def _render_program(env):
    """The jitted chunk renderer of `render_pool`, one per env (so pools of every split share
    the compile)."""
    res = float(env.config.grid_resolution)
    cam_h = float(env.config.camera.camera_height)

    @jax.jit
    def one_chunk(scene, poses):  # scene leaves [c, ...], poses [c, 3] f32
        depth = jax.vmap(env.render_pose)(scene, poses)["depth"]  # [c, 4, H, W]
        free = jax.vmap(lambda nav, org, p: free_distances(nav, org, res, p[:2], p[2]))(
            scene.navigable, scene.origin, poses)
        return (panorama_features(depth), free,
                jax.vmap(lambda d: depth_free_distances(d, cam_h))(depth), depth)

    return one_chunk


def render_pool(split: SplitData, env, n: int, key: jax.Array, chunk: int = 64,
                keep_depth: bool = False) -> PosePool:
    """Renders `n` random navigable poses of `split` with `env` (a pano `NavEnv`; rendering is
    jitted and vmapped in chunks of `chunk` poses) into a PosePool (with the depth images too
    when `keep_depth`)."""
    if env.config.views != "pano":
        raise ValueError(f"waypoints need a panoramic env: EnvConfig.views='pano', got "
                         f"{env.config.views!r}")
    if n < 1 or chunk < 1:
        raise ValueError(f"render_pool: n and chunk must be >= 1, got {n} and {chunk}")
    seed = int(jax.random.randint(key, (), 0, 2 ** 31 - 1))
    scene_index, pose = sample_poses(split, n, np.random.default_rng(seed))
    one_chunk = _render_program(env)
    scenes = jax.tree.map(np.asarray, split.scenes)
    outs = []
    for s in range(0, n, chunk):
        idx, p = scene_index[s: s + chunk], pose[s: s + chunk]
        m = len(idx)
        if m < chunk:  # pad to one program
            idx = np.concatenate([idx, np.repeat(idx[:1], chunk - m)])
            p = np.concatenate([p, np.repeat(p[:1], chunk - m, 0)])
        res = one_chunk(jax.tree.map(lambda x: x[idx], scenes), p)
        outs.append([np.asarray(o)[:m] for o in res[: 4 if keep_depth else 3]])
    feats, free, depth_free = (np.concatenate([o[i] for o in outs]) for i in range(3))
    depth = np.concatenate([o[3] for o in outs]) if keep_depth else None
    return PosePool(scene_index=scene_index, pose=pose, features=feats, free=free,
                    depth_free=depth_free, depth=depth)


# TRAINING


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """The optimiser and the data of `train` (hashable)."""

    steps: int = 2000
    batch_size: int = 32
    lr: float = 3e-3
    pool_size: int = 4096  # random poses rendered once; batches draw from them
    pos_weight: float = 5.0  # weight of the target term of the BCE (waypoint cells are rare)
    render_chunk: int = 64

    def __post_init__(self):
        for name in ("steps", "batch_size", "pool_size", "render_chunk"):
            if getattr(self, name) < 1:
                raise ValueError(f"TrainConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.lr <= 0 or self.pos_weight <= 0:
            raise ValueError(f"TrainConfig.lr and pos_weight must be > 0, got {self.lr} and "
                             f"{self.pos_weight}")


def loss_fn(params: Params, config: WaypointConfig, feats: jax.Array, target: jax.Array,
            pos_weight: float) -> jax.Array:
    """Sigmoid BCE against the soft targets [B, 120, 12], the target term weighted."""
    z = apply_features(params, config, feats)
    ll = pos_weight * target * jax.nn.log_sigmoid(z) + (1 - target) * jax.nn.log_sigmoid(-z)
    return -jnp.mean(ll)


def _rotate(x: jax.Array, shift: jax.Array) -> jax.Array:
    """Rolls [120, ...] by `shift` bins (turning the agent by -shift bins)."""
    return x[(jnp.arange(NUM_ANGLES) + shift) % NUM_ANGLES]


def train(split: SplitData, env, config: WaypointConfig, tc: TrainConfig, key: jax.Array,
          log: Callable[[str], None] = print, pool: PosePool | None = None) -> Params:
    """Trains the predictor on random navigable poses of `split` rendered by `env` (pano).

    A pool of `tc.pool_size` poses is rendered once (`render_pool`, or pass `pool`); each step
    draws `tc.batch_size` of them, each turned by a random multiple of 90 deg (a roll of the
    views, exact for the features), targets from `target_heatmap`, Adam on `loss_fn`.
    """
    k_init, k_pool, k_batch = jax.random.split(key, 3)
    if pool is None:
        pool = render_pool(split, env, tc.pool_size, k_pool, tc.render_chunk)
    if pool.features.shape[-1] != config.rows:
        raise ValueError(f"WaypointConfig.rows={config.rows} but the features have "
                         f"{pool.features.shape[-1]} rows")
    params = init(config, k_init)
    opt = optax.adam(tc.lr)
    opt_state = opt.init(params)
    feats_all, free_all = jnp.asarray(pool.features), jnp.asarray(pool.free)
    n = feats_all.shape[0]

    @jax.jit
    def step(params, opt_state, key):
        k1, k2 = jax.random.split(key)
        idx = jax.random.randint(k1, (tc.batch_size,), 0, n)
        shift = jax.random.randint(k2, (tc.batch_size,), 0, NUM_VIEWS) * (NUM_ANGLES // 4)
        feats = jax.vmap(_rotate)(feats_all[idx], shift)
        target = jax.vmap(target_heatmap)(jax.vmap(_rotate)(free_all[idx], shift))
        loss, g = jax.value_and_grad(loss_fn)(params, config, feats, target, tc.pos_weight)
        updates, opt_state = opt.update(g, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, loss

    every = max(tc.steps // 10, 1)
    for t in range(tc.steps):
        params, opt_state, loss = step(params, opt_state, jax.random.fold_in(k_batch, t))
        if (t + 1) % every == 0 or t == 0:
            log(f"step {t + 1}/{tc.steps}: loss {float(loss):.4f}")
    return params


def predict_pool(params: Params, config: WaypointConfig, pool: PosePool,
                 chunk: int = 512) -> np.ndarray:
    """The predicted heatmaps (probabilities) of a pool: [N, 120, 12] f32."""
    fn = jax.jit(lambda f: jax.nn.sigmoid(apply_features(params, config, f)))
    n = pool.features.shape[0]
    outs = []
    for s in range(0, n, chunk):
        part = np.asarray(pool.features[s: s + chunk])
        m = len(part)
        if m < chunk:
            part = np.concatenate([part, np.repeat(part[:1], chunk - m, 0)])
        outs.append(np.asarray(fn(part))[:m])
    return np.concatenate(outs)


def evaluate(params: Params | None, config: WaypointConfig, pool: PosePool,
             threshold: float = 0.5) -> dict[str, float]:
    """Recall/precision of the predictor on a pool; `params=None`: the depth-only heuristic."""
    if params is None:
        heat = jax.vmap(target_heatmap)(jnp.asarray(pool.depth_free))
    else:
        heat = predict_pool(params, config, pool)
    m = heatmap_metrics(jnp.asarray(heat), jnp.asarray(pool.free), threshold)
    return {k: float(v) for k, v in m.items()}


# SAVE / LOAD


def save(directory: str | Path, params: Params, config: WaypointConfig) -> None:
    """Writes `waypoints.msgpack` (the params) and `waypoints_config.json` into `directory`,
    each atomically."""
    save_model(directory, PARAMS_FILE, CONFIG_FILE, params, config)


def load(directory: str | Path) -> tuple[Params, WaypointConfig]:
    """Inverse of `save`.

    Raises:
      FileNotFoundError: naming the missing file.
      WaypointFileError (a ValueError): naming the malformed file and its bad field, or the
        parameter that does not match the config's architecture.
    """
    return load_model(directory, PARAMS_FILE, CONFIG_FILE, WaypointConfig, init,
                      WaypointFileError, "waypoint",
                      "`waypoints.save` (python -m experiments.train_waypoints)")
