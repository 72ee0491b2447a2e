"""The learned speaker's network: a CNN per frame and a bidirectional LSTM over the path's steps,
a second one over the expert example's tokens, and an LSTM decoder with (Luong) attention over
both and input feeding; `init` and the teacher-forced `loss`."""

from __future__ import annotations

import functools
import math

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from flax import struct

from phinav_jax.scoring.navclip.model import conv_kernel_init
from phinav_jax.sim.env import NUM_ACTIONS
from phinav_jax.speakers.learned.config import BOS, PAD, Params, SpeakerConfig

# MODULES


class FrameCNN(nn.Module):
    """Conv + ReLU layers, then mean and max pooling over the cells: [N, H, W, 3] u8 -> [N, 2C]."""

    config: SpeakerConfig

    @nn.compact
    def __call__(self, rgb: jax.Array) -> jax.Array:
        c = self.config
        x = rgb.astype(jnp.float32) / 255.0 - 0.5  # [N, H, W, 3]
        k = (c.kernel_size, c.kernel_size)
        for ch, s in zip(c.channels, c.strides):
            x = nn.relu(nn.Conv(ch, k, (s, s), "SAME", kernel_init=conv_kernel_init)(x))
        return jnp.concatenate([x.mean(axis=(1, 2)), x.max(axis=(1, 2))], -1)  # [N, 2C]


@struct.dataclass
class Memory:
    """The encoded path, computed once per batch by `Speaker.encode`."""

    states: jax.Array  # [B, T (+ L), 2 * encoder_hidden] f32: steps (then example tokens)
    keys: jax.Array  # [B, T (+ L), attention_dim] f32
    mask: jax.Array  # [B, T (+ L)] bool, False at padding


