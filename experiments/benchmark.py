"""Throughput of the batched env (env steps/s of jit(vmap(step)) inside a jitted `lax.scan`), of
the batched JAX ray caster against MuJoCo's C `mj_multiRay` on the same scenes, poses and rays,
of the Stage 1 training rollout with the CMA policy (steps/s) and of the training update
(re-render + teacher-forced replay + Adam: updates/s and samples/s).

  python -m experiments.benchmark --what=env,render --device=cpu --batch_sizes=1,4,16,64
  python -m experiments.benchmark --what=env --device=gpu --batch_sizes=1,64,512,4096 --views=pano
  python -m experiments.benchmark --what=rollout,train --device=gpu --batch_sizes=5,32,128
  python -m experiments.benchmark --what=rollout,train --device=gpu --batch_sizes=64 --devices=1,8
  python -m experiments.benchmark --what=speaker,tiaw,phinav --device=cpu --preset=tiny \
      --data_dir=data/tiny --batch_sizes=2,8 --width=16 --height=16 --speakers=narrator,learned

The Phi-Nav stages read a built dataset (--data_dir): `speaker`, instructions/s of each speaker
backend on recorded trajectories; `tiaw`, pairs/s of TIAW's scoring (spaCy, navclip, the jnp
`tiaw`); `phinav`, env-steps/s of whole DAgger iterations with the real Trainer, against issue 5's
GPU targets. The render stage adds the `house` and `fast` casters' roofline (`sim.roofline`).

Results replace this device's section in the Markdown file --out and its key in the JSON file
--json: by default out/benchmarks.md and out/benchmarks.json (git-ignored, under the current
directory); the tracked docs/benchmarks.md and docs/benchmarks.json change only when named, e.g.
--out=docs/benchmarks.md --json=docs/benchmarks.json. An existing --out that is not a benchmark
file (no "# Benchmarks" title) or --json that is not a JSON object is refused before anything
runs; either may be '-' for stdout only.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import os
import shlex
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import jax
import numpy as np
from absl import app, flags

from phinav_jax import provenance
from phinav_jax.data.presets import PRESETS, get_preset
from phinav_jax.data.r2r_format import DatasetError, atomic_write_bytes, write_report
from phinav_jax.scenes.mjcf import CameraConfig
from phinav_jax.sim import bench
from phinav_jax.sim.env import EnvConfig, NavEnv

STAGES = ("env", "render", "rollout", "train", "pairs", "speaker", "tiaw", "phinav", "job")
ENV_COLUMNS = ("stage", "views", "caster", "batch", "resolution", "env-steps/s (median)", "min",
               "compile s", "device", "commit")
RENDER_COLUMNS = ("stage", "views", "caster", "batch", "resolution", "Mrays/s (median)", "min",
                  "Mrays/s/core", "vs C", "vs C per core", "geom ids = C", "compile s", "device",
                  "commit")
POLICY_COLUMNS = ("stage", "views", "policy", "batch", "resolution", "steps", "rate (median)",
                  "min", "samples/s", "compile s", "devices", "scaling", "device", "commit")
PAIRS_COLUMNS = ("stage", "views", "method", "chunk", "resolution", "rollout steps", "TPS",
                 "APS", "rollouts/s", "compile s", "device", "commit")
MD_TITLE = ("# Benchmarks\n\nWritten by `python -m experiments.benchmark` (see its docstring); "
            "a run replaces only the section of its own device and stage.\n")
SECTION_MARK = "<!-- benchmark:"

@dataclasses.dataclass(frozen=True)
class BenchConfig:
    what: tuple[str, ...] = ("env",)
    device: str = "cpu"
    preset: str = "r2r"
    houses: int = 8
    batch_sizes: tuple[int, ...] = (1, 8, 64)
    max_batch: int = 1 << 16
    repeats: int = 5
    steps: int = 20
    views: str = "mono"
    caster: str = "house"
    render_casters: tuple[str, ...] = ("house", "fast", "mjx")  # JAX casters of the render stage
    camera: CameraConfig = CameraConfig()
    policy: str = "full"  # CMA size of the rollout/train stages (experiments/configs/common.py)
    data_dir: str = "data/small"  # the pairs stage: a built dataset (instructions, examples)
    budget_s: float = 600.0  # the pairs stage: seconds of collection per method (paper: 600)
    navclip_dir: str = "runs/navclip"  # the pairs stage's scorer (fixed lambda if absent)
    speakers: tuple[str, ...] = ("narrator", "learned")  # the pairs stage's Phi-Nav backends
    speaker_dir: str = "runs/speaker"  # the learned speaker (experiments/train_speaker.py)
    lvlm_model: str = ""  # the lvlm speaker's checkpoint (a local directory or hub id)
    speaker_workers: int = 0  # the narrator's processes (phinav.speaker_workers)
    landmark_workers: int = 0  # spaCy's processes (phinav.landmark_workers)
    speaker_batch: int = 32  # the learned speaker's requests per generation (phinav.speaker_batch)
    updates: int = 8  # the phinav stage: updates per DAgger iteration
    iterations: int = 2  # the phinav stage: timed DAgger iterations (after a compiling one)
    rollout_steps: int = 0  # the phinav stage: longest rollout (0: the preset config's)
    train_steps: int = 64  # T of a training batch (time steps per episode) in the train stage
    devices: tuple[int, ...] = (1,)  # rollout/train: device counts of the batch mesh (sharding.py)
    seed: int = 0
    out: str = "out/benchmarks.md"  # "-": printed only (the tables are printed anyway)
    json: str = "out/benchmarks.json"  # "-": the JSON on stdout
    command: str = ""
    # the job stage: experiments.train's config and extra flags (--config.* overrides)
    job_config: str = "experiments/configs/cma_dagger.py:tiny"
    job_args: tuple[str, ...] = ()
    # train stage: "batched" applies CMA's CNNs to all B x T frames before the recurrent scan
    # (training/update.py's replay); "scan" runs them inside it, step by step (the old replay)
    replay: str = "batched"

    @property
    def resolution(self) -> str:
        return f"{self.camera.width}x{self.camera.height}"


def select_device(device: str) -> None:
    """Forces the CPU backend for `cpu`; for `gpu`, fails unless JAX's default backend is a GPU."""
    if device == "cpu":
        os.environ["JAX_PLATFORMS"] = "cpu"
        jax.config.update("jax_platforms", "cpu")  # no effect once a backend is up: checked below
    platform = jax.devices()[0].platform
    want = "cpu" if device == "cpu" else "gpu"
    if platform != want:
        raise RuntimeError(f"--device={device} asked for a {want} backend but JAX runs on "
                           f"{platform} ({jax.devices()}); install jax[cuda] or pick --device=cpu")


def run_metadata(cfg: BenchConfig, pool: bench.EpisodePool) -> dict:
    """What produced the numbers: device, versions, commit, date, command and workload."""
    dev = jax.devices()[0]
    return {
        "device": dev.device_kind, "platform": dev.platform, "num_devices": jax.device_count(),
        **provenance.host(), "jax_version": jax.__version__,
        "commit": provenance.commit(dirty=True),
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "command": cfg.command, "preset": cfg.preset,
        "houses": len(pool.houses), "budget": dataclasses.asdict(pool.budget),
        "geoms": pool.budget.total, "grid_shape": list(pool.grid_shape), "steps": cfg.steps,
        "repeats": cfg.repeats, "resolution": cfg.resolution, "views": cfg.views,
    }


def _batches(cfg: BenchConfig) -> list[int]:
    return [b for b in sorted(cfg.batch_sizes) if b <= cfg.max_batch]


def _oom_row(base: dict, err: BaseException) -> dict:
    print(f"  batch {base['batch']}: out of memory, stopping this stage ({type(err).__name__})")
    return {**base, "status": "OOM", "error": str(err).splitlines()[0][:300]}


