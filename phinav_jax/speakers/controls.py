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

import dataclasses
from collections.abc import Sequence

import numpy as np

from phinav_jax.speakers.base import Request, SpeakerNeeds

CONTROLS = ("own_instruction", "random_instruction")


@dataclasses.dataclass(frozen=True)
class CopiedInstruction:
    """A control: each request's `field`, an instruction the request already carries, as its I_H
    (`what` names it in the error of a request without it)."""

    name: str  # its CONTROLS name
    field: str  # the Request field copied
    what: str
    needs = SpeakerNeeds()  # a class attribute: a control reads no pixels

    def __call__(self, requests: Sequence[Request], rng: np.random.Generator) -> list[str]:
        out = []
        for i, r in enumerate(requests):
            text = getattr(r, self.field)
            if text is None:
                raise ValueError(f"request {i}: the {self.name} control needs {self.what} "
                                 f"(Request.{self.field})")
            out.append(text)
        return out


@dataclasses.dataclass(frozen=True)
class OwnInstruction(CopiedInstruction):
    """C1: each request's own instruction."""

    name: str = "own_instruction"
    field: str = "instruction"
    what: str = "the episode's own instruction"


@dataclasses.dataclass(frozen=True)
class RandomInstruction(CopiedInstruction):
    """C2: each request's randomly drawn train instruction."""

    name: str = "random_instruction"
    field: str = "example"
    what: str = "the random train instruction the hindsight stage draws"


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