class Speaker(nn.Module):
    """The encoder-decoder; use the pure functions below rather than this module directly."""

    config: SpeakerConfig

    def setup(self) -> None:
        c = self.config
        self.cnn = FrameCNN(c)
        self.frame_norm = nn.LayerNorm()
        self.frame_proj = nn.Dense(c.frame_dim)
        # An embedding table read as a bag: counts [.., NUM_ACTIONS] @ table.
        self.action_table = self.param("action_table", nn.initializers.normal(1.0),
                                       (NUM_ACTIONS, c.action_dim))
        self.encoder = nn.Bidirectional(
            nn.RNN(nn.OptimizedLSTMCell(c.encoder_hidden)),
            nn.RNN(nn.OptimizedLSTMCell(c.encoder_hidden), reverse=True, keep_order=True),
        )
        if c.example_len > 0:  # the expert example's tokens, attended to beside the path
            self.example_encoder = nn.Bidirectional(
                nn.RNN(nn.OptimizedLSTMCell(c.encoder_hidden)),
                nn.RNN(nn.OptimizedLSTMCell(c.encoder_hidden), reverse=True, keep_order=True),
            )
        self.key_proj = nn.Dense(c.attention_dim)
        self.bucket_embed = nn.Embed(c.num_buckets, c.bucket_dim,
                                     embedding_init=nn.initializers.normal(1.0))
        self.init_h = nn.Dense(c.decoder_hidden)
        self.init_c = nn.Dense(c.decoder_hidden)
        self.word_embed = nn.Embed(c.vocab_size, c.word_dim)
        self.cell = nn.OptimizedLSTMCell(c.decoder_hidden)
        self.query_proj = nn.Dense(c.attention_dim)
        self.combine = nn.Dense(c.decoder_hidden)
        self.out = nn.Dense(c.vocab_size)
        self.drop = nn.Dropout(c.dropout)

    def encode(self, frames: jax.Array, actions: jax.Array, step_mask: jax.Array,
               bucket: jax.Array, example: jax.Array, deterministic: bool = True):
        """frames [B, T, (V,) H, W, 3] u8, actions [B, T, NUM_ACTIONS] counts, step_mask [B, T]
        (a prefix), bucket [B], example [B, example_len] i32 (the expert example's ids, PAD
        after them; all PAD: no example) -> (Memory, the decoder's initial carry).

        The memory is the path's steps, then (example_len > 0) the example's tokens: the
        decoder attends to both, and the example's mean state joins the initial state."""
        c = self.config
        b, t = step_mask.shape
        flat = frames.reshape((-1, *frames.shape[-3:]))  # [B*T*V, H, W, 3]
        pooled = self.cnn(flat).reshape(b, t, -1)  # [B, T, V * 2C], the views side by side
        x = nn.gelu(self.frame_proj(self.frame_norm(pooled)))  # [B, T, frame_dim]
        a = actions.astype(jnp.float32) @ self.action_table  # [B, T, action_dim]
        x = self.drop(jnp.concatenate([x, a], -1), deterministic=deterministic)
        m = step_mask[..., None].astype(jnp.float32)  # [B, T, 1]
        lengths = jnp.maximum(jnp.sum(step_mask, 1, dtype=jnp.int32), 1)  # [B]
        states = self.encoder(x * m, seq_lengths=lengths) * m  # [B, T, 2E]
        mean = jnp.sum(states, 1) / jnp.maximum(jnp.sum(m, 1), 1.0)  # [B, 2E]
        cue = [mean, self.bucket_embed(bucket)]  # the expert-in-context cue: length bucket ...
        mask = step_mask
        if c.example_len > 0:  # ... and the example's own words
            ex_mask = example != PAD  # [B, L]
            em = ex_mask[..., None].astype(jnp.float32)
            e = self.drop(self.word_embed(example), deterministic=deterministic)  # [B, L, W]
            ex_len = jnp.maximum(jnp.sum(ex_mask, 1, dtype=jnp.int32), 1)
            ex_states = self.example_encoder(e * em, seq_lengths=ex_len) * em  # [B, L, 2E]
            cue.append(jnp.sum(ex_states, 1) / jnp.maximum(jnp.sum(em, 1), 1.0))  # [B, 2E]
            states = jnp.concatenate([states, ex_states], 1)  # [B, T + L, 2E]
            mask = jnp.concatenate([step_mask, ex_mask], 1)  # [B, T + L]
        keys = self.key_proj(states)  # [B, T (+ L), A]
        s = jnp.concatenate(cue, -1)
        h0, c0 = jnp.tanh(self.init_h(s)), jnp.tanh(self.init_c(s))  # [B, decoder_hidden]
        feed = jnp.zeros((b, c.decoder_hidden), jnp.float32)  # the previous attentional state
        return Memory(states=states, keys=keys, mask=mask), (c0, h0, feed)

    def decode_step(self, memory: Memory, carry, token: jax.Array, deterministic: bool = True):
        """One decoder step: the previous token [B] -> (logits [B, vocab_size], carry)."""
        c_prev, h_prev, feed = carry
        e = self.word_embed(token)  # [B, word_dim]
        x = self.drop(jnp.concatenate([e, feed], -1), deterministic=deterministic)
        (c_new, h), _ = self.cell((c_prev, h_prev), x)  # [B, decoder_hidden]
        q = self.query_proj(h)  # [B, A]
        score = jnp.einsum("bta,ba->bt", memory.keys, q) / math.sqrt(q.shape[-1])  # [B, T]
        weight = jax.nn.softmax(jnp.where(memory.mask, score, -1e9), axis=-1)  # [B, T]
        ctx = jnp.einsum("bt,btd->bd", weight, memory.states)  # [B, 2E]
        feed = jnp.tanh(self.combine(jnp.concatenate([h, ctx], -1)))  # [B, decoder_hidden]
        logits = self.out(self.drop(feed, deterministic=deterministic))  # [B, vocab_size]
        return logits, (c_new, h, feed)

    def __call__(self, frames, actions, step_mask, bucket, example, token):
        memory, carry = self.encode(frames, actions, step_mask, bucket, example)
        return self.decode_step(memory, carry, token)[0]


# PURE API


def init(config: SpeakerConfig, key: jax.Array,
         obs_shape: tuple[int, int] | None = None) -> Params:
    """Initial parameters (flax's "params" collection).

    Args:
      config: the network sizes.
      key: PRNG key.
      obs_shape: (H, W) of the frames (`config.image_shape` if None); the parameters are the same
        for any size.
    """
    return _init(config, tuple(obs_shape or config.image_shape), key)


