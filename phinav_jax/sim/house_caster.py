"""`house`: an exact ray caster for a level camera in the generated houses, several times faster
than `render.cast_fast` on CPU (the method and why it is exact: `cast_house`'s notes below).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from phinav_jax.scenes import catalogue as cat
from phinav_jax.sim.render import FAR

_EPS_T = 1e-6  # smallest accepted ray distance, as `render._first_hit`

# METHOD
#
# Preconditions (the env and the generator always meet them; the tests check them):
# 1. The camera is level (the agent only yaws): all rays of image column j lie in one vertical
#    plane with horizontal unit direction u_j, and pixel (i, j)'s unit direction is
#    d = (h_ij u_j, dz_ij) with h_ij = |d_xy| > 0. Going t along the ray goes s = h_ij t
#    horizontally, at height z(s) = o_z + s dz_ij / h_ij.
# 2. Geoms are turned about z only, boxes and ellipsoids by multiples of 90 degrees (walls,
#    floors and every landmark part of the generator are): a box is then an axis-aligned box in
#    the world with half-extents |R| size, an ellipsoid has world-aligned semi-axes, a capsule
#    stands upright.
#
# Each ray-geom test then splits into a part that depends on the column only (W x G work, once)
# and a few flops per pixel, with the same arithmetic as `render.cast_fast` rearranged:
# - Boxes: the x and y slabs of the slab test are the column's 2-D slab test [sn_j, sf_j]; only
#   the z slab, (z_lo - o_z, z_hi - o_z) * h / dz in units of s, is per pixel.
# - Walls share one z range [z_lo, z_hi] that holds the camera, so along a ray the heights
#   inside it are s in [0, s_top_ij], s_top = max((z_lo - o_z) w, (z_hi - o_z) w), w = h / dz.
#   A wall whose footprint the camera is outside of is hit iff its 2-D entry sn_j <= s_top_ij
#   (the z slab can never be the later entry, i.e. no ray enters such a box from above or
#   below), so among them only the column's nearest wall in 2-D can be a ray's first wall hit:
#   one argmin per column, one compare per pixel. Boxes that break any of this (other heights,
#   camera inside) are simply left to the general box test, so the split is exact whatever the
#   masks say.
# - Spheres: (o - c).d = h P_j + dz (o - c)_z with P_j = (o - c)_xy . u_j per column.
# - Ellipsoids: scaled by the semi-axes e, a = h^2 |u_j / e_xy|^2 + dz^2 / e_z^2 and
#   b = h (o - c)_xy / e_xy . u_j / e_xy + dz (o - c)_z / e_z^2: per-column dots, per-pixel FMAs.
# - Capsules: the side of an upright capsule is a 2-D circle: its entry s_j is per column, only
#   |z(s_j) - c_z| <= half-length is per pixel; the caps are spheres.
# The general boxes (floors, furniture, any wall left over) and the used quadric slots are then
# swept in chunks inside a `while_loop` keeping a running nearest hit per pixel (no [G, H, W]
# array is ever formed), over a per-scene order that puts them first, so parked slots and walls
# cost nothing per pixel. Sweeping a slot that could have been skipped is harmless (its test is
# exact), ties go to the lower slot as in `cast_fast`'s argmin.


def masks(geom_semantic: jax.Array) -> tuple[jax.Array, jax.Array]:
    """wall_mask [G] and used_mask [G] (bool) from a scene's `geom_semantic` (0 = parked)."""
    return geom_semantic == cat.SEMANTIC_ID["wall"], geom_semantic > 0


def _safe(x: jax.Array) -> jax.Array:
    """x with components below 1e-12 in magnitude replaced by +-1e-12 (as `render._box_t`)."""
    return jnp.where(jnp.abs(x) < 1e-12, jnp.where(x < 0, -1e-12, 1e-12), x)


def _world_extent(xmat: jax.Array, size: jax.Array) -> jax.Array:
    """[G, 3] world half-extents of boxes (semi-axes of ellipsoids) turned by 90-degree yaws."""
    return jnp.einsum("gij,gj->gi", jnp.abs(xmat), size)


