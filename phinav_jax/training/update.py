"""The training state and one jitted update: re-render a buffer batch, replay the policy with
teacher forcing, and step Adam on L = L_expert + lambda * L_hindsight (paper Eqs. 1, 6, 7).

A buffer entry of kind expert is supervised by the oracle's actions (weight 1); one of kind
hindsight by its own executed actions under the hindsight instruction (weight lambda).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import optax
from flax import struct
from jax.sharding import Mesh

from phinav_jax.sim.env import Episode, NavEnv
from phinav_jax.training import losses, sharding
from phinav_jax.training.buffer import KIND_EXPERT, KIND_HINDSIGHT
from phinav_jax.training.rollout import PolicyFns


@struct.dataclass
class TrainState:
    params: dict
    opt_state: optax.OptState
    step: jax.Array  # [] i32 updates done


@struct.dataclass
class Batch:
    """A buffer batch on the device (B entries, T steps)."""

    episodes: Episode  # leaves [B, ...]
    tokens: jax.Array  # [B, L] i32
    pose: jax.Array  # [B, T, 3]
    action: jax.Array  # [B, T] i32 executed
    expert_action: jax.Array  # [B, T] i32
    mask: jax.Array  # [B, T] bool
    progress: jax.Array  # [B, T] f32
    weight: jax.Array  # [B] f32 (1, or lambda for hindsight entries)
    kind: jax.Array  # [B] i8


@dataclasses.dataclass(frozen=True)
class LossConfig:
    inflection_coef: float = losses.INFLECTION_WEIGHT
    progress_weight: float = 0.0  # > 0 trains the progress monitor (CMA-PM)
    render_chunk: int = 16  # time steps re-rendered at once (bounds memory)


def render_batch(env: NavEnv, batch: Batch, chunk: int) -> dict[str, jax.Array]:
    """Observations [B, T, ...] of every pose in the batch, rendered on the device."""
    per_t = jax.vmap(env.render_pose)  # over B at one time step
    poses = jnp.swapaxes(batch.pose, 0, 1)  # [T, B, 3]
    obs = jax.lax.map(lambda p: per_t(batch.episodes.scene, p), poses, batch_size=chunk)
    return jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), obs)


def replay(policy: PolicyFns, params, obs, tokens, actions):
    """Teacher-forced pass of one episode: logits [T, 4] and progress [T] with the executed
    actions as the previous-action inputs. Where the policy splits its step (`observe`,
    `think`), every frame's features are computed before the scan, in one batched call (under
    the update's vmap over entries, one call over all B x T frames)."""
    instruction = policy.encode(params, tokens)
    start = policy.init_carry().prev_action
    prev = jnp.concatenate([start[None], actions[:-1]])
    if policy.observe is not None and policy.think is not None:
        features = jax.vmap(lambda o: policy.observe(params, o))(obs)  # leaves [T, ...]
        step = policy.think
    else:
        features, step = obs, policy.step

    def body(carry, x):
        f, p = x
        logits, carry, aux = step(params, f, instruction, carry.replace(prev_action=p))
        return carry, (logits, aux["progress"])

    _, (logits, progress) = jax.lax.scan(body, policy.init_carry(), (features, prev))
    return logits, progress


def batch_loss(policy: PolicyFns, cfg: LossConfig, params, obs, batch: Batch):
    """(scalar loss, metrics) of one batch: Eq. 7 (`losses.phinav_loss`) over its entries, each
    entry's factor `batch.weight` (1 for an expert entry, lambda for a hindsight pair), plus the
    progress monitor's loss where `cfg.progress_weight` > 0."""
    logits, progress = jax.vmap(replay, in_axes=(None, None, 0, 0, 0))(
        policy, params, obs, batch.tokens, batch.action)
    hindsight = batch.kind == KIND_HINDSIGHT
    loss, expert_l, hind_l = losses.phinav_loss(logits, batch.expert_action, batch.action,
                                                batch.mask, hindsight, batch.weight,
                                                cfg.inflection_coef)
    prog = losses.progress_loss(progress, batch.progress, batch.mask & ~hindsight[:, None])
    if cfg.progress_weight > 0:
        loss = loss + cfg.progress_weight * jnp.mean(prog)
    target = jnp.where(hindsight[:, None], batch.action, batch.expert_action)
    valid = batch.mask.astype(jnp.float32)
    acc = jnp.sum((jnp.argmax(logits, -1) == target) * valid) / jnp.maximum(valid.sum(), 1.0)
    n_exp = jnp.maximum(jnp.sum(batch.kind == KIND_EXPERT), 1)
    n_hind = jnp.maximum(jnp.sum(hindsight), 1)
    return loss, {"loss": loss, "expert_loss": jnp.sum(expert_l) / n_exp,
                  "hindsight_loss": jnp.sum(hind_l) / n_hind, "progress_loss": jnp.mean(prog),
                  "accuracy": acc}


def make_update(env: NavEnv, policy: PolicyFns, optimizer: optax.GradientTransformation,
                cfg: LossConfig = LossConfig(), seeds: bool = False, mesh: Mesh | None = None):
    """A jitted `update(state, batch) -> (state, metrics)` with the state's buffers donated.

    With `seeds=True` the state, the batch and the metrics have a leading seed axis S. With a
    `mesh` (training/sharding.py) the batch's entry axis B is split over its devices, the state
    and the metrics are replicated, and the compiler reduces the gradients over the devices."""

    def update(state: TrainState, batch: Batch):
        obs = jax.lax.stop_gradient(render_batch(env, batch, cfg.render_chunk))
        grads, metrics = jax.grad(lambda p: batch_loss(policy, cfg, p, obs, batch),
                                  has_aux=True)(state.params)
        updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        metrics["grad_norm"] = optax.tree_utils.tree_norm(grads)
        return TrainState(params=params, opt_state=opt_state, step=state.step + 1), metrics

    fn = jax.vmap(update) if seeds else update
    if mesh is None:
        return jax.jit(fn, donate_argnums=(0,))
    rep = sharding.replicated(mesh)
    return jax.jit(fn, in_shardings=(rep, sharding.batch_sharding(mesh, int(seeds))),
                   out_shardings=(rep, rep), donate_argnums=(0,))


def init_train_state(params, optimizer: optax.GradientTransformation) -> TrainState:
    return TrainState(params=params, opt_state=optimizer.init(params), step=jnp.int32(0))