def _sweep(cfg: BenchConfig, base_of: Callable[[int], dict],
           measure: Callable[[int], dict]) -> list[dict]:
    """One row per batch size b: `base_of(b)` with `measure(b)`'s fields and status ok; the first
    out-of-memory error ends the sweep with an OOM row (larger batches would fail too)."""
    rows = []
    for b in _batches(cfg):
        base = base_of(b)
        try:
            rows.append({**base, "status": "ok", **measure(b)})
        except Exception as err:  # XLA raises RESOURCE_EXHAUSTED as a runtime error
            if not bench.is_out_of_memory(err):
                raise
            rows.append(_oom_row(base, err))
            break
    return rows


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

        rows += _sweep(cfg, base_of, measure)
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
    for b in _batches(cfg):
        base = {"stage": "render", "views": cfg.views, "batch": b, "resolution": cfg.resolution,
                "rays_per_call": b * poser.config.num_views * cfg.camera.width * cfg.camera.height}
        try:
            batch_rows = _render_batch(cfg, pool, base, reset, casts, mujoco_c)
        except Exception as err:  # XLA raises RESOURCE_EXHAUSTED as a runtime error
            if not bench.is_out_of_memory(err):
                raise
            rows.append(_oom_row({**base, "caster": "jax"}, err))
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

    return _sweep(cfg, lambda b: {"stage": "rollout", "views": cfg.views,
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
            progress=traj.progress, weight=np.ones(b, np.float32), kind=np.zeros(b, np.int8)))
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

    return _sweep(cfg, lambda b: {"stage": "train", "views": cfg.views,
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
    own (`Trainer.add_chunk`)."""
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
        for b in _batches(cfg):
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
                    traj = trainer.collect(state.params, idx, 0.5, trainer._keys(rounds),
                                           trainer.add_chunk(buffers, idx, totals, rounds))
                    if rounds == 0:  # the first round compiles: not counted
                        compile_until = time.perf_counter()
                        rounds += 1
                        continue
                    steps = int(traj.mask.sum())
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
                trainer.ckpt.close()
            lam = totals.get("lambda_mean") if trainer.hindsight else None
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


# SPEAKER, TIAW, PHINAV: THE PHI-NAV STAGES ON A BUILT DATASET (cfg.data_dir)

SPEAKER_COLUMNS = ("stage", "views", "speaker", "batch", "resolution", "instr/s generate (median)",
                   "min", "render+context s", "generate s", "instr/s end to end", "failures",
                   "compile s", "device", "commit")
TIAW_COLUMNS = ("stage", "views", "scorer", "batch", "resolution", "frames", "items/s (median)",
                "min", "render s", "spaCy s", "encode s", "tiaw s", "compile s", "device", "commit")
PHINAV_COLUMNS = ("stage", "views", "method", "chunk", "resolution", "rollout steps",
                  "env-steps/s", "updates/s", "TPS", "APS", "steps/episode", "collect %",
                  "host %", "update %", "vs target (GPU)", "compile s", "device", "commit")
ROOFLINE_COLUMNS = ("caster", "batch", "geoms tested/ray", "FLOP/ray", "bytes/ray", "FLOP/byte",
                    "GFLOP/s", "% peak FP32", "GB/s", "% peak BW", "device", "commit")
# Issue 5's GPU targets: CMA-DAgger rollouts plus updates end to end; Phi-Nav with the learned
# speaker, its pairs per second (TPS, APS).
PHINAV_TARGETS = {"baseline": (("env-steps/s", "env_steps_per_s", 30_000),),
                  "phinav/learned": (("APS", "aps", 35_000), ("TPS", "tps", 500))}


def _split(cfg: BenchConfig):
    """The train split of `cfg.data_dir` and an env of its geom budget at the bench's camera."""
    from phinav_jax.data.dataset import load_split

    train = load_split(cfg.data_dir, "train")
    m = train.manifest
    env = NavEnv(m.budget, EnvConfig(camera=cfg.camera, views=cfg.views, caster=cfg.caster,
                                     semantic=False), agent_radius=m.agent_radius)
    return train, env


def recorded_trajectories(train, b: int, max_steps: int, seed: int):
    """`b` recorded trajectories: ground-truth paths of the train split (episodes drawn without
    repeats, cycled past the split's size), cut at `max_steps`, as the rollout records them:
    episode ids [b] and pose [b, T, 3] f32, action [b, T] i32 (STOP at each path's end) and
    mask [b, T] bool, padded with the last pose."""
    import types

    from phinav_jax.data.poses import path_poses
    from phinav_jax.sim.env import STOP

    order = np.random.default_rng(seed).permutation(len(train))
    idx = order[np.arange(b) % len(train)]
    poses = [path_poses(train, int(i))[:max_steps] for i in idx]
    t = max(len(p) for p in poses)
    pose = np.zeros((b, t, 3), np.float32)
    action = np.full((b, t), STOP, np.int32)
    mask = np.zeros((b, t), bool)
    for k, (i, p) in enumerate(zip(idx, poses)):
        gt = train.gt[str(train.episodes[int(i)]["episode_id"])]["actions"]
        n = len(p)
        pose[k, :n], pose[k, n:] = p, p[-1]
        action[k, : n - 1] = np.asarray(gt, np.int32)[: n - 1]
        mask[k, :n] = True
    return idx, types.SimpleNamespace(pose=pose, action=action, mask=mask)


def _speaker_dir(cfg: BenchConfig, train, tmp: str) -> tuple[str, bool]:
    """(`cfg.speaker_dir`, True) if it holds a trained speaker, else (a folder in `tmp` holding a
    freshly initialised one of the preset's size at the bench's camera, False)."""
    from phinav_jax.speakers import learned

    if (Path(cfg.speaker_dir) / learned.PARAMS_FILE).exists():
        return cfg.speaker_dir, True
    size = cfg.preset if cfg.preset in ("tiny", "r2r") else "small"
    config = learned.SpeakerConfig.preset(size, len(train.vocab), views=cfg.views,
                                          image_shape=(cfg.camera.height, cfg.camera.width))
    out = str(Path(tmp) / "untrained_speaker")
    learned.save(out, learned.init(config, jax.random.key(cfg.seed)), config, train.vocab)
    return out, False


def _hindsight_stage(cfg: BenchConfig, train, env, speaker: str, speaker_dir: str,
                     score: bool = False):
    """The trainer's Stage 2 (`training.hindsight.HindsightStage`) with one speaker; TIAW with
    `cfg.navclip_dir` where `score` (else the fixed lambda 1)."""
    from phinav_jax.training.hindsight import HindsightStage, PhiNavConfig

    pc = PhiNavConfig(enabled=True, speaker=speaker, speaker_dir=speaker_dir,
                      navclip_dir=cfg.navclip_dir, lvlm_model=cfg.lvlm_model or "unused",
                      speaker_workers=cfg.speaker_workers,
                      landmark_workers=cfg.landmark_workers,
                      speaker_batch=cfg.speaker_batch,
                      **({} if score else {"scorer": "none", "lambda_mode": "fixed"}))
    return HindsightStage(pc, train, env, train.instruction_tokens.shape[1], log=lambda s: None)


def bench_speaker(cfg: BenchConfig, pool: bench.EpisodePool) -> list[dict]:
    """Instructions/s of each speaker backend of `cfg.speakers` (in context: each request with
    one expert example) on `batch` recorded trajectories of `cfg.data_dir`'s train split, through
    the trainer's own Stage 2 (`HindsightStage.requests`, `speakers.base.speak`). A backend that
    reads pixels (learned, lvlm) gets both paths' frames re-rendered on the device first: that
    time (with the building of the requests) is reported apart from the generation's."""
    del pool
    from phinav_jax.speakers.base import SpeakStats, speak

    train, env = _split(cfg)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for speaker in cfg.speakers:
            if speaker == "lvlm" and not cfg.lvlm_model:
                print("  speaker lvlm: skipped (no --lvlm_model)", flush=True)
                continue
            label, directory = speaker, cfg.speaker_dir
            if speaker == "learned":
                directory, trained = _speaker_dir(cfg, train, tmp)
                label = "learned" if trained else "learned (untrained)"
            elif speaker == "lvlm":
                label = f"lvlm ({Path(cfg.lvlm_model).name})"
            elif speaker == "narrator" and cfg.speaker_workers > 1:
                label = f"narrator ({cfg.speaker_workers} processes)"
            stage = _hindsight_stage(cfg, train, env, speaker, directory)

            def measure(b: int, stage=stage) -> dict:
                idx, traj = recorded_trajectories(train, b, cfg.train_steps, cfg.seed)
                stats = SpeakStats()

                def once(k: int):
                    rng = np.random.default_rng([cfg.seed, k])
                    t0 = time.perf_counter()
                    frames, steps = stage.speaker_frames(traj, idx)
                    requests = stage.requests(traj, idx, rng, frames, steps)
                    t1 = time.perf_counter()
                    texts = speak(stage.speaker, requests, rng, stats)
                    return t1 - t0, time.perf_counter() - t1, texts

                t0 = time.perf_counter()
                once(cfg.repeats)  # compiles the renderer and the sampling
                compile_s = time.perf_counter() - t0
                stats.requests = stats.failures = 0
                runs = [once(k) for k in range(cfg.repeats)]
                ctx, gen = [r[0] for r in runs], [r[1] for r in runs]
                words = [len(t.split()) for r in runs for t in r[2] if t]
                r = bench.rates(b, gen)
                total = b / float(np.median(np.add(ctx, gen)))
                print(f"  speaker {label:<22} batch {b:>5}: {r['median']:9.1f} instr/s "
                      f"generating, {total:9.1f} end to end (render+context "
                      f"{np.median(ctx):.3f} s, compile {compile_s:.1f} s)", flush=True)
                return {"rate_median": r["median"], "rate_min": r["min"], "unit": "instr/s",
                        "end_to_end_per_s": total, "render_s": float(np.median(ctx)),
                        "generate_s": float(np.median(gen)), "failures": stats.failures,
                        "requests": stats.requests, "words_mean": float(np.mean(words or [0])),
                        "frames": int(traj.pose.shape[1]), "renders": stage.needs_frames,
                        "compile_s": compile_s, "times_s": gen, "render_times_s": ctx}

            rows += _sweep(cfg, lambda b, label=label: {
                "stage": "speaker", "views": cfg.views, "speaker": label, "batch": b,
                "resolution": cfg.resolution}, measure)
    return rows


def _navclip(cfg: BenchConfig, vocab_size: int):
    """(params, config, label): `cfg.navclip_dir`'s navclip, else an untrained one of the
    default architecture (`NavCLIPConfig`'s defaults)."""
    from phinav_jax.scoring import navclip

    if (Path(cfg.navclip_dir) / "navclip.msgpack").exists():
        params, config = navclip.load(cfg.navclip_dir)
        if config.vocab_size != vocab_size:
            raise ValueError(f"{cfg.navclip_dir}: navclip vocab_size {config.vocab_size} != the "
                             f"dataset's {vocab_size} ({cfg.data_dir})")
        return params, config, f"navclip D={config.embed_dim}"
    config = navclip.NavCLIPConfig(vocab_size=vocab_size)
    params = navclip.init(config, jax.random.key(cfg.seed), (cfg.camera.height, cfg.camera.width))
    return params, config, f"navclip (untrained) D={config.embed_dim}"


def make_encoder(navclip_config, chunk: int) -> Callable:
    """`encode(params, rgb [B,T,H,W,3] u8, sentence [B,L], marks [B,M,Lp]) -> (frame_emb
    [B,T,D], sentence_emb [B,D], landmark_emb [B,M,D])`: navclip's f and g, `chunk` trajectories
    at a time."""
    from phinav_jax.scoring import navclip

    def one(p, a):
        rgb, sentence, marks = a
        return (navclip.embed_frames(p, navclip_config, rgb),
                navclip.embed_text(p, navclip_config, sentence),
                navclip.embed_text(p, navclip_config, marks))

    return lambda p, rgb, sentence, marks: jax.lax.map(lambda a: one(p, a),
                                                       (rgb, sentence, marks), batch_size=chunk)


def bench_tiaw(cfg: BenchConfig, pool: bench.EpisodePool) -> list[dict]:
    """Pairs/s of TIAW's scoring stage (Eqs. 2-5) on `batch` recorded trajectories of
    `cfg.data_dir` with their instructions as I_H: spaCy's landmark nouns (parsed afresh each
    run), navclip's embeddings of the frames, sentences and landmarks (`make_encoder`), then the
    vmapped jnp `scoring.tiaw` (`tiaw_lambda`); the frames are re-rendered on the device first
    (reported apart). A second row times the jitted `tiaw_lambda` alone on random embeddings."""
    del pool
    import jax.numpy as jnp

    from phinav_jax.scoring.landmarks import LandmarkExtractor
    from phinav_jax.scoring.tiaw import tiaw_lambda
    from phinav_jax.training.hindsight import _round_up, encode_landmarks, make_path_renderer

    train, env = _split(cfg)
    params, config, label = _navclip(cfg, len(train.vocab))
    extractor = LandmarkExtractor(workers=cfg.landmark_workers)
    renderer = make_path_renderer(env, 16)
    max_landmarks, landmark_tokens = 8, 6  # PhiNavConfig's defaults
    lam_fn = tiaw_lambda("tiaw_landmark")

    def measure(b: int) -> list[dict]:
        idx, traj = recorded_trajectories(train, b, cfg.train_steps, cfg.seed)
        t = _round_up(traj.pose.shape[1])
        pose = np.concatenate([traj.pose, np.repeat(traj.pose[:, -1:], t - traj.pose.shape[1],
                                                    1)], 1)  # [b, T, 3]
        mask = np.zeros((b, t), bool)
        mask[:, : traj.mask.shape[1]] = traj.mask
        texts = [train.episodes[int(i)]["instruction"]["instruction_text"] for i in idx]
        scenes = jax.device_put(jax.tree.map(lambda x: x[train.scene_index[idx]], train.scenes))
        rnd, rnd_c = bench.compile_timed(renderer, scenes, jax.device_put(pose))
        rgb = rnd(scenes, jax.device_put(pose))  # [b, T, H, W, 3] u8, on the device
        render_t = bench.time_runs(rnd, (scenes, jax.device_put(pose)), cfg.repeats)

        def landmarks():
            extractor.clear()  # parse afresh: no run reuses another's parses
            words = extractor.batch(texts, "tiaw_landmark")
            return encode_landmarks(train.vocab, words, max_landmarks, landmark_tokens)

        spacy_t = []
        marks, mark_mask = landmarks()  # warm-up
        for _ in range(cfg.repeats):
            t0 = time.perf_counter()
            marks, mark_mask = landmarks()
            spacy_t.append(time.perf_counter() - t0)
        enc_args = (params, rgb, jax.device_put(train.instruction_tokens[idx]),
                    jax.device_put(marks))
        enc, enc_c = bench.compile_timed(make_encoder(config, min(b, 64)), *enc_args)
        frame_emb, sent, lms = enc(*enc_args)
        encode_t = bench.time_runs(enc, enc_args, cfg.repeats)
        tiaw_args = (frame_emb, jax.device_put(mask), sent, lms, jax.device_put(mark_mask))
        tiaw_c = time.perf_counter()
        jax.block_until_ready(lam_fn(*tiaw_args))
        tiaw_c = time.perf_counter() - tiaw_c
        tiaw_t = bench.time_runs(lam_fn, tiaw_args, cfg.repeats)
        per_run = np.add(np.add(spacy_t, encode_t), tiaw_t)  # the scoring stage, frames given
        r = bench.rates(b, per_run)
        med = lambda x: float(np.median(x))  # noqa: E731
        base = {"stage": "tiaw", "views": cfg.views, "batch": b, "resolution": cfg.resolution,
                "frames": t, "status": "ok", "unit": "pairs/s"}
        spacy_label = ("spaCy" if cfg.landmark_workers <= 1
                       else f"spaCy x{cfg.landmark_workers} processes")
        pipeline = {**base, "scorer": f"{label} + {spacy_label}", "rate_median": r["median"],
                    "rate_min": r["min"], "render_s": med(render_t), "spacy_s": med(spacy_t),
                    "encode_s": med(encode_t), "tiaw_s": med(tiaw_t),
                    "with_render_per_s": b / (med(per_run) + med(render_t)),
                    "landmarks_mean": float(mark_mask.sum(1).mean()),
                    "compile_s": rnd_c + enc_c + tiaw_c, "times_s": per_run.tolist()}
        # The pure jitted tiaw on random unit embeddings of the same shapes.
        keys = jax.random.split(jax.random.key(cfg.seed), 3)
        d = config.embed_dim
        pure_args = (jax.random.normal(keys[0], (b, t, d)), jnp.asarray(mask),
                     jax.random.normal(keys[1], (b, d)),
                     jax.random.normal(keys[2], (b, max_landmarks, d)), jnp.asarray(mark_mask))
        pure_fn, pure_c = bench.compile_timed(lam_fn, *pure_args)
        pure_t = bench.time_runs(pure_fn, pure_args, cfg.repeats)
        p = bench.rates(b, pure_t)
        pure = {**base, "scorer": "jnp tiaw only", "rate_median": p["median"],
                "rate_min": p["min"], "tiaw_s": med(pure_t), "compile_s": pure_c,
                "times_s": pure_t}
        for row in (pipeline, pure):
            print(f"  tiaw {row['scorer']:<34} batch {b:>5}: {row['rate_median']:12.1f} pairs/s",
                  flush=True)
        return [pipeline, pure]

    rows = []
    for b in _batches(cfg):
        try:
            rows += measure(b)
        except Exception as err:  # XLA raises RESOURCE_EXHAUSTED as a runtime error
            if not bench.is_out_of_memory(err):
                raise
            rows.append(_oom_row({"stage": "tiaw", "views": cfg.views, "scorer": label,
                                  "batch": b, "resolution": cfg.resolution}, err))
            break
    return rows


def target_verdicts(method: str, row: dict) -> list[str]:
    """Issue 5's GPU targets for this method next to the row's measurement: met or missed by x."""
    out = []
    for name, field, target in PHINAV_TARGETS.get(method, ()):
        ratio = row[field] / target
        verdict = f"met ({ratio:.2f}x)" if ratio >= 1 else f"missed by {1 / ratio:.1f}x"
        out.append(f"{name} {_num(row[field])} vs >= {target:,}: {verdict}")
    return out


def bench_phinav(cfg: BenchConfig, pool: bench.EpisodePool) -> list[dict]:
    """Env-steps/s of whole DAgger iterations with the real `Trainer` on `cfg.data_dir`: the
    rollout of two chunks of `batch` episodes (beta = 0.5; the host's Stage 2 of chunk 1 while
    chunk 2 rolls out), each chunk's buffer entries (and, with Phi-Nav, its speaker, spaCy and
    TIAW: `Trainer.add_chunk`), then `cfg.updates` updates of the config's batch size from the
    buffer. One compiling iteration first, then `cfg.iterations` timed ones; for the baseline
    and Phi-Nav with each speaker of `cfg.speakers` (one Trainer, so one compile of the rollout
    and the update; the learned speaker freshly initialised where `cfg.speaker_dir` has none)."""
    del pool
    import itertools

    from experiments.configs.cma_dagger import get_config
    from experiments.configs.common import SIZES
    from phinav_jax.training import run as run_lib

    train, _ = _split(cfg)
    have_clip = (Path(cfg.navclip_dir) / "navclip.msgpack").exists()
    config = get_config(cfg.preset if cfg.preset in SIZES else "small").to_dict()
    config["data_dir"] = cfg.data_dir
    config["env"].update(width=cfg.camera.width, height=cfg.camera.height, views=cfg.views,
                         caster=cfg.caster)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        speaker_dir, trained = _speaker_dir(cfg, train, tmp)
        for b in _batches(cfg):
            config["trainer"].update(collect_batch=b, update_size=2 * b, progress_bar=False,
                                     iterations=cfg.iterations + 1)
            if cfg.rollout_steps:
                config["trainer"]["rollout_steps"] = cfg.rollout_steps
            pc, env_cfg, tc = run_lib._configs(config, len(train.vocab))
            trainer = run_lib.Trainer(tc, pc, env_cfg, train, Path(tmp) / f"run{b}",
                                      log=lambda s: None)
            for speaker in (None, *cfg.speakers):
                if speaker == "lvlm" and not cfg.lvlm_model:
                    continue
                method = "baseline" if speaker is None else f"phinav/{speaker}"
                trainer.hindsight = None if speaker is None else _hindsight_stage(
                    cfg, train, trainer.env, speaker, speaker_dir, score=have_clip)
                try:
                    row = _dagger_iterations(cfg, trainer, tc, b, itertools)
                except Exception as err:  # XLA raises RESOURCE_EXHAUSTED as a runtime error
                    if not bench.is_out_of_memory(err):
                        raise
                    rows.append(_oom_row({"stage": "phinav", "views": cfg.views,
                                          "policy": method, "batch": b,
                                          "resolution": cfg.resolution}, err))
                    continue
                label = method + ("" if speaker != "learned" or trained else " (untrained)")
                row = {"stage": "phinav", "views": cfg.views, "policy": label, "batch": b,
                       "resolution": cfg.resolution, "steps": tc.rollout_steps, "status": "ok",
                       "update_batch": tc.batch_size,
                       "scorer": "navclip" if have_clip and speaker else
                       ("fixed" if speaker else "-"), **row}
                row["targets"] = target_verdicts(method, row)
                rows.append(row)
                print(f"  phinav {label:<28} chunk {b:>4}: {row['env_steps_per_s']:9.1f} "
                      f"env-steps/s, {row['updates_per_s']:6.2f} updates/s, TPS "
                      f"{row['tps']:.2f}, APS {row['aps']:.1f}; collect/host/update "
                      f"{row['collect_share']:.0%}/{row['host_share']:.0%}/"
                      f"{row['update_share']:.0%}" + "".join(f"; {t}" for t in row["targets"]),
                      flush=True)
            trainer.ckpt.close()
    return rows


def _dagger_iterations(cfg: BenchConfig, trainer, tc, b: int, itertools) -> dict:
    """One compiling then `cfg.iterations` timed DAgger iterations (see `bench_phinav`)."""
    state, buffers, _ = trainer.initial()
    sums = dict.fromkeys(("env_steps", "episodes", "pairs", "action_pairs", "updates", "collect_s",
                          "host_s", "update_s"), 0.0)
    compile_s = 0.0
    for it in range(cfg.iterations + 1):
        idx = np.random.default_rng([cfg.seed, it]).choice(len(trainer.train), (1, 2 * b))
        totals: dict = {}
        host = [0.0]
        add = trainer.add_chunk(buffers, idx, totals, it)

        def on_chunk(rows, traj, add=add, host=host):
            t0 = time.perf_counter()
            add(rows, traj)
            host[0] += time.perf_counter() - t0

        t0 = time.perf_counter()
        traj = trainer.collect(state.params, idx, 0.5, trainer._keys(it), on_chunk)
        t1 = time.perf_counter()
        order = buffers[0].batches(tc.batch_size, np.random.default_rng([cfg.seed, it, 1]))
        for rows in itertools.islice(itertools.cycle(list(order)), cfg.updates):
            state, _ = trainer.train_step(state, [buffers[0].take(rows)], f"bench {it}")
        jax.block_until_ready(state)
        t2 = time.perf_counter()
        if it == 0:  # compiles the rollout, the update and Stage 2's programs: not counted
            compile_s = t2 - t0
            continue
        steps, n = int(traj.mask.sum()), idx.size
        kept = totals.get("hindsight_kept", 0) if trainer.hindsight is not None else 0
        sums["env_steps"] += steps
        sums["episodes"] += n
        sums["pairs"] += n + kept
        sums["action_pairs"] += steps + steps * kept // n
        sums["updates"] += cfg.updates
        sums["collect_s"] += t1 - t0 - host[0]
        sums["host_s"] += host[0]
        sums["update_s"] += t2 - t1
    wall = sums["collect_s"] + sums["host_s"] + sums["update_s"]
    return {"env_steps_per_s": sums["env_steps"] / wall,
            "updates_per_s": sums["updates"] / max(sums["update_s"], 1e-9),
            "tps": sums["pairs"] / wall, "aps": sums["action_pairs"] / wall,
            "collect_share": sums["collect_s"] / wall, "host_share": sums["host_s"] / wall,
            "update_share": sums["update_s"] / wall, "seconds": wall, "compile_s": compile_s,
            "iterations": cfg.iterations, "updates": cfg.updates,
            **{k: int(v) for k, v in sums.items() if not k.endswith("_s")}}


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


def _pct(x) -> str:
    return "n/a" if x is None else f"{100 * x:.2g}%"


def format_stage_table(what: str, rows: list[dict], meta: dict) -> str:
    """The Markdown table of a speaker, tiaw or phinav stage, or the render stage's roofline."""
    columns = {"speaker": SPEAKER_COLUMNS, "tiaw": TIAW_COLUMNS, "phinav": PHINAV_COLUMNS,
               "roofline": ROOFLINE_COLUMNS}[what]
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    tail = [meta["device"], meta["commit"]]
    for r in rows:
        if what == "roofline":
            if "flops_per_ray" not in r:
                continue
            cells = [r["caster"], str(r["batch"]), _num(r["geoms_tested_per_ray"]),
                     _num(r["flops_per_ray"]), _num(r["bytes_per_ray"]),
                     _num(r["arith_intensity"]), _num(r["gflops"], 2), _pct(r["flops_frac"]),
                     _num(r["gbs"], 2), _pct(r["bytes_frac"])]
            lines.append("| " + " | ".join(cells + tail) + " |")
            continue
        label = r[{"speaker": "speaker", "tiaw": "scorer", "phinav": "policy"}[what]]
        head = [r["stage"], r["views"], label, str(r["batch"]), r["resolution"]]
        if what == "tiaw":
            head.append(str(r.get("frames", "-")))
        if what == "phinav":
            head.append(str(r.get("steps", "-")))
        if r["status"] != "ok":
            mid = [r["status"]] + ["-"] * (len(columns) - len(head) - len(tail) - 1)
        elif what == "speaker":
            mid = [_num(r["rate_median"]), _num(r["rate_min"]), f"{r['render_s']:.3f}",
                   f"{r['generate_s']:.3f}", _num(r["end_to_end_per_s"]), str(r["failures"]),
                   _num(r["compile_s"])]
        elif what == "tiaw":
            sec = lambda k: "-" if k not in r else f"{r[k]:.4f}"  # noqa: E731
            mid = [_num(r["rate_median"]), _num(r["rate_min"]), sec("render_s"),
                   sec("spacy_s"), sec("encode_s"), sec("tiaw_s"), _num(r["compile_s"])]
        else:
            per_episode = r["env_steps"] / r["episodes"] if r.get("episodes") else None
            mid = [_num(r["env_steps_per_s"]), _num(r["updates_per_s"], 2), _num(r["tps"], 2),
                   _num(r["aps"]), _num(per_episode, 1), f"{100 * r['collect_share']:.0f}",
                   f"{100 * r['host_share']:.0f}", f"{100 * r['update_share']:.0f}",
                   "; ".join(r["targets"]) or "-", _num(r["compile_s"])]
        lines.append("| " + " | ".join(head + mid + tail) + " |")
    return "\n".join(lines)


def stage_notes(what: str, rows: list[dict], meta: dict) -> list[str]:
    """The text under a speaker, tiaw, phinav or render section's table (the render stage's
    roofline table with its notes)."""
    if what == "speaker":
        return [f"instr/s = batch / seconds of `speakers.base.speak` on `batch` recorded "
                f"trajectories (ground-truth paths of {meta['data_dir']}'s train split, up to "
                f"{meta['train_steps']} steps) in context (one expert example each, through "
                "`HindsightStage.requests`); `render+context s`: re-rendering both paths' "
                "frames on the device (speakers that read pixels) and building the requests; "
                "end to end = batch / (render+context + generate). `learned (untrained)`: a "
                "freshly initialised speaker (no --speaker_dir), its jitted sampling of the "
                "paper's settings generating to its max length; lvlm: the checkpoint named."]
    if what == "tiaw":
        return ["pairs/s of TIAW's scoring stage (Eqs. 2-5) on `batch` recorded trajectories "
                f"(ground-truth paths of {meta['data_dir']}, `frames` steps padded) with their "
                "instructions as I_H: spaCy's landmark nouns (parsed afresh each run, on the "
                "host), navclip's embeddings of frames, sentence and up to 8 landmarks (one "
                "jitted program, 64 trajectories at a time), and the vmapped jnp `tiaw` "
                "(`tiaw_lambda`, jitted); the frames' re-rendering on the device is timed apart "
                "(`render s`, not in the rate). `jnp tiaw only`: the jitted `tiaw_lambda` alone "
                "on random embeddings of the same shapes. `(untrained)`: no --navclip_dir, a "
                "freshly initialised navclip of the default architecture."]
    if what == "phinav":
        return ["Whole DAgger iterations with the real `Trainer` (beta = 0.5, the preset's "
                f"CMA and update batch, data {meta['data_dir']}): each collects two chunks of "
                "`chunk` episodes (Stage 1 on the device; the host's buffer entries and, with "
                "Phi-Nav, Stage 2 (speaker, spaCy, TIAW with navclip, or lambda 1 without one) "
                "of chunk 1 while chunk 2 rolls out), then "
                f"{meta['updates']} updates from the buffer; {meta['iterations']} timed "
                "iterations after a compiling one (shapes first met later compile within the "
                "timing). env-steps/s = executed steps / wall of the iterations; TPS / APS as "
                "in the pairs stage, over the same wall (updates included); steps/episode = "
                "executed steps per rollout of the timed iterations (each method's own policy "
                "after the compiling iteration's updates: a policy that stops sooner executes "
                "fewer steps, so APS follows its episodes' length); collect % = "
                "collection wall less the host stage, host % = inside `Trainer.add_chunk`, "
                "update % = the updates. Targets (issue 5, for the GPU): CMA-DAgger rollouts "
                "plus updates >= 30,000 env-steps/s; Phi-Nav with the learned speaker APS >= "
                "35,000 and TPS >= 500. `(untrained)`: a freshly initialised learned speaker."]
    if what == "render":
        source = next((r["peak_source"] for r in rows if "peak_source" in r), None)
        if source is None:
            return []
        peak = next(r for r in rows if "peak_source" in r)
        fl = "n/a" if not peak["peak_flops"] else f"{peak['peak_flops'] / 1e12:.3g} TFLOP/s"
        bw = "n/a" if not peak["peak_bytes"] else f"{peak['peak_bytes'] / 1e12:.3g} TB/s"
        return ["", "Roofline of the `house` and `fast` casters (`phinav_jax/sim/roofline.py`: "
                "FLOPs counted from the intersection tests' code per primitive, the geoms each "
                "ray actually tests in the batch's scenes, and the compulsory bytes per ray: "
                "direction in, hit out, the geom table per view; a lower bound of the traffic). "
                f"Peaks: FP32 {fl}, memory {bw} ({source}).", "",
                format_stage_table("roofline", rows, meta)]
    return []


JOB_COLUMNS = ("stage", "config", "cache", "wall s", "start-up s", "setup s", "init s",
               "collect s", "host s", "update s", "checkpoint s", "eval s", "compile s",
               "programs", "cache hits", "cache misses", "device", "commit")
JOB_PARTS = ("startup_s", "setup_s", "init_s", "collect_s", "host_s", "update_s",
             "checkpoint_s", "eval_s")


def run_job(cfg: BenchConfig, workdir: Path, cache: Path) -> dict:
    """One `python -m experiments.train` process of `cfg.job_config` on `cfg.data_dir` with the
    compilation cache `cache`: its wall time and run.json's breakdown (`timings`, `compile`)."""
    cmd = [sys.executable, "-m", "experiments.train", f"--config={cfg.job_config}",
           f"--config.data_dir={cfg.data_dir}", f"--workdir={workdir}",
           f"--compilation_cache={cache}", "--config.trainer.progress_bar=False",
           *cfg.job_args]
    root = str(Path(__file__).resolve().parents[1])  # the checkout, before what the caller had
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        p for p in (root, os.environ.get("PYTHONPATH", "")) if p))
    if cfg.device == "cpu":
        env["JAX_PLATFORMS"] = "cpu"
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-3:]
        raise RuntimeError(f"the job failed (exit {proc.returncode}): {shlex.join(cmd)}: "
                           + " | ".join(tail))
    rec = json.loads((workdir / "run.json").read_text())
    t, c = rec["timings"], rec["compile"]
    return {"wall_s": wall, "startup_s": wall - t["job_s"], **t, **c,
            "updates": rec["updates"], "command": shlex.join(cmd[1:])}


