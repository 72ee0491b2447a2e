"""nDTW and SDTW of metrics version 1 (every step's position) against version 2 (VLN-CE's path,
consecutive repeats dropped) for the reference policies of experiments/main.py (expert, random,
forward-only) and an agent that only turns in place, on one split (docs/design.md, "Metrics
against VLN-CE").

    PYTHONPATH=. python scripts/ndtw_versions.py --data_dir=/tmp/m_tiny --split=val_unseen

Both versions score the same rollouts (seed 0); TL, NE, OSR, SR and SPL do not change.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jax.numpy as jnp

from phinav_jax.data.dataset import load_split
from phinav_jax.data.r2r_format import DatasetError
from phinav_jax.evaluation import metrics, rollouts
from phinav_jax.sim.env import TURN_LEFT


def compare(data_dir: str, split_name: str, seed: int = 0) -> dict[str, dict[str, float]]:
    """{policy: {ndtw_v1, ndtw_v2, sdtw_v1, sdtw_v2, sr}} (fractions) on one split.

    Args:
        data_dir: A dataset of experiments.build_dataset.
        split_name: The split to roll out on.
        seed: The rollouts' seed.

    Returns:
        Per policy, the mean nDTW and SDTW of both versions and the SR.
    """
    split = load_split(data_dir, split_name)
    env, policies = rollouts.reference_policies(load_split(data_dir, "train"), split)
    policies = {
        **policies,
        "spin in place": lambda state, key: jnp.int32(TURN_LEFT),
    }
    out = {}
    for name, policy in policies.items():
        new, _, run = rollouts.evaluate(env, split, policy, seed=seed)
        old = metrics.aggregate(metrics.episode_metrics(
            positions=run["path"], path_len=run["path_len"],
            geodesic_to_goal=run["geodesic_to_goal"],
            start_geodesic=run["geodesic_to_goal"][:, 0], stop_called=run["stop_called"],
            reference=split.reference, reference_len=split.reference_len,
            every_step_ndtw=True))
        out[name] = {"ndtw_v1": old["ndtw"], "ndtw_v2": new["ndtw"], "sdtw_v1": old["sdtw"],
                     "sdtw_v2": new["sdtw"], "sr": new["sr"]}
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data_dir", required=True, help="A dataset of experiments.build_dataset.")
    parser.add_argument("--split", default="val_unseen")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    if not (Path(args.data_dir) / "dataset.json").is_file():
        print(f"error: --data_dir={args.data_dir!r} is not a dataset (no dataset.json); build one "
              "with python -m experiments.build_dataset", file=sys.stderr)
        sys.exit(1)
    try:
        rows = compare(args.data_dir, args.split, args.seed)
    except (DatasetError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(1)
    print(f"{args.split} of {args.data_dir} (seed {args.seed}), percentages")
    print(f"{'policy':<14} {'nDTW v1':>8} {'nDTW v2':>8} {'SDTW v1':>8} {'SDTW v2':>8} {'SR':>7}")
    for name, r in rows.items():
        print(f"{name:<14} {100 * r['ndtw_v1']:8.2f} {100 * r['ndtw_v2']:8.2f} "
              f"{100 * r['sdtw_v1']:8.2f} {100 * r['sdtw_v2']:8.2f} {100 * r['sr']:7.2f}")


if __name__ == "__main__":
    main()
