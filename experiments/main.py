"""The README's main job: build the `small` dataset if absent, then evaluate the reference
policies (expert, random, forward-only) on val_unseen and print VLN-CE's metrics table.

  python -m experiments.main [--data_dir=data/small] [--split=val_unseen]
"""

from __future__ import annotations

import time
from pathlib import Path

from absl import app, flags

from phinav_jax.data.builder import build_dataset, format_stats
from phinav_jax.data.dataset import load_split
from phinav_jax.data.presets import PRESETS, get_preset
from phinav_jax.data.r2r_format import atomic_write_bytes, dumps_json
from phinav_jax.evaluation import metrics, rollouts
from phinav_jax.sim.env import EnvConfig, NavEnv

_DATA = flags.DEFINE_string("data_dir", "data/small", "Dataset folder (built if absent).")
_PRESET = flags.DEFINE_enum("preset", "small", sorted(PRESETS), "Preset to build if absent.")
_SPLIT = flags.DEFINE_string("split", "val_unseen", "Split to evaluate.")
_SEED = flags.DEFINE_integer("seed", 0, "Seed of the random policy.")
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
    return {name: rollouts.evaluate(env, split, pol, seed=seed)[0] for name, pol in policies.items()}


def main(argv):
    del argv
    t0 = time.time()
    if not (Path(_DATA.value) / "dataset.json").exists():
        print(f"building the {_PRESET.value} dataset into {_DATA.value} ...")
        print(format_stats(build_dataset(get_preset(_PRESET.value), _DATA.value, seed=0,
                                         overwrite=Path(_DATA.value).exists())))
    rows = reference_rows(_DATA.value, _SPLIT.value, _SEED.value)
    print(f"\n{_SPLIT.value} of {_DATA.value}")
    print(metrics.format_table(rows))
    print(f"done in {time.time() - t0:.1f} s")
    if _OUT.value:
        atomic_write_bytes(_OUT.value, dumps_json(rows))


if __name__ == "__main__":
    app.run(main)