def bench_job(cfg: BenchConfig, pool: bench.EpisodePool) -> list[dict]:
    """The real training job (experiments.train: train_and_evaluate) twice in fresh processes:
    on an empty compilation cache (cold), then on the cache the first one filled (warm)."""
    del pool
    rows = []
    with tempfile.TemporaryDirectory(prefix="phinav_job_") as tmp:
        cache = Path(tmp) / "xla"
        for state in ("cold", "warm"):
            r = run_job(cfg, Path(tmp) / state, cache)
            rows.append({"stage": "job", "config": cfg.job_config, "cache": state,
                         "status": "ok", **r})
            print(f"  {state}: {r['wall_s']:.1f} s, compile {r['compile_s']:.1f} s, "
                  f"{r['programs']} programs ({r['cache_hits']} hits, {r['cache_misses']} misses)")
    return rows


def format_job_table(rows: list[dict], meta: dict) -> str:
    """The job stage's table: one row per cache state, seconds of each part of the job."""
    lines = ["| " + " | ".join(JOB_COLUMNS) + " |", "|" + "---|" * len(JOB_COLUMNS)]
    for r in rows:
        cells = [r["stage"], f"`{r['config']}`", r["cache"], _num(r["wall_s"])]
        cells += [_num(r.get(k)) for k in JOB_PARTS]
        cells += [_num(r["compile_s"]), str(r["programs"]), str(r["cache_hits"]),
                  str(r["cache_misses"]), meta["device"], meta["commit"]]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


