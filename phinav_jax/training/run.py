"""From a config (ml_collections, as a plain dict) to a trainer and an evaluation: the testable core
of `experiments/train.py` and `experiments/evaluate.py`."""

from __future__ import annotations

import json
import platform
import time
from pathlib import Path

import jax
import numpy as np

from phinav_jax import compile_cache, provenance
from phinav_jax.data.builder import build_augmentation
from phinav_jax.data.dataset import SplitData, load_split, merge_splits, subset_split
from phinav_jax.data.r2r_format import AUG_SPLIT, write_report
from phinav_jax.evaluation import metrics, rollouts
from phinav_jax.policy import cma, etp
from phinav_jax.scenes.mjcf import CameraConfig
from phinav_jax.sim.env import EnvConfig, NavEnv
from phinav_jax.training import sharding
from phinav_jax.training.checkpoint import Checkpointer, load_config, save_config
from phinav_jax.training.etp_rollout import ETPAgent, ETPAgentConfig
from phinav_jax.training.etp_trainer import ETPTrainer, load_waypoints
from phinav_jax.training.etp_trainer import make_greedy_eval as etp_greedy_eval
from phinav_jax.training.hindsight import PhiNavConfig
from phinav_jax.training.trainer import (
    Trainer,
    TrainerConfig,
    seed_slice,
)


def is_etp(config: dict) -> bool:
    """The config trains the panoramic topological agent (`agent = "etp"`), not CMA."""
    agent = config.get("agent", "cma")
    if agent not in ("cma", "etp"):
        raise ValueError(f"agent: unknown value {agent!r}; expected 'cma' or 'etp'")
    return agent == "etp"


def _configs(config: dict, vocab_size: int, max_tokens: int = 200):
    """(policy config, env config, TrainerConfig); the ETP agent's policy is an `ETPConfig` (its
    learned positions cover the dataset's `max_tokens`) and its env the panoramic one."""
    policy = dict(config["policy"])
    for k in ("rgb_channels", "depth_channels", "kernel_sizes", "strides"):
        if k in policy:
            policy[k] = tuple(policy[k])
    e = config["env"]
    if is_etp(config):
        policy.setdefault("max_instruction_len", max_tokens)
        pc = etp.ETPConfig(vocab_size=vocab_size, **policy)
        env_cfg = EnvConfig(camera=CameraConfig(e["width"], e["height"]), views="pano",
                            caster=e["caster"], semantic=False, render=False)
    else:
        pc = cma.CMAConfig(vocab_size=vocab_size, **policy)
        env_cfg = EnvConfig(camera=CameraConfig(e["width"], e["height"]), views=e["views"],
                            caster=e["caster"], semantic=False)
    tc = TrainerConfig(seed=config["seed"], num_seeds=config.get("num_seeds", 1),
                       phinav=PhiNavConfig(**config.get("phinav", {})),
                       mesh=sharding.MeshConfig(**config.get("mesh", {})), **config["trainer"])
    return pc, env_cfg, tc


def agent_config(config: dict) -> tuple[ETPAgentConfig, str]:
    """The ETP agent's decision loop and its waypoint predictor's directory (`config.etp`)."""
    fields = dict(config["etp"])
    return ETPAgentConfig(**{k: v for k, v in fields.items() if k != "waypoint_dir"}), \
        fields.get("waypoint_dir", "")


def make_trainer(config: dict, train: SplitData, workdir: Path, log=print):
    """The CMA `Trainer` or the `ETPTrainer`, as the config's `agent` says."""
    pc, env_cfg, tc = _configs(config, len(train.vocab), train.instruction_tokens.shape[1])
    if is_etp(config):
        agent_cfg, waypoint_dir = agent_config(config)
        return ETPTrainer(tc, pc, agent_cfg, env_cfg, train, workdir, waypoint_dir, log=log)
    return Trainer(tc, pc, env_cfg, train, workdir, log=log)


def expert_subset(train: SplitData, fraction: float, seed: int) -> SplitData:
    """The share `fraction` of the train split's expert episodes (a seeded draw without
    replacement, the same for every training seed): the sample-efficiency study of the paper's
    Sec. 4.4 (best SR against the fraction of expert demonstrations used)."""
    if not 0.0 < fraction <= 1.0:
        raise ValueError(f"expert.fraction must be in (0, 1], got {fraction}")
    if fraction == 1.0:
        return train
    n = max(1, round(fraction * len(train)))
    idx = np.sort(np.random.default_rng([seed, 0x5EED]).choice(len(train), n, replace=False))
    return subset_split(train, idx, f"{train.split}[{n} of {len(train)}]")


