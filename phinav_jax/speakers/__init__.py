"""Hindsight speakers (paper Sec. 3.3): write an instruction I_H for the path the agent executed.

`make_speaker(name, mode, style, **options)` builds a backend of `speakers.base.Backend`.
"""

from __future__ import annotations

SPEAKERS = ("narrator",)


def make_speaker(name: str, mode: str = "in_context", style: str = "r2r", **options):
    if name == "narrator":
        from phinav_jax.speakers.narrator import NarratorConfig, narrator_backend

        return narrator_backend(NarratorConfig(mode=mode, style=style, **options))
    raise ValueError(f"unknown speaker {name!r}; expected one of {SPEAKERS}")
