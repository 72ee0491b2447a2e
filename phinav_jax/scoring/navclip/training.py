"""Training NavCLIP: the batch sampler (with landmark-swapped hard negatives), the optimiser
step and `fit`.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import numpy as np
import optax

from phinav_jax.optim import log_row, warmup_cosine_adamw
from phinav_jax.scoring.navclip.data import FramePhraseData, Phrases
from phinav_jax.scoring.navclip.losses import loss
from phinav_jax.scoring.navclip.model import PAD, NavCLIPConfig, Params, init


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Batch sizes and optimiser of `fit` (hashable: a static argument of `train_step`)."""

    steps: int = 1000
    batch_size: int = 128  # frames, each paired with one phrase in view
    paths_per_batch: int = 32  # trajectory-instruction pairs
    frames_per_path: int = 8  # frames sampled from each path for its mean embedding
    lr: float = 3e-3
    warmup: int = 100
    weight_decay: float = 1e-4
    sentence_weight: float = 1.0  # of the trajectory-instruction loss
    # Landmark-swap hard negatives of the trajectory->instruction loss: each instruction of the
    # batch also appears with its category mentions swapped, each with this probability (at
    # least one), for categories never in view on its path; 0 turns them off.
    hard_negative_rate: float = 0.0
    # Weight of the calibration hinge (`calibration_loss`): categories in view above
    # CALIBRATION_MARGINS[0] cosine, the others below CALIBRATION_MARGINS[1]; 0 turns it off.
    calibration_weight: float = 0.0
    # Weight of the pairwise sigmoid loss on the trajectory-instruction cosine
    # (`sentence_sigmoid_loss`: true pairs above SIGMOID_CENTER, others below); 0 turns it off.
    sigmoid_weight: float = 0.0

    def __post_init__(self):
        if not 0.0 <= self.hard_negative_rate <= 1.0:
            raise ValueError("TrainConfig.hard_negative_rate must be in [0, 1], got "
                             f"{self.hard_negative_rate}")
        if self.calibration_weight < 0:
            raise ValueError("TrainConfig.calibration_weight must be >= 0, got "
                             f"{self.calibration_weight}")
        if self.sigmoid_weight < 0:
            raise ValueError("TrainConfig.sigmoid_weight must be >= 0, got "
                             f"{self.sigmoid_weight}")


def optimizer(tc: TrainConfig) -> optax.GradientTransformation:
    """`phinav_jax.optim.warmup_cosine_adamw` with `tc`'s rate, warm-up, steps and decay."""
    return warmup_cosine_adamw(tc.lr, tc.warmup, tc.steps, tc.weight_decay)


@functools.partial(jax.jit, static_argnums=(3, 4))
def train_step(params: Params, opt_state: optax.OptState, batch: dict[str, jax.Array],
               config: NavCLIPConfig, tc: TrainConfig):
    """One optimiser step: (params, opt_state, metrics). Compiled once per (config, tc, shapes)."""
    (_, metrics), grads = jax.value_and_grad(loss, has_aux=True)(
        params, config, batch, tc.sentence_weight, tc.calibration_weight, tc.sigmoid_weight)
    updates, opt_state = optimizer(tc).update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state, metrics


