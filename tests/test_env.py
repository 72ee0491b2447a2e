"""The MJX env: jitted reset/step, compile-once, walls in every direction, sliding, actions."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from phinav_jax.scenes.mjcf import to_mjcf
from phinav_jax.sim.env import FORWARD, STOP, TURN_LEFT, TURN_RIGHT, check_action


def _finite(tree):
    for leaf in jax.tree.leaves(tree):
        if jnp.issubdtype(leaf.dtype, jax.dtypes.prng_key):
            continue
        a = np.asarray(leaf)
        if np.issubdtype(a.dtype, np.floating):
            assert np.all(np.isfinite(a)), "non-finite value in state"


def test_reset_step_shapes_and_finite(world):
    rng = np.random.default_rng(0)
    s, yaw, g = world.random_pose(rng)
    st = world.reset(jax.random.key(0), world.episode(s, yaw, g))
    cam = world.env.config.camera
    assert st.obs["rgb"].shape == (cam.height, cam.width, 3) and st.obs["rgb"].dtype == jnp.uint8
    assert st.obs["depth"].shape == (cam.height, cam.width)
    assert st.obs["semantic"].shape == (cam.height, cam.width)
    np.testing.assert_allclose(st.path[0, :2], s, atol=1e-5)
    for a in (FORWARD, TURN_LEFT, FORWARD, TURN_RIGHT, FORWARD):
        st = world.step(st, jnp.int32(a))
    _finite(st)
    assert int(st.step) == 5 and int(st.path_len) == 6 and not bool(st.done)
    assert float(st.obs["depth"].max()) <= world.env.config.max_depth
    st = world.step(st, jnp.int32(STOP))
    assert bool(st.done) and bool(st.stop_called)
    frozen = world.step(st, jnp.int32(FORWARD))  # a finished episode does not move
    np.testing.assert_array_equal(frozen.data.qpos, st.data.qpos)
    assert int(frozen.path_len) == int(st.path_len)


def test_turns_are_15_degrees_and_forward_is_25cm(world):
    # A start in the open, facing +x, with room ahead.
    grid = world.house.grid
    dist = world.house.grid.navigable
    rng = np.random.default_rng(1)
    for _ in range(200):
        s, _, g = world.random_pose(rng)
        ahead = s + np.array([0.6, 0.0])
        if world.env._free(world.scene, jnp.asarray(ahead)) and dist[tuple(grid.world_to_cell(s))]:
            break
    st = world.reset(jax.random.key(0), world.episode(s, 0.0, g))
    st2 = world.step(st, jnp.int32(TURN_LEFT))
    assert math.isclose(float(st2.data.qpos[2]), math.radians(15), abs_tol=1e-5)
    st3 = world.step(st2, jnp.int32(TURN_RIGHT))
    assert abs(float(st3.data.qpos[2])) < 1e-5
    st4 = world.step(st3, jnp.int32(FORWARD))
    np.testing.assert_allclose(np.asarray(st4.data.qpos[:2]) - s, [0.25, 0.0], atol=1e-5)


def test_compiles_once(world):
    traces = []

    def counted(state, action):
        traces.append(1)
        return world.env.step(state, action)

    step = jax.jit(counted)
    rng = np.random.default_rng(2)
    s, yaw, g = world.random_pose(rng)
    st = world.reset(jax.random.key(0), world.episode(s, yaw, g))
    for a in (1, 2, 3, 1, 1):
        st = step(st, jnp.int32(a))
    s, yaw, g = world.random_pose(rng)  # a new episode reuses the program too
    st = world.reset(jax.random.key(1), world.episode(s, yaw, g))
    step(st, jnp.int32(1))
    assert len(traces) == 1


def _agent_penetration(house, budget, positions) -> float:
    """Deepest penetration (m) of the agent sphere into any scene geom, by MuJoCo's collision."""
    m = mujoco.MjModel.from_xml_string(to_mjcf(house, budget))
    d = mujoco.MjData(m)
    agent = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "agent")
    worst = 0.0
    for x, y in positions:
        d.qpos[:] = [x, y, 0.0]
        mujoco.mj_forward(m, d)
        for c in d.contact[: d.ncon]:
            other = c.geom1 if c.geom2 == agent else c.geom2
            if agent in (c.geom1, c.geom2) and m.geom_rgba[other][3] > 0:
                if m.geom_bodyid[other] == 0 and c.dist < 0:
                    # The sphere rests on the floor and rolls over rugs (2 cm) by design.
                    if m.geom_pos[other][2] + m.geom_size[other][2] < 0.05:
                        continue
                    worst = max(worst, -float(c.dist))
    return worst