STAGE_FNS = {"env": bench_env, "render": bench_render, "rollout": bench_rollout,
             "train": bench_train, "pairs": bench_pairs}
STAGE_FNS.update(render=bench_render_roofline, speaker=bench_speaker, tiaw=bench_tiaw,
                 phinav=bench_phinav, job=bench_job)


# OUTPUT


def _num(x, digits: int = 1) -> str:
    """A table cell: thousands grouped, `digits` decimals, and two significant digits for a
    nonzero value that those decimals would show as 0 (a slow caster's Mrays/s per core)."""
    if x is None:
        return "-"
    if abs(x) >= 1000:
        return f"{x:,.0f}"
    if x != 0 and abs(x) < 0.5 * 10.0 ** -digits:
        return f"{x:.2g}"
    return f"{x:.{digits}f}"


def format_table(what: str, rows: list[dict], meta: dict) -> str:
    """The Markdown table of one stage's rows."""
    if what == "job":
        return format_job_table(rows, meta)
    if what in ("speaker", "tiaw", "phinav"):
        return format_stage_table(what, rows, meta)
    columns = {"env": ENV_COLUMNS, "render": RENDER_COLUMNS, "pairs": PAIRS_COLUMNS}.get(
        what, POLICY_COLUMNS)
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    for r in rows:
        head = [r["stage"], r["views"], r.get("caster", r.get("policy")), str(r["batch"]),
                r["resolution"]]
        tail = [meta["device"], meta["commit"]]
        if what in ("rollout", "train", "pairs"):
            head.append(str(r["steps"]))
        if r["status"] != "ok":
            mid = [r["status"]] + ["-"] * (len(columns) - len(head) - len(tail) - 1)
        elif what == "env":
            mid = [_num(r["steps_per_s_median"]), _num(r["steps_per_s_min"]),
                   _num(r["compile_s"])]
        elif what == "pairs":
            mid = [f"{_num(r['rate_median'], 2)} TPS", f"{_num(r['rate_min'], 1)} APS",
                   f"{_num(r['samples_per_s'], 2)} rollouts/s", _num(r["compile_s"])]
        elif what in ("rollout", "train"):
            digits = 3 if what == "train" else 1
            mid = [f"{_num(r['rate_median'], digits)} {r['unit']}", _num(r["rate_min"], digits),
                   _num(r["samples_per_s"]), _num(r["compile_s"]), str(r.get("devices", 1)),
                   _num(r.get("scaling"), 2)]
        else:
            mega = lambda x: None if x is None else x / 1e6  # noqa: E731
            mid = [_num(mega(r["rays_per_s_median"]), 2), _num(mega(r["rays_per_s_min"]), 2),
                   _num(mega(r["rays_per_s_per_core"]), 2), _num(r.get("vs_c"), 2),
                   _num(r.get("vs_c_per_core"), 2),
                   _num(None if "geom_agreement" not in r else 100 * r["geom_agreement"], 2)
                   + ("%" if "geom_agreement" in r else ""), _num(r["compile_s"])]
        lines.append("| " + " | ".join(head + mid + tail) + " |")
    return "\n".join(lines)


