"""training/cost.py: the matrix-product FLOPs of a program (scan bodies times their length, a
cond's costliest branch, the gradient's products), XLA's own count, and the peak fraction."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import pytest

from phinav_jax.training.cost import PEAKS, matmul_flops, peak_fraction, report, xla_cost

X = jnp.ones((32, 32))
IMAGE, KERNEL = jnp.ones((2, 8, 8, 4)), jnp.ones((3, 3, 4, 6))  # NHWC, HWIO


def conv(image, kernel):
    return jax.lax.conv_general_dilated(image, kernel, (1, 1), "SAME",
                                        dimension_numbers=("NHWC", "HWIO", "NHWC"))


def test_a_scanned_product_counts_once_per_step_where_xla_counts_it_once():
    def scanned(x, n):
        return jax.lax.scan(lambda c, _: (c @ x, None), x, None, length=n)[0]

    one = 2 * 32**3
    assert matmul_flops(lambda x: scanned(x, 10), X) == 10 * one
    assert matmul_flops(lambda x: scanned(x, 3), X) == 3 * one
    # XLA's HloCostAnalysis: the loop body once (the reason matmul_flops exists).
    assert xla_cost(lambda x: scanned(x, 10), X)["flops"] < 2 * one


def test_convolutions_gradients_and_conds():
    forward = 2 * (2 * 8 * 8 * 6) * 9 * 4  # output cells x window x input features
    assert matmul_flops(conv, IMAGE, KERNEL) == forward
    # The kernel's gradient is one more convolution of the same size (the forward is traced too).
    assert matmul_flops(jax.grad(lambda k: conv(IMAGE, k).sum()), KERNEL) == 2 * forward
    both = jax.jit(lambda x: jax.lax.cond(x.sum() > 0, lambda x: x @ x @ x, lambda x: x @ x, x))
    assert matmul_flops(both, X) == 2 * 2 * 32**3  # the costlier branch


def test_peak_fraction_and_its_errors():
    assert peak_fraction(PEAKS["h100_sxm_bf16"], 2.0, "h100_sxm_bf16") == pytest.approx(0.5)
    with pytest.raises(ValueError, match="unknown peak 'h100'"):
        peak_fraction(1.0, 1.0, "h100")
    with pytest.raises(ValueError, match="seconds must be > 0"):
        peak_fraction(1.0, 0.0, "h100_sxm_fp32")


def test_report_of_a_call():
    r = report(lambda x: x @ x, X, seconds=1e-3, peak="h100_sxm_fp32")
    assert r["matmul_flops"] == 2 * 32**3 and r["xla_flops"] > 0
    assert r["tflop_per_s"] == pytest.approx(2 * 32**3 / 1e-3 / 1e12)
    assert r["peak_fraction"] == pytest.approx(r["tflop_per_s"] * 1e12 / 67e12)
