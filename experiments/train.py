"""Trains a policy, then evaluates it on val_seen and val_unseen.

  python -m experiments.train --config=experiments/configs/cma_dagger.py --workdir=runs/cma_d
  python -m experiments.train --workdir=runs/cma_d          # resume with the saved config
  python -m experiments.train --config=experiments/configs/cma_dagger.py:tiny --workdir=W \
      --config.trainer.iterations=1
  python -m experiments.train --config=experiments/configs/cma_dagger.py --workdir=W \
      --config.mesh.devices=0                                # all GPUs (docs/multi_gpu.md)

Checkpoints (orbax), config.json and vocab.json go into the workdir; metrics per iteration into
metrics.jsonl and TensorBoard (tb/); evaluation into eval_<split>.json. config.json is written
once the run has started (dataset loaded, trainer built), so a start that fails on bad input can
be rerun corrected in the same workdir; its paths are stored so that the run can be resumed and
evaluated from any directory (phinav_jax/training/run.py). Bad input is one `error:` line.
"""

from __future__ import annotations

import sys
from pathlib import Path

import jax
import ml_collections
from absl import app, flags, logging
from ml_collections import config_flags

from experiments.cli import fail, input_errors
from phinav_jax.training.run import load_run_config, train_and_evaluate
from phinav_jax.training.loops import NaNLoss

_CONFIG = config_flags.DEFINE_config_file("config", None, "Config file (see experiments/configs).",
                                          lock_config=True)
_WORKDIR = flags.DEFINE_string("workdir", None, "Run folder: checkpoints, logs, evaluations.")
flags.mark_flag_as_required("workdir")


def _config_arg(argv: list[str]) -> str | None:
    """The value of --config in `argv` (`--config=F[:args]` or `--config F[:args]`), if any."""
    for i, a in enumerate(argv[1:], start=1):
        if a.startswith("--config="):
            return a[len("--config="):]
        if a == "--config" and i + 1 < len(argv):
            return argv[i + 1]
    return None


def _last_error_line(e: BaseException) -> str:
    """A config file's own error, from the traceback text ml_collections puts in its message."""
    lines = [x.strip() for x in str(e).splitlines() if x.strip() and x.strip() != ")"]
    errors = [x for x in lines if x.split(":")[0].endswith(("Error", "Exception"))]
    return errors[-1] if errors else (lines[-1] if lines else type(e).__name__)


def parse_flags(argv: list[str]) -> list[str]:
    """absl's parsing, with a missing config file, a config file that fails and an override of
    a key the config does not have each reported in one line."""
    value = _config_arg(argv)
    if value is not None:
        path = value.split(":", 1)[0]
        if not Path(path).is_file():
            fail(f"--config={value}: config file {path} not found; give one of "
                 "experiments/configs/*.py (e.g. --config=experiments/configs/cma_dagger.py)", 2)
    try:
        return flags.FLAGS(argv)
    except (AttributeError, KeyError, flags.Error) as e:
        bad = [a.split("=")[0] for a in argv[1:] if a.startswith("--config.")]
        if "Error whilst parsing config file" in str(e):
            fail(f"--config={value}: the config file failed: {_last_error_line(e)}", 2)
        fail(f"bad config override ({type(e).__name__}: {e}); overrides "
             f"given: {', '.join(bad) or 'none'}; see experiments/configs/common.py for the keys",
             2)


def main(argv):
    del argv
    logging.set_verbosity(logging.WARNING)  # orbax logs every save at INFO
    errors = input_errors() + (NaNLoss, ValueError, OSError)
    # DatasetError and ConfigMismatch are ValueErrors too; ValueError also covers bad
    # phinav names (speaker, scorer, mode, lambda_mode) and a navclip of another vocabulary.
    # OSError: a missing file, or a full or read-only workdir (checkpoint.WorkdirError).
    try:
        config = _CONFIG.value
        if config is None:
            try:
                config = ml_collections.ConfigDict(load_run_config(_WORKDIR.value))
            except FileNotFoundError:
                fail(f"--config is needed: {_WORKDIR.value} holds no run to resume "
                     "(no config.json); e.g. --config=experiments/configs/cma_dagger.py")
        if config.get("mesh", {}).get("distributed", False):
            # Several hosts: before any other JAX call, so that jax.devices() lists every
            # host's devices (the coordinator and process ids come from the cluster's env).
            jax.distributed.initialize()
        train_and_evaluate(config.to_dict(), _WORKDIR.value)
    except errors as e:
        print(f"error: {' '.join(str(e).split())}", file=sys.stderr)
        sys.exit(1)


if __name__ == "__main__":
    app.run(main, flags_parser=parse_flags)
