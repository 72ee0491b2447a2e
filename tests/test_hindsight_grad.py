"""Finite-difference checks of the gradients of the training loss L = L_expert + lambda *
L_hindsight (paper Eqs. 1, 6, 7), taken through the trainer's own `update.batch_loss` and CMA
policy (`trainer.cma_policy`), on the tiny CMA in float64 with random observations.

float64 needs two shims, both about the dtype of zero initial states only: `cma.initial_carry`
makes float32 GRU states, and flax's `OptimizedLSTMCell.initialize_carry` makes its (c, h) in
its `param_dtype` (float32), so a float64 scan would see its carry change type. Both are cast to
float64; nothing else is changed.
"""

from __future__ import annotations

import contextlib
import dataclasses

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax.traverse_util import flatten_dict
from jax.flatten_util import ravel_pytree

from phinav_jax.policy import cma
from phinav_jax.training.buffer import KIND_EXPERT, KIND_HINDSIGHT
from phinav_jax.training.trainer import cma_policy
from phinav_jax.training.update import Batch, LossConfig, batch_loss

B, T, L = 4, 6, 7  # entries, steps, tokens
KIND = np.array([KIND_EXPERT, KIND_HINDSIGHT, KIND_EXPERT, KIND_HINDSIGHT], np.int8)
LENGTHS = np.array([6, 4, 5, 3])  # valid steps of each entry
OBS_SHAPE = (16, 16)
VOCAB = 30
LAM = 0.37  # lambda of the hindsight entries
JITTER = 0.01  # noise added to the initial parameters
STEP = 1e-5  # central differences along unit directions (float64)
RTOL, ATOL = 1e-6, 1e-9  # |fd - grad.d| <= RTOL |grad.d| + ATOL |grad|
LEAVES = ("action_head/kernel", "attention/text_k/kernel", "compress/kernel", "gru1/in/kernel",
          "embedding/embedding", "instruction_lstm/forward_rnn/cell/ii/kernel",
          "rgb_cnn/Conv_0/kernel", "depth_linear/kernel")
TERMS = {"expert": (1.0, 0.0), "hindsight": (0.0, 1.0), "total": (1.0, LAM)}


def _to64(x):
    return x.astype(jnp.float64) if jnp.issubdtype(x.dtype, jnp.floating) else x


_lstm_initialize_carry = nn.OptimizedLSTMCell.initialize_carry


@nn.nowrap
def _lstm_initialize_carry64(self, rng, input_shape):
    return jax.tree.map(_to64, _lstm_initialize_carry(self, rng, input_shape))


@contextlib.contextmanager
def float64():
    """x64 on, and the instruction LSTM's zero carry in float64 (see the module docstring)."""
    with jax.enable_x64(True), pytest.MonkeyPatch.context() as mp:
        mp.setattr(nn.OptimizedLSTMCell, "initialize_carry", _lstm_initialize_carry64)
        yield


def lams(expert: float, hindsight: float) -> np.ndarray:
    """batch.lam [B]: `expert` on the expert entries, `hindsight` (lambda) on the others."""
    return np.where(KIND == KIND_HINDSIGHT, hindsight, expert)


@dataclasses.dataclass
class Problem:
    flat: np.ndarray  # [P] f64 the parameters, ravelled
    unravel: object
    obs: dict  # rgb [B, T, H, W, 3] u8, depth [B, T, H, W] f64
    batch: dict  # the Batch fields, numpy
    loss_and_grad: object  # jit (flat, obs, batch fields) -> ((loss, metrics), grad [P])

    def __call__(self, flat=None, obs=None, **changes):
        """((loss, metrics), grad) as float64 numpy at `flat`, with Batch fields changed."""
        fields = {**self.batch, **changes}
        with float64():
            (loss, metrics), grad = self.loss_and_grad(
                self.flat if flat is None else flat, self.obs if obs is None else obs, fields)
            return (float(loss), jax.tree.map(np.asarray, metrics)), np.asarray(grad)

    def loss(self, flat, w) -> float:
        return self(flat, lam=w)[0][0]


@pytest.fixture(scope="module")
def problem() -> Problem:
    config = cma.CMAConfig.tiny(vocab_size=VOCAB)
    params = cma.init(config, jax.random.key(0), OBS_SHAPE)
    policy = cma_policy(config)
    # The trainer's policy with a float64 zero carry; encode and step untouched.
    policy = dataclasses.replace(policy,
                                 init_carry=lambda: jax.tree.map(_to64, cma.initial_carry(config)))
    rng = np.random.default_rng(0)
    mask = np.arange(T) < LENGTHS[:, None]
    tokens = rng.integers(1, VOCAB, (B, L)) * (np.arange(L) < np.array([7, 5, 6, 4])[:, None])
    batch = {"tokens": tokens.astype(np.int32), "action": rng.integers(0, 4, (B, T), np.int32),
             "expert_action": rng.integers(0, 4, (B, T), np.int32), "mask": mask,
             "progress": rng.uniform(0, 1, (B, T)), "lam": lams(1.0, LAM), "kind": KIND}
    with float64():
        flat, unravel = ravel_pytree(jax.tree.map(_to64, params))
        obs = {"rgb": rng.integers(0, 256, (B, T, *OBS_SHAPE, 3), np.uint8),
               "depth": rng.uniform(0.0, 10.0, (B, T, *OBS_SHAPE))}

        def total(flat, obs, fields):
            b = Batch(episodes=None, pose=jnp.zeros((B, T, 3)), **fields)
            return batch_loss(policy, LossConfig(), unravel(flat), obs, b)

        loss_and_grad = jax.jit(jax.value_and_grad(total, has_aux=True))
        # Off the initial point, where zero biases put some ReLU inputs exactly at their kink
        # (a conv window of dead units), which central differences see and jax.grad does not.
        flat = np.asarray(flat) + JITTER * rng.normal(size=flat.shape)
    assert flat.dtype == np.float64
    return Problem(flat, unravel, obs, batch, loss_and_grad)


