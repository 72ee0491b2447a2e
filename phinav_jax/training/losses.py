"""Losses: the expert loss (paper Eq. 1) with VLN-CE's inflection weighting, the hindsight loss
(Eq. 6) on the agent's own executed actions, their sum (Eq. 7), and the progress-monitor loss.

Per episode, the weighted cross-entropy is normalised by the episode's total weight and then
averaged over episodes, as VLN-CE's DAgger trainer does; masked (padded) steps weigh nothing.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

INFLECTION_WEIGHT = 3.2  # VLN-CE's inflection_weight_coef for R2R


def inflection_weights(actions: jax.Array, mask: jax.Array, coef: float = INFLECTION_WEIGHT):
    """[..., T] weights: `coef` where the target action differs from the previous step's (and at
    t = 0), else 1; 0 on masked steps."""
    prev = jnp.concatenate([jnp.full_like(actions[..., :1], -1), actions[..., :-1]], axis=-1)
    w = jnp.where(actions != prev, coef, 1.0)
    return w * mask.astype(w.dtype)


def weighted_ce(logits: jax.Array, targets: jax.Array, weights: jax.Array) -> jax.Array:
    """Per-episode weighted cross-entropy, normalised by the episode's weight:
    [..., T, A] -> [...]."""
    logp = jax.nn.log_softmax(logits, axis=-1)
    ce = -jnp.take_along_axis(logp, targets[..., None], axis=-1)[..., 0]
    total = jnp.sum(weights, axis=-1)
    return jnp.sum(ce * weights, axis=-1) / jnp.maximum(total, 1e-8)


def expert_loss(logits, expert_actions, mask, inflection_coef: float = INFLECTION_WEIGHT):
    """Eq. 1: -log pi(a*_t | v_t, I*) over visited states, inflection-weighted.

    Args:
      logits: [B, T, 4]; expert_actions: [B, T] i32; mask: [B, T] bool.

    Returns:
      [B] per-episode losses (0 for an episode with no valid step).
    """
    w = inflection_weights(expert_actions, mask, inflection_coef)
    return weighted_ce(logits, expert_actions, w)


def hindsight_loss(logits, executed_actions, mask, inflection_coef: float = INFLECTION_WEIGHT):
    """Eq. 6: -log pi(a_t | v_t, I_H) on the agent's own executed actions, given the hindsight
    instruction I_H; [B] per episode."""
    w = inflection_weights(executed_actions, mask, inflection_coef)
    return weighted_ce(logits, executed_actions, w)


def phinav_loss(logits, expert_actions, executed_actions, mask, hindsight, lam,
                inflection_coef: float = INFLECTION_WEIGHT):
    """Eq. 7, L = L_expert + lam * L_hindsight, over a batch of B entries, each either an expert
    entry (Eq. 1 on the oracle's actions) or a hindsight pair (Eq. 6 on its executed actions).

    Args:
      logits: [B, T, 4]; expert_actions, executed_actions: [B, T] i32; mask: [B, T] bool.
      hindsight: [B] bool, the entries that are hindsight pairs (I_H in their tokens).
      lam: [B] f32, each entry's factor in the sum: a hindsight pair's lambda (TIAW or fixed),
        1 for an expert entry (0 for a padding copy, which then weighs nothing).

    Returns:
      (loss: the mean over the B entries of lam * the entry's loss, expert [B], hindsight [B]:
      `expert_loss` and `hindsight_loss` per entry, 0 where the entry is of the other kind).
    """
    expert = expert_loss(logits, expert_actions, mask, inflection_coef)  # [B]
    hind = hindsight_loss(logits, executed_actions, mask, inflection_coef)  # [B]
    expert = jnp.where(hindsight, 0.0, expert)
    hind = jnp.where(hindsight, hind, 0.0)
    return jnp.sum(lam * (expert + hind)) / lam.shape[0], expert, hind


def progress_loss(pred: jax.Array, target: jax.Array, mask: jax.Array) -> jax.Array:
    """Masked mean squared error of the progress monitor, [B]."""
    m = mask.astype(pred.dtype)
    return jnp.sum(m * (pred - target) ** 2, -1) / jnp.maximum(jnp.sum(m, -1), 1.0)
