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
"""

from __future__ import annotations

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


def tiaw_lambda(mode: str, fixed: float = 1.0):
    """A batched `(frame_emb [B,T,D], frame_mask, sentence_emb [B,D], landmark_emb [B,M,D],
    landmark_mask) -> lambda [B]` for a lambda mode; non-finite values become 0."""
    if mode not in LAMBDA_MODES:
        raise ValueError(f"unknown lambda_mode {mode!r}; expected one of {LAMBDA_MODES}")

    def batched(frame_emb, frame_mask, sentence_emb, landmark_emb, landmark_mask):
        if mode == "fixed":
            lam = jnp.full(frame_emb.shape[:1], fixed, frame_emb.dtype)
        else:  # the two TIAW modes differ in which words fill `landmark_emb`
            lam = jax.vmap(tiaw)(frame_emb, frame_mask, sentence_emb, landmark_emb,
                                 landmark_mask)[0]
        return jnp.where(jnp.isfinite(lam), lam, 0.0)

    return jax.jit(batched)
