"""Batched expert rollouts: the oracle (`NavEnv.expert_action`) driven to STOP in one jitted loop.

Used by the dataset builder for the ground-truth `actions`/`locations` and by tests and baselines.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from phinav_jax.sim.env import Episode, NavEnv


@functools.partial(jax.jit, static_argnums=(0,))
def _expert_loop(env: NavEnv, keys: jax.Array, episodes: Episode):
    """Steps a batch with the expert until every episode has stopped (or timed out)."""
    t_max = env.config.max_steps
    state = jax.vmap(env.reset)(keys, episodes)
    b = keys.shape[0]
    actions = jnp.full((b, t_max), -1, jnp.int32)
    yaws = jnp.zeros((b, t_max + 1), jnp.float32).at[:, 0].set(state.data.qpos[:, 2])

    def cond(carry):
        st, _, _, t = carry
        return (t < t_max) & ~jnp.all(st.done)

    def body(carry):
        st, acts, yw, t = carry
        a = jax.vmap(env.expert_action)(st)
        acts = acts.at[:, t].set(jnp.where(st.done, -1, a))
        st = jax.vmap(env.step)(st, a)
        yw = yw.at[:, t + 1].set(st.data.qpos[:, 2])
        return st, acts, yw, t + 1

    final, actions, yaws, _ = jax.lax.while_loop(cond, body, (state, actions, yaws, jnp.int32(0)))
    return final, actions, yaws


def expert_rollout(env: NavEnv, episodes: Episode, chunk: int = 64) -> dict[str, np.ndarray]:
    """Runs the expert on a batch of episodes (numpy leaves with a leading axis B).

    Returns numpy arrays: `actions` [B, T] (-1 after the end), `positions` [B, T+1, 3],
    `yaws` [B, T+1], `path_len` [B], `stop_called` [B], `geodesic_to_goal` [B, T+1],
    `collisions` [B]; T = env.config.max_steps.
    """
    b = int(np.shape(episodes.start_yaw)[0])
    outs = []
    for s in range(0, b, chunk):
        n = min(chunk, b - s)
        part = jax.tree.map(lambda x: x[s : s + n], episodes)
        if n < chunk:  # pad to a whole chunk so the program compiles once
            part = jax.tree.map(lambda x: np.concatenate([x, np.repeat(x[:1], chunk - n, 0)]), part)
        keys = jax.random.split(jax.random.key(0), part.start_yaw.shape[0])
        final, actions, yaws = _expert_loop(env, keys, part)
        outs.append(
            dict(
                actions=np.asarray(actions)[:n],
                positions=np.asarray(final.path)[:n],
                yaws=np.asarray(yaws)[:n],
                path_len=np.asarray(final.path_len)[:n],
                stop_called=np.asarray(final.stop_called)[:n],
                geodesic_to_goal=np.asarray(final.geodesic_to_goal)[:n],
                collisions=np.asarray(final.collisions)[:n],
            )
        )
    return {k: np.concatenate([o[k] for o in outs]) for k in outs[0]}
