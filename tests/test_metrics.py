"""Parity of the JAX VLN-CE metrics with the plain-numpy reference, their edge cases, and nDTW's
agreement with VLN-CE's own computation (fastdtw on the deduplicated path)."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from phinav_jax.evaluation import metrics
from phinav_jax.evaluation.reference import dedup_np, dtw_np, episode_metrics_np, ndtw_np

TOL = 1e-5
KEYS = ("tl", "ne", "osr", "sr", "spl", "ndtw", "sdtw")

# One jitted function for the whole file; each array shape compiles once and is reused.
episode_metrics_jit = jax.jit(metrics.episode_metrics)
every_step_jit = jax.jit(metrics.episode_metrics, static_argnames=("every_step_ndtw",))
dtw_jit = jax.jit(metrics.dtw)

# Edge-case episodes are padded to this one shape so they share a single compilation.
EDGE_T, EDGE_R = 8, 8


def _random_batch(rng: np.random.Generator, b: int, t: int, r: int) -> dict[str, np.ndarray]:
    """Random padded episodes; padding is NaN so that any read of it shows in the results.

    About 40% of the steps do not move (a turn, STOP or a blocked move), so positions repeat
    exactly and VLN-CE's deduplication is exercised."""
    path_len = rng.integers(0, t + 1, size=b).astype(np.int32)  # [B]
    path_len[0] = t  # at least one full-length path per batch
    reference_len = rng.integers(1, r + 1, size=b).astype(np.int32)  # [B]
    start = rng.uniform(0.0, 10.0, size=(b, 1, 3))
    steps = rng.normal(0.0, 0.3, size=(b, t, 3)) * (rng.random((b, t, 1)) > 0.4)  # [B, T, 3]
    positions = start + np.cumsum(steps, axis=1)  # [B, T, 3]
    positions[:, 0] = start[:, 0]
    reference = start + np.cumsum(rng.normal(0.0, 0.5, size=(b, r, 3)), axis=1)  # [B, R, 3]
    geodesic = rng.uniform(0.0, 8.0, size=(b, t))  # [B, T]
    start_geodesic = rng.uniform(0.0, 8.0, size=b)  # [B]
    stop_called = rng.random(b) < 0.7  # [B]
    for ep in range(b):
        positions[ep, path_len[ep] :] = np.nan
        geodesic[ep, path_len[ep] :] = np.nan
        reference[ep, reference_len[ep] :] = np.nan
    return dict(
        positions=positions.astype(np.float32),
        path_len=path_len,
        geodesic_to_goal=geodesic.astype(np.float32),
        start_geodesic=start_geodesic.astype(np.float32),
        stop_called=stop_called,
        reference=reference.astype(np.float32),
        reference_len=reference_len,
    )


def _edge_batch(
    path: list, geo: list, start_geodesic: float, stop_called: bool, reference: list
) -> dict[str, np.ndarray]:
    """One episode padded to [1, EDGE_T] / [1, EDGE_R] with NaN."""
    positions = np.full((1, EDGE_T, 3), np.nan, np.float32)  # [1, T, 3]
    geodesic = np.full((1, EDGE_T), np.nan, np.float32)  # [1, T]
    ref = np.full((1, EDGE_R, 3), np.nan, np.float32)  # [1, R, 3]
    if path:
        positions[0, : len(path)] = path
        geodesic[0, : len(geo)] = geo
    ref[0, : len(reference)] = reference
    return dict(
        positions=positions,
        path_len=np.array([len(path)], np.int32),
        geodesic_to_goal=geodesic,
        start_geodesic=np.array([start_geodesic], np.float32),
        stop_called=np.array([stop_called]),
        reference=ref,
        reference_len=np.array([len(reference)], np.int32),
    )


def _both(batch: dict[str, np.ndarray], every_step: bool = False) -> dict[str, np.ndarray]:
    """Runs JAX and the reference, asserts parity, returns the JAX episode-0 values."""
    if every_step:
        got = every_step_jit(**batch, every_step_ndtw=True)
    else:
        got = episode_metrics_jit(**batch)
    got = {k: np.asarray(v) for k, v in got.items()}
    want = episode_metrics_np(**batch, every_step_ndtw=every_step)
    for k in KEYS:
        assert got[k].dtype == np.float32, k
        np.testing.assert_allclose(got[k], want[k], rtol=TOL, atol=TOL, err_msg=k)
    return {k: float(got[k][0]) for k in KEYS}


