"""Ray-cast camera vs MuJoCo's own C ray caster (`mj_multiRay`) on the exported MJCF."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from phinav_jax.scenes import catalogue as cat
from phinav_jax.scenes.mjcf import to_mjcf
from phinav_jax.sim import render
from phinav_jax.sim.env import TURN_LEFT, EnvConfig
from tests.conftest import TINY_CAMERA, make_world


def mujoco_cast(mj_model, mj_data, qpos, camera, cam_index=0):
    """Distances, geom ids and normals of every pixel ray from MuJoCo's C caster."""
    mj_data.qpos[:] = qpos
    mujoco.mj_forward(mj_model, mj_data)
    xmat = mj_data.cam_xmat[cam_index].reshape(3, 3)
    dirs = (render.pixel_directions(camera) @ xmat.T).astype(np.float64)
    n = len(dirs)
    geom = np.zeros(n, np.int32)
    dist = np.zeros(n)
    normal = np.zeros(3 * n)
    agent = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_BODY, "agent")
    mujoco.mj_multiRay(mj_model, mj_data, mj_data.cam_xpos[cam_index].copy(), dirs.ravel(), None,
                       1, agent, geom, dist, normal.reshape(-1, 1), n, 1e6)
    return dist, geom, normal.reshape(n, 3), dirs


@pytest.fixture(scope="module", params=["fast", "mjx"])
def caster_world(request):
    return make_world(EnvConfig(camera=TINY_CAMERA, caster=request.param))


def test_parity_with_mj_multiray(caster_world):
    w = caster_world
    m = mujoco.MjModel.from_xml_string(to_mjcf(w.house, w.budget, w.env.config.camera))
    d = mujoco.MjData(m)
    cast = jax.jit(w.env.cast)
    rng = np.random.default_rng(0)
    equal, total, worst = 0, 0, 0.0
    for _ in range(6):
        s, yaw, g = w.random_pose(rng)
        st = w.reset(jax.random.key(0), w.episode(s, yaw, g))
        dist, geom = cast(w.scene, st.data)
        ref_dist, ref_geom, _, _ = mujoco_cast(m, d, np.asarray(st.data.qpos), w.env.config.camera)
        geom, dist = np.asarray(geom[0]), np.asarray(dist[0])
        same = geom == ref_geom
        equal += same.sum()
        total += same.size
        hit = same & (ref_geom >= 0)
        if hit.any():
            worst = max(worst, float(np.abs(dist[hit] - ref_dist[hit]).max()))
    assert equal / total >= 0.99, f"geom ids agree on {equal / total:.4f} of pixels"
    assert worst < 0.01, f"depth differs by {worst:.4f} m"


def test_normals_match_mujoco(world):
    m = mujoco.MjModel.from_xml_string(to_mjcf(world.house, world.budget, world.env.config.camera))
    d = mujoco.MjData(m)
    rng = np.random.default_rng(5)
    s, yaw, g = world.random_pose(rng)
    st = world.reset(jax.random.key(0), world.episode(s, yaw, g))
    ref_dist, ref_geom, ref_n, dirs = mujoco_cast(m, d, np.asarray(st.data.qpos),
                                                  world.env.config.camera)
    gt = world.budget.total
    n = render.surface_normals(st.data.cam_xpos[0], jnp.asarray(dirs, jnp.float32),
                               jnp.asarray(ref_dist, jnp.float32), jnp.asarray(ref_geom),
                               st.data.geom_xpos[:gt], st.data.geom_xmat[:gt],
                               jnp.asarray(world.scene.geom_size), world.budget.counts())
    hit = ref_geom >= 0
    cos = np.abs(np.sum(np.asarray(n)[hit] * ref_n[hit], -1))
    assert np.mean(cos > 0.999) > 0.97  # box edges may pick either face


def test_observation_channels_agree(world):
    rng = np.random.default_rng(6)
    s, yaw, g = world.random_pose(rng)
    st = world.reset(jax.random.key(0), world.episode(s, yaw, g))
    dist, geom = jax.jit(world.env.cast)(world.scene, st.data)
    geom = np.asarray(geom[0]).reshape(16, 16)
    sem = np.asarray(st.obs["semantic"])
    ref = np.where(geom >= 0, np.asarray(world.scene.geom_semantic)[np.maximum(geom, 0)], 0)
    np.testing.assert_array_equal(sem, ref)
    assert set(np.unique(sem)) <= set(range(len(cat.SEMANTIC_CLASSES)))
    depth = np.asarray(st.obs["depth"])
    # Planar depth = ray distance * cos(angle to the optical axis).
    cos = -render.pixel_directions(world.env.config.camera)[:, 2].reshape(16, 16)
    d = np.asarray(dist[0]).reshape(16, 16)
    np.testing.assert_allclose(depth[geom >= 0], np.minimum(d * cos, 10.0)[geom >= 0], atol=1e-4)
    sky = np.asarray(st.obs["rgb"])[geom < 0]
    assert np.all(sky == np.round(np.array(render.SKY_RGB) * 255).astype(np.uint8))


def test_panorama_views_are_turned_fronts():
    """View k of the panorama equals the front view after turning left 6k times (90k degrees)."""
    w = make_world(EnvConfig(camera=TINY_CAMERA, views="pano", semantic=False))
    rng = np.random.default_rng(8)
    s, yaw, g = w.random_pose(rng)
    st = w.reset(jax.random.key(0), w.episode(s, yaw, g))
    assert st.obs["rgb"].shape == (4, 16, 16, 3)
    pano = np.asarray(st.obs["depth"])
    turned = st
    for k in range(1, 4):
        for _ in range(6):
            turned = w.step(turned, jnp.int32(TURN_LEFT))
        np.testing.assert_allclose(np.asarray(turned.obs["depth"][0]), pano[k], atol=2e-3)
    assert math.isclose(w.env.config.camera.vfov_deg, 90.0)