# Stages whose host work includes spaCy's landmark parses: with `--landmark_workers` > 1 their
# section is a separate one (key suffix /spacy-xN), so both measurements stay side by side.
LANDMARK_STAGES = ("tiaw", "pairs", "phinav")
# Stages that run the learned speaker: a non-default `--speaker_batch` gets its own section too.
SPEAKER_STAGES = ("speaker", "pairs", "phinav")


def section_key(device: str, what: str, views: str = "mono", caster: str = "house") -> str:
    """Sections and JSON keys: device/stage, plus the env's views and caster when not the
    default."""
    variant = "" if what != "env" or (views, caster) == ("mono", "house") else f"/{views}-{caster}"
    return f"{device}/{what}{variant}"


def stage_key(cfg: BenchConfig, device: str, what: str) -> str:
    """The section/JSON key of one stage run with `cfg`: `section_key`, plus the policy and
    resolution of a non-default rollout/train run and the spaCy processes of a landmark stage."""
    key = section_key(device, what, cfg.views, cfg.caster)
    if what in ("rollout", "train") and (cfg.policy, cfg.resolution) != ("full", "64x64"):
        key += f"/{cfg.policy}-{cfg.resolution}"
    if what == "train" and cfg.replay != BenchConfig.replay:
        key += f"/replay-{cfg.replay}"  # beside the default replay's rows
    if what in LANDMARK_STAGES and cfg.landmark_workers > 1:  # beside the one-process rows
        key += f"/spacy-x{cfg.landmark_workers}"
    if what in SPEAKER_STAGES and cfg.speaker_batch != BenchConfig.speaker_batch:
        key += f"/speaker-b{cfg.speaker_batch}"  # beside the default batch's rows
    if what == "job":  # one section per job config (and data)
        name = Path(cfg.job_config.split(":")[0]).stem
        size = cfg.job_config.split(":")[1] if ":" in cfg.job_config else "small"
        key += f"/{name}-{size}/{Path(cfg.data_dir).name}"
    return key


