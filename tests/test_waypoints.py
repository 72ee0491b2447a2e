"""The waypoint predictor (`phinav_jax.policy.waypoints`, ETPNav's): free distances against a numpy
march on a hand corridor, the targets of a T-junction, NMS (k, suppression, threshold, vmap), the
panorama's angle mapping, recall/precision on hand cases, a short training run on the tiny dataset
that must beat the untrained predictor on held-out (val_unseen) houses, and save/load with its
errors.

One tiny dataset, one pano env, one compiled renderer and one trained model serve the module.
"""

from __future__ import annotations

import dataclasses
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from phinav_jax.data.dataset import load_split
from phinav_jax.scenes.mjcf import CameraConfig
from phinav_jax.policy import waypoints as wp
from phinav_jax.sim.env import EnvConfig, NavEnv
from tests.conftest import build_tiny

SIZE = 16
RES = 0.1
TRAIN = wp.TrainConfig(steps=300, batch_size=32, lr=3e-3, pool_size=1024)
# Measured on this setup (300 steps, 1024 train poses, 256 val_unseen poses): recall 0.75,
# precision 0.95 (the depth-only heuristic: 0.88 and 0.83); the untrained predictor (output prior
# 5%) proposes nothing: recall 0.
MIN_RECALL = 0.6
MIN_PRECISION = 0.75


# HAND GRIDS


def corridor() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A 1 m wide corridor along +x (rows 20..29 of y, cols 5..94), the agent 1 m in, facing
    +x: open ahead (8 m), walls 0.5 m left and right, 1 m behind."""
    nav = np.zeros((50, 100), bool)
    nav[20:30, 5:95] = True
    origin = np.array([0.0, 0.0], np.float32)
    xy = np.array([1.5 + 0.013, 2.5 + 0.007], np.float32)
    return nav, origin, xy


def t_junction() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A T: a bar along y (x in [4, 5]) crossed at the agent, a stem from the agent towards -x;
    facing +x there is a wall 0.5 m ahead; open left (+y), right (-y) and behind (-x)."""
    nav = np.zeros((100, 100), bool)
    nav[5:95, 40:50] = True  # the bar: x 4..5 m, y 0.5..9.5 m
    nav[45:55, 5:50] = True  # the stem: y 4.5..5.5 m, x 0.5..5 m
    return nav, np.array([0.0, 0.0], np.float32), np.array([4.5, 5.0], np.float32)


def numpy_march(nav, origin, res, xy, yaw) -> np.ndarray:
    out = np.zeros(wp.NUM_ANGLES, np.float32)
    for i in range(wp.NUM_ANGLES):
        th = yaw + 2 * math.pi * i / wp.NUM_ANGLES
        free = wp.MAX_RANGE
        for k in range(1, 61):
            s = 0.05 * k
            x, y = xy[0] + s * math.cos(th), xy[1] + s * math.sin(th)
            c, r = math.floor((x - origin[0]) / res), math.floor((y - origin[1]) / res)
            inside = 0 <= r < nav.shape[0] and 0 <= c < nav.shape[1]
            if not (inside and nav[r, c]):
                free = 0.05 * (k - 1)
                break
        out[i] = free
    return out


def test_free_distances_match_a_numpy_march_in_a_corridor():
    nav, origin, xy = corridor()
    fn = jax.jit(wp.free_distances, static_argnums=2)
    for yaw in (0.0, 0.4):
        got = np.asarray(fn(jnp.asarray(nav), origin, RES, xy, jnp.float32(yaw)))
        want = numpy_march(nav, origin, RES, xy, yaw)
        assert got.shape == (wp.NUM_ANGLES,) and got.dtype == np.float32
        # f32 vs f64 may differ by one sample where a sample lies on a cell border
        assert np.abs(got - want).max() <= 0.05 + 1e-5
        assert np.mean(np.abs(got - want) < 1e-5) >= 0.95
    got = np.asarray(fn(jnp.asarray(nav), origin, RES, xy, jnp.float32(0.0)))
    assert got[0] == pytest.approx(3.0)  # open ahead
    assert got[30] == pytest.approx(0.45, abs=0.051)  # left wall 0.49 m away
    assert got[90] == pytest.approx(0.5, abs=0.051)  # right wall 0.51 m away
    assert got[60] == pytest.approx(1.0, abs=0.051)  # the corridor's end, 1.01 m behind
    # vmap over poses = one by one
    xys = jnp.stack([xy, xy + 0.3])
    yaws = jnp.array([0.0, 1.0])
    both = jax.vmap(lambda p, y: wp.free_distances(jnp.asarray(nav), origin, RES, p, y))(xys, yaws)
    np.testing.assert_allclose(both[1], fn(jnp.asarray(nav), origin, RES, xys[1], yaws[1]))