def _sweep(pixel_t, geom_args, order, n_active, start, chunk, best):
    """Running nearest hit over the slots `order[:n_active]` (at least), `chunk` per iteration.

    Args:
      pixel_t: (*one slot's geom_args) -> t [H, W] (FAR for none).
      geom_args: arrays with a leading slot axis [n, ...].
      order: [n] int32 slots, those to sweep first; n_active: [] int32.
      start: the type's first slot in the template; best: (t [H, W], geom [H, W]) so far.
    """
    n = order.shape[0]
    pad = -n % chunk
    order = jnp.concatenate([order, jnp.broadcast_to(order[-1:], (pad,))])
    args = tuple(a[order] for a in geom_args)

    def body(carry):
        i, bt, bg = carry
        for j in range(chunk):
            t = pixel_t(*(jax.lax.dynamic_index_in_dim(a, i + j, keepdims=False) for a in args))
            take = t < bt
            bt = jnp.where(take, t, bt)
            bg = jnp.where(take, jax.lax.dynamic_index_in_dim(order, i + j, keepdims=False)
                           + start, bg)
        return i + chunk, bt, bg

    return jax.lax.while_loop(lambda c: c[0] < n_active, body, (jnp.int32(0), *best))[1:]


def _first(mask: jax.Array) -> tuple[jax.Array, jax.Array]:
    """The slots with `mask` first (each part in slot order) [n] int32, and how many [] int32."""
    return jnp.argsort(~mask, stable=True).astype(jnp.int32), jnp.sum(mask, dtype=jnp.int32)


