"""The CMA policy in the loop: steps/s of the Stage 1 rollout, updates/s of the training update
(over one or more devices), and TPS / APS of DAgger's collection (paper Appendix C)."""

from __future__ import annotations

import dataclasses
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import jax
import numpy as np

from experiments.benchmark.harness import BenchConfig, batches, sweep
from phinav_jax.sim import bench
from phinav_jax.sim.env import EnvConfig, NavEnv


# ROLLOUT AND TRAIN: THE CMA POLICY IN THE LOOP


def _policy_kit(cfg: BenchConfig, pool: bench.EpisodePool):
    from experiments.configs.common import POLICY
    from phinav_jax.policy import cma
    from phinav_jax.training.trainer import cma_policy

    if cfg.policy not in POLICY:
        raise ValueError(f"unknown policy size {cfg.policy!r}; expected one of {sorted(POLICY)}")
    pc = cma.CMAConfig(vocab_size=256, **POLICY[cfg.policy])
    env = NavEnv(pool.budget, EnvConfig(camera=cfg.camera, views=cfg.views, caster=cfg.caster,
                                        semantic=False), agent_radius=pool.houses[0].agent_radius)
    params = cma.init(pc, jax.random.key(cfg.seed), (cfg.camera.height, cfg.camera.width))
    return env, cma_policy(pc), params, cma.num_params(params)


def _tokens(b: int, seed: int) -> np.ndarray:
    """[b, 80] i32 instruction ids, 30-80 words each (R2R's lengths), zero-padded."""
    rng = np.random.default_rng(seed)
    tok = rng.integers(4, 256, size=(b, 80)).astype(np.int32)
    tok[np.arange(80)[None] >= rng.integers(30, 80, size=(b, 1))] = 0
    return tok


def _over_devices(cfg: BenchConfig, stage: Callable) -> list[dict]:
    """`stage(cfg, n, put_batch, put_rep)`'s rows for each device count n of `cfg.devices` (the
    batch axis sharded over a mesh of n devices; batch sizes n does not divide are left out),
    each with a `scaling` = rate_n / (n * rate_1) against the 1-device row of the same batch."""
    from phinav_jax.training import sharding

    rows = []
    for n in cfg.devices:
        mesh = sharding.make_mesh(sharding.MeshConfig(devices=n))
        if mesh is None:
            put_batch = put_rep = jax.device_put
        else:
            put_batch = lambda t, m=mesh: sharding.put(t, sharding.batch_sharding(m, 0))  # noqa
            put_rep = lambda t, m=mesh: sharding.put(t, sharding.replicated(m))  # noqa: E731
        sizes = tuple(b for b in cfg.batch_sizes if b % n == 0)
        if len(sizes) < len(cfg.batch_sizes):
            print(f"  {n} devices: batch sizes {sorted(set(cfg.batch_sizes) - set(sizes))} "
                  "left out (not multiples of the device count)")
        rows += [{**r, "devices": n} for r in stage(dataclasses.replace(cfg, batch_sizes=sizes),
                                                    mesh, put_batch, put_rep)]
    one = {r["batch"]: r["rate_median"] for r in rows
           if r["devices"] == 1 and r["status"] == "ok"}
    for r in rows:
        if r["status"] == "ok" and r["batch"] in one:
            r["scaling"] = r["rate_median"] / (r["devices"] * one[r["batch"]])
    return rows


def bench_rollout(cfg: BenchConfig, pool: bench.EpisodePool) -> list[dict]:
    """Steps/s of the jitted Stage 1 rollout (`training.rollout.make_rollout`, beta = 0.5): the
    CMA policy, the expert, the env and the camera in one `lax.scan` of `cfg.steps` steps; the
    batch split over each of `cfg.devices` devices."""
    return _over_devices(cfg, lambda c, mesh, put_batch, put_rep: _bench_rollout(
        c, pool, mesh, put_batch, put_rep))


