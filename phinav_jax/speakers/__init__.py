"""Hindsight speakers (paper Sec. 3.3): write an instruction I_H for the path the agent executed.

`make_speaker(name, mode, style, **options)` builds a backend of `speakers.base.Backend`:
  narrator  privileged, reads the simulator's truth (`speakers.narrator`); options
            hallucination_rate, omission_rate, min_hallucinations, workers (processes; 0:
            in this one)
  learned   a Speaker-Follower encoder-decoder trained in-project (`speakers.learned`,
            `python -m experiments.train_speaker`); option directory
  lvlm      Qwen2.5-VL / Qwen3-VL through transformers with the paper's prompt (`speakers.lvlm`);
            options model (a local directory or hub id), max_new_tokens, device, ...
  describer non-oracle: the path's facts in a phrase bank of its own over the dataset's
            vocabulary, with realistic errors (`speakers.describer`); options vocab (required),
            error_rate, kinds
  own_instruction, random_instruction
            the control arms C1 and C2 (`speakers.controls`): the episode's own instruction,
            a random train instruction; no options
"""

from __future__ import annotations

SPEAKERS = ("narrator", "learned", "lvlm", "describer", "own_instruction", "random_instruction")


def make_speaker(name: str, mode: str = "in_context", style: str = "r2r", **options):
    if name == "narrator":
        from phinav_jax.speakers.narrator import NarratorConfig, narrator_backend

        workers = options.pop("workers", 0)
        return narrator_backend(NarratorConfig(mode=mode, style=style, **options), workers)
    if name == "learned":
        from phinav_jax.speakers.learned import learned_backend

        return learned_backend(mode=mode, **options)
    if name == "lvlm":
        from phinav_jax.speakers.lvlm import LVLMConfig, lvlm_backend

        return lvlm_backend(LVLMConfig(mode=mode, **options))
    if name == "describer":
        from phinav_jax.speakers.describer import describer_backend

        return describer_backend(mode=mode, **options)
    if name in ("own_instruction", "random_instruction"):
        from phinav_jax.speakers.controls import control_backend

        if options:
            raise ValueError(f"the {name} control takes no options, got {sorted(options)}")
        return control_backend(name, mode)
    raise ValueError(f"unknown speaker {name!r}; expected one of {SPEAKERS}")
