"""Ray-cast camera in JAX: RGB shaded by distance, depth in metres, and per-pixel geom ids.

Two casters give the same answer (tests check both against MuJoCo's C `mj_multiRay`):
`fast`, a dense ray x geom intersection of the four primitive types this benchmark uses, and
`mjx`, `mujoco.mjx.ray` vmapped over pixels. Pixel rays follow MuJoCo's camera convention (the
camera looks along its -z axis, x to the right, y up).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from phinav_jax.scenes import catalogue as cat
from phinav_jax.scenes.mjcf import CameraConfig

SKY_RGB = (0.62, 0.74, 0.92)
FAR = 1e6  # "no hit" sentinel distance inside the casters


def pixel_directions(camera: CameraConfig) -> np.ndarray:
    """[H*W, 3] unit ray directions in the camera frame, row-major from the top-left pixel."""
    f = camera.focal_px
    jj, ii = np.meshgrid(np.arange(camera.width), np.arange(camera.height))
    x = (jj + 0.5 - camera.width / 2) / f
    y = -(ii + 0.5 - camera.height / 2) / f
    d = np.stack([x, y, -np.ones_like(x)], axis=-1).reshape(-1, 3)
    return (d / np.linalg.norm(d, axis=-1, keepdims=True)).astype(np.float32)


def _first_hit(t: jax.Array) -> jax.Array:
    """Keeps strictly positive roots, else FAR."""
    return jnp.where(t > 1e-6, t, FAR)


def _box_t(o, d, size):
    """o, d [R, G, 3] in box frames; size [G, 3] half-sizes -> entry distance [R, G]."""
    inv = 1.0 / jnp.where(jnp.abs(d) < 1e-12, jnp.where(d < 0, -1e-12, 1e-12), d)
    t1 = (-size - o) * inv
    t2 = (size - o) * inv
    tnear = jnp.max(jnp.minimum(t1, t2), axis=-1)
    tfar = jnp.min(jnp.maximum(t1, t2), axis=-1)
    hit = (tfar >= tnear) & (tfar > 0)
    t = jnp.where(tnear > 0, tnear, tfar)  # from inside a box, the exit point (as mj_ray)
    return jnp.where(hit, _first_hit(t), FAR)


def _quadric_t(o, d, scale):
    """Ray vs an axis-aligned ellipsoid with semi-axes `scale` [G, 3] at the origin."""
    os_, ds = o / scale, d / scale
    a = jnp.sum(ds * ds, -1)
    b = jnp.sum(os_ * ds, -1)
    c = jnp.sum(os_ * os_, -1) - 1.0
    disc = b * b - a * c
    sq = jnp.sqrt(jnp.maximum(disc, 0.0))
    t0 = (-b - sq) / a
    t1 = (-b + sq) / a
    t = jnp.where(t0 > 1e-6, t0, t1)
    return jnp.where(disc >= 0, _first_hit(t), FAR)


def _capsule_t(o, d, size):
    """Capsule along z with radius size[:, 0] and half-length size[:, 1]."""
    r, h = size[:, 0], size[:, 1]
    # Side: infinite cylinder x^2 + y^2 = r^2, kept where |z| <= h.
    a = d[..., 0] ** 2 + d[..., 1] ** 2
    b = o[..., 0] * d[..., 0] + o[..., 1] * d[..., 1]
    c = o[..., 0] ** 2 + o[..., 1] ** 2 - r**2
    disc = b * b - a * c
    safe_a = jnp.where(a > 1e-12, a, 1.0)
    t_side = (-b - jnp.sqrt(jnp.maximum(disc, 0.0))) / safe_a
    z = o[..., 2] + t_side * d[..., 2]
    side_ok = (disc >= 0) & (a > 1e-12) & (jnp.abs(z) <= h) & (t_side > 1e-6)
    t = jnp.where(side_ok, t_side, FAR)
    # Caps: spheres of radius r at z = +-h.
    for sign in (1.0, -1.0):
        oc = o - jnp.stack([jnp.zeros_like(h), jnp.zeros_like(h), sign * h], -1)
        bb = jnp.sum(oc * d, -1)
        cc = jnp.sum(oc * oc, -1) - r**2
        dd = bb * bb - cc
        ts = -bb - jnp.sqrt(jnp.maximum(dd, 0.0))
        t = jnp.minimum(t, jnp.where((dd >= 0) & (ts > 1e-6), ts, FAR))
    return t


def cast_fast(
    origin: jax.Array,
    dirs: jax.Array,
    geom_xpos: jax.Array,
    geom_xmat: jax.Array,
    geom_size: jax.Array,
    counts: tuple[int, int, int, int],
) -> tuple[jax.Array, jax.Array]:
    """Nearest hit of each ray among the scene's geoms.

    Args:
      origin: [3] shared ray origin (the camera).
      dirs: [R, 3] unit directions, world frame.
      geom_xpos: [G, 3], geom_xmat: [G, 3, 3], geom_size: [G, 3]; slots laid out by type.
      counts: slots per type (box, sphere, capsule, ellipsoid), summing to G.

    Returns:
      dist [R] (metres along the ray, -1 where nothing is hit), geom [R] int32 (slot, -1).
    """
    ts = []
    start = 0
    for g_type, n in zip(cat.GEOM_TYPES, counts):
        sl = slice(start, start + n)
        start += n
        if n == 0:
            continue
        rel = origin[None, :] - geom_xpos[sl]  # [G, 3]
        # Into each geom's frame: x_local = R^T x_world.
        o = jnp.einsum("gji,gj->gi", geom_xmat[sl], rel)[None]  # [1, G, 3]
        d = jnp.einsum("gji,rj->rgi", geom_xmat[sl], dirs)  # [R, G, 3]
        o = jnp.broadcast_to(o, d.shape)
        size = geom_size[sl]
        if g_type == cat.BOX:
            ts.append(_box_t(o, d, size))
        elif g_type == cat.SPHERE:
            ts.append(_quadric_t(o, d, jnp.repeat(size[:, :1], 3, axis=1)))
        elif g_type == cat.CAPSULE:
            ts.append(_capsule_t(o, d, size))
        else:
            ts.append(_quadric_t(o, d, size))
    t = jnp.concatenate(ts, axis=1)  # [R, G]
    geom = jnp.argmin(t, axis=1).astype(jnp.int32)
    dist = jnp.min(t, axis=1)
    hit = dist < FAR
    return jnp.where(hit, dist, -1.0), jnp.where(hit, geom, -1)


def cast_mjx(
    model: mjx.Model, data: mjx.Data, origin: jax.Array, dirs: jax.Array, agent_body: int
) -> tuple[jax.Array, jax.Array]:
    """The same contract as `cast_fast`, by `mjx.ray` vmapped over rays (agent body excluded)."""

    def one(vec):
        return mjx.ray(model, data, origin, vec, bodyexclude=agent_body)

    return jax.vmap(one)(dirs)


def surface_normals(
    origin: jax.Array, dirs: jax.Array, dist: jax.Array, geom: jax.Array,
    geom_xpos: jax.Array, geom_xmat: jax.Array, geom_size: jax.Array,
    counts: tuple[int, int, int, int],
) -> jax.Array:
    """[R, 3] unit world normals at each ray's hit (any caster); zeros where nothing is hit."""
    type_of = jnp.asarray(np.repeat(np.arange(4), counts), jnp.int32)  # [G] type per slot
    g = jnp.maximum(geom, 0)
    R = geom_xmat[g]  # [R, 3, 3]
    p = jnp.einsum("rji,rj->ri", R, origin[None] + dist[:, None] * dirs - geom_xpos[g])
    size = geom_size[g]
    k = type_of[g]
    ratio = jnp.abs(p) / jnp.maximum(size, 1e-6)
    axis = jax.nn.one_hot(jnp.argmax(ratio, -1), 3) * jnp.sign(p)
    cap = p - jnp.stack([jnp.zeros_like(p[:, 0]), jnp.zeros_like(p[:, 0]),
                         jnp.clip(p[:, 2], -size[:, 1], size[:, 1])], -1)
    ell = p / jnp.maximum(size, 1e-6) ** 2
    n_local = jnp.select([k[:, None] == 0, k[:, None] == 1, k[:, None] == 2], [axis, p, cap], ell)
    n = jnp.einsum("rij,rj->ri", R, n_local)
    n = n / jnp.maximum(jnp.linalg.norm(n, axis=-1, keepdims=True), 1e-9)
    return jnp.where((geom >= 0)[:, None], n, 0.0)