@pytest.mark.parametrize("heading_deg", [0, 45, 90, 135, 180, 225, 270, 315, 30])
def test_never_passes_through_walls(world, heading_deg):
    """Push FORWARD 40 times from several starts in each direction: never off the navigable set,
    never into a wall (checked by MuJoCo's C collision on the exported MJCF)."""
    rng = np.random.default_rng(heading_deg)
    positions = []
    yaw = math.radians(heading_deg)
    for _ in range(3):
        s, _, g = world.random_pose(rng)
        st = world.reset(jax.random.key(0), world.episode(s, yaw, g))
        for _ in range(40):
            st = world.step(st, jnp.int32(FORWARD))
            xy = np.asarray(st.data.qpos[:2])
            assert bool(world.env._free(world.scene, jnp.asarray(xy))), xy
            positions.append(xy)
        assert int(st.collisions) > 0  # 10 m in one direction always meets a wall in this house
    assert _agent_penetration(world.house, world.budget, positions) == 0.0


def test_slides_along_walls(world):
    """Facing a wall at 30 degrees off its normal, FORWARD glides along it instead of stopping."""
    house = world.house
    room = house.rooms[0]
    x0, y0, x1, y1 = room.extent
    # Start near the room's south wall, heading 30 degrees below the -x... i.e. into the wall
    # at a shallow angle: yaw = -60 deg has components (0.5, -0.87).
    rng = np.random.default_rng(3)
    grid = house.grid
    cx = (x0 + x1) / 2 - 1.0
    start = None
    for y in np.arange(y0 + 0.25, y0 + 1.5, 0.05):
        r, c = grid.world_to_cell(np.array([cx, y]))
        if grid.navigable[r, c]:
            start = np.array([cx, y])
            break
    assert start is not None
    _, _, g = world.random_pose(rng)
    st = world.reset(jax.random.key(0), world.episode(start, math.radians(-60), g))
    xs, ys = [], []
    for _ in range(12):
        st = world.step(st, jnp.int32(FORWARD))
        xs.append(float(st.data.qpos[0]))
        ys.append(float(st.data.qpos[1]))
    assert int(st.collisions) > 0
    # Against the wall y stops falling, and x keeps growing by the wall-parallel part.
    assert xs[-1] - xs[-5] > 0.3
    assert abs(ys[-1] - ys[-5]) < 0.06


def test_bad_action_is_an_error(world):
    with pytest.raises(ValueError, match="action 4 is not one of 0..3"):
        check_action(4)
    with pytest.raises(ValueError, match="not one of 0..3"):
        check_action(np.array([1, 2, -1]))
    rng = np.random.default_rng(4)
    s, yaw, g = world.random_pose(rng)
    st = world.reset(jax.random.key(0), world.episode(s, yaw, g))
    with pytest.raises(ValueError, match="action 7"):
        world.env.step(st, 7)
    # Under jit the action cannot raise: it is ignored and counted.
    st2 = world.step(st, jnp.int32(7))
    assert int(st2.invalid_actions) == 1
    np.testing.assert_array_equal(st2.data.qpos, st.data.qpos)


@pytest.mark.slow  # 30-34 s of its own in a fresh clone's `make test` (two houses' programs)
def test_vmap_over_different_houses():
    """One program steps a batch of episodes in two different houses."""
    from phinav_jax.scenes.generator import generate_house
    from phinav_jax.scenes.mjcf import GeomBudget
    from phinav_jax.sim import batch
    from phinav_jax.sim.env import EnvConfig, NavEnv
    from tests.conftest import TINY_CAMERA, TINY_HOUSE

    houses = [generate_house(f"scenes/h{i}.xml", 100 + i, TINY_HOUSE) for i in range(2)]
    budget = GeomBudget.fitting(houses)
    shape = tuple(np.max([h.grid.navigable.shape for h in houses], 0))
    env = NavEnv(budget, EnvConfig(camera=TINY_CAMERA, semantic=False))
    eps = []
    for h in houses:
        cells = np.argwhere(h.grid.navigable)
        s, g = h.grid.cell_to_world(cells[0]), h.grid.cell_to_world(cells[-1])
        f = batch.goal_fields(h, g[None], shape)[0]
        eps.append(batch.make_episode(batch.scene_from_house(h, budget, shape), s, 0.5, g, f))
    ep = batch.stack(eps)
    st = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(0), 2), ep)
    st = jax.jit(jax.vmap(env.step))(st, jnp.array([FORWARD, TURN_LEFT]))
    assert st.obs["rgb"].shape == (2, 16, 16, 3)
    assert not np.array_equal(np.asarray(st.obs["rgb"][0]), np.asarray(st.obs["rgb"][1]))
    single = jax.jit(env.reset)(jax.random.key(0), jax.tree.map(lambda x: x[1], ep))
    single = jax.jit(env.step)(single, jnp.int32(TURN_LEFT))
    np.testing.assert_array_equal(np.asarray(single.obs["rgb"]), np.asarray(st.obs["rgb"][1]))


