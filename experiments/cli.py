"""What the absl scripts share: a `main` that turns the expected errors into one line and exit 1.

A bad dataset, a missing model folder or a wrong name is the user's input, not a bug: it gets
`error: <file>: <field>: <value>` on stderr and exit status 1, not a traceback. Anything else
still raises.
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from typing import Any

from phinav_jax.data.r2r_format import DatasetError

INPUT_ERRORS: tuple[type[BaseException], ...] = (DatasetError, FileNotFoundError)


def main_for(run: Callable[[], Any],
             errors: tuple[type[BaseException], ...] = INPUT_ERRORS,
             setup: Callable[[], None] | None = None) -> Callable[[list[str]], None]:
    """Returns an `app.run` main that calls `setup()` then `run()`, exiting 1 on `errors`."""

    def main(argv: list[str]) -> None:
        del argv
        if setup is not None:
            setup()
        try:
            run()
        except errors as e:
            print(f"error: {e}", file=sys.stderr)
            sys.exit(1)

    return main