@pytest.mark.parametrize(
    "seed, b, t, r",
    [(0, 1, 1, 1), (1, 4, 7, 5), (2, 16, 33, 20), (3, 8, 50, 2), (4, 5, 3, 40)],
)
def test_parity_with_reference_on_random_paths(seed: int, b: int, t: int, r: int) -> None:
    batch = _random_batch(np.random.default_rng(seed), b, t, r)
    got = {k: np.asarray(v) for k, v in episode_metrics_jit(**batch).items()}
    want = episode_metrics_np(**batch)
    assert set(got) == set(KEYS)
    for k in KEYS:
        assert got[k].shape == (b,), k
        assert np.all(np.isfinite(got[k])), k
        np.testing.assert_allclose(got[k], want[k], rtol=TOL, atol=TOL, err_msg=k)
    # Version 1 (every step) matches its own reference and never exceeds VLN-CE's nDTW.
    old = {k: np.asarray(v) for k, v in every_step_jit(**batch, every_step_ndtw=True).items()}
    want_old = episode_metrics_np(**batch, every_step_ndtw=True)
    for k in ("ndtw", "sdtw"):
        np.testing.assert_allclose(old[k], want_old[k], rtol=TOL, atol=TOL, err_msg=k)
        assert np.all(old[k] <= got[k] + TOL), k
    for k in ("tl", "ne", "osr", "sr", "spl"):
        np.testing.assert_array_equal(old[k], got[k], err_msg=k)


def test_random_batches_exercise_both_outcomes() -> None:
    batch = _random_batch(np.random.default_rng(2), 16, 33, 20)
    got = episode_metrics_jit(**batch)
    assert 0.0 < float(jnp.mean(got["sr"])) < 1.0
    assert 0.0 < float(jnp.mean(got["osr"])) <= 1.0
    assert float(jnp.max(got["ndtw"])) > 0.0


def test_dtw_hand_computed_three_points() -> None:
    # Costs c[i, j] = |a_i - b_j|:   b0   b1    b2
    #   a0 = (0, 0)                   0    2    sqrt(8)
    #   a1 = (1, 0)                   1    1    sqrt(5)
    #   a2 = (2, 0)                   2    0    2
    # D row 0: 0, 2, 2 + sqrt(8); row 1: 1, 1, 1 + sqrt(5); row 2: 3, 1, 3.
    a = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0]], np.float32)
    b = np.array([[0, 0, 0], [2, 0, 0], [2, 2, 0]], np.float32)
    assert dtw_np(a, b) == pytest.approx(3.0, abs=1e-12)
    # Drop the last agent point: D[1, 2] = 1 + sqrt(5).
    assert dtw_np(a[:2], b) == pytest.approx(1.0 + math.sqrt(5.0), abs=1e-12)

    a_pad = np.full((5, 3), np.nan, np.float32)
    b_pad = np.full((4, 3), np.nan, np.float32)
    a_pad[:3], b_pad[:3] = a, b
    assert float(dtw_jit(a_pad, 3, b_pad, 3)) == pytest.approx(3.0, abs=TOL)
    assert float(dtw_jit(a_pad, 2, b_pad, 3)) == pytest.approx(1.0 + math.sqrt(5.0), abs=TOL)
    # Drop the last reference point: D[2, 1] = 1, via (a0, b0), (a1, b1), (a2, b1).
    assert float(dtw_jit(a_pad, 3, b_pad, 2)) == pytest.approx(1.0, abs=TOL)
    assert dtw_np(a, b[:2]) == pytest.approx(1.0, abs=1e-12)
    assert float(dtw_jit(a_pad, 0, b_pad, 3)) == math.inf


