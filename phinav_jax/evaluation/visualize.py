"""Looking at episodes: a top-down map of a house with the reference and agent paths, the
egocentric RGB-D frames of one rollout, and a video writer (mp4 through imageio-ffmpeg, else gif).
"""

from __future__ import annotations

import functools
import importlib.util
import io
import math
import os
import tempfile
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from matplotlib import patheffects
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Circle, Polygon, Rectangle
from PIL import Image

from phinav_jax.data.dataset import SplitData
from phinav_jax.data.r2r_format import DatasetError, atomic_write_bytes, gt_file
from phinav_jax.evaluation.rollouts import (
    expert_policy,
    forward_only_policy,
    random_policy,
    train_action_stats,
)
from phinav_jax.scenes import catalogue as cat
from phinav_jax.scenes.house import House
from phinav_jax.sim.env import EnvConfig, NavEnv

POLICIES = ("expert", "gt", "random", "forward")
SUCCESS_RADIUS = 3.0  # R2R-CE's success distance, metres
MAP_WIDTH_PX = 800
_DPI = 100
_WALL_CLASSES = (cat.SEMANTIC_ID["wall"], cat.SEMANTIC_ID["door frame"])
_OUTLINE = [patheffects.withStroke(linewidth=2.0, foreground="white")]


# --- top-down map -------------------------------------------------------------------------------


def _lighten(rgb, amount: float) -> tuple[float, float, float]:
    return tuple(float(c + (1.0 - c) * amount) for c in rgb)


def _darken(rgb, amount: float) -> tuple[float, float, float]:
    return tuple(float(c * (1.0 - amount)) for c in rgb)


def _footprint(x: float, y: float, length: float, depth: float, yaw: float) -> np.ndarray:
    """[4, 2] corners of a length x depth rectangle centred at (x, y), rotated by yaw."""
    half = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]], np.float64) * [length / 2, depth / 2]
    c, s = math.cos(yaw), math.sin(yaw)
    return half @ np.array([[c, s], [-s, c]]) + [x, y]


def _label_spot(extent, n_chars: int, objects, metres_per_px: float) -> tuple[float, float]:
    """Where in a room its name overlaps no landmark: the first free spot of a fixed list."""
    x0, y0, x1, y1 = extent
    half_w = 0.5 * n_chars * 7.5 * metres_per_px  # ~7.5 px a bold character at 9 pt, 100 dpi
    half_h = 9.0 * metres_per_px
    boxes = []
    for obj in objects:
        c = _footprint(obj.position[0], obj.position[1], obj.size[0], obj.size[1], obj.yaw)
        boxes.append((*c.min(0), *c.max(0)))
    for fx, fy in ((0.5, 0.5), (0.5, 0.62), (0.5, 0.38), (0.5, 0.74), (0.5, 0.26), (0.35, 0.5),
                   (0.65, 0.5), (0.5, 0.86), (0.5, 0.14)):
        cx, cy = x0 + fx * (x1 - x0), y0 + fy * (y1 - y0)
        if not any(cx - half_w < bx1 and bx0 < cx + half_w and cy - half_h < by1
                   and by0 < cy + half_h for bx0, by0, bx1, by1 in boxes):
            return cx, cy
    return (x0 + x1) / 2, (y0 + y1) / 2


def _xy(points) -> np.ndarray | None:
    """[..., 2 or 3] -> [..., 2] float64 (x, y), or None."""
    if points is None:
        return None
    a = np.asarray(points, np.float64)
    return a[..., :2]


