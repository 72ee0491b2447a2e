"""The shared encoder optimiser (`phinav_jax.optim`): its schedule's guards, the log
rows, and that both encoders' `optimizer(tc)` are that one transformation."""

import jax.numpy as jnp
import numpy as np
import pytest

from phinav_jax.scoring import navclip
from phinav_jax.speakers import learned
from phinav_jax.optim import log_row, warmup_cosine_adamw


def _rates(opt, steps):
    """The step sizes the optimiser applies to a parameter whose gradient is always 1."""
    params = {"w": jnp.zeros(())}
    state = opt.init(params)
    rates = []
    for _ in range(steps):
        updates, state = opt.update({"w": jnp.ones(())}, state, params)
        rates.append(-float(updates["w"]))
    return np.array(rates)


def test_warm_up_then_cosine_decay_to_five_percent():
    rates = _rates(warmup_cosine_adamw(1e-2, warmup=4, steps=20, weight_decay=0.0), 21)
    assert rates[0] == 0.0
    assert np.all(np.diff(rates[:5]) > 0)   # warm-up
    assert rates[4] == pytest.approx(1e-2, rel=1e-3)
    assert np.all(np.diff(rates[4:]) < 0)   # decay
    assert rates[20] == pytest.approx(5e-4, rel=1e-3)


@pytest.mark.parametrize("steps", [1, 2])
def test_a_warm_up_longer_than_the_run_is_cut_to_fit(steps):
    rates = _rates(warmup_cosine_adamw(1e-2, warmup=100, steps=steps, weight_decay=0.0), 3)
    assert np.all(np.isfinite(rates))
    assert rates.max() == pytest.approx(1e-2, rel=1e-3)


@pytest.mark.parametrize("module", [navclip, learned])
def test_both_encoders_use_the_shared_optimiser(module):
    tc = module.TrainConfig()
    ours = _rates(module.optimizer(tc), 3)
    shared = _rates(warmup_cosine_adamw(tc.lr, tc.warmup, tc.steps, tc.weight_decay), 3)
    np.testing.assert_array_equal(ours, shared)


def test_log_row_appends_floats_and_prints_one_line():
    history, lines = [], []
    log_row(history, 7, {"loss": jnp.asarray(1.25), "acc": np.float32(0.5)}, lines.append)
    assert history == [{"step": 7, "loss": 1.25, "acc": 0.5}]
    assert all(type(v) is float for k, v in history[0].items() if k != "step")
    assert lines == ["step     7  loss 1.250  acc 0.500"]