def test_empty_path() -> None:
    reference = [[0, 0, 0], [1, 0, 0]]
    far = _both(_edge_batch([], [], 5.0, True, reference))
    assert far == dict(tl=0.0, ne=5.0, osr=0.0, sr=0.0, spl=0.0, ndtw=0.0, sdtw=0.0)
    near = _both(_edge_batch([], [], 2.0, True, reference))
    assert near == dict(tl=0.0, ne=2.0, osr=1.0, sr=1.0, spl=1.0, ndtw=0.0, sdtw=0.0)


def test_agent_that_never_moves() -> None:
    path = [[0, 0, 0]] * 4
    reference = [[0, 0, 0], [1, 0, 0], [2, 0, 0]]
    got = _both(_edge_batch(path, [5.0] * 4, 5.0, True, reference))
    assert got["tl"] == 0.0
    assert got["ne"] == 5.0
    assert got["sr"] == 0.0 and got["osr"] == 0.0 and got["spl"] == 0.0
    # DTW = 0 + 1 + 2 (the agent's point is matched to every reference point).
    assert got["ndtw"] == pytest.approx(math.exp(-3.0 / 9.0), abs=TOL)
    # Standing still at a start already within 3 m and stopping is a success with SPL 1.
    got = _both(_edge_batch(path, [1.0] * 4, 1.0, True, reference))
    assert got["sr"] == 1.0 and got["spl"] == 1.0
    assert got["sdtw"] == pytest.approx(math.exp(-3.0 / 9.0), abs=TOL)


def test_spl_is_sr_when_start_and_length_are_zero() -> None:
    got = _both(_edge_batch([[1, 1, 0]] * 2, [0.0, 0.0], 0.0, True, [[1, 1, 0]]))
    assert got["tl"] == 0.0 and got["sr"] == 1.0 and got["spl"] == 1.0
    assert got["ndtw"] == 1.0


def test_agent_path_longer_than_reference() -> None:
    xs = [0, 0, 0, 1, 1, 1, 2, 2]  # 8 agent points, 3 reference points
    path = [[x, 0, 0] for x in xs]
    reference = [[0, 0, 0], [1, 0, 0], [2, 0, 0]]
    got = _both(_edge_batch(path, [4.0, 4, 4, 3.5, 3.5, 3.5, 2.5, 2.5], 4.0, True, reference))
    assert got["tl"] == pytest.approx(2.0, abs=TOL)
    assert got["ndtw"] == 1.0  # repeats are absorbed by the warping: DTW = 0
    assert got["sr"] == 1.0 and got["spl"] == 1.0
    # Off the reference by 1 m everywhere. VLN-CE keeps 3 of the 8 points: DTW = 3.
    shifted = [[x, 1, 0] for x in xs]
    got = _both(_edge_batch(shifted, [4.0] * 8, 4.0, False, reference))
    assert got["ndtw"] == pytest.approx(math.exp(-3.0 / 9.0), abs=TOL)
    # Version 1 paid every repeat again: DTW = 8, nDTW = exp(-8 / 9).
    old = _both(_edge_batch(shifted, [4.0] * 8, 4.0, False, reference), every_step=True)
    assert old["ndtw"] == pytest.approx(math.exp(-8.0 / 9.0), abs=TOL)


def test_reference_of_a_single_point() -> None:
    path = [[0, 0, 0], [3, 0, 0], [3, 4, 0]]
    got = _both(_edge_batch(path, [6.0, 4.0, 1.0], 6.0, True, [[0, 0, 0]]))
    # DTW = sum of distances to the one point: 0 + 3 + 5.
    assert got["ndtw"] == pytest.approx(math.exp(-8.0 / 3.0), abs=TOL)
    assert got["tl"] == pytest.approx(7.0, abs=TOL)
    assert got["spl"] == pytest.approx(6.0 / 7.0, abs=TOL)


def test_sr_requires_stop_called() -> None:
    path = [[0, 0, 0], [1, 0, 0]]
    reference = [[0, 0, 0], [1, 0, 0]]
    stopped = _both(_edge_batch(path, [4.0, 1.0], 4.0, True, reference))
    assert stopped["sr"] == 1.0 and stopped["spl"] == 1.0 and stopped["sdtw"] == 1.0
    not_stopped = _both(_edge_batch(path, [4.0, 1.0], 4.0, False, reference))
    assert not_stopped["ne"] == 1.0 and not_stopped["osr"] == 1.0
    assert not_stopped["sr"] == 0.0 and not_stopped["spl"] == 0.0 and not_stopped["sdtw"] == 0.0
    assert not_stopped["ndtw"] == 1.0


