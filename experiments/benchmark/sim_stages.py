"""The simulator's stages: env steps/s of the batched env, and rays/s of the JAX casters against
MuJoCo's C `mj_multiRay` on the same scenes, poses and rays, with the casters' roofline."""

from __future__ import annotations

import os

import jax
import numpy as np

from experiments.benchmark.harness import BenchConfig, batches, oom_row, sweep
from phinav_jax.sim import bench
from phinav_jax.sim.env import EnvConfig, NavEnv


# ENV STEPS/S


def bench_env(cfg: BenchConfig, pool: bench.EpisodePool) -> list[dict]:
    """Env steps/s with rendering (the configured views and caster) and without, per batch."""
    radius = pool.houses[0].agent_radius
    variants = [("env", True), ("env (no render)", False)]
    rows = []
    for stage, render in variants:
        env = NavEnv(pool.budget, EnvConfig(camera=cfg.camera, views=cfg.views, render=render,
                                            caster=cfg.caster), agent_radius=radius)
        reset = jax.jit(jax.vmap(env.reset))
        rollout = bench.make_rollout(env)

        def base_of(b):  # called within this iteration of the loop
            return {"stage": stage, "views": cfg.views if render else "-",
                    "caster": cfg.caster if render else "-", "batch": b,
                    "resolution": cfg.resolution if render else "-", "steps": cfg.steps}

        def measure(b):
            eps, _ = pool.episodes(b, cfg.seed)
            states = reset(jax.random.split(jax.random.key(cfg.seed), b), jax.device_put(eps))
            actions = jax.device_put(bench.action_pattern(cfg.steps, b))
            fn, compile_s = bench.compile_timed(rollout, states, actions)
            times = bench.time_runs(fn, (states, actions), cfg.repeats)
            r = bench.rates(b * cfg.steps, times)
            print(f"  {stage:<16} batch {b:>5}: {r['median']:10.1f} env-steps/s "
                  f"(min {r['min']:.1f}, compile {compile_s:.1f} s)", flush=True)
            return {"steps_per_s_median": r["median"], "steps_per_s_min": r["min"],
                    "compile_s": compile_s, "times_s": times}

        rows += sweep(cfg, base_of, measure)
    return rows


# RENDER: JAX CASTERS VS MUJOCO'S C mj_multiRay


def bench_render(cfg: BenchConfig, pool: bench.EpisodePool) -> list[dict]:
    """Rays/s of jit(vmap(env.cast)) (each of `render_casters`) and of `mj_multiRay`, per batch."""
    radius = pool.houses[0].agent_radius
    poser = NavEnv(pool.budget, EnvConfig(camera=cfg.camera, views=cfg.views, render=False),
                   agent_radius=radius)
    casts = {c: jax.vmap(NavEnv(pool.budget, EnvConfig(camera=cfg.camera, views=cfg.views,
                                                       caster=c), agent_radius=radius).cast)
             for c in cfg.render_casters}
    reset = jax.jit(jax.vmap(poser.reset))
    mujoco_c = bench.MujocoCaster(pool.houses, pool.budget, cfg.camera)
    rows = []
    for b in batches(cfg):
        base = {"stage": "render", "views": cfg.views, "batch": b, "resolution": cfg.resolution,
                "rays_per_call": b * poser.config.num_views * cfg.camera.width * cfg.camera.height}
        try:
            batch_rows = _render_batch(cfg, pool, base, reset, casts, mujoco_c)
        except Exception as err:  # XLA raises RESOURCE_EXHAUSTED as a runtime error
            if not bench.is_out_of_memory(err):
                raise
            rows.append(oom_row({**base, "caster": "jax"}, err))
            break
        rows += batch_rows
        for row in batch_rows:
            print(f"  render {row['caster']:<16} batch {b:>5}: "
                  f"{row['rays_per_s_median'] / 1e6:8.2f} Mrays/s", flush=True)
    return rows


