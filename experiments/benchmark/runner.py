"""The benchmark's run: the stages by name, `run` (each stage's rows into the Markdown and JSON
files) and the command line's flags and `main`."""

from __future__ import annotations

import dataclasses
import shlex
import sys

from absl import flags

from experiments.benchmark.harness import STAGES, BenchConfig, run_metadata, select_device
from experiments.benchmark.job import bench_job
from experiments.benchmark.output import (
    OutputError,
    check_outputs,
    stage_key,
    update_json,
    update_markdown,
)
from experiments.benchmark.phinav_stages import bench_phinav, bench_speaker, bench_tiaw
from experiments.benchmark.policy_stages import bench_pairs, bench_rollout, bench_train
from experiments.benchmark.sim_stages import bench_env, bench_render_roofline
from experiments.benchmark.tables import format_section, format_table
from phinav_jax.data.presets import PRESETS, get_preset
from phinav_jax.data.r2r_format import DatasetError
from phinav_jax.scenes.mjcf import CameraConfig
from phinav_jax.sim import bench


# The render stage's rows carry the `house` and `fast` casters' roofline.
STAGE_FNS = {"env": bench_env, "render": bench_render_roofline, "rollout": bench_rollout,
             "train": bench_train, "pairs": bench_pairs, "speaker": bench_speaker,
             "tiaw": bench_tiaw, "phinav": bench_phinav, "job": bench_job}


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