def _bench_rollout(cfg, pool, mesh, put_batch, put_rep) -> list[dict]:
    from phinav_jax.training.rollout import make_rollout

    env, policy, params, n_params = _policy_kit(cfg, pool)
    rollout = make_rollout(env, policy, cfg.steps, mesh=mesh)
    params = put_rep(params)

    def measure(b: int) -> dict:
        eps, _ = pool.episodes(b, cfg.seed)
        args = (params, put_batch(eps), put_batch(_tokens(b, cfg.seed)),
                np.float32(0.5), put_rep(jax.random.key(cfg.seed)))
        fn, compile_s = bench.compile_timed(rollout, *args)
        times = bench.time_runs(fn, args, cfg.repeats)
        r = bench.rates(b * cfg.steps, times)
        print(f"  rollout batch {b:>5}: {r['median']:10.1f} steps/s (compile {compile_s:.1f} s)",
              flush=True)
        return {"rate_median": r["median"], "rate_min": r["min"], "samples_per_s": r["median"],
                "unit": "steps/s", "compile_s": compile_s, "times_s": times}

    return sweep(cfg, lambda b: {"stage": "rollout", "views": cfg.views,
                                  "policy": f"{cfg.policy} ({n_params:,})", "batch": b,
                                  "resolution": cfg.resolution, "steps": cfg.steps}, measure)


def bench_train(cfg: BenchConfig, pool: bench.EpisodePool) -> list[dict]:
    """Updates/s of the jitted training update (`training.update.make_update`) on batches of
    `batch` episodes x `train_steps` time steps: re-rendering every pose, the teacher-forced
    replay, the loss of Eq. 1 (Eq. 7 with lambda = 0), its gradient and Adam; the batch split
    over each of `cfg.devices` devices (the gradients reduced by the compiler)."""
    return _over_devices(cfg, lambda c, mesh, put_batch, put_rep: _bench_train(
        c, pool, mesh, put_batch, put_rep))


def _bench_train(cfg, pool, mesh, put_batch, put_rep) -> list[dict]:
    import optax

    from phinav_jax.training.rollout import make_rollout
    from phinav_jax.training.update import Batch, init_train_state, make_update

    env, policy, params, n_params = _policy_kit(cfg, pool)
    collect = make_rollout(env, policy, cfg.train_steps, mesh=mesh)
    optimizer = optax.adam(2.5e-4)
    if cfg.replay not in ("batched", "scan"):
        raise ValueError(f"--replay={cfg.replay!r}: expected 'batched' or 'scan'")
    replayed = policy if cfg.replay == "batched" else dataclasses.replace(
        policy, observe=None, think=None)
    update = make_update(env, replayed, optimizer, mesh=mesh)

    def measure(b: int) -> dict:
        eps, _ = pool.episodes(b, cfg.seed)
        eps, tokens = put_batch(eps), put_batch(_tokens(b, cfg.seed))
        traj, _ = collect(put_rep(params), eps, tokens, np.float32(0.5),
                          put_rep(jax.random.key(cfg.seed)))
        batch = put_batch(Batch(
            episodes=eps, tokens=tokens, pose=traj.pose, action=traj.action,
            expert_action=traj.expert_action, mask=np.ones(traj.mask.shape, bool),
            progress=traj.progress, lam=np.ones(b, np.float32), kind=np.zeros(b, np.int8)))
        state = put_rep(init_train_state(jax.tree.map(jax.numpy.array, params), optimizer))
        t0 = time.perf_counter()
        fn = update.lower(state, batch).compile()
        compile_s = time.perf_counter() - t0
        state, _ = jax.block_until_ready(fn(state, batch))  # warm-up
        times = []
        for _ in range(cfg.repeats):  # the update donates its state: feed it back
            t0 = time.perf_counter()
            state, m = jax.block_until_ready(fn(state, batch))
            times.append(time.perf_counter() - t0)
        r = bench.rates(1, times)
        print(f"  train batch {b:>5} x {cfg.train_steps}: {r['median']:8.3f} updates/s, "
              f"{r['median'] * b * cfg.train_steps:10.1f} samples/s (compile {compile_s:.1f} s)",
              flush=True)
        return {"rate_median": r["median"], "rate_min": r["min"],
                "samples_per_s": r["median"] * b * cfg.train_steps, "unit": "updates/s",
                "compile_s": compile_s, "times_s": times, "final_loss": float(m["loss"])}

    return sweep(cfg, lambda b: {"stage": "train", "views": cfg.views,
                                  "policy": f"{cfg.policy} ({n_params:,})", "batch": b,
                                  "resolution": cfg.resolution, "steps": cfg.train_steps},
                  measure)


