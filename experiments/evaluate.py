"""Evaluates the latest checkpoint of a training workdir on one split (greedy actions).

  python -m experiments.evaluate --workdir=runs/cma_d --split=val_unseen

Prints the paper's table layout and writes W/eval_<split>.json (aggregates as fractions and,
per episode, the positions, stop_called and the geodesic distances) and W/episodes_<split>.jsonl.gz
(every seed's per-episode scalar records, the input of `experiments.protocol`).
"""

from __future__ import annotations

from absl import app, flags, logging

from experiments.cli import main_for
from phinav_jax.training.run import evaluate_workdir

_WORKDIR = flags.DEFINE_string("workdir", None, "Training workdir.")
_SPLIT = flags.DEFINE_enum("split", "val_unseen", ["train", "val_seen", "val_unseen", "test"],
                           "Split (test: the untouched one, only for the protocol's analysis).")
flags.mark_flag_as_required("workdir")


def _setup() -> None:
    logging.set_verbosity(logging.WARNING)  # orbax logs every save at INFO


main = main_for(lambda: evaluate_workdir(_WORKDIR.value, _SPLIT.value), setup=_setup)


if __name__ == "__main__":
    app.run(main)
