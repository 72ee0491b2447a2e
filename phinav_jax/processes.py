"""Process pools for the host's pure-Python stages (the narrator's texts, spaCy's parses), which
the GIL would serialise in threads. Pools are spawned, not forked (the parent runs JAX), and made
once per configuration for the life of the process."""

from __future__ import annotations

import concurrent.futures
import multiprocessing
from collections.abc import Callable

_POOLS: dict[tuple, concurrent.futures.ProcessPoolExecutor] = {}


def spawn_pool(workers: int, initializer: Callable | None = None,
               initargs: tuple = ()) -> concurrent.futures.ProcessPoolExecutor:
    """The pool of `workers` spawned processes, each run through `initializer(*initargs)` once;
    the same pool for the same arguments on every call."""
    key = (workers, initializer, initargs)
    if key not in _POOLS:
        _POOLS[key] = concurrent.futures.ProcessPoolExecutor(
            workers, mp_context=multiprocessing.get_context("spawn"), initializer=initializer,
            initargs=initargs)
    return _POOLS[key]