def sample_batch(data: FramePhraseData, rng: np.random.Generator,
                 tc: TrainConfig) -> dict[str, np.ndarray]:
    """A training batch (numpy):

    frames [B, H, W, 3] u8 (frames with some phrase in view), phrase_tokens [B, PHRASE_LEN],
    phrase_id [B] (one phrase in view in each, uniformly), visible [B, P]; path_frames
    [K, T, H, W, 3] u8 and path_mask [K, T] (T frames of each of K distinct paths, in order),
    instruction_tokens [K, L] (one instruction of each path).
    """
    candidates = np.nonzero(data.visible.any(1))[0]
    if candidates.size == 0:
        raise ValueError(f"{data.split}: no frame has a landmark phrase in view")
    idx = rng.choice(candidates, tc.batch_size, replace=candidates.size < tc.batch_size)
    vis = data.visible[idx]  # [B, P]
    phrase_id = np.argmax(rng.random(vis.shape) * vis, axis=1).astype(np.int32)  # [B]
    k = tc.paths_per_batch
    paths = rng.choice(data.num_paths, k, replace=data.num_paths < k)
    t = tc.frames_per_path
    frame_idx = np.zeros((k, t), np.int64)
    mask = np.zeros((k, t), bool)
    instr = np.zeros(k, np.int64)
    for r, p in enumerate(paths):
        n = int(data.path_len[p])
        pick = np.sort(rng.choice(n, t, replace=False)) if n >= t else np.arange(n)
        frame_idx[r, : len(pick)] = data.path_start[p] + pick
        frame_idx[r, len(pick):] = data.path_start[p]
        mask[r, : len(pick)] = True
        instr[r] = rng.choice(np.nonzero(data.episode_path == p)[0])
    batch = {
        "frames": data.rgb[idx],
        "phrase_tokens": data.phrases.tokens[phrase_id],
        "phrase_id": phrase_id,
        "visible": vis,
        "path_frames": data.rgb[frame_idx],
        "path_mask": mask,
        "instruction_tokens": data.instruction_tokens[instr],
    }
    if tc.hard_negative_rate > 0:
        neg = np.zeros_like(batch["instruction_tokens"])
        valid = np.zeros(k, bool)
        for r, p in enumerate(paths):
            frames = slice(int(data.path_start[p]), int(data.path_start[p] + data.path_len[p]))
            seen = data.visible[frames, : data.phrases.num_categories].any(0)  # [C]
            neg[r], valid[r] = swap_landmarks(batch["instruction_tokens"][r], data.phrases,
                                              seen, rng, tc.hard_negative_rate)
        batch["negative_tokens"], batch["negative_valid"] = neg, valid
    if tc.calibration_weight > 0:
        batch["category_tokens"] = data.phrases.tokens[: data.phrases.num_categories]
    return batch


def category_mentions(tokens: np.ndarray, phrases: Phrases) -> list[tuple[int, int, int]]:
    """The category names in a token row, longest match first: (start, length, category) with
    category an index into the first `phrases.num_categories` phrases."""
    names = [tuple(int(t) for t in row if t != PAD)
             for row in phrases.tokens[: phrases.num_categories]]
    row = [int(t) for t in tokens if t != PAD]
    out, i = [], 0
    while i < len(row):
        best = max((c for c, n in enumerate(names) if tuple(row[i: i + len(n)]) == n),
                   key=lambda c: len(names[c]), default=None)
        if best is None:
            i += 1
        else:
            out.append((i, len(names[best]), best))
            i += len(names[best])
    return out


def swap_landmarks(tokens: np.ndarray, phrases: Phrases, seen: np.ndarray,
                   rng: np.random.Generator, rate: float) -> tuple[np.ndarray, bool]:
    """A hard negative of an instruction [L]: each category mention swapped, with probability
    `rate` (at least one), for a category not in `seen` [C] bool (those in view on its path),
    as the narrator's `hallucination_rate` does to text. Returns (tokens [L], changed)."""
    mentions = category_mentions(tokens, phrases)
    unseen = np.nonzero(~np.asarray(seen, bool))[0]
    if not mentions or unseen.size == 0:
        return np.asarray(tokens).copy(), False
    swap = rng.random(len(mentions)) < rate
    swap[rng.integers(len(mentions))] = True
    row = [int(t) for t in tokens if t != PAD]
    out, last = [], 0
    for (start, n, _), on in zip(mentions, swap):
        if on:
            new = rng.choice(unseen)
            out += row[last:start] + [int(t) for t in phrases.tokens[new] if t != PAD]
            last = start + n
    out += row[last:]
    res = np.full(len(tokens), PAD, np.asarray(tokens).dtype)
    res[: min(len(out), len(tokens))] = out[: len(tokens)]
    return res, True


def fit(data: FramePhraseData, config: NavCLIPConfig, tc: TrainConfig = TrainConfig(),
        seed: int = 0, params: Params | None = None, log=print,
        log_every: int = 100) -> tuple[Params, list[dict[str, float]]]:
    """Trains from `init` (or `params`) for `tc.steps` steps on `data`.

    Returns:
      The params and the metrics of every `log_every`-th step (and the last).
    """
    if params is None:
        params = init(config, jax.random.key(seed), data.rgb.shape[1:3])
    opt_state = optimizer(tc).init(params)
    rng = np.random.default_rng(seed)
    history = []
    for step in range(tc.steps):
        params, opt_state, metrics = train_step(params, opt_state, sample_batch(data, rng, tc),
                                                config, tc)
        if step % log_every == 0 or step == tc.steps - 1:
            log_row(history, step, metrics, log)
    return params, history


# RETRIEVAL METRICS

