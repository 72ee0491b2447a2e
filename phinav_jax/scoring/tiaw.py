"""TIAW, the trajectory-instruction alignment weight lambda of paper Sec. 3.4 (Eqs. 2-5).

Given embeddings of the frames of an executed trajectory (f(v_i)), of the hindsight instruction
as a sentence (g(I_H)) and of its landmark nouns (g(m_j)), all from one dual encoder:

  S_coarse = sim(mean_i f(v_i), g(I_H))                                   (Eq. 2)
  A_{M->V} = 1/|M| sum_j max_i sim(f(v_i), g(m_j))                        (Eq. 3)
  A_{V->M} = 1/|V| sum_i max_j sim(f(v_i), g(m_j))                        (Eq. 4)
  S_fine   = 2 A+_{M->V} A+_{V->M} / (A+_{M->V} + A+_{V->M} + eps),  A+ = max(0, A)   (Eq. 5)
  lambda   = (S_coarse + S_fine) / 2

`sim` is the cosine similarity. Masks mark the valid frames (T padded) and landmarks (M padded);
with no landmark, S_fine = 0. The mean of Eq. 2 is taken over the raw frame embeddings, as the
equation writes it. Pure `jnp`, `vmap`pable over a batch of pairs.

`batched_tiaw` is the one batched form every caller uses (training's Stage 2 with navclip or
transformers' CLIP, experiments/tiaw_analysis.py): it also gives the weight `lam` that Eq. 7
multiplies, TIAW with a non-finite value set to 0 and a negative one clipped at 0 (a negative
coarse cosine would push the executed actions away).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

EPSILON = 1e-6
# How lambda is set for a hindsight pair: TIAW with landmark nouns (the paper's TIAW-dagger),
# TIAW with every content word in place of the nouns (EMScore-like), or a constant.
LAMBDA_MODES = ("tiaw_landmark", "tiaw", "fixed")


def _unit(x: jax.Array) -> jax.Array:
    return x / jnp.maximum(jnp.linalg.norm(x, axis=-1, keepdims=True), 1e-12)


def cosine_matrix(a: jax.Array, b: jax.Array) -> jax.Array:
    """[..., N, D] x [..., K, D] -> [..., N, K] cosine similarities."""
    return jnp.einsum("...nd,...kd->...nk", _unit(a), _unit(b))


def tiaw(
    frame_emb: jax.Array,  # [T, D] f(v_i)
    frame_mask: jax.Array,  # [T] bool: valid frames (at least one)
    sentence_emb: jax.Array,  # [D] g(I_H)
    landmark_emb: jax.Array,  # [M, D] g(m_j)
    landmark_mask: jax.Array,  # [M] bool: valid landmarks (may be none)
    eps: float = EPSILON,
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(lambda, S_coarse, S_fine), scalars, of one trajectory-instruction pair (Eqs. 2-5)."""
    fm = frame_mask.astype(frame_emb.dtype)
    lm = landmark_mask.astype(frame_emb.dtype)
    n_frames = jnp.maximum(fm.sum(), 1.0)
    n_marks = lm.sum()
    mean_frame = jnp.sum(frame_emb * fm[:, None], axis=0) / n_frames
    coarse = cosine_matrix(mean_frame[None], sentence_emb[None])[0, 0]

    sim = cosine_matrix(frame_emb, landmark_emb)  # [T, M]
    neg = jnp.finfo(sim.dtype).min
    best_frame = jnp.max(jnp.where(fm[:, None] > 0, sim, neg), axis=0)  # [M] max over frames
    best_mark = jnp.max(jnp.where(lm[None, :] > 0, sim, neg), axis=1)  # [T] max over landmarks
    m_to_v = jnp.sum(jnp.where(lm > 0, best_frame, 0.0)) / jnp.maximum(n_marks, 1.0)
    v_to_m = jnp.sum(jnp.where(fm > 0, best_mark, 0.0)) / n_frames
    a, b = jnp.maximum(m_to_v, 0.0), jnp.maximum(v_to_m, 0.0)
    fine = jnp.where(n_marks > 0, 2.0 * a * b / (a + b + eps), 0.0)
    return (coarse + fine) / 2.0, coarse, fine


class TIAWScores(NamedTuple):
    """TIAW of a batch of B trajectory-instruction pairs (a pytree; unpacks as (lam, coarse,
    fine, tiaw))."""

    lam: jax.Array  # [B] f32 Eq. 7's weight: tiaw, non-finite -> 0, clipped at 0
    coarse: jax.Array  # [B] f32 S_coarse (Eq. 2)
    fine: jax.Array  # [B] f32 S_fine (Eq. 5)
    tiaw: jax.Array  # [B] f32 (S_coarse + S_fine) / 2 as computed (may be negative or NaN)


def batched_tiaw(
    frame_emb: jax.Array,  # [B, T, D]
    frame_mask: jax.Array,  # [B, T] bool
    sentence_emb: jax.Array,  # [B, D]
    landmark_emb: jax.Array,  # [B, M, D]
    landmark_mask: jax.Array,  # [B, M] bool
    eps: float = EPSILON,
) -> TIAWScores:
    """`tiaw` over a batch of pairs, with lambda = max(tiaw, 0) where finite, else 0."""
    lam, coarse, fine = jax.vmap(lambda *a: tiaw(*a, eps=eps))(
        jnp.asarray(frame_emb), jnp.asarray(frame_mask), jnp.asarray(sentence_emb),
        jnp.asarray(landmark_emb), jnp.asarray(landmark_mask))
    clean = jnp.where(jnp.isfinite(lam), jnp.maximum(lam, 0.0), 0.0)
    return TIAWScores(lam=clean, coarse=coarse, fine=fine, tiaw=lam)
