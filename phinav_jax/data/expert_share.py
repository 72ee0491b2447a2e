"""The share of the train split's expert episodes an asset (the learned speaker, navclip, the
waypoint predictor) was trained on, recorded beside it as ASSET/expert_share.json (paper Sec. 4.4,
sample efficiency: a Phi-Nav arm at 50/70/90% must use assets trained on its own share only).

`record` writes the share, the subset seed and the episode ids; `read` an asset's record (an
asset folder without one was trained before the record existed, on the whole train split:
share 1); `check_asset` refuses an asset trained on another subset than the run that uses it.
The subset itself is the agent's own draw (`training.run.expert_subset`, through the train
scripts' --share flag: `experiments.expert_share`).
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Sequence
from pathlib import Path

import jax
import numpy as np

from phinav_jax.data.dataset import SplitData
from phinav_jax.data.r2r_format import atomic_write_bytes

SHARE_FILE = "expert_share.json"


class ShareError(ValueError):
    """An asset trained on other expert episodes than the arm or run that uses it."""


def houses_of(split: SplitData) -> SplitData:
    """`split` with only the houses its episodes visit (an asset trained on random poses of the
    houses, the waypoint predictor, sees no house outside the share); the episodes' scene
    indices renumbered."""
    used = np.unique(split.scene_index)  # [S'] increasing
    if len(used) == len(split.houses):
        return split
    remap = np.full(len(split.houses), -1, np.int32)
    remap[used] = np.arange(len(used), dtype=np.int32)
    return dataclasses.replace(split, houses=[split.houses[int(i)] for i in used],
                               scenes=jax.tree.map(lambda x: x[used], split.scenes),
                               scene_index=remap[split.scene_index])


def record(out: str | os.PathLike, episode_ids: Sequence[int], share: float, subset_seed: int,
           of: int) -> dict:
    """Writes OUT/expert_share.json for an asset trained on the episodes `episode_ids` (`of`:
    the train split's episodes) and returns it."""
    doc = {"share": float(share), "subset_seed": int(subset_seed), "episodes": len(episode_ids),
           "of": int(of), "episode_ids": sorted(int(e) for e in episode_ids)}
    Path(out).mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(Path(out) / SHARE_FILE, (json.dumps(doc) + "\n").encode())
    return doc


def read(asset_dir: str | os.PathLike) -> dict:
    """An asset's expert_share.json; an asset without one was trained on the whole train split
    (the train scripts before --share): share 1, "recorded" False."""
    path = Path(asset_dir) / SHARE_FILE
    if not path.is_file():
        return {"share": 1.0, "subset_seed": 0, "recorded": False}
    try:
        doc = json.loads(path.read_text())
        share, seed = float(doc["share"]), int(doc["subset_seed"])
    except (ValueError, KeyError, TypeError) as e:
        raise ShareError(f"{path}: not an expert_share.json ({e}); retrain the asset") from e
    return {**doc, "share": share, "subset_seed": seed, "recorded": True}


def check_asset(asset_dir: str | os.PathLike, share: float, subset_seed: int,
                what: str) -> dict:
    """Raises ShareError unless the asset in `asset_dir` was trained on the subset (`share`,
    `subset_seed`) of the run that uses it (`what` names the asset and the run). Returns the
    asset's record."""
    rec = read(asset_dir)
    if share >= 1.0 and rec["share"] >= 1.0:
        return rec
    fix = (f"retrain it with --share={share:g} --subset_seed={subset_seed} (the run's "
           "expert.fraction and expert.subset_seed)")
    if rec["share"] > share:
        raise ShareError(f"{what}: {asset_dir} was trained on {100 * rec['share']:g}% of the "
                         f"expert episodes, more than the {100 * share:g}% the run allows; {fix}")
    if rec["share"] != share or rec["subset_seed"] != subset_seed:
        raise ShareError(f"{what}: {asset_dir} was trained on another subset of the expert "
                         f"episodes ({100 * rec['share']:g}%, subset_seed {rec['subset_seed']}) "
                         f"than the run's ({100 * share:g}%, subset_seed {subset_seed}); {fix}")
    return rec
