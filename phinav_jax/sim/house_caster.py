"""`house`: an exact ray caster for a level camera in the generated houses, with the contract of
`render.cast_fast` and much less work per ray.

Why it can be exact. Two preconditions, which the env and the generator always meet (and
tests/test_house_caster.py checks):
1. The camera is level (the agent only yaws), so all rays of image column j lie in one vertical
   plane with horizontal unit direction u_j: pixel (i, j)'s direction is d = (h_ij u_j, dz_ij),
   h_ij = |d_xy| > 0. Going t along the ray goes s = h_ij t horizontally, at height
   z(s) = o_z + s / w_ij with w_ij = h_ij / dz_ij.
2. Geoms are turned about z only, boxes and ellipsoids by multiples of 90 degrees (walls, floors
   and every landmark part are): a box is then axis-aligned in the world with half-extents
   |R| size, an ellipsoid has world-aligned semi-axes, a capsule stands upright.

The method. Each ray-geom test splits into a part that depends on the column only (W x G work,
done once) and a few flops per pixel; the tests are `cast_fast`'s, rearranged, not approximated.
- Boxes (floors, furniture): the x and y slabs of the slab test are the column's 2-D slab test
  [sn_j, sf_j]; only the z slab, (z_lo - o_z, z_hi - o_z) * w_ij in units of s, is per pixel.
- Walls: all walls span one z range [z_lo, z_hi] holding the camera height, so along any ray the
  heights inside it are s in [0, s_top_ij] (s_top = max((z_lo - o_z) w, (z_hi - o_z) w)). For a
  wall whose footprint the camera is outside of, the z slab is entered at s < 0, so it can never
  decide the entry: no ray enters such a wall from above or below, the entry is the 2-D one, sn_j,
  and the wall is hit iff sn_j <= s_top_ij. Hence the first wall a ray hits, if any, is the
  column's nearest wall in 2-D (any farther wall is farther than s_top too): one argmin per column
  and one compare per pixel, instead of a slab test per pixel and wall. The wall set is the
  caller's `wall_mask` minus any box that breaks this (another z range, camera inside or within
  1 um of the footprint); those go to the general box test, so any mask gives the same image.
- Spheres and capsule caps: `cast_fast`'s quadratic per pixel, with the discriminant taken from
  the ray's distance to the centre (no cancellation on grazing rays, so closer to MuJoCo's float64
  than `cast_fast`). Capsule sides: an upright cylinder is a circle in the column's plane, so its
  entry s_j is per column and only |z(s_j) - c_z| <= half-length is per pixel.
- Ellipsoids: in coordinates scaled by the semi-axes e the direction is (h u_j / e_xy, dz / e_z),
  u_j / e_xy per column.
The general boxes and the used quadric slots are swept in chunks inside a `while_loop` that keeps
a running nearest hit per pixel (no [G, H, W] array is formed), over a per-scene order that puts
them first and stops after the last one, so walls and parked slots (`used_mask` False: at z = -50,
below the floors) cost nothing per pixel. Sweeping a slot that could have been skipped is
harmless (its test is exact); ties go to the lower slot, as `cast_fast`'s argmin.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from phinav_jax.scenes import catalogue as cat
from phinav_jax.sim.render import FAR

_EPS_T = 1e-6  # smallest accepted ray distance, as `render._first_hit`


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
    dx, dy, dz = d[..., 0], d[..., 1], d[..., 2]  # [H, W] each
    h = jnp.sqrt(dx * dx + dy * dy)  # horizontal speed, > 0 when level
    aa = dx * dx + dy * dy + dz * dz  # [H, W] |d|^2, 1 up to rounding (kept as `cast_fast`)
    inv_aa = 1.0 / aa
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
        lo = (c[:, None, :2] - e[:, None, :2] - origin[:2]) * inv  # [nb, W, 2]
        hi = (c[:, None, :2] + e[:, None, :2] - origin[:2]) * inv
        sn = jnp.max(jnp.minimum(lo, hi), -1)  # [nb, W]
        sf = jnp.min(jnp.maximum(lo, hi), -1)
        zl = c[:, 2] - e[:, 2] - origin[2]  # [nb]
        zh = c[:, 2] + e[:, 2] - origin[2]

        # Walls: the column's nearest wall, kept where the ray is still below its top.
        ref = jnp.argmax(wall_mask[sl])
        # Outside by > 1 um in x or y: every entry is at s > 1 um >= the per-pixel s threshold.
        outside = jnp.any(jnp.abs(origin[:2] - c[:, :2]) - e[:, :2] > _EPS_T, -1)
        wall = (wall_mask[sl] & used_mask[sl] & outside & (zl == zl[ref]) & (zh == zh[ref])
                & (zl[ref] < 0) & (zh[ref] > 0))
        cand = jnp.where(wall[:, None] & (sf >= sn) & (sn > 0), sn, FAR)  # [nb, W]
        s_wall, g_wall = jnp.min(cand, 0), jnp.argmin(cand, 0).astype(jnp.int32)
        s_top = jnp.maximum(zl[ref] * w, zh[ref] * w)  # [H, W]
        wall_hit = (s_wall < FAR) & (s_wall <= s_top)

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

    # SPHERES, CAPSULES, ELLIPSOIDS
    def roots(rx, ry, rz, r2):
        """Both roots of |rel + t d| = r, with the discriminant from the distance of the ray to
        the centre (no cancellation on grazing rays)."""
        b = (dx * rx + dy * ry + dz * rz) * inv_aa  # the ray's closest approach at t = -b
        qx, qy, qz = rx - b * dx, ry - b * dy, rz - b * dz
        disc = (r2 - (qx * qx + qy * qy + qz * qz)) * inv_aa
        sq = jnp.sqrt(jnp.maximum(disc, 0.0))
        return -b - sq, -b + sq, disc >= 0

    def sphere_t(rx, ry, rz, r2):
        t0, t1, real = roots(rx, ry, rz, r2)
        t = jnp.where(t0 > _EPS_T, t0, t1)
        return jnp.where(real & (t > _EPS_T), t, FAR)

    def capsule_t(s_side, rx, ry, rz, half, r2):
        t_side = s_side / h
        ok = (jnp.abs(rz + t_side * dz) <= half) & (t_side > _EPS_T)
        t = jnp.where(ok, t_side, FAR)
        for cap_z in (rz - half, rz + half):  # the caps: spheres at z = +-half
            t0, _, real = roots(rx, ry, cap_z, r2)
            t = jnp.minimum(t, jnp.where(real & (t0 > _EPS_T), t0, FAR))
        return t

    def ellipsoid_t(ux, uy, inv_ez, ox, oy, oz):  # in coordinates scaled by the semi-axes
        sx, sy, sz = h * ux, h * uy, dz * inv_ez
        inv_a = 1.0 / (sx * sx + sy * sy + sz * sz)
        b = (ox * sx + oy * sy + oz * sz) * inv_a
        qx, qy, qz = ox - b * sx, oy - b * sy, oz - b * sz
        disc = (1.0 - (qx * qx + qy * qy + qz * qz)) * inv_a
        sq = jnp.sqrt(jnp.maximum(disc, 0.0))
        t0, t1 = -b - sq, -b + sq
        t = jnp.where(t0 > _EPS_T, t0, t1)
        return jnp.where((disc >= 0) & (t > _EPS_T), t, FAR)

    for k in (1, 2, 3):
        if counts[k] == 0:
            continue
        sl = slots[k]
        rel = origin - geom_xpos[sl]  # [n, 3]
        size = geom_size[sl]
        if k == 1:
            fn, args = sphere_t, (rel[:, 0], rel[:, 1], rel[:, 2], size[:, 0] ** 2)
        elif k == 2:
            r2, half = size[:, 0] ** 2, size[:, 1]
            p = rel[:, None, 0] * u[:, 0] + rel[:, None, 1] * u[:, 1]  # [n, W]
            qx, qy = rel[:, None, 0] - p * u[:, 0], rel[:, None, 1] - p * u[:, 1]
            disc = r2[:, None] - (qx * qx + qy * qy)  # the side: a circle in the column's plane
            s_side = jnp.where(disc >= 0, -p - jnp.sqrt(jnp.maximum(disc, 0.0)), -FAR)
            fn, args = capsule_t, (s_side, rel[:, 0], rel[:, 1], rel[:, 2], half, r2)
        else:
            e = _world_extent(geom_xmat[sl], size)
            os_ = rel / e
            ue = u / e[:, None, :2]  # [n, W, 2]
            fn, args = ellipsoid_t, (ue[..., 0], ue[..., 1], 1.0 / e[:, 2], os_[:, 0],
                                     os_[:, 1], os_[:, 2])
        order, n_active = _first(used_mask[sl])
        best = _sweep(fn, args, order, n_active, starts[k], chunk, best)

    t, geom = best[0].reshape(-1), best[1].reshape(-1)
    hit = t < FAR
    return jnp.where(hit, t, -1.0), jnp.where(hit, geom, -1)
