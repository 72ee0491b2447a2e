"""The `house` caster vs MuJoCo's C `mj_multiRay` and vs `cast_fast` on the same rays, over random
poses of a few generated houses, and the preconditions its exactness rests on."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from phinav_jax.scenes import catalogue as cat
from phinav_jax.scenes.generator import HouseConfig, generate_house
from phinav_jax.scenes.mjcf import CameraConfig
from phinav_jax.sim import bench, house_caster, render
from phinav_jax.sim.env import EnvConfig, NavEnv
from tests.conftest import TINY_HOUSE

POSES = 30  # per camera, cycling over the houses
TOL_M = 1e-4  # distance tolerance where the hit geoms agree


@pytest.fixture(scope="module")
def pool() -> bench.EpisodePool:
    houses = [
        generate_house("scenes/hc_000.xml", 7, TINY_HOUSE),
        generate_house("scenes/hc_001.xml", 1, HouseConfig(rows=(2, 2), cols=(2, 2))),
        generate_house("scenes/hc_002.xml", 2, HouseConfig(rows=(2, 2), cols=(3, 3))),
    ]
    return bench.EpisodePool.of(houses, seed=0)


@pytest.fixture(scope="module")
def casts(pool):
    """(width, height) -> the casts of `_casts` at that camera, each computed once."""
    cache = {}

    def get(width: int, height: int):
        if (width, height) not in cache:
            cache[width, height] = _casts(pool, CameraConfig(width=width, height=height))
        return cache[width, height]

    return get


def _casts(pool: bench.EpisodePool, camera: CameraConfig):
    """{"house", "fast", "C"}: (dist, geom) [B, R] on the same rays, plus the episodes, states and
    house index of each pose."""
    envs = {c: NavEnv(pool.budget, EnvConfig(camera=camera, render=False, caster=c))
            for c in ("house", "fast")}
    eps, which = pool.episodes(POSES, seed=3)
    keys = jax.random.split(jax.random.key(0), POSES)
    states = jax.jit(jax.vmap(envs["house"].reset))(keys, jax.device_put(eps))
    out = {c: tuple(np.asarray(x)[:, 0]
                    for x in jax.jit(jax.vmap(env.cast))(eps.scene, states.data))
           for c, env in envs.items()}
    mj = bench.MujocoCaster(pool.houses, pool.budget, camera)
    origins, dirs = mj.prepare(which, np.asarray(states.data.qpos), 1)
    out["C"] = tuple(x[:, 0] for x in mj.cast(which, origins, dirs))
    return out, eps, states, which


@pytest.mark.parametrize("width,height", [(16, 16), (33, 21)])
def test_parity_with_mj_multiray_and_fast(casts, width, height):
    out, _, _, _ = casts(width, height)
    dist, geom = out["house"]
    assert dist.shape == geom.shape == (POSES, width * height) and geom.dtype == np.int32
    assert np.all((geom >= 0) == (dist > 0)) and np.all(dist[geom < 0] == -1.0)
    assert 0.5 < np.mean(geom >= 0) < 1.0  # mostly walls, floors and furniture, some sky
    for ref in ("C", "fast"):
        ref_dist, ref_geom = out[ref]
        same = geom == ref_geom
        assert same.mean() >= 0.999, f"geom ids = {ref} on {same.mean():.5f} of pixels"
        hit = same & (ref_geom >= 0)
        worst = float(np.abs(dist - ref_dist)[hit].max())
        assert worst <= TOL_M, f"distance differs from {ref} by {worst:.2e} m"


def test_preconditions_hold(pool, casts):
    """Level cameras, yaw-only geoms (boxes and ellipsoids by 90-degree multiples), walls of one
    height range holding the camera with the camera outside every wall, wall hits on vertical
    faces: what the module docstring's argument for exactness assumes."""
    camera = CameraConfig(width=16, height=16)
    _, eps, states, which = casts(16, 16)
    data = states.data
    cam_up = np.asarray(data.cam_xmat)[:, :, :, 1]  # [B, cams, 3]: each camera's y axis
    np.testing.assert_allclose(cam_up, np.broadcast_to([0.0, 0.0, 1.0], cam_up.shape), atol=1e-6)
    g = pool.budget.total
    xmat = np.asarray(data.geom_xmat)[:, :g]
    used = np.asarray(eps.scene.geom_semantic) > 0
    np.testing.assert_allclose(xmat[..., 2, 2][used], 1.0, atol=1e-6)  # turned about z only
    n_box, n_sph, n_cap, _ = pool.budget.counts()
    aligned = np.concatenate([np.arange(n_box), np.arange(n_box + n_sph + n_cap, g)])
    rows = np.abs(xmat[:, aligned])  # a signed permutation: one +-1 per row
    assert np.all(np.isclose(rows.max(-1), 1.0, atol=1e-6)[used[:, aligned]])

    wall = np.asarray(eps.scene.geom_semantic) == cat.SEMANTIC_ID["wall"]  # [B, G]
    pos = np.asarray(data.geom_xpos)[:, :g]
    extent = np.einsum("bgij,bgj->bgi", np.abs(xmat), np.asarray(eps.scene.geom_size))
    z_lo, z_hi = (pos - extent)[..., 2][wall], (pos + extent)[..., 2][wall]
    assert len(np.unique(z_lo)) == len(np.unique(z_hi)) == 1  # one height range for all walls
    cam = np.asarray(data.cam_xpos)[:, 0]  # [B, 3]
    assert np.all((z_lo[0] < cam[:, 2]) & (cam[:, 2] < z_hi[0]))
    inside = np.all(np.abs(cam[:, None, :2] - pos[..., :2]) <= extent[..., :2], -1)
    assert not (inside & wall).any()

    # mj_multiRay's own normals: every wall hit is on a vertical face (never entered from above
    # or below), as argued for a camera whose height is inside the walls' range.
    mj = bench.MujocoCaster(pool.houses, pool.budget, camera)
    origins, dirs = mj.prepare(which, np.asarray(data.qpos), 1)
    n_rays = camera.width * camera.height
    for k, i in enumerate(which):
        geom = np.zeros(n_rays, np.int32)
        dist, normal = np.zeros(n_rays), np.zeros(3 * n_rays)
        mujoco.mj_multiRay(mj.models[i], mj.datas[i], origins[k, 0], dirs[k, 0], None, 1,
                           mj.agent[i], geom, dist, normal.reshape(-1, 1), n_rays, 1e6)
        on_wall = (geom >= 0) & wall[k][np.maximum(geom, 0)]
        assert on_wall.any()
        assert np.all(np.abs(normal.reshape(n_rays, 3)[on_wall, 2]) < 1e-9)


