"""The README's main job: build the `small` dataset if absent, train CMA-DAgger on it (the
`cma_dagger` config, resuming if the workdir holds part of the run), and print VLN-CE's metrics
table on val_unseen for the trained policy next to the expert, random and forward-only policies.

  python -m experiments.main [--data_dir=data/small] [--workdir=runs/main] [--split=val_unseen]
  python -m experiments.main --train=False      # the reference policies only
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

from absl import app, flags, logging

from phinav_jax.data.builder import build_dataset, format_stats
from phinav_jax.data.dataset import load_split
from phinav_jax.data.presets import PRESETS, get_preset
from phinav_jax.data.r2r_format import DatasetError, atomic_write_bytes, dumps_json
from phinav_jax.evaluation import metrics, rollouts
from phinav_jax.sim.env import EnvConfig, NavEnv
from phinav_jax.training.checkpoint import ConfigMismatch
from phinav_jax.training.trainer import NaNLoss

_DATA = flags.DEFINE_string("data_dir", "data/small", "Dataset folder (built if absent).")
_PRESET = flags.DEFINE_enum("preset", "small", sorted(PRESETS), "Preset to build if absent.")
_SPLIT = flags.DEFINE_string("split", "val_unseen", "Split of the table.")
_SEED = flags.DEFINE_integer("seed", 0, "Seed of the random policy and of the training run.")
_TRAIN = flags.DEFINE_bool("train", True, "Train CMA-DAgger (else the reference rows only).")
_WORKDIR = flags.DEFINE_string("workdir", "runs/main", "Workdir of the CMA-DAgger run.")
_OUT = flags.DEFINE_string("out", None, "Optional JSON file for the aggregates.")


def reference_rows(data_dir: str, split_name: str, seed: int = 0) -> dict[str, dict[str, float]]:
    """Aggregate metrics of the expert, random and forward-only policies on one split."""
    train = load_split(data_dir, "train")
    split = load_split(data_dir, split_name)
    m = split.manifest
    env = NavEnv(m.budget, EnvConfig(render=False, grid_resolution=m.grid_resolution),
                 agent_radius=m.agent_radius)
    probs, n_fwd = rollouts.train_action_stats(train)
    policies = {
        "expert": rollouts.expert_policy(env),
        "random": rollouts.random_policy(probs),
        "forward-only": rollouts.forward_only_policy(n_fwd),
    }
    return {name: rollouts.evaluate(env, split, pol, seed=seed)[0]
            for name, pol in policies.items()}


def train_rows(data_dir: str, workdir: str, split_name: str, seed: int) -> dict[str, dict]:
    """Trains (or resumes, or reloads) CMA-DAgger with the `cma_dagger` small config."""
    from experiments.configs import cma_dagger
    from phinav_jax.training.run import train_and_evaluate

    config = cma_dagger.get_config("small")
    config.data_dir = data_dir
    config.seed = seed
    config.eval.splits = (split_name,)
    results = train_and_evaluate(config.to_dict(), workdir)
    return {"CMA-DAgger (trained)": results[split_name]["aggregate"]}


def main(argv):
    del argv
    logging.set_verbosity(logging.WARNING)  # orbax logs every save at INFO
    t0 = time.time()
    try:
        if not (Path(_DATA.value) / "dataset.json").exists():
            print(f"building the {_PRESET.value} dataset into {_DATA.value} ...")
            print(format_stats(build_dataset(get_preset(_PRESET.value), _DATA.value, seed=0,
                                             overwrite=Path(_DATA.value).exists())))
        rows = reference_rows(_DATA.value, _SPLIT.value, _SEED.value)
        if _TRAIN.value:
            rows |= train_rows(_DATA.value, _WORKDIR.value, _SPLIT.value, _SEED.value)
    except (DatasetError, ConfigMismatch, NaNLoss) as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(1)
    print(f"\n{_SPLIT.value} of {_DATA.value}")
    print(metrics.format_table(rows))
    print(f"done in {time.time() - t0:.1f} s")
    if _OUT.value:
        atomic_write_bytes(_OUT.value, dumps_json(rows))


if __name__ == "__main__":
    app.run(main)