def test_osr_true_while_sr_false() -> None:
    path = [[0, 0, 0], [2, 0, 0], [4, 0, 0]]
    got = _both(_edge_batch(path, [5.0, 1.0, 5.5], 5.0, True, [[0, 0, 0], [2, 0, 0]]))
    assert got["osr"] == 1.0
    assert got["sr"] == 0.0 and got["spl"] == 0.0
    assert got["ne"] == 5.5


def test_spl_uses_max_when_path_shorter_than_start_distance() -> None:
    # TL = 1.5 < d_start = 4 (geodesic around a wall): SPL = 4 / max(4, 1.5) = 1, not 4 / 1.5.
    path = [[0, 0, 0], [1.5, 0, 0]]
    got = _both(_edge_batch(path, [4.0, 2.5], 4.0, True, [[0, 0, 0], [1.5, 0, 0]]))
    assert got["tl"] == pytest.approx(1.5, abs=TOL)
    assert got["spl"] == 1.0
    # TL = 8 > d_start = 4: SPL = 4 / 8.
    path = [[0, 0, 0], [4, 0, 0], [8, 0, 0]]
    got = _both(_edge_batch(path, [4.0, 3.5, 2.0], 4.0, True, [[0, 0, 0], [8, 0, 0]]))
    assert got["spl"] == pytest.approx(0.5, abs=TOL)


def test_ndtw_is_exactly_one_when_path_equals_reference() -> None:
    rng = np.random.default_rng(7)
    path = rng.uniform(-5.0, 5.0, size=(6, 3)).astype(np.float32).tolist()
    got = _both(_edge_batch(path, [2.0] * 6, 6.0, True, path))
    assert got["ndtw"] == 1.0
    assert got["sdtw"] == 1.0


def test_aggregate_and_format_table() -> None:
    per_episode = {
        "tl": jnp.array([2.0, 4.0]),
        "ne": jnp.array([1.0, 5.0]),
        "osr": jnp.array([1.0, 1.0]),
        "sr": jnp.array([1.0, 0.0]),
        "spl": jnp.array([0.5, 0.0]),
        "ndtw": jnp.array([0.8, 0.4]),
        "sdtw": jnp.array([0.8, 0.0]),
    }
    means = metrics.aggregate(per_episode)
    assert all(type(v) is float for v in means.values())
    assert means["tl"] == 3.0 and means["sr"] == 0.5
    assert means["ndtw"] == pytest.approx(0.6, abs=1e-7)
    tagged = metrics.tag_version(means)
    assert metrics.METRICS_VERSION == 2 and tagged["metrics_version"] == 2
    assert "metrics_version" not in means and {**means, "metrics_version": 2} == tagged
    assert metrics.tag_version({"aggregate": means}, 1) == {"aggregate": means,
                                                           "metrics_version": 1}

    table = metrics.format_table({"expert": means, "random": dict(means, tl=10.0, sr=0.0)})
    header, expert, random = table.split("\n")
    assert header.split() == ["TL", "NE↓", "OSR↑", "SR↑", "SPL↑", "nDTW↑", "SDTW↑"]
    expected = ["expert", "3.00", "3.00", "100.00", "50.00", "25.00", "60.00", "40.00"]
    assert expert.split() == expected
    assert random.split()[:5] == ["random", "10.00", "3.00", "100.00", "0.00"]


# --- VLN-CE's path: consecutive repeats dropped -------------------------------------------------