def training_pool(config: dict, log=print) -> SplitData:
    """The train split (its `expert.fraction`), with the augmentation pairs appended when
    `augment.enabled` (built into the dataset folder first if absent)."""
    train = load_split(config["data_dir"], "train")
    expert = config.get("expert", {})
    fraction = float(expert.get("fraction", 1.0))
    train = expert_subset(train, fraction, int(expert.get("subset_seed", 0)))
    if fraction < 1.0:
        log(f"training on {len(train)} expert episodes ({100 * fraction:g}% of the train split)")
    aug = config.get("augment", {})
    if not aug.get("enabled", False):
        return train
    if not (Path(config["data_dir"]) / f"{AUG_SPLIT}.json.gz").exists():
        log(f"building {AUG_SPLIT} in {config['data_dir']} ...")
        build_augmentation(config["data_dir"], aug["paths_per_train_path"], aug["seed"],
                           tuple(aug["styles"]), log=log)
    pool = merge_splits(train, load_split(config["data_dir"], AUG_SPLIT))
    log(f"training on {len(train)} train + {len(pool) - len(train)} {AUG_SPLIT} episodes")
    return pool


def train_and_evaluate(config: dict, workdir: str | Path, log=print) -> dict:
    """Trains (or resumes) the run in `workdir`, then evaluates it on the config's eval splits."""
    # The config's names first (agent, phinav's speaker, scorer, modes): a typo fails before
    # the config is saved (a corrected rerun in the same workdir is then not "another config")
    # and before the augmentation pairs or anything else are built.
    t0_job = time.time()
    compile_cache.listen()  # run.json's "compile": the programs and seconds from here on
    is_etp(config)
    PhiNavConfig(**config.get("phinav", {}))
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    save_config(workdir, config)
    train = training_pool(config, log)
    t0 = time.time()
    trainer = make_trainer(config, train, workdir, log)
    tc = trainer.cfg
    evaluators: dict = {}  # split -> make_evaluator's, built once for the curve and the end

    def evaluator(split_name: str):
        if split_name not in evaluators:
            evaluators[split_name] = make_evaluator(config, split_name)
        return evaluators[split_name]

    every = int(config["eval"].get("every", 0))
    if every > 0:
        trainer.curve_every = every
        trainer.curve = learning_curve(
            evaluator(config["eval"].get("curve_split", "val_unseen")), workdir, log)
    t_loop = time.time()
    state = trainer.run()
    wall = time.time() - t0
    log(f"trained in {wall:.1f} s ({int(state.step[0])} updates"
        + (f" of each of {tc.num_seeds} seeds)" if tc.num_seeds > 1 else ")"))
    results = {}
    t_eval = time.time()
    for split in config["eval"]["splits"]:
        results[split] = evaluate_params(config, state.params, split, workdir, log=log,
                                         evaluate=evaluator(split))
    # The job's wall-time breakdown (experiments.benchmark --what=job reads it): the trainer's
    # stages, the evaluation, and the process's compile work so far.
    # setup_s: config, data and trainer; loop_s: trainer.run (init, collect, host, update,
    # checkpoint inside it); job_s: this function up to here.
    t_end = time.time()
    timings = {**getattr(trainer, "timings", {}), "setup_s": t_loop - t0_job,
               "loop_s": t_eval - t_loop, "eval_s": t_end - t_eval, "job_s": t_end - t0_job}
    record = {"train_wall_s": wall, "device": jax.devices()[0].device_kind,
              "mesh_devices": sharding.mesh_size(getattr(trainer, "mesh", None)),
              "platform": platform.platform(), "commit": provenance.commit(),
              **provenance.host(),
              "updates": int(state.step[0]), "seeds": tc.seeds,
              "stopped_by_time_budget": trainer.stopped_by_time_budget,
              "timings": timings, "compile": compile_cache.totals()}
    write_report(workdir / "run.json", record, sort_keys=True)
    return results


CURVE_FILE = "curve.jsonl"


def learning_curve(evaluate, workdir: Path, log=print):
    """`curve(step, state)`: the greedy SR, SPL and NE of every seed on the split of `evaluate`
    (`make_evaluator`'s, compiled once), one line of `workdir/curve.jsonl` per point."""
    split_name = evaluate.split.split

    def curve(step: int, state) -> None:
        per_seed = [agg for agg, _, _ in evaluate(state.params)]
        rec = {"step": step, "split": split_name, "updates": int(state.step[0]),
               **{k: [float(a[k]) for a in per_seed] for k in ("sr", "spl", "ne")}}
        with open(workdir / CURVE_FILE, "a") as f:
            f.write(json.dumps(rec) + "\n")
        log(f"curve at {step}: {split_name} SR "
            + ", ".join(f"{100 * v:.1f}" for v in rec["sr"]))

    return curve


