"""From a config (ml_collections, as a plain dict) to a trainer and an evaluation: the testable core
of `experiments/train.py` and `experiments/evaluate.py`."""

from __future__ import annotations

import platform
import subprocess
import time
from pathlib import Path

import jax

from phinav_jax.data.dataset import load_split
from phinav_jax.evaluation import metrics, rollouts
from phinav_jax.policy import cma
from phinav_jax.scenes.mjcf import CameraConfig
from phinav_jax.sim.env import EnvConfig, NavEnv
from phinav_jax.training.checkpoint import Checkpointer, load_config, save_config
from phinav_jax.training.rollout import make_greedy_eval
from phinav_jax.training.trainer import Trainer, TrainerConfig, cma_policy, write_json


def _configs(config: dict, vocab_size: int):
    policy = dict(config["policy"])
    for k in ("rgb_channels", "depth_channels"):
        policy[k] = tuple(policy[k])
    pc = cma.CMAConfig(vocab_size=vocab_size, **policy)
    e = config["env"]
    env_cfg = EnvConfig(camera=CameraConfig(e["width"], e["height"]), views=e["views"],
                        caster=e["caster"], semantic=False)
    tc = TrainerConfig(seed=config["seed"], **config["trainer"])
    return pc, env_cfg, tc


def commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, check=True, cwd=Path(__file__).parent).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def train_and_evaluate(config: dict, workdir: str | Path, log=print) -> dict:
    """Trains (or resumes) the run in `workdir`, then evaluates it on the config's eval splits."""
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    save_config(workdir, config)
    train = load_split(config["data_dir"], "train")
    pc, env_cfg, tc = _configs(config, len(train.vocab))
    t0 = time.time()
    trainer = Trainer(tc, pc, env_cfg, train, workdir, log=log)
    state = trainer.run()
    wall = time.time() - t0
    log(f"trained in {wall:.1f} s ({int(state.step)} updates)")
    results = {}
    for split in config["eval"]["splits"]:
        results[split] = evaluate_params(config, state.params, split, workdir, log=log)
    write_json(workdir / "run.json", {"train_wall_s": wall, "device": jax.devices()[0].device_kind,
                                      "platform": platform.platform(), "commit": commit(),
                                      "updates": int(state.step)})
    return results


def evaluate_params(config: dict, params, split_name: str, workdir: Path, log=print) -> dict:
    split = load_split(config["data_dir"], split_name)
    pc, env_cfg, _ = _configs(config, len(split.vocab))
    m = split.manifest
    env = NavEnv(m.budget, env_cfg, agent_radius=m.agent_radius)
    eval_fn = make_greedy_eval(env, cma_policy(pc))
    agg, per, run = rollouts.evaluate_policy(env, split, eval_fn, params,
                                             batch_size=config["eval"]["batch_size"])
    write_json(workdir / f"eval_{split_name}.json",
               {"split": split_name, "aggregate": agg,
                "episodes": rollouts.episode_records(split, run, per)})
    log(f"{split_name}:\n" + metrics.format_table({config.get("name", "policy"): agg}))
    return agg


def evaluate_workdir(workdir: str | Path, split_name: str, log=print) -> dict:
    """Evaluates the latest checkpoint of a finished or partial run."""
    workdir = Path(workdir)
    config = load_config(workdir)
    if config is None:
        raise FileNotFoundError(f"{workdir}/config.json not found: not a training workdir")
    train = load_split(config["data_dir"], "train")
    pc, env_cfg, tc = _configs(config, len(train.vocab))
    trainer = Trainer(tc, pc, env_cfg, train, workdir, log=log)
    if Checkpointer(workdir).latest_step() is None:
        raise FileNotFoundError(f"{workdir}/checkpoints holds no checkpoint")
    state, _, _ = trainer.restore()
    return evaluate_params(config, state.params, split_name, workdir, log=log)