def test_dedup_keeps_first_and_each_change() -> None:
    path = np.array(
        [[0, 0, 0], [0, 0, 0], [1, 0, 0], [1, 0, 0], [1, 0, 0], [0, 0, 0], [0, 0, 1e-6]],
        np.float32,
    )  # [7, 3]: a return to an earlier point and a 1e-6 move both count as moves
    want = path[[0, 2, 5, 6]]
    np.testing.assert_array_equal(dedup_np(path), want)
    padded = np.full((9, 3), np.nan, np.float32)
    padded[:7] = path
    keep = np.asarray(jax.jit(metrics.vlnce_keep)(padded, 7))
    np.testing.assert_array_equal(keep, [1, 0, 1, 0, 0, 1, 1, 0, 0])
    compact, n = jax.jit(metrics.dedup_path)(padded, 7)
    assert int(n) == 4
    np.testing.assert_array_equal(np.asarray(compact)[:4], want)
    np.testing.assert_array_equal(np.asarray(compact)[4:], 0.0)
    # Only the valid prefix counts; an empty path keeps nothing.
    assert int(jax.jit(metrics.dedup_path)(padded, 2)[1]) == 1
    assert not np.any(np.asarray(jax.jit(metrics.vlnce_keep)(padded, 0)))
    assert dedup_np(np.zeros((0, 3))).shape == (0, 3)


def test_spin_in_place_scores_vlnce_value() -> None:
    """An agent that only turns (and stops) at a start 1 m beside the reference's start: VLN-CE
    records one position, so DTW = the sum of its distances to the reference points."""
    start = np.array([0.0, 1.0, 0.0])
    reference = [[0.25 * k, 0.0, 0.0] for k in range(4)]  # [4, 3]
    path = [start.tolist()] * EDGE_T  # 7 turns after the start, the last one STOP
    got = _both(_edge_batch(path, [5.0] * EDGE_T, 5.0, True, reference))
    dtw_vlnce = sum(float(np.linalg.norm(start - np.array(r))) for r in reference)
    want = math.exp(-dtw_vlnce / (4 * 3.0))
    assert got["ndtw"] == pytest.approx(want, abs=TOL)
    assert got["ndtw"] > 0.6
    # Version 1: 8 points for 4 reference points, the 4 extra ones at >= 1 m (nearest: R[0]).
    old = _both(_edge_batch(path, [5.0] * EDGE_T, 5.0, True, reference), every_step=True)
    assert old["ndtw"] == pytest.approx(math.exp(-(dtw_vlnce + 4.0) / (4 * 3.0)), abs=TOL)
    # A longer spin changes nothing for VLN-CE, while version 1 tends to 0.
    long_path = np.full((1, 400, 3), start, np.float32)  # [1, 400, 3]
    ref = np.asarray(reference, np.float32)[None]  # [1, R, 3]
    args = (long_path, np.array([400]), ref, np.array([4]))
    new = jax.vmap(metrics.ndtw)(*args)
    old_long = jax.vmap(metrics.ndtw_every_step)(*args)
    assert float(new[0]) == pytest.approx(want, abs=TOL)
    assert float(old_long[0]) < 1e-6


def test_single_point_reference_and_empty_reference() -> None:
    path = [[0, 0, 0], [0, 0, 0], [3, 0, 0], [3, 4, 0], [3, 4, 0]]
    got = _both(_edge_batch(path, [6.0, 6.0, 4.0, 1.0, 1.0], 6.0, True, [[0, 0, 0]]))
    assert got["ndtw"] == pytest.approx(math.exp(-8.0 / 3.0), abs=TOL)
    assert ndtw_np(np.array(path, np.float64), np.zeros((1, 3))) == pytest.approx(
        math.exp(-8.0 / 3.0), abs=1e-12)
    with pytest.raises(ValueError, match="reference path is empty"):
        ndtw_np(np.zeros((2, 3)), np.zeros((0, 3)))
    batch = _edge_batch(path, [6.0] * 5, 6.0, True, [[0, 0, 0]])
    batch["reference_len"] = np.array([0], np.int32)
    with pytest.raises(ValueError, match=r"reference_len\[0\] is 0: every episode needs"):
        metrics.episode_metrics(**batch)
    with pytest.raises(ValueError, match=r"reference_len\[0\] is 0: every episode needs"):
        episode_metrics_np(**batch)