def read_curve(workdir: str | Path) -> list[dict]:
    """curve.jsonl's points in step order, the last record of a repeated step kept (a resumed
    run may evaluate a point twice)."""
    path = Path(workdir) / CURVE_FILE
    if not path.exists():
        return []
    points = {}
    for line in path.read_text().splitlines():
        if line.strip():
            rec = json.loads(line)
            points[rec["step"]] = rec
    return [points[k] for k in sorted(points)]


def make_evaluator(config: dict, split_name: str):
    """`evaluate(params [K, ...]) -> [(aggregate, per-episode, raw rollout)] per seed`: the
    greedy evaluation on one split, its env and compiled rollout built once."""
    split = load_split(config["data_dir"], split_name)
    pc, env_cfg, tc = _configs(config, len(split.vocab), split.instruction_tokens.shape[1])
    m = split.manifest
    if is_etp(config):  # the decision loop walks between nodes with the env's actions
        env = NavEnv(m.budget, env_cfg, agent_radius=m.agent_radius)
        agent_cfg, waypoint_dir = agent_config(config)
        eval_fn = etp_greedy_eval(ETPAgent(env, pc, agent_cfg,
                                           *load_waypoints(agent_cfg, waypoint_dir)))
    else:
        sharding.check_divisible(sharding.make_mesh(tc.mesh),
                                 **{"eval.batch_size": config["eval"]["batch_size"]})
        # One program for all the splits (and the learning curve) of this dataset.
        env, eval_fn = rollouts.greedy_program(m.budget, env_cfg, m.agent_radius, pc, tc.mesh)

    # CMA skips trailing PAD: its splits share one program at 32-token buckets; the ETP
    # agent's learned positions are sized by the split's own length.
    bucket = None if is_etp(config) else rollouts.TOKEN_BUCKET

    def evaluate(params):
        return [rollouts.evaluate_policy(env, split, eval_fn, seed_slice(params, k),
                                         batch_size=config["eval"]["batch_size"],
                                         token_bucket=bucket)
                for k in range(tc.num_seeds)]

    evaluate.split, evaluate.seeds = split, tc.seeds
    return evaluate


def evaluate_params(config: dict, params, split_name: str, workdir: Path, log=print,
                    evaluate=None) -> dict:
    """Greedy evaluation of every seed of `params` [K, ...] on one split.

    Writes `workdir/eval_<split>.json`: `aggregate` (the mean over seeds, fractions; the metrics
    of the one seed when K = 1), `aggregate_std` (std over seeds), `seeds` (each seed's
    aggregate) and `episodes` (per episode of the first seed; `seed_episodes` has all of them).
    Returns that dict. `evaluate`: `make_evaluator(config, split_name)`'s, where one exists.
    """
    evaluate = evaluate or make_evaluator(config, split_name)
    split, seeds = evaluate.split, evaluate.seeds
    per_seed, episodes, forced = [], [], []
    for agg, per, run in evaluate(params):
        per_seed.append(agg)
        episodes.append(rollouts.episode_records(split, run, per))
        if "forced_stop" in run:
            forced.append(float(np.mean(run["forced_stop"])))
    mean = {k: float(np.mean([a[k] for a in per_seed])) for k in per_seed[0]}
    std = {k: float(np.std([a[k] for a in per_seed])) for k in per_seed[0]}
    out = {"split": split_name, "aggregate": mean, "aggregate_std": std, "seeds": seeds,
           "seed_aggregates": per_seed, "episodes": episodes[0]}
    if len(seeds) > 1:
        out["seed_episodes"] = episodes
    if forced:  # the ETP agent: the share of episodes whose STOP its decision limit forced
        out["forced_stop_rate"] = forced
        log(f"{split_name}: STOP forced at the decision limit in "
            + ", ".join(f"{100 * f:.1f}%" for f in forced) + " of the episodes")
    write_report(workdir / f"eval_{split_name}.json", out, sort_keys=True)
    name = config.get("name", "policy")
    if len(seeds) > 1:
        rows = {f"{name} seed {s}": a for s, a in zip(seeds, per_seed)}
        table = metrics.format_table(rows | {f"{name} mean": mean, f"{name} std": std})
        log(f"{split_name} ({len(seeds)} seeds):\n{table}")
    else:
        log(f"{split_name}:\n" + metrics.format_table({name: mean}))
    return out


def evaluate_workdir(workdir: str | Path, split_name: str, log=print) -> dict:
    """Evaluates the latest checkpoint of a finished or partial run."""
    workdir = Path(workdir)
    config = load_config(workdir)
    if config is None:
        raise FileNotFoundError(f"{workdir}/config.json not found: not a training workdir")
    train = training_pool(config, log)
    trainer = make_trainer(config, train, workdir, log)
    if Checkpointer(workdir).latest_step() is None:
        raise FileNotFoundError(f"{workdir}/checkpoints holds no checkpoint")
    state = trainer.restore()[0]
    return evaluate_params(config, state.params, split_name, workdir, log=log)