def cast_house(
    origin: jax.Array,
    dirs: jax.Array,
    image_shape: tuple[int, int],
    geom_xpos: jax.Array,
    geom_xmat: jax.Array,
    geom_size: jax.Array,
    counts: tuple[int, int, int, int],
    wall_mask: jax.Array,
    used_mask: jax.Array,
    chunk: int = 4,
) -> tuple[jax.Array, jax.Array]:
    """Nearest hit of each pixel ray of a level camera (`render.cast_fast`'s contract).

    Args:
      origin: [3] the camera position.
      dirs: [H*W, 3] unit world directions, row-major over the image (`pixel_directions` turned
        by a camera whose y axis is world z).
      image_shape: (H, W), static.
      geom_xpos: [G, 3], geom_xmat: [G, 3, 3], geom_size: [G, 3]; slots laid out by type.
      counts: slots per type (box, sphere, capsule, ellipsoid), summing to G.
      wall_mask: [G] bool, the walls (`masks`); a hint: any slot is exact either way.
      used_mask: [G] bool, False only for slots no ray can hit (parked below the floor).
      chunk: slots per `while_loop` iteration, static.

    Returns:
      dist [H*W] (metres along the ray, -1 where nothing is hit), geom [H*W] int32 (slot, -1).
    """
    height, width = image_shape
    d = dirs.reshape(height, width, 3)
    h = jnp.sqrt(d[..., 0] ** 2 + d[..., 1] ** 2)  # [H, W] horizontal speed, > 0 when level
    dz = d[..., 2]
    u = d[0, :, :2] / h[0, :, None]  # [W, 2] each column's horizontal unit direction
    w = h / _safe(dz)  # [H, W] horizontal distance per metre of height
    eps_s = _EPS_T * h
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).tolist()
    slots = [slice(s, s + n) for s, n in zip(starts, counts)]

    # BOXES: 2-D slabs per column, z slab per pixel; in units of s until the end.
    best = (jnp.full((height, width), FAR), jnp.full((height, width), -1, jnp.int32))
    n_box = counts[0]
    if n_box:
        sl = slots[0]
        c, e = geom_xpos[sl], _world_extent(geom_xmat[sl], geom_size[sl])
        inv = 1.0 / _safe(u)  # [W, 2]
        lo = (c[:, None, :2] - e[:, None, :2] - origin[:2]) * inv  # [B, W, 2]
        hi = (c[:, None, :2] + e[:, None, :2] - origin[:2]) * inv
        sn = jnp.max(jnp.minimum(lo, hi), -1)  # [B, W]
        sf = jnp.min(jnp.maximum(lo, hi), -1)
        zl = c[:, 2] - e[:, 2] - origin[2]  # [B]
        zh = c[:, 2] + e[:, 2] - origin[2]

        # Walls: the column's nearest wall, kept where the ray is still below its top.
        ref = jnp.argmax(wall_mask[sl])
        outside = jnp.any(jnp.abs(origin[:2] - c[:, :2]) > e[:, :2], -1)
        wall = (wall_mask[sl] & used_mask[sl] & outside & (zl == zl[ref]) & (zh == zh[ref])
                & (zl[ref] < 0) & (zh[ref] > 0))
        cand = jnp.where(wall[:, None] & (sf >= sn) & (sn > 0), sn, FAR)  # [B, W]
        s_wall, g_wall = jnp.min(cand, 0), jnp.argmin(cand, 0).astype(jnp.int32)
        s_top = jnp.maximum(zl[ref] * w, zh[ref] * w)  # [H, W]
        wall_hit = (s_wall <= s_top) & (s_wall > eps_s)

        def box_s(sn_g, sf_g, zl_g, zh_g):
            z0, z1 = zl_g * w, zh_g * w
            near = jnp.maximum(sn_g, jnp.minimum(z0, z1))
            far = jnp.minimum(sf_g, jnp.maximum(z0, z1))
            s = jnp.where(near > 0, near, far)  # from inside a box, the exit point (as mj_ray)
            return jnp.where((far >= near) & (s > eps_s), s, FAR)

        order, n_active = _first(used_mask[sl] & ~wall)
        bs, bg = _sweep(box_s, (sn, sf, zl, zh), order, n_active, 0, chunk, best)
        take = wall_hit & ((s_wall < bs) | ((s_wall == bs) & (g_wall < bg)))
        bs, bg = jnp.where(take, s_wall, bs), jnp.where(take, g_wall, bg)
        best = (jnp.where(bs < FAR, bs / h, FAR), bg)

    # SPHERES, CAPSULES, ELLIPSOIDS: per-column dot products, a few FMAs per pixel.
    def sphere_t(p, rz, cc):
        b = h * p + dz * rz  # (o - c) . d
        disc = b * b - cc
        sq = jnp.sqrt(jnp.maximum(disc, 0.0))
        t0, t1 = -b - sq, -b + sq
        t = jnp.where(t0 > _EPS_T, t0, t1)
        return jnp.where((disc >= 0) & (t > _EPS_T), t, FAR)

    def capsule_t(s_side, rz, half, p_top, rz_top, cc_top, p_bot, rz_bot, cc_bot):
        t_side = s_side / h
        ok = (jnp.abs(rz + t_side * dz) <= half) & (t_side > _EPS_T)
        t = jnp.where(ok, t_side, FAR)
        for p, rz_cap, cc in ((p_top, rz_top, cc_top), (p_bot, rz_bot, cc_bot)):
            b = h * p + dz * rz_cap
            dd = b * b - cc
            ts = -b - jnp.sqrt(jnp.maximum(dd, 0.0))
            t = jnp.minimum(t, jnp.where((dd >= 0) & (ts > _EPS_T), ts, FAR))
        return t

    def ellipsoid_t(a_col, b_col, cz, bz, cc):
        a = (h * h) * a_col + (dz * dz) * cz
        b = h * b_col + dz * bz
        disc = b * b - a * cc
        sq = jnp.sqrt(jnp.maximum(disc, 0.0))
        t0, t1 = (-b - sq) / a, (-b + sq) / a
        t = jnp.where(t0 > _EPS_T, t0, t1)
        return jnp.where((disc >= 0) & (t > _EPS_T), t, FAR)

    def column_dot(rel):  # [n, 3] -> [n, W]: rel_xy . u_j
        return rel[:, None, 0] * u[:, 0] + rel[:, None, 1] * u[:, 1]

    for k in (1, 2, 3):
        if counts[k] == 0:
            continue
        sl = slots[k]
        rel = origin - geom_xpos[sl]  # [n, 3]
        size = geom_size[sl]
        if k == 1:
            fn, args = sphere_t, (column_dot(rel), rel[:, 2], jnp.sum(rel * rel, -1) - size[:, 0] ** 2)
        elif k == 2:
            r, half = size[:, 0], size[:, 1]
            p = column_dot(rel)
            disc = p * p - (rel[:, None, 0] ** 2 + rel[:, None, 1] ** 2 - r[:, None] ** 2)
            s_side = jnp.where(disc >= 0, -p - jnp.sqrt(jnp.maximum(disc, 0.0)), -FAR)
            caps = []
            for sign in (1.0, -1.0):
                cap = rel - jnp.stack([jnp.zeros_like(half), jnp.zeros_like(half), sign * half], -1)
                caps += [column_dot(cap), cap[:, 2], jnp.sum(cap * cap, -1) - r**2]
            fn, args = capsule_t, (s_side, rel[:, 2], half, *caps)
        else:
            e = _world_extent(geom_xmat[sl], size)
            os_ = rel / e
            ue = u / e[:, None, :2]  # [n, W, 2]
            a_col = jnp.sum(ue * ue, -1)
            b_col = os_[:, None, 0] * ue[..., 0] + os_[:, None, 1] * ue[..., 1]
            fn, args = ellipsoid_t, (a_col, b_col, 1.0 / e[:, 2] ** 2, os_[:, 2] / e[:, 2],
                                     jnp.sum(os_ * os_, -1) - 1.0)
        order, n_active = _first(used_mask[sl])
        best = _sweep(fn, args, order, n_active, starts[k], chunk, best)

    t, geom = best[0].reshape(-1), best[1].reshape(-1)
    hit = t < FAR
    return jnp.where(hit, t, -1.0), jnp.where(hit, geom, -1)
