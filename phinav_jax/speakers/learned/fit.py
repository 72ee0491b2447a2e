"""Training the learned speaker (`fit`: AdamW with warm-up and cosine decay on the teacher-forced
loss) and describing every path of a split (`generate`)."""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import numpy as np
import optax

from phinav_jax.optim import log_row, warmup_cosine_adamw
from phinav_jax.buckets import padded_size
from phinav_jax.speakers.learned.config import SAMPLING, Params, SpeakerConfig
from phinav_jax.speakers.learned.data import SpeakerData, make_batch
from phinav_jax.speakers.learned.decoding import sample
from phinav_jax.speakers.learned.model import init, loss

# TRAINING


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Optimiser of `fit` (hashable: a static argument of `train_step`)."""

    steps: int = 300
    batch_size: int = 32
    lr: float = 2e-3
    warmup: int = 30
    weight_decay: float = 1e-4


def optimizer(tc: TrainConfig) -> optax.GradientTransformation:
    """`phinav_jax.optim.warmup_cosine_adamw` with `tc`'s rate, warm-up, steps and decay."""
    return warmup_cosine_adamw(tc.lr, tc.warmup, tc.steps, tc.weight_decay)


@functools.partial(jax.jit, static_argnums=(3, 4))
def train_step(params: Params, opt_state: optax.OptState, batch: dict[str, jax.Array],
               config: SpeakerConfig, tc: TrainConfig, key: jax.Array):
    """One optimiser step: (params, opt_state, metrics)."""
    (_, metrics), grads = jax.value_and_grad(loss, has_aux=True)(params, config, batch, key)
    updates, opt_state = optimizer(tc).update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state, metrics


def fit(data: SpeakerData, config: SpeakerConfig, tc: TrainConfig = TrainConfig(), seed: int = 0,
        params: Params | None = None, log=print,
        log_every: int = 100) -> tuple[Params, list[dict[str, float]]]:
    """Trains from `init` (or `params`) for `tc.steps` steps on `data`.

    Returns:
      The params and the metrics of every `log_every`-th step (and the last).
    """
    if params is None:
        params = init(config, jax.random.key(seed), data.frames.shape[-3:-1])
    opt_state = optimizer(tc).init(params)
    rng = np.random.default_rng(seed)
    key = jax.random.key(seed + 1)
    history = []
    for step in range(tc.steps):
        key, sub = jax.random.split(key)
        params, opt_state, metrics = train_step(params, opt_state,
                                                make_batch(data, rng, tc.batch_size, config),
                                                config, tc, sub)
        if step % log_every == 0 or step == tc.steps - 1:
            log_row(history, step, metrics, log)
    return params, history


def generate(params: Params, config: SpeakerConfig, data: SpeakerData, bucket: np.ndarray,
             example: np.ndarray, key: jax.Array, greedy: bool = False, batch_size: int = 64,
             **sampling: Any) -> np.ndarray:
    """`sample` of every path of `data` with buckets [K] and expert examples [K, example_len]
    (all PAD: none), in fixed-size batches; [K, max_len]."""
    k = data.num_paths
    size = padded_size(k, batch_size)
    opts = {**SAMPLING, **sampling}
    out = []
    for i, s in enumerate(range(0, k, size)):
        idx = np.arange(s, min(s + size, k))
        pad = np.concatenate([idx, np.repeat(idx[:1], size - len(idx))])
        tokens = sample(params, config, data.frames[pad], data.actions[pad],
                        data.step_mask[pad], np.asarray(bucket, np.int32)[pad],
                        np.asarray(example, np.int32)[pad], jax.random.fold_in(key, i),
                        greedy=greedy, **opts)
        out.append(np.asarray(tokens)[: len(idx)])
    return np.concatenate(out)

