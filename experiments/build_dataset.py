"""Builds a dataset in R2R-CE's format on procedural houses.

  python -m experiments.build_dataset --preset=small --out_dir=data/small [--style=rxr] [--seed=0]
  python -m experiments.build_dataset --out_dir=data/small --augment_only   # adds train_aug

--out_dir must be absent or an empty folder; --overwrite replaces a dataset already there (a
folder with dataset.json) and nothing else. An existing path is refused in one line.
"""

from __future__ import annotations

import time

from absl import app, flags

from experiments.cli import main_for

from phinav_jax.data.builder import build_augmentation, build_dataset, format_stats
from phinav_jax.data.presets import PRESETS, get_preset

_PRESET = flags.DEFINE_enum("preset", "small", sorted(PRESETS), "Dataset size preset.")
_OUT = flags.DEFINE_string("out_dir", None, "Folder to write (absent or empty, or a dataset "
                           "with --overwrite).")
_STYLE = flags.DEFINE_enum("style", "r2r", ["r2r", "rxr"], "Instruction style.")
_SEED = flags.DEFINE_integer("seed", 0, "Seed of houses, paths and instructions.")
_OVERWRITE = flags.DEFINE_bool("overwrite", False, "Replace the dataset in out_dir (only a "
                               "folder with dataset.json is replaced).")
_AUG = flags.DEFINE_bool("augment_only", False,
                         "Add the augmentation split train_aug to the built dataset in out_dir.")
_AUG_PATHS = flags.DEFINE_float("aug_paths_per_train_path", 2.0,
                                "Augmentation paths per train path (one instruction each).")
_AUG_SEED = flags.DEFINE_integer("aug_seed", 1, "Seed of the augmentation paths and texts.")
flags.mark_flag_as_required("out_dir")


def _run() -> None:
    t0 = time.time()
    if _AUG.value:
        build_augmentation(_OUT.value, _AUG_PATHS.value, _AUG_SEED.value,
                           overwrite=_OVERWRITE.value)
        print(f"wrote {_OUT.value}/train_aug/train_aug.json.gz in {time.time() - t0:.1f} s")
        return
    stats = build_dataset(get_preset(_PRESET.value), _OUT.value, style=_STYLE.value,
                          seed=_SEED.value, overwrite=_OVERWRITE.value)
    print(format_stats(stats))
    print(f"wrote {_OUT.value} in {time.time() - t0:.1f} s")


main = main_for(_run)


if __name__ == "__main__":
    app.run(main)
