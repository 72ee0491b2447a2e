"""TIAW (Eqs. 2-5) against a plain numpy implementation, with the edge cases: no landmark,
all-negative similarities, padded frames and landmarks, and a batch under vmap."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from phinav_jax.scoring import batched_tiaw, tiaw

EPS = 1e-6


def numpy_tiaw(frames, sentence, marks, eps=EPS):
    """Eqs. 2-5 written out with loops over the valid frames and landmarks only."""
    frames, sentence, marks = (np.asarray(x, np.float64) for x in (frames, sentence, marks))

    def cos(u, v):
        return float(u @ v / (np.linalg.norm(u) * np.linalg.norm(v)))

    coarse = cos(frames.mean(0), sentence)
    if len(marks) == 0:
        return (coarse + 0.0) / 2, coarse, 0.0
    s = np.array([[cos(f, m) for m in marks] for f in frames])
    m_to_v = np.mean([max(s[:, j]) for j in range(len(marks))])
    v_to_m = np.mean([max(s[i, :]) for i in range(len(frames))])
    a, b = max(0.0, m_to_v), max(0.0, v_to_m)
    fine = 2 * a * b / (a + b + eps)
    return (coarse + fine) / 2, coarse, fine


def padded(rng, t, m, t_pad=12, m_pad=6, d=16, shift=0.0):
    frames = rng.normal(size=(t_pad, d)) + shift
    marks = rng.normal(size=(m_pad, d)) + shift
    sentence = rng.normal(size=d) + shift
    fmask, lmask = np.arange(t_pad) < t, np.arange(m_pad) < m
    return frames, fmask, sentence, marks, lmask


@pytest.mark.parametrize("t,m", [(1, 1), (5, 3), (12, 6), (7, 0), (3, 6)])
def test_tiaw_matches_numpy(t, m):
    rng = np.random.default_rng(t * 10 + m)
    for _ in range(5):
        f, fm, s, lm_emb, lm = padded(rng, t, m, shift=0.3)
        got = tiaw(*(jnp.asarray(x, jnp.float32) if x.dtype != bool else jnp.asarray(x)
                     for x in (f, fm, s, lm_emb, lm)))
        want = numpy_tiaw(f[:t], s, lm_emb[:m])
        np.testing.assert_allclose(np.array(got, np.float64), want, atol=1e-5)
        if m == 0:
            assert float(got[2]) == 0.0


def test_all_negative_similarities_give_zero_fine_score():
    rng = np.random.default_rng(0)
    direction = rng.normal(size=8)
    frames = np.abs(rng.normal(size=(4, 8))) * 0.1 + direction  # all near +direction
    marks = np.abs(rng.normal(size=(3, 8))) * 0.1 - direction  # all near -direction
    f = jnp.asarray(frames, jnp.float32)
    lam, coarse, fine = tiaw(f, jnp.ones(4, bool), jnp.asarray(direction, jnp.float32),
                             jnp.asarray(marks, jnp.float32), jnp.ones(3, bool))
    assert float(fine) == 0.0 and float(coarse) > 0.9
    np.testing.assert_allclose(float(lam), float(coarse) / 2, rtol=1e-6)
    np.testing.assert_allclose([float(lam), float(coarse), float(fine)],
                               numpy_tiaw(frames, direction, marks), atol=1e-5)


def test_padding_is_ignored_and_aligned_pairs_score_higher():
    rng = np.random.default_rng(1)
    f, fm, s, lm_emb, lm = padded(rng, 4, 2)
    base = tiaw(jnp.asarray(f), jnp.asarray(fm), jnp.asarray(s), jnp.asarray(lm_emb),
                jnp.asarray(lm))
    f2, lm2 = f.copy(), lm_emb.copy()
    f2[4:] = 1e3 * rng.normal(size=f2[4:].shape)  # garbage in the padding
    lm2[2:] = -1e3
    again = tiaw(jnp.asarray(f2), jnp.asarray(fm), jnp.asarray(s), jnp.asarray(lm2),
                 jnp.asarray(lm))
    np.testing.assert_allclose(np.array(base), np.array(again), atol=1e-6)
    # Landmarks and a sentence that are the frames themselves score near 1.
    frames = rng.normal(size=(4, 16))
    lam, coarse, fine = tiaw(jnp.asarray(frames), jnp.ones(4, bool),
                             jnp.asarray(frames.mean(0)), jnp.asarray(frames), jnp.ones(4, bool))
    assert float(coarse) > 0.999 and float(fine) > 0.99 and float(lam) > float(base[0])


def test_batched_tiaw_zeroes_non_finite_and_clips_negative_lambda():
    rng = np.random.default_rng(2)
    items = [padded(rng, t, m) for t, m in [(3, 2), (12, 0), (6, 6)]]
    batch = [jnp.asarray(np.stack([it[k] for it in items])) for k in range(5)]
    scores = jax.jit(batched_tiaw)(*batch)
    want = np.array([numpy_tiaw(f[fm], s, marks[lm]) for f, fm, s, marks, lm in items])  # [3, 3]
    np.testing.assert_allclose(np.asarray(scores.tiaw), want[:, 0], atol=1e-5)
    np.testing.assert_allclose(np.asarray(scores.coarse), want[:, 1], atol=1e-5)
    np.testing.assert_allclose(np.asarray(scores.fine), want[:, 2], atol=1e-5)
    np.testing.assert_allclose(np.asarray(scores.lam), np.maximum(want[:, 0], 0.0), atol=1e-5)
    poisoned = list(batch)
    poisoned[2] = batch[2].at[0].set(jnp.nan)
    out = batched_tiaw(*poisoned)
    assert np.isnan(out.tiaw[0]) and out.lam[0] == 0.0 and np.isfinite(out.lam).all()
    # A pair whose sentence points away from its frames has TIAW < 0 and lambda 0.
    frames = rng.normal(size=(1, 4, 16)) + 3.0
    away = batched_tiaw(frames, np.ones((1, 4), bool), -frames.mean(1), np.zeros((1, 1, 16)),
                        np.zeros((1, 1), bool))
    assert float(away.tiaw[0]) < 0.0 and float(away.lam[0]) == 0.0
