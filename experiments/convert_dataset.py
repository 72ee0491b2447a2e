"""Converts a dataset of format version 1 into the current one (2): VLN-CE's layout, habitat's
vocabulary spelling, gt `locations` and `reference_path` without consecutive repeats.

  python -m experiments.convert_dataset --data_dir=data/small --out_dir=data/small_v2

Version 1 kept `{split}.json.gz` and `{split}_gt.json.gz` flat in the dataset folder, spelled the
special tokens `<PAD>`, `<UNK>`, `<BOS>`, `<EOS>` and stored a gt position per action. The
conversion writes `{split}/{split}.json.gz` and `{split}/{split}_gt.json.gz`, respells the tokens
(their indices, and so every `instruction_tokens`, stay the same), drops the repeated positions,
copies `scenes/` and every other file unchanged and sets `format_version` to 2. The input is
only read; the output goes to a hidden sibling folder first and is renamed into place, and an
existing `--out_dir` is refused.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

from absl import app, flags

from experiments.cli import fail, main_for
from phinav_jax.data.dataset import parse_vocab
from phinav_jax.data.r2r_format import (
    AUG_SPLIT,
    FORMAT_VERSION,
    SPLITS,
    DatasetError,
    atomic_write_bytes,
    drop_repeats,
    dumps_json,
    read_episodes,
    read_gt,
    split_files,
    write_json_gz,
)

# Defined only where no script imported beside this one (a test process) defined them first.
if "data_dir" not in flags.FLAGS:
    flags.DEFINE_string("data_dir", None, "The dataset to convert (read only).")
if "out_dir" not in flags.FLAGS:
    flags.DEFINE_string("out_dir", None, "The folder to write (must not exist).")


def convert_dataset(data_dir: str | os.PathLike, out_dir: str | os.PathLike,
                    log=print) -> dict[str, int]:
    """Writes the format version 1 dataset `data_dir` as a version 2 dataset at `out_dir`.

    Args:
      data_dir: a dataset built with format_version 1; never modified.
      out_dir: where the converted dataset goes; must not exist.
      log: called with one line per split.

    Returns:
      {split: number of episodes} of the splits converted.

    Raises:
      DatasetError: a missing or malformed input, one of another version, or an existing out_dir.
    """
    src, dst = Path(data_dir), Path(out_dir)
    manifest_path = src / "dataset.json"
    if not manifest_path.is_file():
        raise DatasetError(f"{manifest_path}: not found; --data_dir must be a dataset folder")
    if dst.exists():
        raise DatasetError(f"{dst}: already exists; pass a new --out_dir (nothing is overwritten)")
    if dst.resolve().is_relative_to(src.resolve()):
        raise DatasetError(f"{dst}: is inside --data_dir {src}; pass a folder outside it")
    try:
        manifest = json.loads(manifest_path.read_text())
        version = manifest["format_version"]
    except (json.JSONDecodeError, KeyError, TypeError) as e:
        raise DatasetError(f"{manifest_path}: malformed manifest ({type(e).__name__}: {e})") from e
    if version == FORMAT_VERSION:
        raise DatasetError(f"{manifest_path}: field 'format_version': already {FORMAT_VERSION}, "
                           "nothing to convert")
    if version != 1:
        raise DatasetError(f"{manifest_path}: field 'format_version': {version!r}; this command "
                           "converts version 1")
    tmp = dst.parent / f".{dst.name}.partial-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)  # our own leftover: the same name and process id
    tmp.mkdir(parents=True)
    counts = {}
    try:
        done: set[Path] = set()
        for split in SPLITS + (AUG_SPLIT,):
            ep_path, gt_path = split_files(src, split)
            if not ep_path.exists() and split == AUG_SPLIT:
                continue  # train_aug is optional
            episodes, vocab_json = read_episodes(src, split)
            vocab = parse_vocab(vocab_json, ep_path)
            gt = read_gt(src, split)
            for ep in episodes:
                ep["reference_path"] = drop_repeats(ep["reference_path"])
            for g in gt.values():
                g["locations"] = drop_repeats(g["locations"])
            write_json_gz(tmp / split / f"{split}_gt.json.gz", gt)
            write_json_gz(tmp / split / f"{split}.json.gz",
                          {"episodes": episodes, "instruction_vocab": vocab.to_json()})
            done |= {ep_path, gt_path}
            counts[split] = len(episodes)
            log(f"{split}: {len(episodes)} episodes, {len(gt)} gt records")
        for entry in sorted(src.iterdir()):  # scenes/ and everything else, as they are
            if entry in done or entry.name == "dataset.json":
                continue
            if entry.is_dir():
                shutil.copytree(entry, tmp / entry.name, symlinks=True)
            else:
                shutil.copy2(entry, tmp / entry.name, follow_symlinks=False)
        atomic_write_bytes(tmp / "dataset.json",
                           dumps_json({**manifest, "format_version": FORMAT_VERSION}))
        os.replace(tmp, dst)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)
    return counts


def _run() -> None:
    data_dir, out_dir = flags.FLAGS.data_dir, flags.FLAGS.out_dir
    if not data_dir or not out_dir:
        fail("--data_dir and --out_dir are both needed: --data_dir=OLD_DATASET --out_dir=NEW")
    counts = convert_dataset(data_dir, out_dir)
    print(f"wrote {out_dir} (format_version {FORMAT_VERSION}, "
          f"{sum(counts.values())} episodes in {len(counts)} splits)")


main = main_for(_run)

if __name__ == "__main__":
    app.run(main)
