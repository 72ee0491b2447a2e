"""Observations rendered at given poses in stacked scenes, in fixed-size chunks (one compile per
chunk size), off the rollout: NavCLIP's training frames, the learned speaker's videos."""

from __future__ import annotations

import functools
from collections.abc import Callable

import jax
import numpy as np

from phinav_jax.buckets import padded_size
from phinav_jax.sim.env import NavEnv


@functools.partial(jax.jit, static_argnums=(0,))
def _render(env: NavEnv, scenes, scene_idx: jax.Array, poses: jax.Array) -> dict[str, jax.Array]:
    """Observations of poses [B, 3] in scenes[scene_idx] [B] (scenes: leaves [S, ...])."""
    def one(s, p):
        return env.render_pose(jax.tree.map(lambda x: x[s], scenes), p)

    obs = jax.vmap(one)(scene_idx, poses)
    return {k: obs[k] for k in ("rgb", "semantic", "instance")}


def render_frames(env: NavEnv, scenes, scene_idx: np.ndarray, poses: np.ndarray,
                  chunk: int = 256) -> dict[str, np.ndarray]:
    """rgb [F, H, W, 3] u8, semantic [F, H, W] u8 and instance [F, H, W] i16 of poses [F, 3]
    (x, y, yaw) in the scenes `scene_idx` [F] of stacked `scenes` (leaves [S, ...]: a split's
    `SplitData.scenes`, or `sim.batch.stack` of any houses), rendered `chunk` at a time (fewer
    frames: padded to a power of two, `buckets.padded_size`)."""
    n = len(poses)
    size = padded_size(n, chunk)
    outs = []
    for s in range(0, n, size):
        idx = np.arange(s, min(s + size, n))
        pad = np.concatenate([idx, np.repeat(idx[:1], size - len(idx))])
        obs = _render(env, scenes, scene_idx[pad], poses[pad])
        outs.append({k: np.asarray(v)[: len(idx)] for k, v in obs.items()})
    out = {k: np.concatenate([o[k] for o in outs]) for k in outs[0]}
    out["semantic"] = out["semantic"].astype(np.uint8)
    out["instance"] = out["instance"].astype(np.int16)
    return out


def make_path_renderer(env: NavEnv, chunk: int) -> Callable:
    """jit `(scenes [B], pose [B,T,3]) -> rgb [B,T,H,W,3] u8` (mono) or `[B,T,4,H,W,3]` (pano):
    the frames of whole paths, for speakers and scorers that read pixels on the host."""

    def run(scenes, pose):
        def one(a):
            scene, p = a
            return jax.vmap(lambda q: env.render_pose(scene, q)["rgb"])(p)

        return jax.lax.map(one, (scenes, pose), batch_size=chunk)

    return jax.jit(run)
