"""Stage 1: on-policy rollouts with expert mixing (paper Sec. 3.1), and greedy evaluation rollouts.

At each step the executed action is the expert's with probability beta, else the policy's (a
sample, or its argmax with `greedy=True`); every visited state records its pose, the executed and
expert actions and the progress target, so that the buffer can re-render it later. One jitted
`lax.scan` over steps, `vmap`ped over a batch of episodes in different houses.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct
from jax.sharding import Mesh

from phinav_jax.sim.env import Episode, NavEnv, State
from phinav_jax.training import sharding


@dataclasses.dataclass(frozen=True)
class PolicyFns:
    """A recurrent instruction-following policy as pure functions (unbatched, one episode).

    encode(params, tokens [L]) -> instruction encoding
    init_carry() -> carry with a `prev_action` field
    step(params, obs, instruction, carry) -> (logits [4], carry, aux dict with "progress")

    A policy whose step splits into a per-frame part and a recurrent part may also give
    observe(params, obs) -> features and think(params, features, instruction, carry) -> as step,
    with step = think(observe(obs)): the teacher-forced replay of an update then applies
    `observe` to all B x T frames in one batched call, outside the scan over time.
    """

    encode: Callable[[Any, jax.Array], Any]
    init_carry: Callable[[], Any]
    step: Callable[[Any, dict, Any, Any], tuple[jax.Array, Any, dict]]
    observe: Callable[[Any, dict], Any] | None = None
    think: Callable[[Any, Any, Any, Any], tuple[jax.Array, Any, dict]] | None = None


@struct.dataclass
class Trajectory:
    """What a rollout visited, per episode; a leading batch axis B when batched."""

    pose: jax.Array  # [T, 3] f32 (x, y, yaw) of each visited state, before its action
    action: jax.Array  # [T] i32 executed action
    expert_action: jax.Array  # [T] i32 oracle action at that state
    mask: jax.Array  # [T] bool: the state was visited (episode not yet done)
    progress: jax.Array  # [T] f32 progress-monitor target at that state
    frames: dict | None = None  # {key: [T, ...]} the frames seen there (`frame_keys`), or None


def make_rollout(env: NavEnv, policy: PolicyFns, num_steps: int, greedy: bool = False,
                 seeds: bool = False, mesh: Mesh | None = None,
                 frame_keys: tuple[str, ...] = ()):
    """A jitted `rollout(params, episodes, tokens, beta, key) -> (Trajectory, final State)`.

    Args of the returned function: episodes (batched `Episode`, B), tokens [B, L] i32, beta []
    f32 (expert probability), key. Episodes that run past `num_steps` are cut there (done=False).
    With `seeds=True` every argument but beta has a leading seed axis S (params [S, ...],
    episodes [S, B, ...], tokens [S, B, L], key [S]): K independent runs in one program.
    With a `mesh` (training/sharding.py) the episode axis B of the inputs and outputs is split
    over its devices and the parameters are replicated. With `frame_keys` the trajectory keeps
    those observations of every visited state (`Trajectory.frames`: DAgger's frame cache,
    training/frame_cache.py), else only what re-renders them.
    """

    def one(params, ep: Episode, tokens: jax.Array, beta: jax.Array, key: jax.Array):
        k_reset, k_steps = jax.random.split(key)
        instruction = policy.encode(params, tokens)
        state = env.reset(k_reset, ep)

        def body(carry, k):
            st, pc = carry
            logits, pc, _ = policy.step(params, st.obs, instruction, pc)
            expert = env.expert_action(st)
            k_sample, k_mix = jax.random.split(k)
            own = jnp.argmax(logits) if greedy else jax.random.categorical(k_sample, logits)
            action = jnp.where(jax.random.uniform(k_mix) < beta, expert, own).astype(jnp.int32)
            rec = Trajectory(pose=st.data.qpos, action=action, expert_action=expert,
                             mask=~st.done, progress=env.progress(st),
                             frames={k: st.obs[k] for k in frame_keys} if frame_keys else None)
            return (env.step(st, action), pc.replace(prev_action=action)), rec

        keys = jax.random.split(k_steps, num_steps)
        (final, _), traj = jax.lax.scan(body, (state, policy.init_carry()), keys)
        return traj, final

    def rollout(params, episodes: Episode, tokens: jax.Array, beta, key):
        keys = jax.random.split(key, tokens.shape[0])
        beta = jnp.asarray(beta, jnp.float32)
        return jax.vmap(one, in_axes=(None, 0, 0, None, 0))(params, episodes, tokens, beta, keys)

    fn = jax.vmap(rollout, in_axes=(0, 0, 0, None, 0)) if seeds else rollout
    if mesh is None:
        return jax.jit(fn)
    rep, per_episode = sharding.replicated(mesh), sharding.batch_sharding(mesh, int(seeds))
    return jax.jit(fn, in_shardings=(rep, per_episode, per_episode, rep, rep),
                   out_shardings=(per_episode, per_episode))


@jax.jit
def chunk_keys(keys: jax.Array, first: jax.Array) -> jax.Array:
    """Each seed's key for the collect chunk whose first episode is at position `first` (i32 []):
    fold_in(key, first) of every key of `keys` [K]. One jitted program, looked up by its
    function and shapes: the same fold vmapped eagerly is batched anew at every call, and its
    program was compiled again at DAgger iteration 2 of tests/test_compile.py's 2 x 2 job in the
    full test run (the same bits either way)."""
    return jax.vmap(jax.random.fold_in, in_axes=(0, None))(keys, first)


def final_record(final: State) -> dict[str, jax.Array]:
    """The parts of a final state the metrics need (batched)."""
    return dict(path=final.path, path_len=final.path_len, stop_called=final.stop_called,
                geodesic_to_goal=final.geodesic_to_goal)


def make_greedy_eval(env: NavEnv, policy: PolicyFns, mesh: Mesh | None = None,
                     seeds: bool = False):
    """A jitted `evaluate(params, episodes, tokens, key) -> final State` (batched): the policy's
    argmax actions until every episode has stopped or reached the env's step limit (with a
    `mesh`, the episodes split over its devices). With `seeds=True` the parameters have a
    leading seed axis S (params [S, ...], the rest shared) and the final State [S, B, ...]: the
    K policies of one vmapped run on the same episodes in one program."""

    def run(params, episodes: Episode, tokens: jax.Array, key: jax.Array):
        b = tokens.shape[0]
        instr = jax.vmap(policy.encode, in_axes=(None, 0))(params, tokens)
        state = jax.vmap(env.reset)(jax.random.split(key, b), episodes)
        carry = jax.vmap(lambda _: policy.init_carry())(jnp.arange(b))
        step = jax.vmap(policy.step, in_axes=(None, 0, 0, 0))

        def cond(c):
            st, _, t = c
            return (t < env.config.max_steps) & ~jnp.all(st.done)

        def body(c):
            st, pc, t = c
            logits, pc, _ = step(params, st.obs, instr, pc)
            action = jnp.argmax(logits, -1).astype(jnp.int32)
            return jax.vmap(env.step)(st, action), pc.replace(prev_action=action), t + 1

        final, _, _ = jax.lax.while_loop(cond, body, (state, carry, jnp.int32(0)))
        return final

    fn = jax.vmap(run, in_axes=(0, None, None, None)) if seeds else run
    if mesh is None:
        return jax.jit(fn)
    rep, shared = sharding.replicated(mesh), sharding.batch_sharding(mesh, 0)
    out = sharding.batch_sharding(mesh, int(seeds))  # [S?, B, ...] split along B
    return jax.jit(fn, in_shardings=(rep, shared, shared, rep), out_shardings=out)
