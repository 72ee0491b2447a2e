"""Batched expert rollouts: the oracle (`NavEnv.expert_action`) driven to STOP in one jitted scan.

Used by the dataset builder for the ground-truth `actions`/`locations` and by tests and baselines.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from phinav_jax.sim.env import Episode, NavEnv, State


@functools.partial(jax.jit, static_argnums=(0,))
def _expert_scan(env: NavEnv, keys: jax.Array, episodes: Episode):
    def run_one(key, ep):
        state = env.reset(key, ep)

        def body(st: State, _):
            a = env.expert_action(st)
            a = jnp.where(st.done, -1, a)  # padding after the end
            nxt = env.step(st, jnp.maximum(a, 0))
            return nxt, (a, st.data.qpos[2])

        final, (actions, yaws) = jax.lax.scan(body, state, None, length=env.config.max_steps)
        return final, actions, yaws

    return jax.vmap(run_one)(keys, episodes)


def expert_rollout(env: NavEnv, episodes: Episode, chunk: int = 256) -> dict[str, np.ndarray]:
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
        if n < chunk and b > chunk:  # pad the last chunk so the program compiles once
            part = jax.tree.map(lambda x: np.concatenate([x, np.repeat(x[:1], chunk - n, 0)]), part)
        keys = jax.random.split(jax.random.key(0), part.start_yaw.shape[0])
        final, actions, yaws = _expert_scan(env, keys, part)
        yaw_last = final.data.qpos[:, 2:3]
        outs.append(
            dict(
                actions=np.asarray(actions)[:n],
                positions=np.asarray(final.path)[:n],
                yaws=np.concatenate([np.asarray(yaws), np.asarray(yaw_last)], 1)[:n],
                path_len=np.asarray(final.path_len)[:n],
                stop_called=np.asarray(final.stop_called)[:n],
                geodesic_to_goal=np.asarray(final.geodesic_to_goal)[:n],
                collisions=np.asarray(final.collisions)[:n],
            )
        )
    return {k: np.concatenate([o[k] for o in outs]) for k in outs[0]}