def test_targets_sit_in_the_open_directions_of_a_t_junction():
    nav, origin, xy = t_junction()
    free = wp.free_distances(jnp.asarray(nav), origin, RES, xy, jnp.float32(0.0))
    a, j, m = jax.jit(wp.target_waypoints)(free)
    a, j, m = np.asarray(a), np.asarray(j), np.asarray(m)
    assert a.shape == j.shape == m.shape == (wp.MAX_CANDIDATES,)
    got = sorted(a[m].tolist())
    assert len(got) == 3, (got, free)
    for have, want in zip(got, (30, 60, 90)):  # left, behind, right
        assert abs(have - want) <= 2
    np.testing.assert_array_equal(j[m], 10)  # min(3.0 - 0.25, 3.0) = 2.75 m -> bin 10 (2.75 m)
    heat = np.asarray(jax.jit(wp.target_heatmap)(free))
    assert heat.shape == (wp.NUM_ANGLES, wp.NUM_DISTANCES) and heat.dtype == np.float32
    assert 0.0 <= heat.min() and heat.max() <= 1.0
    per_angle = heat.max(1)
    for want in (30, 60, 90):
        assert per_angle[want - 2: want + 3].max() == pytest.approx(1.0)
    assert per_angle[np.r_[110:120, 0:11]].max() < 0.01  # the wall ahead
    # turning the agent by 30 bins turns the targets with it
    turned = wp.free_distances(jnp.asarray(nav), origin, RES, xy, jnp.float32(math.pi / 2))
    a2, _, m2 = wp.target_waypoints(turned)
    got2 = sorted(((np.asarray(a2)[np.asarray(m2)] + 30) % 120).tolist())
    assert len(got2) == 3 and np.abs(np.subtract(got2, got)).max() <= 2, (got2, got)
    # a closed room has no opening
    assert not np.asarray(wp.target_waypoints(jnp.full((120,), 0.5)))[2].any()


def test_nms_keeps_k_suppresses_neighbours_and_respects_the_threshold():
    h = np.zeros((wp.NUM_ANGLES, wp.NUM_DISTANCES), np.float32)
    h[10, 4] = 0.9
    h[13, 5] = 0.8  # within +-7 angles and +-2 distances of (10, 4): suppressed
    h[118, 4] = 0.85  # 12 bins from (10, 4) circularly: kept
    h[2, 4] = 0.7  # 8 bins from 10, 4 from 118: suppressed by (118, 4)
    h[10, 9] = 0.75  # same angle, 5 distance bins away: kept
    h[60, 0] = 0.6
    h[90, 11] = 0.3  # below the threshold
    ang, dist, m = jax.jit(wp.candidates)(jnp.asarray(h))
    ang, dist, m = np.asarray(ang), np.asarray(dist), np.asarray(m)
    assert ang.shape == dist.shape == m.shape == (wp.MAX_CANDIDATES,)
    np.testing.assert_array_equal(m, [True, True, True, True, False])
    bins = np.round(ang[m] / (2 * math.pi / 120)).astype(int) % 120
    np.testing.assert_array_equal(bins, [10, 118, 10, 60])
    np.testing.assert_allclose(dist[m], [1.25, 1.25, 2.5, 0.25])
    assert ang[1] == pytest.approx(-2 * 2 * math.pi / 120, abs=1e-6)  # in [-pi, pi)
    assert ang[~m].tolist() == [0.0] and dist[~m].tolist() == [0.0]
    # k = 2 keeps the best two; a high threshold keeps none
    _, _, m2 = wp.candidates(jnp.asarray(h), k=2)
    assert np.asarray(m2).tolist() == [True, True]
    assert not np.asarray(wp.candidates(jnp.asarray(h), threshold=0.95)[2]).any()
    # many peaks: at most k
    many = np.zeros_like(h)
    many[::10, 3] = 0.9
    assert int(np.asarray(wp.candidates(jnp.asarray(many))[2]).sum()) == wp.MAX_CANDIDATES
    # vmap = one by one
    batch = jnp.stack([jnp.asarray(h), jnp.asarray(many), jnp.zeros_like(h)])
    va, vd, vm = jax.jit(jax.vmap(wp.candidates))(batch)
    for b in range(3):
        for x, y in zip((va[b], vd[b], vm[b]), wp.candidates(batch[b])):
            np.testing.assert_array_equal(x, y)
    assert not np.asarray(vm[2]).any()
    # to_world
    pts = wp.to_world(jnp.array([1.0, 2.0]), jnp.float32(math.pi / 2), jnp.array([0.0, math.pi]),
                      jnp.array([1.0, 2.0]))
    np.testing.assert_allclose(pts, [[1.0, 3.0], [1.0, 0.0]], atol=1e-6)
    with pytest.raises(ValueError, match="heatmap must be"):
        wp.candidates(jnp.zeros((120, 6)))


