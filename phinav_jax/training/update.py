"""The training state and one jitted update: re-render a buffer batch, replay the policy with
teacher forcing, and step Adam on L = L_expert + lambda * L_hindsight (paper Eqs. 1, 6, 7).

A buffer entry of kind expert is supervised by the oracle's actions (`lam` 1); one of kind
hindsight by its own executed actions under the hindsight instruction (`lam` lambda).

Two programs run that update. `make_update` takes one batch assembled on the host. `make_epoch`
runs C updates in one `lax.scan` on the device: it reads each batch from the device-resident
buffer (`buffer.DeviceBuffer`) at the given row indices and the houses' scenes from a device
table (`SceneTable`), so an epoch needs no host round trip per update; its metrics come back
[C] per call. Both apply the same `apply_update`.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import optax
from flax import struct
from jax.sharding import Mesh

from phinav_jax.sim.env import Episode, NavEnv, Scene
from phinav_jax.training import losses, sharding
from phinav_jax.training.buffer import KIND_EXPERT, KIND_HINDSIGHT, DeviceBuffer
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
    lam: jax.Array  # [B] f32 Eq. 7's factor (1, or lambda for hindsight entries)
    kind: jax.Array  # [B] i8
    # the frames of `pose` where the trainer keeps them (`frame_cache`: rgb [B, T, H, W, 3] u8,
    # depth [B, T, H, W] f32); None: the update renders them
    obs: dict | None = None


@dataclasses.dataclass(frozen=True)
class LossConfig:
    inflection_coef: float = losses.INFLECTION_WEIGHT
    progress_weight: float = 0.0  # > 0 trains the progress monitor (CMA-PM)
    render_chunk: int = 16  # time steps re-rendered at once (bounds memory)


@struct.dataclass
class SceneTable:
    """The train split's houses on the device, for `make_epoch` to look up an entry's scene."""

    scenes: Scene  # leaves [S, ...], one house each
    scene_index: jax.Array  # [N] i32 house of each train episode

    def of(self, episode_index: jax.Array) -> Scene:
        """The scenes of episodes `episode_index` [B]: leaves [B, ...]."""
        house = self.scene_index[episode_index]  # [B]
        return jax.tree.map(lambda x: x[house], self.scenes)


def render_poses(env: NavEnv, scene: Scene, pose: jax.Array, chunk: int) -> dict[str, jax.Array]:
    """Observations [B, T, ...] at poses `pose` [B, T, 3] in scenes `scene` (leaves [B, ...]),
    rendered on the device `chunk` time steps at a time."""
    per_t = jax.vmap(env.render_pose)  # over B at one time step
    poses = jnp.swapaxes(pose, 0, 1)  # [T, B, 3]
    obs = jax.lax.map(lambda p: per_t(scene, p), poses, batch_size=chunk)
    return jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), obs)


def render_batch(env: NavEnv, batch: Batch, chunk: int) -> dict[str, jax.Array]:
    """Observations [B, T, ...] of every pose in the batch, rendered on the device."""
    return render_poses(env, batch.episodes.scene, batch.pose, chunk)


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
    entry's factor `batch.lam` (1 for an expert entry, lambda for a hindsight pair), plus the
    progress monitor's loss where `cfg.progress_weight` > 0."""
    logits, progress = jax.vmap(replay, in_axes=(None, None, 0, 0, 0))(
        policy, params, obs, batch.tokens, batch.action)
    hindsight = batch.kind == KIND_HINDSIGHT
    loss, expert_l, hind_l = losses.phinav_loss(logits, batch.expert_action, batch.action,
                                                batch.mask, hindsight, batch.lam,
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


def apply_update(env: NavEnv, policy: PolicyFns, optimizer: optax.GradientTransformation,
                 cfg: LossConfig, state: TrainState, scene: Scene, batch: Batch):
    """One update of one seed: render `batch`'s poses in `scene` (leaves [B, ...]; the batch's
    own `episodes` are not read) unless the batch holds their frames, the loss's gradient, one
    optimizer step. (state, metrics)."""
    obs = batch.obs if batch.obs is not None else render_poses(env, scene, batch.pose,
                                                               cfg.render_chunk)
    obs = jax.lax.stop_gradient(obs)
    grads, metrics = jax.grad(lambda p: batch_loss(policy, cfg, p, obs, batch),
                              has_aux=True)(state.params)
    updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    metrics["grad_norm"] = optax.tree_utils.tree_norm(grads)
    return TrainState(params=params, opt_state=opt_state, step=state.step + 1), metrics


def make_update(env: NavEnv, policy: PolicyFns, optimizer: optax.GradientTransformation,
                cfg: LossConfig = LossConfig(), seeds: bool = False, mesh: Mesh | None = None):
    """A jitted `update(state, batch) -> (state, metrics)` with the state's buffers donated.

    With `seeds=True` the state, the batch and the metrics have a leading seed axis S. With a
    `mesh` (training/sharding.py) the batch's entry axis B is split over its devices, the state
    and the metrics are replicated, and the compiler reduces the gradients over the devices."""

    def update(state: TrainState, batch: Batch):
        return apply_update(env, policy, optimizer, cfg, state, batch.episodes.scene, batch)

    fn = jax.vmap(update) if seeds else update
    if mesh is None:
        return jax.jit(fn, donate_argnums=(0,))
    rep = sharding.replicated(mesh)
    return jax.jit(fn, in_shardings=(rep, sharding.batch_sharding(mesh, int(seeds))),
                   out_shardings=(rep, rep), donate_argnums=(0,))


def make_epoch(env: NavEnv, policy: PolicyFns, optimizer: optax.GradientTransformation,
               cfg: LossConfig = LossConfig(), seeds: bool = False):
    """A jitted `epoch(state, buffer, table, rows, valid) -> (state, metrics)` that runs C
    updates in one `lax.scan` on the device, the state donated.

    Args of the returned function: `state` a TrainState; `buffer` a `DeviceBuffer` (leaves
    [N, ...]); `table` the `SceneTable` of the buffer's episodes; `rows` [C, B] i32 the buffer
    rows of each update's batch; `valid` [C] bool, False for a padding update (the state passes
    through it unchanged and its metrics are zero), so that one compiled C serves every epoch
    length. With `seeds=True` the state, the buffer, `rows` ([C, S, B]) and the metrics have a
    seed axis S (after C for rows and metrics); `valid` is shared by the seeds, so a padding
    update is skipped by a real branch, not computed and discarded. Returns the state after the
    valid updates and the metrics [C] (or [C, S]) of each.

    Each update is `apply_update` on the same values as `make_update` given the host's batch
    of those rows; the scan compiles it in another context, so results agree with a sequence of
    `make_update` calls to float rounding (tests/test_epoch.py measures it)."""

    def one(state: TrainState, buffer: DeviceBuffer, table: SceneTable, rows: jax.Array):
        e = buffer.take(rows)  # leaves [B, ...]
        batch = Batch(episodes=None, tokens=e.tokens, pose=e.pose, action=e.action,
                      expert_action=e.expert_action, mask=e.mask, progress=e.progress,
                      lam=e.lam, kind=e.kind)
        return apply_update(env, policy, optimizer, cfg, state, table.of(e.episode_index), batch)

    step = jax.vmap(one, in_axes=(0, 0, None, 0)) if seeds else one

    def epoch(state: TrainState, buffer: DeviceBuffer, table: SceneTable, rows: jax.Array,
              valid: jax.Array):
        _, shapes = jax.eval_shape(step, state, buffer, table, rows[0])

        def skip(s, r):
            return s, jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), shapes)

        def body(s, x):
            r, ok = x
            return jax.lax.cond(ok, lambda s, r: step(s, buffer, table, r), skip, s, r)

        return jax.lax.scan(body, state, (rows, valid))

    return jax.jit(epoch, donate_argnums=(0,))


def init_train_state(params, optimizer: optax.GradientTransformation) -> TrainState:
    return TrainState(params=params, opt_state=optimizer.init(params), step=jnp.int32(0))
