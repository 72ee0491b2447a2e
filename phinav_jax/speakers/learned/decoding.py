"""The learned speaker's decoding with the paper's sampling settings (App. "Configuration of the
HSA"): HF's repetition penalty, then temperature, top-k and nucleus top-p; greedy as HF's greedy
search with the penalty. The LSTM state is the scan's carry (the analogue of the KV cache)."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from phinav_jax.data.vocab import Vocab
from phinav_jax.speakers.learned.config import BOS, EOS, PAD, Params, SpeakerConfig
from phinav_jax.speakers.learned.model import Speaker, check_frames

# DECODING


def apply_repetition_penalty(logits: jax.Array, seen: jax.Array, penalty) -> jax.Array:
    """HF's `RepetitionPenaltyLogitsProcessor`: the logit of every token already generated
    (`seen` [..., V] bool) is divided by `penalty` where it is positive and multiplied by it where
    it is negative; others are unchanged."""
    penalised = jnp.where(logits < 0, logits * penalty, logits / penalty)
    return jnp.where(seen, penalised, logits)


def warp_logits(logits: jax.Array, temperature, top_k, top_p) -> jax.Array:
    """HF's sampling warpers in their order: temperature, top-k, top-p; removed tokens -inf.

    top-k keeps the tokens whose logit is >= the k-th largest (ties kept; `top_k <= 0`: off);
    top-p (nucleus) removes, in ascending order of probability, the tokens whose cumulative
    probability (of themselves and all less likely ones) is <= 1 - top_p, always keeping the most
    likely one (`top_p >= 1`: off).
    """
    logits = logits / temperature
    v = logits.shape[-1]
    kth = jnp.take(-jnp.sort(-logits, axis=-1), jnp.clip(top_k, 1, v) - 1, axis=-1)  # [...]
    logits = jnp.where((top_k > 0) & (logits < kth[..., None]), -jnp.inf, logits)
    order = jnp.argsort(logits, axis=-1)  # ascending
    sorted_logits = jnp.take_along_axis(logits, order, -1)
    cum = jnp.cumsum(jax.nn.softmax(sorted_logits, axis=-1), axis=-1)
    remove_sorted = (cum <= 1.0 - top_p) & (jnp.arange(v) < v - 1)  # the most likely stays
    remove = jnp.take_along_axis(remove_sorted, jnp.argsort(order, axis=-1), -1)
    return jnp.where((top_p < 1.0) & remove, -jnp.inf, logits)


def process_logits(logits: jax.Array, seen: jax.Array, temperature=0.75, top_k=50, top_p=0.9,
                   repetition_penalty=1.1) -> jax.Array:
    """The logits that `sample` draws from: PAD and BOS removed, then
    `apply_repetition_penalty` and `warp_logits`. logits [..., V], seen [..., V] bool."""
    logits = logits.at[..., jnp.array([PAD, BOS])].set(-jnp.inf)
    return warp_logits(apply_repetition_penalty(logits, seen, repetition_penalty),
                       temperature, top_k, top_p)


def sample(params: Params, config: SpeakerConfig, frames, actions, step_mask, bucket, example,
           key: jax.Array, temperature: float = 0.75, top_p: float = 0.9, top_k: int = 50,
           repetition_penalty: float = 1.1, greedy: bool = False) -> jax.Array:
    """Instructions for a batch of paths: tokens [B, max_len] i32, each row its words, then EOS,
    then PAD (a row that never emits EOS has max_len words).

    Args:
      params, config: the speaker.
      frames: [B, T, (4,) H, W, 3] u8; actions [B, T, NUM_ACTIONS]; step_mask [B, T] bool (a
        prefix; see `prepare_steps` and `pad_steps`).
      bucket: [B] i32, the length bucket to imitate (`length_bucket`) or
        `config.no_example_bucket`.
      example: [B, example_len] i32, the expert example's ids (`data.example_ids`; all PAD: no
        example, as zero-shot).
      key: PRNG key (unused when greedy).
      temperature, top_p, top_k, repetition_penalty: the paper's sampling settings by default
        (traced: changing them does not recompile).
      greedy: the argmax of the repetition-penalised logits (temperature, top-k and top-p do not
        change it), as HF's greedy search with a repetition penalty.
    """
    for name, value, ok in (("temperature", temperature, lambda x: x > 0),
                            ("top_p", top_p, lambda x: 0 < x <= 1),
                            ("repetition_penalty", repetition_penalty, lambda x: x > 0)):
        if isinstance(value, (int, float)) and not ok(value):
            raise ValueError(f"sample: {name}={value} is out of range")
    frames = jnp.asarray(frames)
    check_frames(config, frames)
    return _sample(params, config, bool(greedy), frames, jnp.asarray(actions, jnp.float32),
                   jnp.asarray(step_mask, bool), jnp.asarray(bucket, jnp.int32),
                   jnp.asarray(example, jnp.int32).reshape(len(bucket), config.example_len), key,
                   jnp.float32(temperature), jnp.float32(top_p), jnp.int32(top_k),
                   jnp.float32(repetition_penalty))


@functools.partial(jax.jit, static_argnums=(1, 2))
def _sample(params, config: SpeakerConfig, greedy: bool, frames, actions, step_mask, bucket,
            example, key, temperature, top_p, top_k, repetition_penalty) -> jax.Array:
    model = Speaker(config)
    variables = {"params": params}
    memory, carry = model.apply(variables, frames, actions, step_mask, bucket, example, True,
                                method=Speaker.encode)
    b = step_mask.shape[0]
    v = config.vocab_size

    def body(state, k):
        token, carry, seen, done = state
        logits, carry = model.apply(variables, memory, carry, token, True,
                                    method=Speaker.decode_step)
        if greedy:
            logits = logits.at[:, jnp.array([PAD, BOS])].set(-jnp.inf)
            nxt = jnp.argmax(apply_repetition_penalty(logits, seen, repetition_penalty), -1)
        else:
            warped = process_logits(logits, seen, temperature, top_k, top_p, repetition_penalty)
            nxt = jax.random.categorical(k, warped, axis=-1)
        nxt = jnp.where(done, PAD, nxt).astype(jnp.int32)  # masked after EOS
        seen = seen | (jax.nn.one_hot(nxt, v, dtype=bool) & ~done[:, None])
        done = done | (nxt == EOS)
        return (nxt, carry, seen, done), nxt

    state = (jnp.full((b,), BOS, jnp.int32), carry, jnp.zeros((b, v), bool),
             jnp.zeros((b,), bool))
    _, tokens = jax.lax.scan(body, state, jax.random.split(key, config.max_len))
    return tokens.T  # [B, max_len]


def decode(vocab: Vocab, tokens: np.ndarray) -> list[str]:
    """`sample`'s rows as texts (up to the EOS)."""
    return [vocab.decode(row) for row in np.asarray(tokens)]