def shade(
    dist: jax.Array, geom: jax.Array, normals: jax.Array, dirs: jax.Array,
    geom_rgba: jax.Array, cos_to_axis: jax.Array, max_depth: float,
) -> tuple[jax.Array, jax.Array]:
    """RGB (uint8) lit by a headlight and darkened with distance, and planar depth in metres.

    Args:
      dist: [R] ray distance or -1; geom: [R] slot or -1; normals: [R, 3]; dirs: [R, 3] world;
      geom_rgba: [G, 4]; cos_to_axis: [R] cosine between each ray and the optical axis;
      max_depth: far clip (misses read as max_depth, as Habitat's depth sensor).
    """
    hit = geom >= 0
    depth = jnp.where(hit, jnp.minimum(dist * cos_to_axis, max_depth), max_depth)
    base = geom_rgba[jnp.maximum(geom, 0), :3]
    lambert = jnp.abs(jnp.sum(normals * dirs, -1))
    light = (0.35 + 0.65 * lambert) * (0.45 + 0.55 * jnp.exp(-jnp.maximum(dist, 0.0) / 8.0))
    rgb = jnp.where(hit[:, None], base * light[:, None], jnp.asarray(SKY_RGB))
    return jnp.round(jnp.clip(rgb, 0.0, 1.0) * 255).astype(jnp.uint8), depth