def top_down_map(
    house: House,
    reference=None,
    agent_path=None,
    goal=None,
    start=None,
    *,
    start_yaw: float | None = None,
    success_radius: float = SUCCESS_RADIUS,
    title: str | None = None,
    width_px: int = MAP_WIDTH_PX,
) -> np.ndarray:
    """Draws a house from above, with an episode's paths on it.

    Rooms are filled with their (lightened) floor colour and labelled with their type; walls are
    drawn dark, tinted by their colour, so doorways show as gaps; the non-navigable margin (walls
    and obstacles inflated by the agent radius) is shaded faintly; each landmark is its rotated
    footprint in its own colour, labelled with its category.

    Args:
      house: the house to draw.
      reference: [R, 2|3] the reference path (the episode's dense gt `locations`), a green line.
      agent_path: [T, 2|3] the agent's positions, a blue line.
      goal: [2|3] the goal, a star with the success radius as a dashed circle.
      start: [2|3] the start, a circle (with a heading arrow if `start_yaw` is given).
      start_yaw: the start heading, radians about z.
      success_radius: radius of the dashed circle around the goal, metres.
      title: text above the map.
      width_px: width of the image in pixels.

    Returns:
      [H, width_px, 3] uint8 RGB image; the same inputs give the same pixels.
    """
    sx, sy = float(house.size[0]), float(house.size[1])
    pad = 0.4
    ax_w, ax_h = sx + 2 * pad, sy + 2 * pad
    # Margins in inches; the axes fill the rest and the figure height follows the house's aspect.
    left, right, bottom, top = 0.7, 0.15, 0.55, 0.4
    width_in = width_px / _DPI
    axes_w_in = width_in - left - right
    height_in = axes_w_in * ax_h / ax_w + bottom + top
    fig = Figure(figsize=(width_in, height_in), dpi=_DPI)
    canvas = FigureCanvasAgg(fig)
    ax = fig.add_axes((left / width_in, bottom / height_in, axes_w_in / width_in,
                       1 - (bottom + top) / height_in))
    ax.set_xlim(-pad, sx + pad)
    ax.set_ylim(-pad, sy + pad)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_facecolor((0.97, 0.97, 0.97))
    if title:
        ax.set_title(title, fontsize=9, loc="left")

    # FLOORS AND ROOM NAMES
    for room in house.rooms:
        x0, y0, x1, y1 = room.extent
        floor = _lighten(cat.COLOURS[room.floor_colour], 0.6)
        ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, facecolor=floor, edgecolor="none",
                               zorder=0))
        metres_per_px = ax_w / (axes_w_in * _DPI)
        lx, ly = _label_spot(room.extent, len(room.type), house.objects, metres_per_px)
        ax.text(lx, ly, room.type, ha="center", va="center", fontsize=9,
                fontweight="bold", color=(0.2, 0.2, 0.2), zorder=5, path_effects=_OUTLINE)

    # NON-NAVIGABLE MARGIN (faint): where the agent's centre may not go
    grid = house.grid
    h, w = grid.navigable.shape
    shade = np.zeros((h, w, 4), np.float32)
    shade[~grid.navigable] = (0.0, 0.0, 0.0, 0.07)
    x_end = grid.origin[0] + w * grid.resolution
    y_end = grid.origin[1] + h * grid.resolution
    ax.imshow(shade, origin="lower", extent=(grid.origin[0], x_end, grid.origin[1], y_end),
              interpolation="nearest", zorder=1)

    # WALLS (dark, tinted by their colour); doorways are the gaps between them
    for g in house.geoms:
        if g.semantic in _WALL_CLASSES and g.type == cat.BOX:
            corners = _footprint(g.pos[0], g.pos[1], 2 * g.size[0], 2 * g.size[1], g.yaw)
            colour = _darken(g.rgba[:3], 0.65)
            ax.add_patch(Polygon(corners, closed=True, facecolor=colour, edgecolor=colour,
                                 linewidth=0.3, zorder=3))

    # LANDMARKS: rotated footprints in their own colour, with the category name
    for obj in house.objects:
        length, depth, _ = obj.size
        corners = _footprint(obj.position[0], obj.position[1], length, depth, obj.yaw)
        category = cat.CATEGORY_BY_NAME.get(obj.category)
        flat = category is not None and not category.obstacle
        ax.add_patch(Polygon(corners, closed=True, facecolor=cat.COLOURS[obj.colour],
                             edgecolor=(0.1, 0.1, 0.1), linewidth=0.6, alpha=0.6 if flat else 1.0,
                             zorder=2 if flat else 4))
        ax.text(obj.position[0], obj.position[1], obj.category, ha="center", va="center",
                fontsize=6, color=(0.05, 0.05, 0.05), zorder=6, path_effects=_OUTLINE)

    # PATHS, START AND GOAL
    ref, path = _xy(reference), _xy(agent_path)
    if ref is not None and len(ref):
        ax.plot(ref[:, 0], ref[:, 1], color=(0.1, 0.7, 0.2), linewidth=6.0, alpha=0.6,
                solid_capstyle="round", zorder=7, label="reference")
    if path is not None and len(path):
        ax.plot(path[:, 0], path[:, 1], color=(0.1, 0.3, 0.9), linewidth=1.6, marker="o",
                markersize=2.0, zorder=8, label="agent")
    s = _xy(start)
    if s is not None:
        ax.add_patch(Circle(tuple(s), 0.15, facecolor="white", edgecolor="black", linewidth=1.5,
                            zorder=9))
        if start_yaw is not None:
            ax.arrow(s[0], s[1], 0.45 * math.cos(start_yaw), 0.45 * math.sin(start_yaw),
                     width=0.03, head_width=0.14, color="black", zorder=9)
    g_ = _xy(goal)
    if g_ is not None:
        ax.add_patch(Circle(tuple(g_), success_radius, fill=False, linestyle="--", linewidth=1.2,
                            edgecolor=(0.85, 0.1, 0.1), zorder=7))
        ax.plot([g_[0]], [g_[1]], marker="*", markersize=16, color=(0.95, 0.15, 0.1),
                markeredgecolor="black", zorder=9, linestyle="none", label="goal")
    if (ref is not None and len(ref)) or (path is not None and len(path)) or g_ is not None:
        ax.legend(loc="lower right", bbox_to_anchor=(1.0, 1.0), ncol=3, fontsize=7,
                  frameon=False, borderaxespad=0.2)

    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()