def directions(problem: Problem, grad: np.ndarray) -> dict[str, np.ndarray]:
    """Unit directions in parameter space: the gradient's, three random ones over all the
    parameters and one random one inside each leaf of LEAVES."""
    rng = np.random.default_rng(1)
    out = {"gradient": grad / np.linalg.norm(grad)}
    for i in range(3):
        d = rng.normal(size=problem.flat.shape)
        out[f"random {i}"] = d / np.linalg.norm(d)
    tree = problem.unravel(np.arange(problem.flat.size, dtype=np.float64))
    index = {k: np.asarray(v).ravel().astype(np.int64)
             for k, v in flatten_dict(tree, sep="/").items()}
    for name in LEAVES:
        d = np.zeros_like(problem.flat)
        d[index[name]] = rng.normal(size=index[name].size)
        out[name] = d / np.linalg.norm(d)
    return out


def central_difference(problem: Problem, w: np.ndarray, d: np.ndarray) -> float:
    return (problem.loss(problem.flat + STEP * d, w)
            - problem.loss(problem.flat - STEP * d, w)) / (2 * STEP)


@pytest.mark.parametrize("term", list(TERMS))
def test_gradient_matches_central_differences(problem, term):
    w = lams(*TERMS[term])
    (loss, _), grad = problem(lam=w)
    assert np.isfinite(loss) and loss > 0 and grad.dtype == np.float64
    norm = np.linalg.norm(grad)
    assert norm > 1e-3
    for name, d in directions(problem, grad).items():
        exact, fd = float(grad @ d), central_difference(problem, w, d)
        assert abs(fd - exact) <= RTOL * abs(exact) + ATOL * norm, (term, name, exact, fd)


def test_total_is_linear_in_lambda(problem):
    """d/dparams (L_e + lam L_h) = grad L_e + lam grad L_h, and the loss is the batch mean of
    lam * per-entry loss, i.e. (n_e * expert_loss + lam * n_h * hindsight_loss) / B in terms
    of the per-kind means that batch_loss reports."""
    (le, me), ge = problem(lam=lams(1.0, 0.0))
    (lh, mh), gh = problem(lam=lams(0.0, 1.0))
    (lt, mt), gt = problem(lam=lams(1.0, LAM))
    np.testing.assert_allclose(lt, le + LAM * lh, rtol=1e-13)
    np.testing.assert_allclose(gt, ge + LAM * gh, rtol=1e-10, atol=1e-14 * np.abs(gt).max())
    assert np.linalg.norm(gh - ge) > 0.1 * np.linalg.norm(ge)  # two different terms
    n_e, n_h = int(np.sum(KIND == KIND_EXPERT)), int(np.sum(KIND == KIND_HINDSIGHT))
    for m in (me, mh, mt):  # the per-kind metrics do not depend on lam
        np.testing.assert_allclose(m["expert_loss"], mt["expert_loss"], rtol=1e-13)
        np.testing.assert_allclose(m["hindsight_loss"], mt["hindsight_loss"], rtol=1e-13)
    np.testing.assert_allclose(
        lt, (n_e * mt["expert_loss"] + LAM * n_h * mt["hindsight_loss"]) / B, rtol=1e-13)


def test_lambda_zero_gives_exactly_the_expert_gradient(problem):
    """With lambda = 0 the hindsight entries contribute nothing, bit for bit: whatever their
    frames, instruction and actions, and the same as masking them out of the batch."""
    w0 = lams(1.0, 0.0)
    (l0, _), g0 = problem(lam=w0)
    rng = np.random.default_rng(2)
    hind = KIND == KIND_HINDSIGHT
    obs = {k: v.copy() for k, v in problem.obs.items()}
    obs["rgb"][hind] = rng.integers(0, 256, obs["rgb"][hind].shape, np.uint8)
    obs["depth"][hind] = rng.uniform(0.0, 10.0, obs["depth"][hind].shape)
    changed = {k: problem.batch[k].copy() for k in ("tokens", "action", "expert_action")}
    for k, hi in (("tokens", VOCAB), ("action", 4), ("expert_action", 4)):
        changed[k][hind] = rng.integers(1 if k == "tokens" else 0, hi, changed[k][hind].shape)
    (l1, _), g1 = problem(obs=obs, lam=w0, **changed)
    assert l1 == l0
    np.testing.assert_array_equal(g1, g0)
    # No hindsight entries at all: the same rows as expert entries with no valid step.
    (l2, _), g2 = problem(lam=lams(1.0, 1.0), kind=np.full(B, KIND_EXPERT, np.int8),
                          mask=problem.batch["mask"] & ~hind[:, None])
    assert l2 == l0
    np.testing.assert_array_equal(g2, g0)


def test_hindsight_term_is_supervised_by_the_executed_actions(problem):
    """Eq. 6: the hindsight gradient ignores the oracle's actions on hindsight entries and
    follows their executed ones."""
    hind = KIND == KIND_HINDSIGHT
    wh = lams(0.0, 1.0)
    _, gh = problem(lam=wh)
    other = problem.batch["expert_action"].copy()
    other[hind] = (other[hind] + 1) % 4
    np.testing.assert_array_equal(problem(lam=wh, expert_action=other)[1], gh)
    executed = problem.batch["action"].copy()
    executed[hind] = (executed[hind] + 1) % 4
    assert np.linalg.norm(problem(lam=wh, action=executed)[1] - gh) > 1e-3