def format_section(what: str, rows: list[dict], meta: dict, key: str | None = None) -> str:
    """One device + stage section: marker, heading, provenance line, table and notes."""
    key = key or f"{meta['device']}/{what}"
    host = f"host {meta['host_cpu']}, {meta['cpu_count']} CPU cores"
    if meta["platform"] != meta["device"]:
        host = f"{meta['platform']}, {host}"
    lines = [
        f"{SECTION_MARK} {key} -->",
        f"## {key.split('/', 1)[1]} on {meta['device']} ({host}), {meta['date'][:10]}",
        "",
        f"`{meta['command']}`",
        "",
        f"jax {meta['jax_version']}, commit {meta['commit']}, preset {meta['preset']} "
        f"({meta['houses']} houses cycled over the batch, {meta['geoms']} geom slots, grid "
        f"{meta['grid_shape'][0]}x{meta['grid_shape'][1]}), timed runs per row: "
        f"{meta['repeats']} after a warm-up run, compile time excluded from the rates; other "
        f"processes kept {_num(meta['other_cores'], 2)} of the {meta['cpu_count']} cores busy "
        "on average during this stage (/proc/stat).",
        "",
        format_table(what, rows, meta),
        "",
    ]
    if what == "job":  # no houses or timed repeats: the job's own processes
        lines[5] = (f"jax {meta['jax_version']}, commit {meta['commit']}, data "
                    f"{meta['data_dir']}; other processes kept {_num(meta['other_cores'], 2)} of "
                    f"the {meta['cpu_count']} cores busy on average during this stage "
                    "(/proc/stat).")
    if what in ("speaker", "tiaw", "phinav"):
        lines += stage_notes(what, rows, meta)
    elif what == "job":
        lines.append(
            f"Each row is one `python -m experiments.train` process ({rows[0]['command']}, "
            "with the workdir and cache folder of that row), the first on an empty persistent "
            "compilation cache, the second on the cache the first filled. start-up = the "
            "process's wall less `train_and_evaluate`'s (interpreter, imports, jax); setup = "
            "config, data and trainer; init, collect (rollouts on the device, less the host's "
            "part), host (buffer adds and Stage 2, batch assembly), update, checkpoint: "
            "`Trainer.timings`, each with its programs' first-call compile; eval = the "
            "evaluation splits. compile = jax's lowering and XLA's compile (or, on a hit, the "
            "cache's load) summed over the process's programs (tracing, not in it, is in "
            "run.json's `compile.trace_s`); it overlaps the parts.")
    elif what == "pairs":
        lines.append(f"TPS / APS (paper Appendix C): trajectory-instruction and action-"
                     f"instruction pairs made per second by DAgger's collection (beta = 0.5, the "
                     f"`small` CMA, data {meta['data_dir']}) in {meta['budget_s']:.0f} s after "
                     "a compiling round; Phi-Nav adds a hindsight pair per rollout (the "
                     "narrator in context, TIAW with navclip), its Stage 2 run on the host "
                     "while the device rolls out the next chunk. The paper measures 600 s.")
    elif what == "rollout":
        lines.append(f"steps/s = batch x {meta['steps']} steps / seconds of one call of the "
                     "jitted Stage 1 rollout (`training.rollout.make_rollout`, beta = 0.5, "
                     f"caster {meta['caster']}): the CMA policy, the expert, the env and its "
                     "camera in one `lax.scan`; instructions of 30-80 random tokens.")
    elif what == "train":
        lines.append("updates/s of the jitted training update (`training.update.make_update`) "
                     "on a batch of `batch` episodes x `steps` time steps: every pose "
                     "re-rendered, the teacher-forced replay, the inflection-weighted loss, its "
                     "gradient and Adam; samples/s = updates/s x batch x steps. The update "
                     "donates its state, which each run feeds back.")
    elif what == "env":
        lines.append(f"env-steps/s = batch x {meta['steps']} steps / seconds of one jitted "
                     "`lax.scan` over jit(vmap(step)) (a fixed FORWARD-heavy action pattern); "
                     "`min` is the slowest run.")
    else:
        lines.append("Rays/s of one jit(vmap(env.cast)) call over the batch; `(scan)`: "
                     f"{meta['steps']} such casts in one jitted `lax.scan` (as in a rollout; the "
                     "cameras nudged 1 um per cast so the cast cannot be hoisted); `mujoco C`: a "
                     "Python loop making one `mj_multiRay` call per env and view (forward "
                     "kinematics done beforehand, normals off). Per core: JAX's rate divided by "
                     f"os.cpu_count() = {meta['cpu_count']} (its thread count on CPU), the C "
                     "call on one thread. `geom ids = C`: pixels whose hit geom equals MuJoCo's.")
        lines += stage_notes(what, rows, meta)
    return "\n".join(lines) + "\n"