# --- rollouts with frames -----------------------------------------------------------------------


def render_env(split: SplitData, width: int | None = None, height: int | None = None,
               max_steps: int = 500) -> NavEnv:
    """A monocular rendering env matching `split`'s dataset (its budget, grid and camera).

    Args:
      split: the loaded split.
      width: camera width in pixels (default: the dataset's camera).
      height: camera height in pixels (default: the dataset's camera).
      max_steps: the episode's step limit.
    """
    m = split.manifest
    camera = m.camera
    if width is not None or height is not None:
        camera = type(camera)(**{**camera.__dict__, "width": width or camera.width,
                                 "height": height or camera.height})
    config = EnvConfig(camera=camera, views="mono", semantic=False,
                       grid_resolution=m.grid_resolution, max_steps=max_steps)
    return NavEnv(m.budget, config, agent_radius=m.agent_radius)


@functools.lru_cache(maxsize=8)
def _compiled(env: NavEnv):
    """The env's jitted reset, step and expert policy (compiled once per env)."""
    return jax.jit(env.reset), jax.jit(env.step), jax.jit(expert_policy(env))


def episode_frames(env: NavEnv, split: SplitData, index: int, policy: str = "expert",
                   seed: int = 0) -> dict[str, np.ndarray]:
    """Runs episode `index` of `split` in a rendering env and returns every frame.

    Args:
      env: a rendering env over the split's budget (see `render_env`).
      split: the loaded split.
      index: position of the episode in `split.episodes`.
      policy: "expert" (the env's oracle), "gt" (replays `split.gt`'s actions), "random" (the
        split's ground-truth action distribution) or "forward" (its mean FORWARD count, then STOP).
      seed: seeds the random policy.

    Returns:
      rgb [T, H, W, 3] uint8, depth [T, H, W] f32 metres, pose [T, 3] f32 (x, y, yaw radians),
      actions [T - 1] i32, positions [T, 3] f32; frame t is seen after t actions.
    """
    if policy not in POLICIES:
        raise ValueError(f"unknown policy {policy!r}; expected one of {POLICIES}")
    if not 0 <= index < len(split):
        raise IndexError(f"episode index {index} out of range for {len(split)} episodes")
    if env.config.views != "mono" or not env.config.render:
        raise ValueError("episode_frames needs a rendering monocular env (views='mono')")
    reset, step, expert = _compiled(env)
    episode = split.episode_batch(np.asarray(index))
    key = jax.random.key(seed)
    ep = split.episodes[index]
    eid = str(ep["episode_id"])
    if policy == "gt":
        if eid not in split.gt:
            raise DatasetError(f"{gt_file(split.data_dir, split.split)}: episode {eid}: "
                               "missing from the ground truth")
        replay = [int(a) for a in split.gt[eid]["actions"]]
        choose = lambda st, k, t: replay[t] if t < len(replay) else None  # noqa: E731
    elif policy == "expert":
        choose = lambda st, k, t: expert(st, k)  # noqa: E731
    else:
        probs, n_fwd = train_action_stats(split)
        fn = random_policy(probs) if policy == "random" else forward_only_policy(n_fwd)
        fn = jax.jit(fn)
        choose = lambda st, k, t: fn(st, k)  # noqa: E731

    state = reset(key, episode)
    rgb, depth, pose, actions = [], [], [], []

    def record(st):
        rgb.append(np.asarray(st.obs["rgb"]))
        depth.append(np.asarray(st.obs["depth"]))
        pose.append(np.asarray(st.data.qpos))

    record(state)
    t = 0
    while not bool(state.done) and t < env.config.max_steps:
        action = choose(state, jax.random.fold_in(key, t), t)
        if action is None:
            break
        actions.append(int(action))
        state = step(state, jnp.int32(action))
        record(state)
        t += 1
    n = int(state.path_len)
    return {
        "rgb": np.stack(rgb).astype(np.uint8),  # [T, H, W, 3]
        "depth": np.stack(depth).astype(np.float32),  # [T, H, W]
        "pose": np.stack(pose).astype(np.float32),  # [T, 3]
        "actions": np.asarray(actions, np.int32),  # [T - 1]
        "positions": np.asarray(state.path[:n], np.float32),  # [T, 3]
    }


