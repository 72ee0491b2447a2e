"""Trains a policy, then evaluates it on val_seen and val_unseen.

  python -m experiments.train --config=experiments/configs/cma_dagger.py --workdir=runs/cma_d
  python -m experiments.train --workdir=runs/cma_d          # resume with the saved config
  python -m experiments.train --config=experiments/configs/cma_dagger.py:tiny --workdir=W \
      --config.trainer.iterations=1
  python -m experiments.train --config=experiments/configs/cma_dagger.py --workdir=W \
      --config.mesh.devices=0                                # all GPUs (docs/multi_gpu.md)

Checkpoints (orbax) and config.json go into the workdir; metrics per iteration into
metrics.jsonl and TensorBoard (tb/); evaluation into eval_<split>.json.
"""

from __future__ import annotations

import sys

import jax
import ml_collections
from absl import app, flags, logging
from ml_collections import config_flags

from phinav_jax.data.r2r_format import DatasetError
from phinav_jax.training.checkpoint import ConfigMismatch, load_config
from phinav_jax.training.run import train_and_evaluate
from phinav_jax.training.trainer import NaNLoss

_CONFIG = config_flags.DEFINE_config_file("config", None, "Config file (see experiments/configs).",
                                          lock_config=True)
_WORKDIR = flags.DEFINE_string("workdir", None, "Run folder: checkpoints, logs, evaluations.")
flags.mark_flag_as_required("workdir")


def parse_flags(argv: list[str]) -> list[str]:
    """absl's parsing, with an override of a key the config does not have reported in a line."""
    try:
        return flags.FLAGS(argv)
    except (AttributeError, KeyError, flags.Error) as e:
        bad = [a.split("=")[0] for a in argv[1:] if a.startswith("--config.")]
        print(f"error: bad config override ({type(e).__name__}: {e}); overrides given: "
              f"{', '.join(bad) or 'none'}; see experiments/configs/common.py for the keys",
              file=sys.stderr)
        sys.exit(2)


def main(argv):
    del argv
    logging.set_verbosity(logging.WARNING)  # orbax logs every save at INFO
    config = _CONFIG.value
    if config is None:
        saved = load_config(_WORKDIR.value)
        if saved is None:
            raise app.UsageError(f"--config is needed: {_WORKDIR.value}/config.json not found")
        config = ml_collections.ConfigDict(saved)
    if config.get("mesh", {}).get("distributed", False):
        # Several hosts: before any other JAX call, so that jax.devices() lists every host's
        # devices (the coordinator and process ids come from the cluster's environment).
        jax.distributed.initialize()
    try:
        train_and_evaluate(config.to_dict(), _WORKDIR.value)
    except (DatasetError, ConfigMismatch, NaNLoss, OSError, ValueError) as e:
        # DatasetError and ConfigMismatch are ValueErrors too; ValueError also covers bad
        # phinav names (speaker, scorer, mode, lambda_mode) and a navclip of another vocabulary.
        # OSError: a missing file, or a full or read-only workdir (checkpoint.WorkdirError).
        print(f"error: {e}", file=sys.stderr)
        sys.exit(1)


if __name__ == "__main__":
    app.run(main, flags_parser=parse_flags)