def test_wall_mask_is_only_a_hint(pool):
    """Any wall mask gives the same image: walls left out go to the general box test, and slots
    wrongly marked as walls (other heights: furniture, parked slots) are kept out of the wall
    shortcut."""
    camera = CameraConfig(width=16, height=16)
    env = NavEnv(pool.budget, EnvConfig(camera=camera, render=False, caster="house"))
    eps, _ = pool.episodes(6, seed=5)
    states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(1), 6),
                                          jax.device_put(eps))
    g = pool.budget.total
    dirs0 = jnp.asarray(render.pixel_directions(camera))

    @jax.jit
    @jax.vmap
    def cast(data, wall, used, size):
        return house_caster.cast_house(
            data.cam_xpos[0], dirs0 @ data.cam_xmat[0].T, (camera.height, camera.width),
            data.geom_xpos[:g], data.geom_xmat[:g], size, pool.budget.counts(), wall, used)

    semantic = np.asarray(eps.scene.geom_semantic)
    wall, used = (np.asarray(m) for m in house_caster.masks(semantic))
    size = eps.scene.geom_size
    dist, geom = (np.asarray(x) for x in cast(states.data, wall, used, size))
    for other in (np.zeros_like(wall), semantic != cat.SEMANTIC_ID["floor"]):
        d, k = (np.asarray(x) for x in cast(states.data, other, used, size))
        np.testing.assert_array_equal(k, geom)
        np.testing.assert_allclose(d, dist, atol=1e-6)