def depth_to_rgb(depth: np.ndarray, max_depth: float = 10.0) -> np.ndarray:
    """[..., H, W] metres -> [..., H, W, 3] uint8 greys (near is bright, far or none is black)."""
    d = np.clip(np.asarray(depth, np.float32) / max_depth, 0.0, 1.0)
    grey = np.where(d > 0, (1.0 - d) * 255.0, 0.0).astype(np.uint8)
    return np.repeat(grey[..., None], 3, axis=-1)


# --- video --------------------------------------------------------------------------------------


def upscale(frames: np.ndarray, min_size: int = 256) -> np.ndarray:
    """[..., H, W, C] -> nearest-neighbour upscaled by the smallest integer factor reaching
    `min_size` pixels on the shorter side."""
    h, w = frames.shape[-3], frames.shape[-2]
    k = max(1, math.ceil(min_size / min(h, w)))
    return np.repeat(np.repeat(frames, k, axis=-3), k, axis=-2)


def has_ffmpeg() -> bool:
    """Whether imageio can write mp4 here (its ffmpeg plugin needs the imageio-ffmpeg package)."""
    return importlib.util.find_spec("imageio_ffmpeg") is not None


def _replace(tmp: str, path: Path) -> None:
    """Renames a finished temporary file onto `path`, with the umask's usual permissions."""
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)
    os.replace(tmp, path)


def write_video(path: str | os.PathLike, frames: np.ndarray, fps: int = 6,
                min_size: int = 256) -> Path:
    """Writes frames as an .mp4 (with an ffmpeg backend) or else an animated .gif, atomically.

    Args:
      path: where to write; its suffix is replaced by the format actually written.
      frames: [T, H, W, 3] or [T, H, W] uint8.
      fps: frames per second.
      min_size: frames are upscaled (nearest neighbour) to at least this many pixels.

    Returns:
      The path written (`.mp4` or `.gif`).
    """
    frames = np.asarray(frames)
    if frames.ndim == 3:
        frames = np.repeat(frames[..., None], 3, axis=-1)
    if frames.ndim != 4 or frames.shape[-1] != 3 or len(frames) == 0:
        raise ValueError(f"frames must be [T, H, W, 3] with T >= 1, got {frames.shape}")
    frames = upscale(frames.astype(np.uint8), min_size)
    mp4 = has_ffmpeg()
    out = Path(path).with_suffix(".mp4" if mp4 else ".gif")
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{out.name}.", suffix=out.suffix, dir=out.parent)
    os.close(fd)
    try:
        if mp4:
            import imageio.v2 as imageio

            with imageio.get_writer(tmp, format="FFMPEG", mode="I", fps=fps,
                                    macro_block_size=1) as writer:
                for f in frames:
                    writer.append_data(f)
        else:
            images = [Image.fromarray(f) for f in frames]
            images[0].save(tmp, format="GIF", save_all=True, append_images=images[1:],
                           duration=max(1, round(1000 / fps)), loop=0)
        _replace(tmp, out)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return out


def write_png(path: str | os.PathLike, image: np.ndarray) -> Path:
    """Writes an [H, W, 3] uint8 image as a PNG, atomically; returns the path."""
    buf = io.BytesIO()
    Image.fromarray(np.asarray(image, np.uint8)).save(buf, format="PNG")
    atomic_write_bytes(path, buf.getvalue())
    return Path(path)


def write_npz(path: str | os.PathLike, **arrays: np.ndarray) -> Path:
    """Writes `arrays` into a compressed .npz, atomically; returns the path."""
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    atomic_write_bytes(path, buf.getvalue())
    return Path(path)