def _vlnce_walk(rng: np.random.Generator, start: np.ndarray, steps: int) -> np.ndarray:
    """A VLN-CE-like action sequence's positions: 0.25 m FORWARD, 15 degree turns and a few
    blocked moves (which do not move), as float32 like the env's. [steps + 1, 3]."""
    pos = [start.astype(np.float32)]
    heading = rng.uniform(0, 2 * np.pi)
    for _ in range(steps):
        u = rng.random()
        if u < 0.35:  # TURN_LEFT / TURN_RIGHT
            heading += np.radians(15.0) * rng.choice([-1.0, 1.0])
            pos.append(pos[-1])
        elif u < 0.42:  # blocked FORWARD
            pos.append(pos[-1])
        else:
            step = 0.25 * np.array([np.cos(heading), np.sin(heading), 0.0])
            pos.append((pos[-1] + step).astype(np.float32))
    return np.stack(pos)


def test_ndtw_agrees_with_vlnce_fastdtw() -> None:
    """VLN-CE's NDTW: `fastdtw(locations, gt_locations, dist=euclidean)[0]` on the path with
    repeats dropped. fastdtw (radius 1) is approximate and never below the exact DTW; over 300
    episodes ours agrees within 0.1 nDTW points and is never above its DTW."""
    fastdtw = pytest.importorskip("fastdtw").fastdtw

    def euclidean(p: np.ndarray, q: np.ndarray) -> float:
        return float(np.linalg.norm(np.asarray(p) - np.asarray(q), ord=2))

    rng = np.random.default_rng(38)
    n_ep, t_max, r_max = 300, 64, 48
    positions = np.zeros((n_ep, t_max, 3), np.float32)  # [B, T, 3]
    reference = np.zeros((n_ep, r_max, 3), np.float32)  # [B, R, 3]
    path_len = rng.integers(1, t_max + 1, n_ep).astype(np.int32)  # [B]
    reference_len = rng.integers(1, r_max + 1, n_ep).astype(np.int32)  # [B]
    for ep in range(n_ep):
        start = rng.uniform(-5.0, 5.0, 3) * np.array([1.0, 1.0, 0.0])
        positions[ep, : path_len[ep]] = _vlnce_walk(rng, start, path_len[ep] - 1)
        # The reference: the gt `locations` of an expert walk from the same start, its turns
        # repeated as in our gt files.
        reference[ep, : reference_len[ep]] = _vlnce_walk(rng, start, reference_len[ep] - 1)
    ours = np.asarray(jax.jit(jax.vmap(metrics.ndtw))(positions, path_len, reference,
                                                        reference_len))  # [B]
    ours_dtw = np.asarray(jax.jit(jax.vmap(
        lambda a, n, b, m: metrics.dtw(a, n, b, m, keep=metrics.vlnce_keep(a, n))))(
        positions, path_len, reference, reference_len))  # [B]
    theirs, theirs_dtw, removed = [], [], 0
    for ep in range(n_ep):
        locations = [p.tolist() for p in dedup_np(positions[ep, : path_len[ep]])]
        removed += path_len[ep] - len(locations)
        gt_locations = reference[ep, : reference_len[ep]].tolist()
        distance = fastdtw(locations, gt_locations, dist=euclidean)[0]
        theirs_dtw.append(distance)
        theirs.append(math.exp(-distance / (len(gt_locations) * 3.0)))
    theirs, theirs_dtw = np.asarray(theirs), np.asarray(theirs_dtw)
    assert removed > 0.25 * path_len.sum()  # repeats are common, as in real rollouts
    assert np.all(ours_dtw <= theirs_dtw * (1 + 1e-5) + 1e-4)
    gap = 100.0 * (theirs - ours)  # [B] nDTW points
    print(f"nDTW points, fastdtw minus exact: max {gap.max():.4f}, mean {gap.mean():.4f}, "
          f"min {gap.min():.4f}; fastdtw above exact in {int((theirs_dtw > ours_dtw + 1e-4).sum())}"
          f" of {n_ep}")
    assert np.max(np.abs(gap)) < 0.1
    assert abs(100.0 * float(np.mean(ours - theirs))) < 0.1
    # Exact agreement with our own numpy DTW on some of them.
    for ep in range(0, n_ep, 30):
        path = positions[ep, : path_len[ep]].astype(np.float64)
        ref = reference[ep, : reference_len[ep]].astype(np.float64)
        assert ours[ep] == pytest.approx(ndtw_np(path, ref), abs=TOL)
