"""The control arms' "speakers" (issue 42): they write nothing, they pair the executed path with an
instruction that already exists, so that Phi-Nav's gain can be told apart from that of the extra
on-policy paths alone.

  own_instruction     C1: the episode's own instruction I (`Request.instruction`), the path the
                      agent executed paired with the instruction it was following;
  random_instruction  C2: a random train instruction: the expert example I* the hindsight stage
                      draws for every request uniformly from the train split with its explicit
                      rng (`Request.example`, drawn whatever the mode), unrelated to the path.

Both keep the `speakers.base.Backend` interface, so the hindsight stage uses them as any speaker;
the arms train them with a fixed weight (phinav.lambda_mode = "fixed", fixed_lambda = 1).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from phinav_jax.speakers.base import Request, SpeakerNeeds

CONTROLS = ("own_instruction", "random_instruction")


class OwnInstruction:
    """C1: each request's own instruction."""

    needs = SpeakerNeeds()

    def __call__(self, requests: Sequence[Request], rng: np.random.Generator) -> list[str]:
        out = []
        for i, r in enumerate(requests):
            if r.instruction is None:
                raise ValueError(f"request {i}: the own_instruction control needs the episode's "
                                 "own instruction (Request.instruction)")
            out.append(r.instruction)
        return out


class RandomInstruction:
    """C2: each request's randomly drawn train instruction."""

    needs = SpeakerNeeds()

    def __call__(self, requests: Sequence[Request], rng: np.random.Generator) -> list[str]:
        out = []
        for i, r in enumerate(requests):
            if r.example is None:
                raise ValueError(f"request {i}: the random_instruction control needs the random "
                                 "train instruction the hindsight stage draws (Request.example)")
            out.append(r.example)
        return out


def control_backend(name: str, mode: str = "in_context"):
    """The control speaker `name` (one of CONTROLS); `mode` must not be "template"."""
    if mode not in ("in_context", "zero_shot"):
        raise ValueError(f"the {name} control has no {mode!r} mode; it copies an instruction "
                         "(use mode 'in_context')")
    if name == "own_instruction":
        return OwnInstruction()
    if name == "random_instruction":
        return RandomInstruction()
    raise ValueError(f"unknown control speaker {name!r}; expected one of {CONTROLS}")
