"""The update's arithmetic (issue 41): its FLOPs and their fraction of a GPU's peak.

Two counts of one jitted function at given arguments:

- `xla_cost`: XLA's own estimate of the compiled program,
  `jax.jit(fn).lower(*args).compile().cost_analysis()` ("flops", "bytes accessed"). XLA's
  HloCostAnalysis counts the body of a while loop once, whatever its trip count, so for the
  update (a `lax.scan` over the T steps of the replay, a `lax.map` over the render's chunks, the
  epoch program's scan over updates) it undercounts by about the trip counts.
- `matmul_flops`: the FLOPs of the matrix products and convolutions of the traced program (its
  jaxpr, the gradient's products included), every `scan` body counted `length` times, a `cond`
  by its costliest branch and a `while_loop`'s body once (its trip count is not static):
  2 * prod(output) * prod(contracted sizes) for a `dot_general`, 2 * prod(output) *
  prod(kernel window) * kernel input features for a `conv_general_dilated` (SAME padding's
  zero taps included). Element-wise work (the ray casting, activations, Adam) is left out: the
  tensor cores' peak applies to these products only.

`peak_fraction(flops, seconds, peak)`: achieved FLOP/s over a peak of `PEAKS` (NVIDIA H100 Tensor
Core GPU datasheet, H100 SXM: FP32 67 TFLOP/s, TF32 Tensor Core 494.7 and BF16 Tensor Core
989.4 TFLOP/s dense, the datasheet's 989 / 1,979 being without / with 2:4 sparsity).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import jax
from jax.extend import core as jex_core

# FLOP/s, NVIDIA H100 Tensor Core GPU datasheet (H100 SXM, dense: no structured sparsity).
PEAKS = {"h100_sxm_bf16": 989.4e12, "h100_sxm_tf32": 494.7e12, "h100_sxm_fp32": 67e12}


def xla_cost(fn: Callable, *args) -> dict:
    """XLA's cost analysis of `fn` (jitted here if it is not) compiled for `args`: {"flops",
    "bytes_accessed"} (a while loop's body counted once: see the module docstring)."""
    jitted = fn if hasattr(fn, "lower") else jax.jit(fn)
    analysis = jitted.lower(*args).compile().cost_analysis()
    if isinstance(analysis, (list, tuple)):  # older jax: one dict per device program
        analysis = analysis[0]
    return {"flops": float(analysis.get("flops", 0.0)),
            "bytes_accessed": float(analysis.get("bytes accessed", 0.0))}


def matmul_flops(fn: Callable, *args) -> float:
    """FLOPs of the dot products and convolutions `fn(*args)` runs (see the module docstring);
    `fn` may be jitted (its donation is not exercised: nothing runs, it is only traced)."""
    return _jaxpr_flops(jax.make_jaxpr(fn)(*args).jaxpr)


def peak_fraction(flops: float, seconds: float, peak: str) -> float:
    """The share of `PEAKS[peak]` that `flops` in `seconds` achieved."""
    if peak not in PEAKS:
        raise ValueError(f"unknown peak {peak!r}; expected one of {', '.join(PEAKS)}")
    if seconds <= 0:
        raise ValueError(f"seconds must be > 0, got {seconds}")
    return flops / seconds / PEAKS[peak]


def _eqn_flops(eqn) -> float:
    name = eqn.primitive.name
    if name == "dot_general":
        (lhs_contract, _), _ = eqn.params["dimension_numbers"]
        lhs = eqn.invars[0].aval.shape
        out = eqn.outvars[0].aval.shape
        return 2.0 * math.prod(out) * math.prod(lhs[d] for d in lhs_contract)
    if name == "conv_general_dilated":
        rhs = eqn.invars[1].aval.shape
        out = eqn.outvars[0].aval.shape
        spec = eqn.params["dimension_numbers"].rhs_spec  # (out features, in features, spatial...)
        window = math.prod(rhs[d] for d in spec[2:])
        return 2.0 * math.prod(out) * window * rhs[spec[1]]
    return 0.0


def _sub_jaxprs(eqn):
    for v in eqn.params.values():
        for x in (v if isinstance(v, (list, tuple)) else (v,)):
            if isinstance(x, jex_core.ClosedJaxpr):
                yield x.jaxpr
            elif isinstance(x, jex_core.Jaxpr):
                yield x


def _jaxpr_flops(jaxpr) -> float:
    total = 0.0
    for eqn in jaxpr.eqns:
        name = eqn.primitive.name
        if name == "scan":
            total += eqn.params["length"] * _jaxpr_flops(eqn.params["jaxpr"].jaxpr)
        elif name == "cond":
            total += max(_jaxpr_flops(b.jaxpr) for b in eqn.params["branches"])
        else:
            total += _eqn_flops(eqn) + sum(_jaxpr_flops(j) for j in _sub_jaxprs(eqn))
    return total


def report(fn: Callable, *args, seconds: float, peak: str) -> dict:
    """Both counts of `fn(*args)` and the share of `PEAKS[peak]` that one call of `seconds`
    reached by the matrix-product count: {"matmul_flops", "xla_flops", "xla_bytes",
    "tflop_per_s", "peak_fraction"}."""
    flops, xla = matmul_flops(fn, *args), xla_cost(fn, *args)
    return {"matmul_flops": flops, "xla_flops": xla["flops"],
            "xla_bytes": xla["bytes_accessed"], "tflop_per_s": flops / seconds / 1e12,
            "peak_fraction": peak_fraction(flops, seconds, peak)}