def _render_batch(cfg, pool, base, reset, casts, mujoco_c) -> list[dict]:
    """One batch size's rows: each JAX caster, then MuJoCo's C caster on the same rays."""
    b, rays = base["batch"], base["rays_per_call"]
    eps, which = pool.episodes(b, cfg.seed)
    states = reset(jax.random.split(jax.random.key(cfg.seed), b), jax.device_put(eps))
    num_views = 1 if cfg.views == "mono" else 4
    origins, dirs = mujoco_c.prepare(which, np.asarray(states.data.qpos), num_views)
    ref_dist, ref_geom = mujoco_c.cast(which, origins, dirs)
    times = bench.time_runs(lambda: mujoco_c.cast(which, origins, dirs), (), cfg.repeats)
    c_rate = bench.rates(rays, times)
    c_row = {**base, "caster": "mujoco C", "status": "ok", "threads": 1,
             "rays_per_s_median": c_rate["median"], "rays_per_s_min": c_rate["min"],
             "rays_per_s_per_core": c_rate["median"], "compile_s": None, "times_s": times}
    jax_threads = os.cpu_count() if jax.devices()[0].platform == "cpu" else None
    rows = []
    args = (jax.device_put(eps.scene), states.data)
    for name, cast in casts.items():
        fn, compile_s = bench.compile_timed(cast, *args)
        dist, geom = (np.asarray(x) for x in fn(*args))
        same = (geom == ref_geom) & (ref_geom >= 0)
        check = {"geom_agreement": float(np.mean(geom == ref_geom)),
                 "depth_max_abs_diff": float(np.abs(dist - ref_dist)[same].max(initial=0.0))}
        scan_fn, scan_compile_s = bench.compile_timed(bench.make_cast_scan(cast, cfg.steps), *args)
        variants = ((f"jax {name}", fn, 1, compile_s, check),
                    (f"jax {name} (scan)", scan_fn, cfg.steps, scan_compile_s, {}))
        for label, f, casts_per_run, c_s, extra in variants:
            times = bench.time_runs(f, args, cfg.repeats)
            r = bench.rates(rays * casts_per_run, times)
            per_core = r["median"] / jax_threads if jax_threads else None
            rows.append({
                **base, "caster": label, "status": "ok", "threads": jax_threads,
                "casts_per_run": casts_per_run, "rays_per_s_median": r["median"],
                "rays_per_s_min": r["min"], "rays_per_s_per_core": per_core,
                "vs_c": r["median"] / c_rate["median"],
                "vs_c_per_core": per_core / c_rate["median"] if per_core else None,
                **extra, "compile_s": c_s, "times_s": times,
            })
    return rows + [c_row]


def bench_render_roofline(cfg: BenchConfig, pool: bench.EpisodePool) -> list[dict]:
    """The render stage's rows (`bench_render`), the `house` and `fast` casters' with their
    roofline (`sim.roofline`): geoms tested, FLOPs and compulsory bytes per ray (means over the
    batch's scenes), achieved GFLOP/s and GB/s and their fractions of the device's peaks."""
    from phinav_jax.sim import roofline

    rows = bench_render(cfg, pool)
    dev = jax.devices()[0]
    peaks = roofline.device_peaks(dev.device_kind, dev.platform)
    counts = pool.budget.counts()
    rays_per_view = cfg.camera.width * cfg.camera.height
    for row in rows:
        parts = row["caster"].split()
        if row["status"] != "ok" or parts[0] != "jax" or parts[1] not in ("house", "fast"):
            continue
        which = np.arange(row["batch"]) % len(pool.houses)  # `EpisodePool.episodes`' houses
        tested = np.stack([roofline.geoms_tested(np.asarray(pool.scenes[i].geom_semantic),
                                                 counts, parts[1]) for i in which])
        flops = float(np.mean([roofline.flops_per_ray(t, counts, parts[1], cfg.camera.height)
                               for t in tested]))
        nbytes = roofline.bytes_per_ray(pool.budget.total, rays_per_view)
        row.update(geoms_tested_per_ray=float(tested.sum(1).mean()),
                   geoms_tested_by_type=tested.mean(0).tolist(), flops_per_ray=flops,
                   bytes_per_ray=nbytes, peak_flops=peaks["flops"], peak_bytes=peaks["bytes"],
                   peak_source=peaks["source"],
                   **roofline.roofline(row["rays_per_s_median"], flops, nbytes, peaks))
    return rows

