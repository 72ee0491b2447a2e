"""The control arms' speakers C1 (own instruction) and C2 (random train instruction): the texts
they pair with the executed paths, through the same interface and `speak` as any speaker."""

from __future__ import annotations

import numpy as np
import pytest

from phinav_jax.speakers import SPEAKERS, make_speaker
from phinav_jax.speakers.base import Request, SpeakStats, speak


def _requests(n: int, instruction: bool = True) -> list[Request]:
    return [Request(house=None, pose=np.zeros((3, 3), np.float32), actions=np.ones(3, np.int32),
                    example=f"random train instruction {i}",
                    instruction=f"own instruction {i}" if instruction else None)
            for i in range(n)]


def test_controls_copy_the_instruction_they_name():
    assert {"own_instruction", "random_instruction"} <= set(SPEAKERS)
    reqs = _requests(4)
    own = make_speaker("own_instruction")(reqs, np.random.default_rng(0))
    rand = make_speaker("random_instruction")(reqs, np.random.default_rng(0))
    assert own == [f"own instruction {i}" for i in range(4)]
    assert rand == [f"random train instruction {i}" for i in range(4)]
    stats = SpeakStats()
    assert speak(make_speaker("own_instruction", "zero_shot"), reqs, np.random.default_rng(0),
                 stats) == own and stats.failures == 0


def test_controls_refuse_what_they_cannot_do():
    stats = SpeakStats()  # no own instruction in the requests: every text fails, counted
    out = speak(make_speaker("own_instruction"), _requests(3, instruction=False),
                np.random.default_rng(0), stats)
    assert out == [None] * 3 and stats.failures == 3
    with pytest.raises(ValueError, match="needs the episode's own instruction"):
        make_speaker("own_instruction")(_requests(1, instruction=False), np.random.default_rng(0))
    with pytest.raises(ValueError, match="no 'template' mode"):
        make_speaker("random_instruction", "template")
    with pytest.raises(ValueError, match="takes no options"):
        make_speaker("own_instruction", error_rate=0.2)