def test_recall_and_precision_on_hand_cases():
    bin_rad = 2 * math.pi / 120
    true_a = jnp.array([0, 30, 60, 0])
    true_d = jnp.array([3, 3, 3, 0])
    true_m = jnp.array([True, True, True, False])
    pred_a = jnp.array([4 * bin_rad, -90 * bin_rad + 2 * math.pi, 60 * bin_rad, 0.0, 0.0])
    pred_d = jnp.array([1.25, 1.0, 2.5, 1.0, 0.0])
    pred_m = jnp.array([True, True, True, False, False])
    # bin 0 matched (12 deg, 0.25 m); bin 30 matched by 30 (= -90 + 120); bin 60 is 1.5 m off
    r = wp.recall(pred_a, pred_d, pred_m, true_a, true_d, true_m)
    assert float(r) == pytest.approx(2 / 3)
    assert float(wp.recall(pred_a, pred_d, pred_m * False, true_a, true_d, true_m)) == 0.0
    assert float(wp.recall(pred_a, pred_d, pred_m, true_a, true_d, true_m * False)) == 1.0
    free = jnp.full((120,), 1.2)
    assert float(wp.precision(pred_a, pred_d, pred_m, free)) == pytest.approx(2 / 3)
    # batched: pooled over the batch
    r2 = wp.recall(jnp.stack([pred_a] * 2), jnp.stack([pred_d] * 2), jnp.stack([pred_m] * 2),
                   jnp.stack([true_a] * 2), jnp.stack([true_d] * 2), jnp.stack([true_m] * 2))
    assert float(r2) == pytest.approx(2 / 3)


