"""The train scripts' `--share` and `--subset_seed` flags (experiments.train_speaker,
train_navclip, train_waypoints): the share of the train split's expert episodes an asset is
trained on, drawn as the agent's training draws it (`phinav_jax.training.run.expert_subset`, as
`--config.expert.fraction` / `--config.expert.subset_seed` do), recorded beside the asset by
`phinav_jax.data.expert_share.record` (OUT/expert_share.json).
"""

from __future__ import annotations

import os

from absl import app, flags

from phinav_jax.data import expert_share
from phinav_jax.data.dataset import SplitData
from phinav_jax.data.expert_share import ShareError
from phinav_jax.training.run import expert_subset

SHARE = flags.DEFINE_float("share", 1.0, "The share of the train split's expert episodes to train "
                           "on, in (0, 1]: the subset the agent's --config.expert.fraction draws.")
SUBSET_SEED = flags.DEFINE_integer("subset_seed", 0, "The subset's seed (the agent's "
                                   "--config.expert.subset_seed).")


def select(train: SplitData, share: float, subset_seed: int) -> SplitData:
    """The share of `train`'s expert episodes, drawn as the agent's training draws it."""
    if not 0.0 < share <= 1.0:
        raise ShareError(f"--share={share}: must be in (0, 1]")
    return expert_subset(train, share, subset_seed)


def from_flags(train: SplitData) -> SplitData:
    """`select` with --share and --subset_seed (a bad share is a usage error)."""
    try:
        return select(train, SHARE.value, SUBSET_SEED.value)
    except ShareError as e:
        raise app.UsageError(str(e)) from e


def record(out: str | os.PathLike, subset: SplitData, of: int) -> dict:
    """OUT/expert_share.json for an asset trained on `subset` with --share and --subset_seed."""
    return expert_share.record(out, [e["episode_id"] for e in subset.episodes], SHARE.value,
                               SUBSET_SEED.value, of)
