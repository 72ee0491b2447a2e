"""Evaluates the latest checkpoint of a training workdir on one split (greedy actions).

  python -m experiments.evaluate --workdir=runs/cma_d --split=val_unseen

Prints the paper's table layout and writes W/eval_<split>.json (aggregates as fractions and,
per episode, the positions, stop_called and the geodesic distances).
"""

from __future__ import annotations

import sys

from absl import app, flags, logging

from phinav_jax.data.r2r_format import DatasetError
from phinav_jax.training.run import evaluate_workdir

_WORKDIR = flags.DEFINE_string("workdir", None, "Training workdir.")
_SPLIT = flags.DEFINE_enum("split", "val_unseen", ["train", "val_seen", "val_unseen"], "Split.")
flags.mark_flag_as_required("workdir")


def main(argv):
    del argv
    logging.set_verbosity(logging.WARNING)  # orbax logs every save at INFO
    try:
        evaluate_workdir(_WORKDIR.value, _SPLIT.value)
    except (DatasetError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(1)


if __name__ == "__main__":
    app.run(main)
