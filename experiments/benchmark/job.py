"""The real training job (`python -m experiments.train`) in fresh processes, on a cold then a warm
persistent compilation cache: its wall time and run.json's breakdown."""

from __future__ import annotations

import json
import os
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from experiments.benchmark.harness import BenchConfig
from phinav_jax.sim import bench


def run_job(cfg: BenchConfig, workdir: Path, cache: Path) -> dict:
    """One `python -m experiments.train` process of `cfg.job_config` on `cfg.data_dir` with the
    compilation cache `cache`: its wall time and run.json's breakdown (`timings`, `compile`)."""
    cmd = [sys.executable, "-m", "experiments.train", f"--config={cfg.job_config}",
           f"--config.data_dir={cfg.data_dir}", f"--workdir={workdir}",
           f"--compilation_cache={cache}", "--config.trainer.progress_bar=False",
           *cfg.job_args]
    root = str(Path(__file__).resolve().parents[2])  # the checkout, before what the caller had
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

