"""The optimiser and log rows shared by the in-project encoders (navclip, the learned speaker).

Not part of the paper's method: both auxiliary models are trained as small transformers
usually are, with AdamW, a linear warm-up, a cosine decay to 5% of the peak rate and the
gradient norm clipped at 1. The navigation policy keeps its own plain Adam
(`training/trainer.py`).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping

import optax


def warmup_cosine_adamw(lr: float, warmup: int, steps: int,
                        weight_decay: float) -> optax.GradientTransformation:
    """AdamW at peak rate `lr`, warm-up over `warmup` steps (at most steps - 1), cosine decay to
    0.05 * lr at `steps`, gradients clipped at global norm 1."""
    schedule = optax.warmup_cosine_decay_schedule(
        0.0, lr, min(warmup, max(steps - 1, 1)), max(steps, 2), lr * 0.05)
    return optax.chain(optax.clip_by_global_norm(1.0),
                       optax.adamw(schedule, weight_decay=weight_decay))


def log_row(history: list[dict], step: int, metrics: Mapping, log: Callable[[str], None]) -> None:
    """Append `{"step": step, **metrics}` (as floats) to `history` and print it as one line."""
    row = {"step": step, **{k: float(v) for k, v in metrics.items()}}
    history.append(row)
    log(f"step {step:5d}  " + "  ".join(f"{k} {v:.3f}" for k, v in row.items() if k != "step"))
