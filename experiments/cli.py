"""What the absl scripts share: quiet imports, a `main` that turns the expected errors into one
line and exit 1, and the reference-policy rows of a metrics table.

A bad dataset, a missing model folder, a wrong name or a path that would be overwritten is the
user's input, not a bug: it gets `error: <what>: <why>; <fix>` on stderr and exit status 1, not a
traceback. Anything else still raises.

`silence_third_party()` runs when `experiments` is imported (experiments/__init__.py), so before
any script imports jax or mujoco: mujoco-mjx prints "Failed to import warp" and "Failed to import
mujoco_warp" on stdout at its import when the optional `warp` package is absent (it is not used
here), and XLA's C++ INFO lines and absl's INFO records say nothing a user acts on.
"""

from __future__ import annotations

import contextlib
import io
import logging
import os
import sys
from collections.abc import Callable
from typing import Any, NoReturn

from phinav_jax.data.r2r_format import DatasetError

# mujoco-mjx's own lines when its optional warp backend is missing (mujoco/mjx/warp/__init__.py)
_MJX_NOISE = ("Failed to import warp:", "Failed to import mujoco_warp:")


def silence_third_party() -> None:
    """Imports mujoco.mjx with its warp lines dropped and lowers third-party logging to WARNING.

    Other lines printed during that import are passed on. Idempotent; a missing mujoco is left
    for the importing code to report.
    """
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "1")  # XLA's C++ INFO lines (jaxlib reads it)
    if "mujoco.mjx" not in sys.modules:
        buf = io.StringIO()
        try:
            with contextlib.redirect_stdout(buf):
                import mujoco.mjx  # noqa: F401
        except ImportError:
            pass
        finally:
            kept = [line for line in buf.getvalue().splitlines()
                    if line and not line.startswith(_MJX_NOISE)]
            if kept:
                print("\n".join(kept))
    for name in ("jax", "absl", "orbax"):
        logging.getLogger(name).setLevel(logging.WARNING)


# The input errors that need no heavy import; `input_errors()` adds the training run's.
INPUT_ERRORS: tuple[type[BaseException], ...] = (DatasetError, FileNotFoundError, FileExistsError,
                                                 NotADirectoryError)


def input_errors() -> tuple[type[BaseException], ...]:
    """The exceptions that mean bad input: a dataset, a path, a config, a workdir.

    Returns:
      DatasetError, FileNotFoundError, FileExistsError, NotADirectoryError and the training
      run's ConfigMismatch (imported here, not at module import, to keep this module light).
    """
    from phinav_jax.training.checkpoint import ConfigMismatch

    return INPUT_ERRORS + (ConfigMismatch,)


def fail(message: str, code: int = 1) -> NoReturn:
    """Prints `error: <message>` (one line) on stderr and exits with `code`."""
    print(f"error: {' '.join(str(message).split())}", file=sys.stderr)
    sys.exit(code)


def main_for(run: Callable[[], Any],
             errors: tuple[type[BaseException], ...] | None = None,
             setup: Callable[[], None] | None = None) -> Callable[[list[str]], None]:
    """An `app.run` main that calls `setup()` then `run()`, a one-line error and exit 1 on
    `errors`.

    Args:
      run: the script's work.
      errors: the exceptions that are the user's input (default: `input_errors()`).
      setup: called first (e.g. logging levels).

    Returns:
      `main(argv)` for `absl.app.run`.
    """

    def main(argv: list[str]) -> None:
        del argv
        if setup is not None:
            setup()
        from absl import logging as absl_logging

        absl_logging.set_verbosity(absl_logging.WARNING)  # orbax logs every save at INFO
        try:
            run()
        except (errors if errors is not None else input_errors()) as e:
            fail(str(e))

    return main


def reference_rows(data_dir: str, split_name: str, seed: int = 0) -> dict[str, dict[str, float]]:
    """Aggregate metrics of the expert, random and forward-only policies on one split.

    The random policy draws actions with the train split's action frequencies and the
    forward-only one walks the train split's mean number of forward steps, both from the train
    split of `data_dir` itself.

    Args:
      data_dir: a built dataset.
      split_name: the split of the table.
      seed: seed of the random policy.

    Returns:
      {policy name: aggregate metrics (fractions)}.
    """
    from phinav_jax.data.dataset import load_split
    from phinav_jax.evaluation import rollouts

    split = load_split(data_dir, split_name)
    env, policies = rollouts.reference_policies(load_split(data_dir, "train"), split)
    return {name: rollouts.evaluate(env, split, pol, seed=seed)[0]
            for name, pol in policies.items()}
