"""The README's main job: build the `small` dataset if absent, train CMA-DAgger on it (the
`cma_dagger` config, resuming if the workdir holds part of the run), and print VLN-CE's metrics
table on val_unseen for the trained policy next to the expert, random and forward-only policies.

  python -m experiments.main [--data_dir=data/small] [--workdir=runs/main] [--split=val_unseen]
  python -m experiments.main --train=False      # the reference policies only

The run lands in --workdir (runs/main under the folder the command runs from; the last lines
print its absolute path). --data_dir is used if it holds a dataset and built there if it is absent
or an empty folder; any other existing folder is refused, nothing in it touched.
"""

from __future__ import annotations

import time
from pathlib import Path

from absl import app, flags

from experiments.cli import input_errors, main_for, reference_rows
from phinav_jax.data.builder import build_dataset, format_stats
from phinav_jax.data.presets import PRESETS, get_preset
from phinav_jax.data.r2r_format import atomic_write_bytes, dumps_json
from phinav_jax.evaluation import metrics
from phinav_jax.training.loops import NaNLoss

_DATA = flags.DEFINE_string("data_dir", "data/small",
                            "Dataset folder (built there if absent or an empty folder).")
_PRESET = flags.DEFINE_enum("preset", "small", sorted(PRESETS), "Preset to build if absent.")
_SPLIT = flags.DEFINE_string("split", "val_unseen", "Split of the table.")
_SEED = flags.DEFINE_integer("seed", 0, "Seed of the random policy and of the training run.")
_TRAIN = flags.DEFINE_bool("train", True, "Train CMA-DAgger (else the reference rows only).")
_WORKDIR = flags.DEFINE_string("workdir", "runs/main", "Workdir of the CMA-DAgger run.")
_OUT = flags.DEFINE_string("out", None, "Optional JSON file for the aggregates.")

__all__ = ["reference_rows", "train_rows", "ensure_dataset", "main"]


def ensure_dataset(data_dir: str, preset: str) -> None:
    """Builds the `preset` dataset into `data_dir` unless one is there already.

    Args:
      data_dir: the dataset folder: a built dataset (kept), absent or an empty folder (built).
      preset: the preset to build.

    Raises:
      FileExistsError: `data_dir` exists and holds something else than a dataset (nothing in
        it is touched).
    """
    path = Path(data_dir)
    if (path / "dataset.json").is_file():
        return
    if path.exists() and not (path.is_dir() and not any(path.iterdir())):
        raise FileExistsError(
            f"--data_dir={data_dir}: {path} exists but is not a dataset (no dataset.json), and "
            "main builds only into a new or empty folder; pick a new --data_dir "
            "(e.g. --data_dir=data/small) or build one with experiments.build_dataset")
    print(f"building the {preset} dataset into {data_dir} ...")
    print(format_stats(build_dataset(get_preset(preset), data_dir, seed=0)))


def train_rows(data_dir: str, workdir: str, split_name: str, seed: int) -> dict[str, dict]:
    """Trains (or resumes, or reloads) CMA-DAgger with the `cma_dagger` small config."""
    from experiments.configs import cma_dagger
    from phinav_jax.training.run import train_and_evaluate

    config = cma_dagger.get_config("small")
    config.data_dir = data_dir
    config.seed = seed
    config.eval.splits = (split_name,)
    # each entry rendered once, not at every update: less training time on a CPU, the numbers
    # as re-rendering's to float rounding (docs/benchmarks.md, "make main's training on the CPU")
    config.trainer.keep_frames = True
    results = train_and_evaluate(config.to_dict(), workdir)
    return {"CMA-DAgger (trained)": results[split_name]["aggregate"]}


def _run() -> None:
    t0 = time.time()
    ensure_dataset(_DATA.value, _PRESET.value)
    rows = reference_rows(_DATA.value, _SPLIT.value, _SEED.value)
    if _TRAIN.value:
        rows |= train_rows(_DATA.value, _WORKDIR.value, _SPLIT.value, _SEED.value)
    print(f"\n{_SPLIT.value} of {_DATA.value} (metrics v{metrics.METRICS_VERSION}: "
          "nDTW as VLN-CE computes it, the any-angle geodesic)")
    print(metrics.format_table(rows))
    if _TRAIN.value:
        print(f"the CMA-DAgger run is in {Path(_WORKDIR.value).resolve()} (evaluate it with "
              f"python -m experiments.evaluate --workdir={_WORKDIR.value})")
    print(f"done in {time.time() - t0:.1f} s")
    if _OUT.value:
        atomic_write_bytes(_OUT.value, dumps_json(metrics.tag_version(rows)))


def main(argv):
    main_for(_run, errors=input_errors() + (NaNLoss,))(argv)


if __name__ == "__main__":
    app.run(main)