def bench_pairs(cfg: BenchConfig, pool: bench.EpisodePool) -> list[dict]:
    """TPS and APS (paper Appendix C): trajectory-instruction and action-instruction pairs made
    per second by DAgger's collection within a time budget, for the baseline (one pair per
    rollout: the expert's instruction) and with Phi-Nav for each of `cfg.speakers` (plus the
    hindsight pair: that speaker's I_H scored by TIAW with navclip, or a fixed lambda where no
    navclip is trained; a pair whose lambda is 0 is not counted). The `small`-size CMA and
    config (`tiny` with `policy="tiny"`, for tests); beta = 0.5; `batch` episodes per chunk. Both
    methods put their pairs into the DAgger buffer, so the host work per chunk is the trainer's
    own (`Trainer.collect`)."""
    del pool
    from experiments.configs.cma_dagger import get_config
    from phinav_jax.data.dataset import load_split
    from phinav_jax.training import run as run_lib

    train = load_split(cfg.data_dir, "train")
    rows = []
    have_clip = (Path(cfg.navclip_dir) / "navclip.msgpack").exists()
    for speaker in (None, *cfg.speakers):
        if speaker == "lvlm" and not cfg.lvlm_model:
            print("  pairs phinav/lvlm: skipped (no --lvlm_model)", flush=True)
            continue
        method = "baseline" if speaker is None else f"phinav/{speaker}"
        config = get_config("tiny" if cfg.policy == "tiny" else "small").to_dict()
        config["data_dir"] = cfg.data_dir
        config["env"].update(width=cfg.camera.width, height=cfg.camera.height)
        config["phinav"].update(enabled=speaker is not None, speaker=speaker or "narrator",
                                navclip_dir=cfg.navclip_dir, speaker_dir=cfg.speaker_dir,
                                lvlm_model=cfg.lvlm_model or "unused",
                                speaker_workers=cfg.speaker_workers,
                                landmark_workers=cfg.landmark_workers,
                                speaker_batch=cfg.speaker_batch,
                                **({} if have_clip else {"scorer": "none",
                                                         "lambda_mode": "fixed"}))
        for b in batches(cfg):
            config["trainer"].update(collect_batch=b, update_size=b, progress_bar=False)
            pc, env_cfg, tc = run_lib._configs(config, len(train.vocab))
            with tempfile.TemporaryDirectory() as tmp:
                trainer = run_lib.Trainer(tc, pc, env_cfg, train, tmp, log=lambda s: None)
                state, buffers, _ = trainer.initial()
                n_traj = n_pairs = n_action_pairs = rounds = 0
                t0 = compile_until = time.perf_counter()
                while True:
                    idx = np.random.default_rng([cfg.seed, rounds]).choice(len(train), (1, b))
                    totals: dict = {}
                    steps = trainer.collect(state.params, idx, 0.5, (rounds,), buffers,
                                            totals)["collected_steps"]
                    if rounds == 0:  # the first round compiles: not counted
                        compile_until = time.perf_counter()
                        rounds += 1
                        continue
                    ok = totals.get("hindsight_kept", 0)  # 0 for the baseline
                    n_traj += b
                    n_pairs += b + ok
                    # Every step pairs with the expert instruction, and with I_H where one was
                    # written (its share of the steps, taken as the share of rollouts).
                    n_action_pairs += steps + steps * ok // b
                    rounds += 1
                    if time.perf_counter() - compile_until >= cfg.budget_s:
                        break
                seconds = time.perf_counter() - compile_until
                trainer.files.close()
            lam = totals.get("lambda_mean") if trainer.stage2 else None
            rows.append({"stage": "pairs", "views": cfg.views, "policy": method, "batch": b,
                         "resolution": cfg.resolution, "steps": tc.rollout_steps,
                         "status": "ok", "rate_median": n_pairs / seconds,
                         "rate_min": n_action_pairs / seconds, "samples_per_s":
                         n_traj / seconds, "unit": "TPS", "compile_s":
                         compile_until - t0, "seconds": seconds, "trajectories": n_traj,
                         "pairs": n_pairs, "action_pairs": n_action_pairs,
                         "scorer": "navclip" if have_clip else "fixed", "last_lambda": lam})
            print(f"  pairs {method:<16} chunk {b:>4}: TPS {n_pairs / seconds:8.2f}, APS "
                  f"{n_action_pairs / seconds:9.1f} ({n_traj} rollouts in {seconds:.0f} s)",
                  flush=True)
    return rows

