"""The shared base of the training configs: VLN-CE's CMA and DAgger defaults, sized by preset.

`get_config("small")` (the default) is sized for the `small` dataset on a CPU; `"tiny"` for tests;
`"r2r"` uses VLN-CE's own numbers (10 iterations of 5,000 episodes, 4 epochs, batch 5).
"""

from __future__ import annotations

import ml_collections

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
        algorithm="dagger", lr=2.5e-4, batch_size=batch, rollout_steps=steps, collect_batch=32,
        overlap_host=True,  # Stage 2 of chunk c on the host while the device rolls out c + 1
        iterations=iterations, epochs=epochs, p=0.75, update_size=update_size,
        updates=200, decay_every=50, ratio_base=0.75, sample_policy=True,
        inflection_coef=3.2, progress_weight=0.0, render_chunk=16, log_every=10,
        time_budget_s=0.0,  # scheduled sampling: stop (checkpointed, resumable) after this long
        progress_bar=True))
    # The "-Aug" pairs (builder.build_augmentation): sampled with the train episodes when enabled.
    c.augment = ml_collections.ConfigDict(dict(enabled=False, paths_per_train_path=2.0, seed=1,
                                               styles=("terse", "directional", "precise")))
    # Phi-Nav's hindsight cycle (phinav_jax/training/hindsight.py: PhiNavConfig); off here.
    c.phinav = ml_collections.ConfigDict(dict(
        enabled=False, speaker="narrator", mode="in_context", scorer="navclip",
        lambda_mode="tiaw_landmark", fixed_lambda=1.0, navclip_dir="runs/navclip",
        max_landmarks=8, landmark_tokens=6, hallucination_rate=0.0, omission_rate=0.0,
        speaker_timeout_s=0.0, speaker_workers=0, landmark_workers=0, speaker_batch=32,
        score_chunk=16,
        hf_clip_dir="", speaker_dir="runs/speaker",
        lvlm_model="Qwen/Qwen2.5-VL-7B-Instruct", lvlm_max_new_tokens=160, hf_device="cpu",
        stop_at_end=True))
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
    c.mesh = ml_collections.ConfigDict(dict(devices=1, axis="batch", distributed=False))
    return c
