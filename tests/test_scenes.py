"""The house generator, the MJCF export and the occupancy grid."""

from __future__ import annotations

import hashlib

import mujoco
import numpy as np
import pytest

from phinav_jax.scenes import catalogue as cat
from phinav_jax.scenes.generator import HouseConfig, generate_house
from phinav_jax.scenes.house import dumps_metadata, house_from_metadata
from phinav_jax.scenes.mjcf import GeomBudget, scene_arrays, template_slots, to_mjcf
from phinav_jax.scenes.occupancy import largest_component, rasterise_rectangles

CONFIG = HouseConfig(rows=(2, 3), cols=(2, 3))


@pytest.fixture(scope="module")
def houses():
    return [generate_house(f"scenes/h{i:02d}.xml", 1000 + i, CONFIG) for i in range(12)]


def test_same_seed_same_bytes(houses, tmp_path):
    a = houses[0]
    b = generate_house(a.scene_id, a.seed, CONFIG)
    budget = GeomBudget.fitting(houses)
    assert to_mjcf(a, budget) == to_mjcf(b, budget)
    assert dumps_metadata(a) == dumps_metadata(b)
    np.testing.assert_array_equal(a.grid.navigable, b.grid.navigable)
    c = generate_house(a.scene_id, a.seed + 1, CONFIG)
    assert hashlib.sha1(to_mjcf(c, budget).encode()).digest() != hashlib.sha1(
        to_mjcf(a, budget).encode()).digest()


def test_mjcf_loads_standalone(houses, tmp_path):
    budget = GeomBudget.fitting(houses)
    for h in houses[:4]:
        path = tmp_path / "house.xml"
        path.write_text(to_mjcf(h, budget))
        m = mujoco.MjModel.from_xml_path(str(path))
        assert m.ngeom == budget.total + 1  # every slot plus the agent
        assert m.nmat >= 1 and m.ncam == 4
        assert not np.any(m.geom_type == mujoco.mjtGeom.mjGEOM_CYLINDER)
        arr = scene_arrays(h, budget)
        np.testing.assert_allclose(arr["geom_pos"], m.geom_pos[: budget.total], atol=1e-6)
        # Geoms of every type keep their metadata order within their type.
        slots = template_slots(h, budget)
        for i, g in enumerate(h.geoms):
            assert mujoco.mjtGeom(m.geom_type[slots[i]]).name.lower().endswith(g.type)


def test_rooms_doors_and_landmarks(houses):
    for h in houses:
        rows, cols = h.grid_shape
        assert len(h.rooms) == rows * cols
        types = [r.type for r in h.rooms]
        distinct = min(len(types), len(cat.ROOM_TYPES))
        assert len(set(types)) >= distinct - 2  # distinct while they last (a few repeats allowed)
        # Doorways: a spanning tree (connected) plus possible loops, each between neighbours.
        assert len(h.doors) >= len(h.rooms) - 1
        for d in h.doors:
            (r1, c1), (r2, c2) = h.rooms[d.rooms[0]].cell, h.rooms[d.rooms[1]].cell
            assert abs(r1 - r2) + abs(c1 - c2) == 1
        comp = largest_component(h.grid.navigable)
        assert set(np.unique(h.grid.room_index[comp])) >= set(range(len(h.rooms)))
        for o in h.objects:
            assert o.category in cat.CATEGORY_BY_NAME and o.colour in cat.COLOURS
            assert o.colour in cat.CATEGORY_BY_NAME[o.category].colours
            x0, y0, x1, y1 = h.rooms[o.room].extent
            assert (x0 - 1e-6 <= o.position[0] <= x1 + 1e-6
                    and y0 - 1e-6 <= o.position[1] <= y1 + 1e-6)
        for r in h.rooms:  # required furniture is present (it always fits in these rooms)
            present = {o.category for o in h.objects if o.room == r.index}
            assert set(cat.ROOM_TYPE_BY_NAME[r.type].required) <= present
    # Loops appear in some houses: paths then have real choices.
    assert any(len(h.doors) > len(h.rooms) - 1 for h in houses)
    shapes = {g.type for h in houses for g in h.geoms}
    assert shapes == set(cat.GEOM_TYPES)


def test_walls_coloured_per_room_type(houses):
    h = houses[0]
    for g in h.geoms:
        if g.semantic == cat.SEMANTIC_ID["wall"]:
            room = h.rooms[g.room]
            assert room.wall_colour in cat.ROOM_TYPE_BY_NAME[room.type].wall_colours
            assert tuple(g.rgba[:3]) == cat.COLOURS[room.wall_colour]


def test_metadata_round_trip(houses):
    h = houses[1]
    import json

    meta = json.loads(dumps_metadata(h))
    back = house_from_metadata(meta, {"occupied": h.grid.occupied, "navigable": h.grid.navigable,
                                      "room_index": h.grid.room_index})
    assert back == h or dumps_metadata(back) == dumps_metadata(h)


def test_rasterise_rotated_rectangle():
    occ = rasterise_rectangles((40, 40), (0.0, 0.0), 0.1, [(2.0, 2.0, 1.0, 0.05, np.pi / 4)])
    # A 2 m x 0.1 m bar at 45 degrees: the cells along the diagonal through (2, 2) are hit.
    for t in np.linspace(-0.6, 0.6, 7):
        x = y = 2.0 + t
        assert occ[int(y / 0.1), int(x / 0.1)]
    assert not occ[int(2.6 / 0.1), int(1.4 / 0.1)]


def test_navigable_keeps_clear_of_walls(houses):
    """Every navigable cell centre is farther than the agent radius from every wall box."""
    h = houses[2]
    walls = [g for g in h.geoms if g.semantic == cat.SEMANTIC_ID["wall"]]
    pts = h.grid.cell_to_world(np.argwhere(h.grid.navigable))
    for g in walls:
        dx = np.maximum(np.abs(pts[:, 0] - g.pos[0]) - g.size[0], 0)
        dy = np.maximum(np.abs(pts[:, 1] - g.pos[1]) - g.size[1], 0)
        assert np.min(np.hypot(dx, dy)) > h.agent_radius + 0.05


def test_budget_overflow_is_an_error(houses):
    small = GeomBudget(box=3, sphere=1, capsule=1, ellipsoid=1)
    with pytest.raises(ValueError, match=r"exceed the budget"):
        to_mjcf(houses[0], small)


def test_train_and_unseen_seeds_disjoint():
    import numpy.random as npr

    from phinav_jax.data.presets import get_preset

    p = get_preset("r2r")
    seeds = npr.SeedSequence([0, 0x5EED]).spawn(3)[0].generate_state(
        p.train_scenes + p.unseen_scenes)
    assert len(set(seeds.tolist())) == len(seeds)