def test_expert_reaches_the_goal_and_progress_rises(world):
    rng = np.random.default_rng(11)
    for _ in range(3):
        s, yaw, g = world.random_pose(rng)
        st = world.reset(jax.random.key(0), world.episode(s, yaw, g))
        # Zero up to rounding: on a GPU the recomputed distance may differ from the stored one in
        # the last bits (on an H200, 2026-12-21, an exact == 0.0 here failed).
        assert float(world.env.progress(st)) == pytest.approx(0.0, abs=1e-5)
        progress = []
        for _ in range(200):
            st = world.step(st, world.expert(st))
            progress.append(float(world.env.progress(st)))
            if bool(st.done):
                break
        assert bool(st.stop_called)
        assert float(world.env.geodesic_distance(st)) <= world.env.config.expert_stop_distance
        assert progress[-1] > 0.9 or float(st.geodesic_to_goal[0]) < 0.3
        # Geodesic distance never rises along the expert's path (turns keep it, steps lower it).
        geo = np.asarray(st.geodesic_to_goal[: int(st.path_len)])
        assert np.all(np.diff(geo) <= 1e-4)


def test_geodesic_lookup_falls_back_to_the_nearest_reachable_cell():
    from phinav_jax.sim import geodesic

    res = 0.1
    field = np.full((12, 12), geodesic.UNREACHABLE, np.float32)
    field[:, :4] = np.arange(4, dtype=np.float32)[None, :] * res + 1.0  # reachable columns 0-3
    origin = jnp.zeros(2)
    # inside the reachable part: bilinear between cell centres (column 1.5 -> 1.15 m)
    np.testing.assert_allclose(geodesic.lookup(jnp.asarray(field), origin, res,
                                               jnp.array([0.2, 0.55])), 1.15, atol=1e-5)
    # at the centre of cell (5, 6): no neighbour reachable; nearest is column 3, 3 cells away
    got = geodesic.lookup(jnp.asarray(field), origin, res, jnp.array([0.65, 0.55]))
    np.testing.assert_allclose(got, field[5, 3] + 3 * res, atol=1e-5)
    # beyond the search radius: unreachable
    far = geodesic.lookup(jnp.asarray(field), origin, res, jnp.array([1.15, 0.55]))
    assert float(far) == geodesic.UNREACHABLE


def test_fill_pockets_gives_a_pocket_the_nearest_reached_value_plus_the_way_there():
    from phinav_jax.sim import geodesic

    res = 0.1
    nav = np.zeros((10, 10), bool)
    nav[:4, :4] = True  # the goal's room
    nav[4:8, 4:8] = True  # a pocket touching it only across the blocked corner (3,4)/(4,3)
    field = np.full((1, 12, 12), geodesic.UNREACHABLE, np.float32)  # padded past the grid
    field[0, :4, :4] = 1.0 + np.add.outer(np.arange(4), np.arange(4)) * res
    out = geodesic.fill_pockets(field, nav, res)
    np.testing.assert_array_equal(out[0, :4, :4], field[0, :4, :4])  # reached cells unchanged
    np.testing.assert_allclose(out[0, 4, 4], field[0, 3, 3] + np.sqrt(2) * res, rtol=1e-6)
    np.testing.assert_allclose(out[0, 7, 7], field[0, 3, 3] + np.sqrt(32) * res, rtol=1e-6)
    assert (out[0][~np.pad(nav, ((0, 2), (0, 2)))] == geodesic.UNREACHABLE).all()  # walls stay
    # a pocket 4+ cells deep, beyond lookup's own fallback radius, now has a finite distance
    got = geodesic.lookup(jnp.asarray(out[0]), jnp.zeros(2), res, jnp.array([0.75, 0.75]))
    np.testing.assert_allclose(float(got), out[0, 7, 7], rtol=1e-5)  # the centre of (7, 7)
    raw = geodesic.lookup(jnp.asarray(field[0]), jnp.zeros(2), res, jnp.array([0.75, 0.75]))
    assert float(raw) == geodesic.UNREACHABLE