@functools.partial(jax.jit, static_argnums=(0, 1))
def _init(config: SpeakerConfig, obs_shape: tuple[int, int], key: jax.Array) -> Params:
    views = () if config.views == "mono" else (config.num_views,)
    frames = jnp.zeros((1, 1, *views, *obs_shape, 3), jnp.uint8)
    return Speaker(config).init(key, frames, jnp.zeros((1, 1, NUM_ACTIONS)), jnp.ones((1, 1), bool),
                                jnp.zeros((1,), jnp.int32),
                                jnp.full((1, config.example_len), BOS, jnp.int32),
                                jnp.full((1,), BOS))["params"]


def num_params(params: Params) -> int:
    """The number of scalars in `params`."""
    return sum(int(x.size) for x in jax.tree_util.tree_leaves(params))


def check_frames(config: SpeakerConfig, frames) -> None:
    want = 5 if config.views == "mono" else 6
    if frames.ndim != want or frames.shape[-1] != 3:
        raise ValueError(f"frames must be [B, T, {'' if want == 5 else '4, '}H, W, 3] for views="
                         f"{config.views!r}, got shape {tuple(frames.shape)}")


@functools.partial(jax.jit, static_argnums=(1,))
def loss(params: Params, config: SpeakerConfig, batch: dict[str, jax.Array],
         key: jax.Array | None = None) -> tuple[jax.Array, dict[str, jax.Array]]:
    """Teacher-forced token cross-entropy, averaged over the real (non-PAD) target tokens.

    Args:
      params: from `init`.
      config: the sizes.
      batch: frames [B, T, (4,) H, W, 3] u8, actions [B, T, NUM_ACTIONS] f32 (`action_counts`),
        step_mask [B, T] bool (a prefix), bucket [B] i32, example [B, example_len] i32 (the
        expert example's ids; all PAD: none) and tokens [B, L] i32 (the target: the
        instruction's ids, then EOS, then PAD; `make_batch`).
      key: PRNG key of dropout; None (or `config.dropout == 0`): no dropout.

    Returns:
      The scalar loss and metrics: `loss`, `token_acc` (teacher-forced argmax accuracy) and
      `perplexity`.
    """
    check_frames(config, batch["frames"])
    model = Speaker(config)
    deterministic = key is None or config.dropout == 0.0
    enc_key, dec_key = jax.random.split(key) if not deterministic else (None, None)
    variables = {"params": params}
    memory, carry = model.apply(
        variables, batch["frames"], batch["actions"], batch["step_mask"], batch["bucket"],
        batch["example"], deterministic, method=Speaker.encode,
        rngs={} if deterministic else {"dropout": enc_key})
    targets = batch["tokens"].astype(jnp.int32)  # [B, L]
    b, length = targets.shape
    inputs = jnp.concatenate([jnp.full((b, 1), BOS, jnp.int32), targets[:, :-1]], 1)  # [B, L]
    step_keys = (jax.random.split(dec_key, length) if not deterministic
                 else jnp.zeros((length,), jnp.uint32))

    def body(carry, xs):
        token, k = xs
        rngs = {} if deterministic else {"dropout": k}
        logits, carry = model.apply(variables, memory, carry, token, deterministic,
                                    method=Speaker.decode_step, rngs=rngs)
        return carry, logits

    _, logits = jax.lax.scan(body, carry, (inputs.T, step_keys))  # [L, B, V]
    logits = jnp.swapaxes(logits, 0, 1)  # [B, L, V]
    mask = (targets != PAD).astype(jnp.float32)  # [B, L]
    nll = optax.softmax_cross_entropy_with_integer_labels(logits, targets)  # [B, L]
    count = jnp.maximum(mask.sum(), 1.0)
    total = jnp.sum(nll * mask) / count
    acc = jnp.sum((jnp.argmax(logits, -1) == targets) * mask) / count
    return total, {"loss": total, "token_acc": acc, "perplexity": jnp.exp(total)}