def test_panorama_features_map_columns_to_angles():
    depth = np.full((4, SIZE, SIZE), 5.0, np.float32)
    depth[1, :, 3] = 1.0  # view 1 (heading 90 deg), column 3: left of its heading
    feats = np.asarray(wp.panorama_features(jnp.asarray(depth)))
    assert feats.shape == (wp.NUM_ANGLES, SIZE)
    focal = (SIZE / 2) / math.tan(math.radians(45))
    # 119.4 deg: bins 39 and 40 read column 3
    theta = 90 + math.degrees(math.atan((SIZE / 2 - 3 - 0.5) / focal))
    want = round(theta / 3)
    hit = np.flatnonzero(np.isclose(feats[:, 0], 0.1))
    assert want in hit and np.abs(hit - theta / 3).max() <= 1.5, (hit, theta / 3)
    np.testing.assert_allclose(np.delete(feats, hit, 0), 0.5)
    # the straight-ahead bin reads the front view's central column; 180 deg the back view's
    depth2 = np.full((4, SIZE, SIZE), 5.0, np.float32)
    depth2[0, :, SIZE // 2] = 2.0  # 0 deg lies between columns 7 and 8: rounds to 8
    depth2[2, :, SIZE // 2] = 3.0
    f2 = np.asarray(wp.panorama_features(jnp.asarray(depth2)))
    assert f2[0, 0] == pytest.approx(0.2) and f2[60, 0] == pytest.approx(0.3)
    # rows: min(H, 16), taken evenly; leading axes kept
    tall = jnp.asarray(np.arange(4 * 32 * 8, dtype=np.float32).reshape(4, 32, 8))
    assert wp.panorama_features(tall).shape == (120, 16)
    assert wp.panorama_features(jnp.stack([tall, tall])).shape == (2, 120, 16)
    with pytest.raises(ValueError, match="depth must be"):
        wp.panorama_features(jnp.zeros((3, 16, 16)))


def test_config_errors_name_the_field():
    with pytest.raises(ValueError, match="kernel_size"):
        wp.WaypointConfig(kernel_size=4)
    with pytest.raises(ValueError, match="dilations"):
        wp.WaypointConfig(channels=(8, 8), dilations=(1,))
    with pytest.raises(ValueError, match="TrainConfig.steps"):
        wp.TrainConfig(steps=0)


# TRAINING


@dataclasses.dataclass
class Kit:
    env: NavEnv
    config: wp.WaypointConfig
    params0: dict
    params: dict
    val_pool: wp.PosePool
    depth: np.ndarray  # [2, 4, SIZE, SIZE] two rendered panoramas


@pytest.fixture(scope="module")
def kit(tmp_path_factory) -> Kit:
    root = tmp_path_factory.mktemp("waypoints") / "tiny"
    build_tiny(root)
    train, val = load_split(root, "train"), load_split(root, "val_unseen")
    m = train.manifest
    env = NavEnv(m.budget, EnvConfig(views="pano", camera=CameraConfig(SIZE, SIZE),
                                     semantic=False), agent_radius=m.agent_radius)
    key = jax.random.key(0)
    pool = wp.render_pool(train, env, TRAIN.pool_size, jax.random.key(1))
    val_pool = wp.render_pool(val, env, 256, jax.random.key(2), keep_depth=True)  # same program
    config = wp.WaypointConfig(rows=SIZE)
    params = wp.train(train, env, config, TRAIN, key, log=lambda s: None, pool=pool)
    params0 = wp.init(config, jax.random.split(key, 3)[0])
    return Kit(env, config, params0, params, val_pool, val_pool.depth[:2])


def test_training_beats_the_untrained_predictor_on_held_out_houses(kit):
    trained = wp.evaluate(kit.params, kit.config, kit.val_pool)
    untrained = wp.evaluate(kit.params0, kit.config, kit.val_pool)
    heuristic = wp.evaluate(None, kit.config, kit.val_pool)
    print(f"trained {trained}\nuntrained {untrained}\ndepth heuristic {heuristic}")
    assert trained["targets"] > 1.0  # the poses have openings to find
    assert trained["recall"] > untrained["recall"] + 0.2
    assert trained["recall"] >= MIN_RECALL
    assert trained["precision"] >= MIN_PRECISION
    assert 1.0 <= trained["candidates"] <= wp.MAX_CANDIDATES


def test_apply_takes_depth_and_vmaps(kit):
    logits = jax.jit(wp.apply, static_argnums=1)(kit.params, kit.config, jnp.asarray(kit.depth))
    assert logits.shape == (2, wp.NUM_ANGLES, wp.NUM_DISTANCES)
    one = wp.apply(kit.params, kit.config, jnp.asarray(kit.depth[1]))
    np.testing.assert_allclose(one, logits[1], atol=1e-5)
    np.testing.assert_allclose(one, wp.apply_features(
        kit.params, kit.config, wp.panorama_features(jnp.asarray(kit.depth[1]))), atol=1e-6)
    # the pool's features are those of the rendered depth
    np.testing.assert_allclose(wp.panorama_features(jnp.asarray(kit.depth)),
                               kit.val_pool.features[:2], atol=1e-6)
    with pytest.raises(ValueError, match="WaypointConfig.rows"):
        wp.apply(kit.params, kit.config, jnp.zeros((4, 8, 8)))


def test_save_load_round_trip_and_errors(kit, tmp_path):
    wp.save(tmp_path, kit.params, kit.config)
    params, config = wp.load(tmp_path)
    assert config == kit.config
    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(kit.params)):
        np.testing.assert_array_equal(a, b)
    cfg_path = tmp_path / wp.CONFIG_FILE
    good = json.loads(cfg_path.read_text())

    with pytest.raises(FileNotFoundError, match=wp.CONFIG_FILE):
        wp.load(tmp_path / "nowhere")
    other = tmp_path / "config_only"
    other.mkdir()
    (other / wp.CONFIG_FILE).write_text(json.dumps(good))
    with pytest.raises(FileNotFoundError, match=wp.PARAMS_FILE):
        wp.load(other)
    cfg_path.write_text(json.dumps({**good, "widths": [1]}))
    with pytest.raises(wp.WaypointFileError, match=r"waypoints_config.json.*'widths'"):
        wp.load(tmp_path)
    cfg_path.write_text(json.dumps({**good, "kernel_size": "five"}))
    with pytest.raises(wp.WaypointFileError, match=r"waypoints_config.json.*'kernel_size'"):
        wp.load(tmp_path)
    cfg_path.write_text(json.dumps({**good, "channels": [8, 32, 32, 32]}))
    with pytest.raises(wp.WaypointFileError,
                       match=r"waypoints.msgpack.*'Conv_0/(bias|kernel)'.*shape"):
        wp.load(tmp_path)
    cfg_path.write_text("{not json")
    with pytest.raises(wp.WaypointFileError, match="waypoints_config.json"):
        wp.load(tmp_path)
    cfg_path.write_text(json.dumps(good))
    (tmp_path / wp.PARAMS_FILE).write_bytes(b"\x00\x01")
    with pytest.raises(wp.WaypointFileError, match="waypoints.msgpack"):
        wp.load(tmp_path)
