"""Evaluates the latest checkpoint of a training workdir on one split (greedy actions), on the
run's own dataset or on any other of the same format (another seed, preset or RxR style), with
the expert, random and forward-only policies of that dataset beside it.

  python -m experiments.evaluate --workdir=runs/cma_d --split=val_unseen
  python -m experiments.evaluate --workdir=runs/main --data_dir=data/seed991 --split=val_unseen

On its own dataset it writes W/eval_<split>.json (aggregates as fractions and, per episode, the
positions, stop_called and the geodesic distances) and W/episodes_<split>.jsonl.gz (every seed's
per-episode scalar records, the input of `experiments.protocol`). On another dataset (--data_dir) the
instructions are re-encoded from their text through the run's vocabulary (W/vocab.json, or the
train split's of the run's own dataset for runs made before it was saved): words it lacks map to
the unknown token and instructions longer than the run's token width are truncated, both counted
in the output line and in the report, W/eval_<split>.<dataset name>-<hash>.json (never the run's
own eval_<split>.json). Works from any directory (phinav_jax/training/run.py says how a run's
paths are stored). `--split=test` is the untouched split: only for the protocol's analysis.
"""

from __future__ import annotations

from absl import app, flags

from experiments.cli import main_for, reference_rows
from phinav_jax.evaluation import metrics
from phinav_jax.training.run import evaluate_workdir, load_run_config

_WORKDIR = flags.DEFINE_string("workdir", None, "Training workdir.")
_SPLIT = flags.DEFINE_enum("split", "val_unseen", ["train", "val_seen", "val_unseen", "test"],
                           "Split (test: the untouched one, only for the protocol's analysis).")
_DATA = flags.DEFINE_string("data_dir", None, "Another dataset of the same format to evaluate on "
                            "(default: the run's own).")
_REFS = flags.DEFINE_bool("references", True, "Also the expert, random and forward-only rows of "
                          "the same dataset and split.")
_SEED = flags.DEFINE_integer("seed", 0, "Seed of the random policy's row.")
flags.mark_flag_as_required("workdir")


def _run() -> None:
    report = evaluate_workdir(_WORKDIR.value, _SPLIT.value, data_dir=_DATA.value)
    if not _REFS.value:
        return
    config = load_run_config(_WORKDIR.value)
    data_dir = _DATA.value or config["data_dir"]
    name = config.get("name", "policy")
    rows = {f"{name} (this run)": report["aggregate"]}
    rows |= reference_rows(data_dir, _SPLIT.value, _SEED.value)
    print(f"\n{_SPLIT.value} of {data_dir}")
    print(metrics.format_table(rows))


main = main_for(_run)


if __name__ == "__main__":
    app.run(main)