class OutputError(ValueError):
    """An --out or --json that names a file this benchmark did not write."""


def check_outputs(md: str | os.PathLike, js: str | os.PathLike) -> None:
    """Refuses, before any stage runs, output files that are not the benchmark's own.

    Args:
      md: the Markdown file to update ("-": none).
      js: the JSON file to update ("-": stdout).

    Raises:
      OutputError: naming the file and the fix.
    """
    if str(md) != "-" and str(js) != "-" and os.path.abspath(md) == os.path.abspath(js):
        raise OutputError(f"--out and --json are the same file {md}; give two files")
    if str(md) != "-":
        _check_markdown(Path(md))
    if str(js) != "-":
        _read_json_object(Path(js))


def _check_markdown(path: Path) -> str:
    """The text of an existing benchmark Markdown file (MD_TITLE when absent)."""
    if not path.exists():
        return MD_TITLE
    if not path.is_file():
        raise OutputError(f"--out={path}: not a file; give a Markdown file to write")
    text = path.read_text(errors="replace")
    if not text.startswith(MD_TITLE.split("\n")[0]):
        raise OutputError(f"--out={path}: exists and is not a benchmark file (it does not start "
                          f"with {MD_TITLE.splitlines()[0]!r}); give a new file or one this "
                          "benchmark wrote")
    return text


def _read_json_object(path: Path) -> dict:
    """The object of an existing benchmark JSON file ({} when absent)."""
    if not path.exists():
        return {}
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise OutputError(f"--json={path}: exists and is not a benchmark JSON file "
                          f"({type(e).__name__}); give a new file or one this benchmark wrote") from e
    if not isinstance(data, dict):
        raise OutputError(f"--json={path}: exists and is not a benchmark JSON file (not an "
                          "object); give a new file or one this benchmark wrote")
    return data


def update_markdown(path: str | os.PathLike, key: str, section: str) -> None:
    """Replaces the section marked `key` (or appends it), keeping every other section; a path
    of "-" writes nothing."""
    if str(path) == "-":
        return
    path = Path(path)
    text = _check_markdown(path)
    head, *parts = text.split(f"\n{SECTION_MARK} ")
    sections = [f"{SECTION_MARK} {p}".rstrip("\n") + "\n" for p in parts]
    marker = f"{SECTION_MARK} {key} -->"
    found = False
    for i, s in enumerate(sections):
        if s.splitlines()[0] == marker:
            sections[i], found = section, True
    if not found:
        sections.append(section)
    out = head.rstrip("\n") + "\n\n" + "\n".join(sections)
    atomic_write_bytes(path, out.encode())


