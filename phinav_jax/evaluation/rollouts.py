"""Batched evaluation rollouts of a policy over a whole split, and VLN-CE metrics over the result.

A policy is a pure function `policy(state, key) -> action` (per episode; vmapped here). The
rollout is one jitted `lax.scan` over `max_steps`, vmapped over a batch of episodes; batches are
padded so the program compiles once per batch size.

A learned policy's greedy evaluation is one program for every split of a dataset:
`training.run.greedy_program` hands out the same jitted function for the same env, policy,
mesh and seed count, and `greedy_runs(..., token_bucket=TOKEN_BUCKET)` pads the instructions to
a multiple of that many tokens (trailing PAD, which CMA's encoder skips), so splits whose
longest instructions differ share it. The seeds of a vmapped run are evaluated together
(`evaluate_seeds`), one program per chunk of episodes.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from phinav_jax.data.dataset import SplitData
from phinav_jax.evaluation import metrics
from phinav_jax.sim.batch import padded_chunks
from phinav_jax.sim.env import FORWARD, STOP, EnvConfig, NavEnv, State

Policy = Callable[[State, jax.Array], jax.Array]


def expert_policy(env: NavEnv) -> Policy:
    return lambda state, key: env.expert_action(state)


def random_policy(probs) -> Policy:
    """Samples each action from fixed probabilities (VLN-CE's random baseline uses the train
    split's action distribution)."""
    logits = jnp.log(jnp.asarray(probs, jnp.float32))
    return lambda state, key: jax.random.categorical(key, logits).astype(jnp.int32)


def forward_only_policy(num_forward: int) -> Policy:
    """FORWARD `num_forward` times, then STOP (VLN-CE's hand-crafted baseline)."""
    return lambda state, key: jnp.where(state.step < num_forward, FORWARD, STOP).astype(jnp.int32)


def train_action_stats(split: SplitData) -> tuple[np.ndarray, int]:
    """The action distribution and the mean number of FORWARD steps of a split's ground truth."""
    counts = np.zeros(4)
    fwd = []
    for g in split.gt.values():
        counts += np.bincount(np.asarray(g["actions"], np.int64), minlength=4)[:4]
        fwd.append(g["forward_steps"])
    return counts / counts.sum(), int(round(float(np.mean(fwd))))


def reference_policies(train: SplitData, split: SplitData) -> tuple[NavEnv, dict[str, Policy]]:
    """The env of `split` (no rendering) and VLN-CE's reference policies on it: the expert, random
    (actions drawn with `train`'s action frequencies) and forward-only (`train`'s mean number of
    forward steps, then STOP)."""
    m = split.manifest
    env = NavEnv(m.budget, EnvConfig(render=False, grid_resolution=m.grid_resolution),
                 agent_radius=m.agent_radius)
    probs, n_fwd = train_action_stats(train)
    return env, {"expert": expert_policy(env), "random": random_policy(probs),
                 "forward-only": forward_only_policy(n_fwd)}


def _make_runner(env: NavEnv, policy: Policy):
    def run_one(key, ep):
        state = env.reset(key, ep)

        def body(st, k):
            return env.step(st, policy(st, k)), None

        keys = jax.random.split(key, env.config.max_steps)
        final, _ = jax.lax.scan(body, state, keys)
        return dict(path=final.path, path_len=final.path_len, stop_called=final.stop_called,
                    geodesic_to_goal=final.geodesic_to_goal, collisions=final.collisions)

    return jax.jit(jax.vmap(run_one))


def run_split(env: NavEnv, split: SplitData, policy: Policy, batch_size: int = 64,
              seed: int = 0, runner=None) -> dict[str, np.ndarray]:
    """Runs `policy` from every start of `split`; returns per-episode numpy arrays."""
    runner = runner or _make_runner(env, policy)
    outs = []
    for idx, pad in padded_chunks(len(split), batch_size):
        keys = jax.random.split(jax.random.fold_in(jax.random.key(seed), int(idx[0])),
                                batch_size)
        res = runner(keys, split.episode_batch(pad))
        outs.append({k: np.asarray(v)[: len(idx)] for k, v in res.items()})
    return {k: np.concatenate([o[k] for o in outs]) for k in outs[0]}


def split_metrics(split: SplitData, run: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """VLN-CE metrics of a `run_split` result, per episode."""
    m = metrics.episode_metrics(
        positions=jnp.asarray(run["path"]),
        path_len=jnp.asarray(run["path_len"]),
        geodesic_to_goal=jnp.asarray(run["geodesic_to_goal"]),
        start_geodesic=jnp.asarray(run["geodesic_to_goal"][:, 0]),
        stop_called=jnp.asarray(run["stop_called"]),
        reference=jnp.asarray(split.reference),
        reference_len=jnp.asarray(split.reference_len),
    )
    return {k: np.asarray(v) for k, v in m.items()}


def evaluate(env: NavEnv, split: SplitData, policy: Policy, batch_size: int = 64, seed: int = 0,
             runner=None) -> tuple[dict[str, float], dict[str, np.ndarray], dict[str, np.ndarray]]:
    """(aggregate metrics, per-episode metrics, raw rollout) of `policy` on `split`."""
    run = run_split(env, split, policy, batch_size, seed, runner)
    per = split_metrics(split, run)
    return metrics.aggregate(per), per, run




TOKEN_BUCKET = 32  # evaluation instructions are padded to a multiple of this many tokens


def bucket_tokens(tokens: np.ndarray, bucket: int = TOKEN_BUCKET) -> np.ndarray:
    """`tokens` [B, L] with trailing PAD (0) up to the next multiple of `bucket` tokens.

    Args:
      tokens: [B, L] int32, real tokens first.
      bucket: the multiple.

    Returns:
      [B, ceil(L / bucket) * bucket] int32, the same instructions.
    """
    width = -(-tokens.shape[1] // bucket) * bucket
    return np.pad(tokens, ((0, 0), (0, width - tokens.shape[1])))


def greedy_runs(split: SplitData, eval_fn, params, batch_size: int = 32, seed: int = 0,
                token_bucket: int | None = None, num_seeds: int | None = None) -> list[dict]:
    """The raw greedy rollouts of a learned policy on every episode of `split`, one dict of
    per-episode numpy arrays per seed.

    Args:
      split: the episodes, in chunks of `batch_size` (the last one padded).
      eval_fn: `training.rollout.make_greedy_eval`'s (params, episodes, tokens, key) -> final
        State; with `num_seeds`, the same vmapped over the leading seed axis of `params` only.
      params: one policy's, or with `num_seeds` K policies' stacked [K, ...].
      seed: the evaluation key (chunk c's is fold_in(key(seed), its first episode), the same
        for every seed).
      token_bucket: instructions padded to a multiple of that many tokens (for a policy that
        skips trailing PAD, as CMA does; see the module docstring).
      num_seeds: K when `eval_fn` evaluates K policies at once, None for one.
    """
    outs = []
    tokens = split.instruction_tokens  # [N, L] i32
    if token_bucket:
        tokens = bucket_tokens(tokens, token_bucket)  # [N, L'] i32
    for idx, pad in padded_chunks(len(split), batch_size):
        final = eval_fn(params, split.episode_batch(pad), tokens[pad],
                        jax.random.fold_in(jax.random.key(seed), int(idx[0])))
        res = dict(path=final.path, path_len=final.path_len, stop_called=final.stop_called,
                   geodesic_to_goal=final.geodesic_to_goal, collisions=final.collisions)
        if "forced_stop" in final.info:  # the ETP agent's STOP at its decision limit
            res["forced_stop"] = final.info["forced_stop"]
        res = {k: np.asarray(v) for k, v in res.items()}  # [K, b, ...] or [b, ...]
        outs.append({k: v[:, : len(idx)] if num_seeds else v[None, : len(idx)]
                     for k, v in res.items()})
    return [{k: np.concatenate([o[k][s] for o in outs]) for k in outs[0]}
            for s in range(num_seeds or 1)]


def evaluate_policy(env: NavEnv, split: SplitData, eval_fn, params, batch_size: int = 32,
                    seed: int = 0, token_bucket: int | None = None):
    """Greedy evaluation of a learned policy (`training.rollout.make_greedy_eval`) on a split:
    (aggregate metrics, per-episode metrics, raw rollout); see `greedy_runs`."""
    run, = greedy_runs(split, eval_fn, params, batch_size, seed, token_bucket)
    per = split_metrics(split, run)
    return metrics.aggregate(per), per, run


def evaluate_seeds(split: SplitData, eval_fn, params, num_seeds: int, batch_size: int = 32,
                   seed: int = 0, token_bucket: int | None = None) -> list[tuple]:
    """`evaluate_policy` of K policies `params` [K, ...] in one program per chunk (`eval_fn`
    vmapped over the seed axis of the parameters, `greedy_runs`): per seed (aggregate,
    per-episode metrics, raw rollout)."""
    out = []
    for run in greedy_runs(split, eval_fn, params, batch_size, seed, token_bucket, num_seeds):
        per = split_metrics(split, run)
        out.append((metrics.aggregate(per), per, run))
    return out


def episode_records(split: SplitData, run: dict, per: dict) -> list[dict]:
    """Per-episode records for `eval_<split>.json`."""
    out = []
    for i, ep in enumerate(split.episodes):
        n = int(run["path_len"][i])
        out.append({
            "episode_id": ep["episode_id"],
            "positions": np.round(run["path"][i, :n], 4).tolist(),
            "stop_called": bool(run["stop_called"][i]),
            "final_geodesic_distance": float(run["geodesic_to_goal"][i, n - 1]),
            "start_geodesic_distance": float(run["geodesic_to_goal"][i, 0]),
            **({"forced_stop": bool(run["forced_stop"][i])} if "forced_stop" in run else {}),
            **{k: float(v[i]) for k, v in per.items()},
        })
    return out
