"""Builds a dataset in R2R-CE's format on procedural houses.

  python -m experiments.build_dataset --preset=small --out_dir=data/small [--style=rxr] [--seed=0]
"""

from __future__ import annotations

import time

from absl import app, flags

from phinav_jax.data.builder import build_dataset
from phinav_jax.data.presets import PRESETS, get_preset

_PRESET = flags.DEFINE_enum("preset", "small", sorted(PRESETS), "Dataset size preset.")
_OUT = flags.DEFINE_string("out_dir", None, "Folder to write (must not exist unless --overwrite).")
_STYLE = flags.DEFINE_enum("style", "r2r", ["r2r", "rxr"], "Instruction style.")
_SEED = flags.DEFINE_integer("seed", 0, "Seed of houses, paths and instructions.")
_OVERWRITE = flags.DEFINE_bool("overwrite", False, "Replace an existing out_dir.")
flags.mark_flag_as_required("out_dir")


def format_stats(stats: dict) -> str:
    lines = [f"dataset preset={stats['preset']} style={stats['style']} seed={stats['seed']} "
             f"vocab={stats['vocab_size']} words"]
    lines.append(f"{'split':<11} {'episodes':>8} {'paths':>6} {'scenes':>6} "
                 f"{'path m (mean±std, min-max)':>28} {'words (mean±std)':>17}")
    for split, s in stats["splits"].items():
        lines.append(
            f"{split:<11} {s['episodes']:>8} {s['paths']:>6} {s['scenes']:>6} "
            f"{s['path_length_mean']:>9.2f} ± {s['path_length_std']:<5.2f} "
            f"{s['path_length_min']:>5.2f}-{s['path_length_max']:<6.2f} "
            f"{s['instruction_words_mean']:>8.1f} ± {s['instruction_words_std']:<5.1f}"
        )
    return "\n".join(lines)


def main(argv):
    del argv
    t0 = time.time()
    stats = build_dataset(get_preset(_PRESET.value), _OUT.value, style=_STYLE.value,
                          seed=_SEED.value, overwrite=_OVERWRITE.value)
    print(format_stats(stats))
    print(f"wrote {_OUT.value} in {time.time() - t0:.1f} s")


if __name__ == "__main__":
    app.run(main)