def update_json(path: str | os.PathLike, key: str, record: dict) -> None:
    """Sets `record` under `key` in the JSON object at `path`, keeping the other keys; a path
    of "-" prints {key: record} instead."""
    if str(path) == "-":
        print(json.dumps({key: record}, sort_keys=True, indent=1, default=str))
        return
    path = Path(path)
    data = _read_json_object(path)
    data[key] = record
    write_report(path, data, sort_keys=True)


def run(cfg: BenchConfig) -> dict[str, dict]:
    """Runs the stages, updates the Markdown and JSON files and returns {key: {meta, rows}}."""
    for w in cfg.what:
        if w not in STAGES:
            raise ValueError(f"unknown stage {w!r}; expected some of {STAGES}")
    check_outputs(cfg.out, cfg.json)
    houses = bench.bench_houses(get_preset(cfg.preset).house, cfg.houses, cfg.seed)
    pool = bench.EpisodePool.of(houses, cfg.seed)
    meta = run_metadata(cfg, pool)
    print(f"{meta['device']} ({meta['platform']}), jax {meta['jax_version']}, commit "
          f"{meta['commit']}; {len(pool.houses)} {cfg.preset} houses, {pool.budget.total} geoms")
    results = {}
    for w in cfg.what:
        print(f"{w}:")
        other = bench.OtherLoad()
        rows = STAGE_FNS[w](cfg, pool)
        key = stage_key(cfg, meta["device"], w)
        stage_meta = {**meta, "other_cores": other.cores(), "caster": cfg.caster,
                      "policy": cfg.policy, "train_steps": cfg.train_steps,
                      "data_dir": cfg.data_dir, "budget_s": cfg.budget_s,
                      "updates": cfg.updates, "iterations": cfg.iterations}
        results[key] = {"meta": stage_meta, "rows": rows}
        update_markdown(cfg.out, key, format_section(w, rows, stage_meta, key))
        update_json(cfg.json, key, results[key])
        print(format_table(w, rows, stage_meta))
    written = [f for f in (cfg.out, cfg.json) if f != "-"]
    if written:
        print(f"wrote {' and '.join(written)}")
    return results


def define_flags() -> None:
    """The command-line flags, defined only when run as a script (so that importing this module
    next to other experiments' scripts, as the tests do, defines no clashing flag names)."""
    flags.DEFINE_list("what", ["env"], f"Stages to run, of {STAGES}.")
    flags.DEFINE_enum("device", "cpu", ["cpu", "gpu"], "cpu forces JAX_PLATFORMS=cpu.")
    flags.DEFINE_enum("preset", "r2r", sorted(PRESETS), "Preset whose HouseConfig is used.")
    flags.DEFINE_integer("houses", 8, "Generated houses the batch cycles through.")
    flags.DEFINE_list("batch_sizes", ["1", "8", "64"], "Batch sizes, ascending.")
    flags.DEFINE_integer("max_batch", 1 << 16, "Largest batch size to try.")
    flags.DEFINE_integer("repeats", 5, "Timed runs per row (after one warm-up run).")
    flags.DEFINE_integer("steps", 20, "Env steps per timed `lax.scan` rollout.")
    flags.DEFINE_enum("views", "mono", ["mono", "pano"], "Camera views per env.")
    flags.DEFINE_enum("caster", "house", ["fast", "house", "mjx"], "Ray caster of the env stage.")
    flags.DEFINE_list("render_casters", ["house", "fast", "mjx"],
                      "JAX casters the render stage times, of fast, house and mjx.")
    flags.DEFINE_integer("width", 64, "Camera width in pixels.")
    flags.DEFINE_integer("height", 64, "Camera height in pixels.")
    flags.DEFINE_integer("seed", 0, "Seed of houses and start poses.")
    flags.DEFINE_enum("policy", "full", ["tiny", "small", "full"],
                      "CMA size of the rollout and train stages (full: the r2r configs').")
    flags.DEFINE_integer("train_steps", 64, "Time steps per episode of a train-stage batch.")
    flags.DEFINE_list("devices", ["1"], "Rollout/train: device counts of the batch mesh, e.g. "
                      "1,8 (0: all); a scaling column rate_N / (N rate_1) where 1 is among them.")
    flags.DEFINE_string("data_dir", "data/small", "Dataset of the pairs stage.")
    flags.DEFINE_float("budget_s", 600.0, "Seconds of collection per method (pairs stage).")
    flags.DEFINE_string("navclip_dir", "runs/navclip", "navclip of the pairs stage.")
    flags.DEFINE_list("speakers", ["narrator", "learned"],
                      "Phi-Nav speaker backends of the pairs stage (narrator, learned, lvlm).")
    flags.DEFINE_string("speaker_dir", "runs/speaker", "The learned speaker of the pairs stage.")
    flags.DEFINE_string("lvlm_model", "", "The lvlm speaker's checkpoint (pairs stage).")
    flags.DEFINE_integer("speaker_workers", 0, "The narrator's processes (0: in this one).")
    flags.DEFINE_integer("landmark_workers", 0, "spaCy's processes parsing the landmarks (tiaw, "
                         "pairs, phinav; 0: in this one).")
    flags.DEFINE_integer("speaker_batch", 32, "The learned speaker's requests generated at once "
                         "(speaker, pairs, phinav; phinav.speaker_batch).")
    flags.DEFINE_integer("updates", 8, "Updates per DAgger iteration (phinav stage).")
    flags.DEFINE_integer("iterations", 2, "Timed DAgger iterations (phinav stage).")
    flags.DEFINE_integer("rollout_steps", 0, "Longest rollout of the phinav stage (0: the "
                         "preset config's).")
    flags.DEFINE_enum("replay", BenchConfig.replay, ["batched", "scan"], "Train stage: CMA's "
                      "CNNs on all frames before the recurrent scan (batched) or inside it.")
    flags.DEFINE_string("job_config", BenchConfig.job_config, "The job stage's "
                        "experiments.train --config (its data: --data_dir).")
    flags.DEFINE_multi_string("job_arg", [], "The job stage: an extra experiments.train flag, "
                              "e.g. --job_arg=--config.trainer.iterations=1 (repeatable).")
    flags.DEFINE_string("out", "out/benchmarks.md", "Markdown file to update ('-': none; the "
                        "tracked docs/benchmarks.md only when named).")
    flags.DEFINE_string("json", "out/benchmarks.json", "JSON file of raw numbers to update ('-': "
                        "stdout; docs/benchmarks.json only when named).")


def main(argv):
    del argv
    f = flags.FLAGS
    select_device(f.device)
    cfg = BenchConfig(
        what=tuple(f.what), device=f.device, preset=f.preset, houses=f.houses,
        batch_sizes=tuple(int(b) for b in f.batch_sizes), max_batch=f.max_batch,
        repeats=f.repeats, steps=f.steps, views=f.views, caster=f.caster,
        render_casters=tuple(f.render_casters),
        camera=CameraConfig(width=f.width, height=f.height), seed=f.seed, out=f.out, json=f.json,
        policy=f.policy, train_steps=f.train_steps, devices=tuple(int(d) for d in f.devices),
        data_dir=f.data_dir, budget_s=f.budget_s,
        navclip_dir=f.navclip_dir, speakers=tuple(f.speakers), speaker_dir=f.speaker_dir,
        lvlm_model=f.lvlm_model, speaker_workers=f.speaker_workers,
        landmark_workers=f.landmark_workers, speaker_batch=f.speaker_batch,
        command=shlex.join(["python", "-m", "experiments.benchmark"] + sys.argv[1:]),
    )
    cfg = dataclasses.replace(cfg, updates=f.updates, iterations=f.iterations,
                              rollout_steps=f.rollout_steps, job_config=f.job_config,
                              job_args=tuple(f.job_arg), replay=f.replay)
    try:
        run(cfg)
    except (OutputError, DatasetError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(1)


if __name__ == "__main__":
    define_flags()
    app.run(main)
