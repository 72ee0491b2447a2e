"""The shared base of the training configs: VLN-CE's CMA and DAgger defaults, sized by preset.

`get_config("small")` (the default) is sized for the `small` dataset on a CPU; `"tiny"` for tests;
`"r2r"` uses VLN-CE's own numbers (10 iterations of 5,000 episodes, 4 epochs, batch 5).

The trainer's, Phi-Nav's and the mesh's settings and their defaults are those of the dataclasses
that read them (`TrainerConfig`, `PhiNavConfig`, `MeshConfig`): taken from there, with only the
sizes of a preset set here.
"""

from __future__ import annotations

import dataclasses

import ml_collections

from phinav_jax.training.hindsight import PhiNavConfig
from phinav_jax.training.sharding import MeshConfig
from phinav_jax.training.trainer import TrainerConfig

# TrainerConfig's fields set elsewhere in the config: the seeds at the top, phinav and mesh apart.
NOT_TRAINER = ("seed", "num_seeds", "phinav", "mesh")


def defaults(cls, skip: tuple[str, ...] = ()) -> dict:
    """The fields of a config dataclass and their defaults, as a ConfigDict's dict."""
    return {f.name: getattr(cls(), f.name) for f in dataclasses.fields(cls) if f.name not in skip}

SIZES = {
    # data_dir, width, iterations, update_size, epochs, batch, rollout_steps, policy size
    "tiny": ("data/tiny", 16, 2, 8, 1, 4, 60, "tiny"),
    "small": ("data/small", 32, 6, 150, 2, 8, 100, "small"),
    "r2r": ("data/r2r", 64, 10, 5000, 4, 5, 500, "full"),
}
POLICY = {
    "tiny": dict(embed_dim=16, instruction_hidden=16, rgb_channels=(8, 16, 16),
                 depth_channels=(4, 8, 8), rgb_dim=32, depth_dim=16, action_embed_dim=8,
                 hidden_size=32),
    "small": dict(embed_dim=32, instruction_hidden=64, rgb_channels=(16, 32, 32),
                  depth_channels=(8, 16, 16), rgb_dim=64, depth_dim=32, action_embed_dim=16,
                  hidden_size=128),
    "full": dict(embed_dim=50, instruction_hidden=128, rgb_channels=(32, 64, 64),
                 depth_channels=(16, 32, 32), rgb_dim=256, depth_dim=128, action_embed_dim=32,
                 hidden_size=512),
}


def base_config(size: str = "small") -> ml_collections.ConfigDict:
    if size not in SIZES:
        raise ValueError(f"unknown config size {size!r}; expected one of {sorted(SIZES)}")
    data_dir, width, iterations, update_size, epochs, batch, steps, policy = SIZES[size]
    c = ml_collections.ConfigDict()
    c.size = size
    c.data_dir = data_dir
    c.seed = 0
    c.num_seeds = 1  # K > 1: seeds seed..seed+K-1 in one compiled program; mean and std reported
    c.env = ml_collections.ConfigDict(dict(width=width, height=width, views="mono",
                                           caster="house"))
    c.policy = ml_collections.ConfigDict(dict(POLICY[policy], use_progress_monitor=False))
    c.trainer = ml_collections.ConfigDict(dict(
        defaults(TrainerConfig, NOT_TRAINER), batch_size=batch, rollout_steps=steps,
        iterations=iterations, epochs=epochs, update_size=update_size))
    # The "-Aug" pairs (builder.build_augmentation): sampled with the train episodes when enabled.
    c.augment = ml_collections.ConfigDict(dict(enabled=False, paths_per_train_path=2.0, seed=1,
                                               styles=("terse", "directional", "precise")))
    # Phi-Nav's hindsight cycle (phinav_jax/training/hindsight.py: PhiNavConfig); off here.
    c.phinav = ml_collections.ConfigDict(defaults(PhiNavConfig))
    # every > 0: the learning curve, SR on curve_split every `every` DAgger iterations or
    # scheduled-sampling updates, into the workdir's curve.jsonl (the sample-efficiency figure)
    c.eval = ml_collections.ConfigDict(dict(splits=("val_seen", "val_unseen"), batch_size=32,
                                            every=0, curve_split="val_unseen"))
    # The share of the train split's expert episodes used (a seeded subset, the same for every
    # training seed; paper Sec. 4.4's sample efficiency: 0.5, 0.7, 0.9, 1.0).
    c.expert = ml_collections.ConfigDict(dict(fraction=1.0, subset_seed=0))
    # Data parallelism (phinav_jax/training/sharding.py, docs/multi_gpu.md): devices 1 is one
    # device (no mesh), 0 all of them; trainer.collect_batch, trainer.batch_size and
    # eval.batch_size must be multiples of it. distributed: jax.distributed.initialize() first.
    c.mesh = ml_collections.ConfigDict(defaults(MeshConfig))
    return c
