"""NavCLIP's losses: multi-positive symmetric InfoNCE for frame<->phrase and
trajectory<->instruction (the S_coarse of Eq. 2), a calibration hinge on absolute cosines and a
pairwise sigmoid loss, and the total of a batch.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from phinav_jax.scoring.navclip.model import (
    NavCLIPConfig,
    Params,
    embed_frames,
    embed_text,
    logit_scale,
    unit,
)

CALIBRATION_MARGINS = (0.5, 0.0)  # (in view: cosine at least, not in view: cosine at most)


def calibration_loss(frames: jax.Array, categories: jax.Array, visible: jax.Array) -> jax.Array:
    """A hinge on the absolute frame-category cosine; [] f32.

    The InfoNCE terms only rank texts against each other; TIAW reads absolute cosines and clips
    them at 0 (A+ of Eqs. 3-4), so a category that is not in view should score <= 0 and one that
    is in view well above it. The mean hinge over the pairs in view plus the mean over the pairs
    not in view (each kind weighted alike, as most categories are out of view).

    Args:
      frames: [B, D] unit frame embeddings; categories: [C, D] unit embeddings of the bare
        category names; visible: [B, C] bool, category c in view in frame b.
    """
    hi, lo = CALIBRATION_MARGINS
    cos = frames @ categories.T  # [B, C]
    pos = visible.astype(cos.dtype)
    below = jnp.sum(jax.nn.relu(hi - cos) * pos) / jnp.maximum(pos.sum(), 1.0)
    above = jnp.sum(jax.nn.relu(cos - lo) * (1 - pos)) / jnp.maximum((1 - pos).sum(), 1.0)
    return below + above


SIGMOID_SCALE, SIGMOID_CENTER = 10.0, 0.3  # logit = scale * (cosine - center)


def sentence_sigmoid_loss(cos: jax.Array, hard_cos: jax.Array | None = None,
                          hard_valid: jax.Array | None = None) -> jax.Array:
    """A pairwise sigmoid loss on trajectory-instruction cosines (the sigmoid loss of SigLIP,
    Zhai et al. 2023, with a fixed scale and bias); [] f32.

    InfoNCE is unchanged by adding a constant to a row's logits, so it leaves each path's cosine
    level free: a faithful instruction of one path may score below a hallucinated one of
    another, and S_coarse (Eq. 2), read as an absolute number across episodes, varies from path
    to path more than with faithfulness. Here every pair is a binary decision against one
    threshold shared by all paths: true pairs above SIGMOID_CENTER, another path's instruction
    and the landmark-swapped copy below. The mean over the true pairs, plus the mean over the
    other paths' instructions, plus the mean over the valid hard negatives (each kind weighted
    alike).

    Args:
      cos: [K, K] cosine of path i's mean frame embedding and instruction j (pair i = (i, i)).
      hard_cos: [K] cosine of path i and its landmark-swapped instruction, or None.
      hard_valid: [K] bool, the swapped copy differs from the instruction.
    """
    k = cos.shape[0]
    z = SIGMOID_SCALE * (cos - SIGMOID_CENTER)  # [K, K]
    eye = jnp.eye(k, dtype=cos.dtype)
    total = (jnp.sum(jax.nn.softplus(-z) * eye) / k
             + jnp.sum(jax.nn.softplus(z) * (1 - eye)) / max(k * (k - 1), 1))
    if hard_cos is not None:
        v = hard_valid.astype(cos.dtype)
        zh = SIGMOID_SCALE * (hard_cos - SIGMOID_CENTER)  # [K]
        total = total + jnp.sum(jax.nn.softplus(zh) * v) / jnp.maximum(v.sum(), 1.0)
    return total


def multi_positive_mask(visible: jax.Array, phrase_id: jax.Array) -> jax.Array:
    """pos[i, j]: the phrase paired with frame j is in view in frame i; [B, B] bool.

    Args:
      visible: [B, P] bool, the phrases in view in each frame of the batch.
      phrase_id: [B] i32, the phrase paired with each frame (one in view there).
    """
    return jnp.take(visible, phrase_id, axis=1)


def contrastive_loss(logits: jax.Array, pos: jax.Array,
                     extra: jax.Array | None = None) -> jax.Array:
    """Symmetric InfoNCE of paired rows and columns (pair i = row i, column i) with extra
    positives left out of the negatives; [] f32.

    Args:
      logits: [B, B] similarities times the logit scale, row i a frame, column j a text.
      pos: [B, B] bool, text j is also true of frame i; the diagonal is taken as True.
      extra: [B, E] logits of more wrong texts for each row (hard negatives; -1e9 where absent),
        which join the rows' softmax only.

    Row i's loss is -log softmax over {column i}, the columns that are not positives of row i
    and row i of `extra`; column j's the same over {row j} and the rows that text j is not true
    of.
    """
    b = logits.shape[0]
    eye = jnp.eye(b, dtype=bool)
    keep = eye | ~pos  # [B, B] the pair itself and the true negatives
    masked = jnp.where(keep, logits, -1e9)
    diag = jnp.diagonal(logits)  # [B]
    row_logits = masked if extra is None else jnp.concatenate([masked, extra], 1)
    rows = jax.nn.logsumexp(row_logits, axis=1) - diag  # [B] frame -> text
    cols = jax.nn.logsumexp(masked, axis=0) - diag  # [B] text -> frame
    return 0.5 * (rows.mean() + cols.mean())


@functools.partial(jax.jit, static_argnums=(1, 3, 4, 5))
def loss(params: Params, config: NavCLIPConfig, batch: dict[str, jax.Array],
         sentence_weight: float = 1.0, calibration_weight: float = 0.0,
         sigmoid_weight: float = 0.0) -> tuple[jax.Array, dict[str, jax.Array]]:
    """The training loss of a batch from `sample_batch`: frame<->phrase + sentence_weight *
    trajectory<->instruction InfoNCE (+ calibration_weight * `calibration_loss` where the batch
    holds `category_tokens`, + sigmoid_weight * `sentence_sigmoid_loss`).

    The three weights are static (a new program per value, as `train_step` compiles per
    TrainConfig anyway), so a term whose weight is 0 is not in the program at all.

    Returns:
      The scalar loss and metrics: `phrase_loss`, `sentence_loss`, `phrase_acc` (in-batch
      frame->phrase top-1 among the batch's phrases counting any phrase in view), `scale`;
      `calibration_loss` and `sigmoid_loss` where those terms are on.
    """
    scale = logit_scale(params, config)
    frames = embed_frames(params, config, batch["frames"])  # [B, D]
    texts = embed_text(params, config, batch["phrase_tokens"])  # [B, D]
    pos = multi_positive_mask(batch["visible"], batch["phrase_id"])  # [B, B]
    logits = scale * frames @ texts.T  # [B, B]
    phrase_loss = contrastive_loss(logits, pos)
    phrase_acc = jnp.mean(jnp.take_along_axis(pos, jnp.argmax(logits, 1)[:, None], 1))

    traj = embed_frames(params, config, batch["path_frames"])  # [K, T, D]
    m = batch["path_mask"].astype(jnp.float32)[..., None]  # [K, T, 1]
    mean = unit(jnp.sum(traj * m, 1) / jnp.maximum(jnp.sum(m, 1), 1.0))  # [K, D] (Eq. 2)
    sent = embed_text(params, config, batch["instruction_tokens"])  # [K, D]
    k = mean.shape[0]
    neg = neg_logits = None
    if "negative_tokens" in batch:  # landmark-swapped copies: extra wrong columns of each row
        neg = embed_text(params, config, batch["negative_tokens"])  # [K, D]
        neg_logits = jnp.where(batch["negative_valid"][None, :], scale * mean @ neg.T, -1e9)
    sentence_loss = contrastive_loss(scale * mean @ sent.T, jnp.eye(k, dtype=bool), neg_logits)
    total = phrase_loss + sentence_weight * sentence_loss
    metrics = {"phrase_loss": phrase_loss, "sentence_loss": sentence_loss,
               "phrase_acc": phrase_acc, "scale": scale}
    if sigmoid_weight > 0:  # (the weights are static: with it off, the program is the plain one)
        hard_cos = None if neg is None else jnp.sum(mean * neg, axis=1)  # [K] own swapped copy
        metrics["sigmoid_loss"] = sentence_sigmoid_loss(
            mean @ sent.T, hard_cos, batch.get("negative_valid"))
        total = total + sigmoid_weight * metrics["sigmoid_loss"]
    if "category_tokens" in batch:  # the calibration hinge (TrainConfig.calibration_weight)
        cats = embed_text(params, config, batch["category_tokens"])  # [C, D]
        c = cats.shape[0]
        metrics["calibration_loss"] = calibration_loss(frames, cats, batch["visible"][:, :c])
        total = total + calibration_weight * metrics["calibration_loss"]
    return total, {"loss": total, **metrics}

