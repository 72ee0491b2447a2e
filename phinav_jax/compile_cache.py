"""The persistent XLA compilation cache, on by default in every entry point, and a count of the
programs a process compiles.

Every `python -m experiments.X` calls `enable()` once its flags are parsed (experiments/
__init__.py), so a program compiled by one run is loaded from disk by the next: the same config
rerun, the runs of `experiments.reproduce` (its subprocesses inherit the directory through
`PHINAV_COMPILATION_CACHE`) and, with scripts/gpu_run.sh, the runs on fresh GPU machines.

Where the cache lives, first match wins: the `--compilation_cache` flag, the environment
variables `PHINAV_COMPILATION_CACHE` then `JAX_COMPILATION_CACHE_DIR` (the test suite's, set in
tests/__init__.py), then `$XDG_CACHE_HOME/phinav_jax/xla` (default `~/.cache/phinav_jax/xla`).
The value `off` runs without it. JAX keys an entry by the program's HLO, the compile options,
the backend, the device kind and the jax/jaxlib versions, so an entry written by another jax or
another device is never loaded (it is a miss, and stays on disk); `enable` says so in the log
when the folder's `writers.json` names another writer. A folder that cannot be written gets one
warning and the run goes on without a cache.

`fast_gpu_compiles` (also called by every entry point) lowers the threefry PRNG to jax's GPU
kernel instead of XLA's unrolled rounds: the same random bits, and on one H100 the parameter
init's compile went from 17.5 s to 3.1 s and a cold job's compiles from 106.8 s to 87.5 s
(docs/benchmarks.md, "Cold compiles under compile settings"). It changes nothing on the CPU.

`CompileCounter` counts what a process compiled, by program name (jax's compile log), and the
persistent cache's hits and misses (`jax.monitoring` events).
"""

from __future__ import annotations

import json
import logging
import os
import re
import tempfile
import threading
import warnings
from collections import Counter
from pathlib import Path

import jax

ENV_VAR = "PHINAV_COMPILATION_CACHE"
JAX_ENV_VAR = "JAX_COMPILATION_CACHE_DIR"
OFF = ("off", "none", "0", "false")
WRITERS_FILE = "writers.json"  # who wrote the folder's entries (jax version, device kind)

HIT_EVENT = "/jax/compilation_cache/cache_hits"
MISS_EVENT = "/jax/compilation_cache/cache_misses"
# jax's compile-path durations: tracing, lowering to MLIR, and XLA's compile (or, on a hit,
# the persistent cache's load); their sum is the seconds a process spends getting programs.
TRACE_EVENT = "/jax/core/compile/jaxpr_trace_duration"
LOWER_EVENT = "/jax/core/compile/jaxpr_to_mlir_module_duration"
BACKEND_EVENT = "/jax/core/compile/backend_compile_duration"

_lock = threading.Lock()
_state: dict = {"dir": None, "warned": False, "listener": False, "checked": False}
_totals: Counter = Counter()  # compile events of this process (counts and seconds)


def default_dir() -> Path:
    """`$XDG_CACHE_HOME/phinav_jax/xla`, `~/.cache/phinav_jax/xla` without XDG_CACHE_HOME."""
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "phinav_jax" / "xla"


def resolve(flag_value: str | None = None) -> Path | None:
    """The cache folder to use (see the module docstring), None when turned off.

    Args:
      flag_value: `--compilation_cache`'s value; None or "" when not given.

    Returns:
      The folder (absolute, `~` expanded), or None for `off`.
    """
    for value in (flag_value, os.environ.get(ENV_VAR), os.environ.get(JAX_ENV_VAR)):
        if value:
            return None if value.strip().lower() in OFF else Path(value).expanduser().resolve()
    return default_dir()


def _writable(directory: Path) -> str | None:
    """None if a file can be made in `directory` (made if missing), else why not."""
    try:
        directory.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=directory, prefix=".probe-"):
            pass  # the probe is ours, and removed on close
    except OSError as e:
        return f"{type(e).__name__}: {e.strerror or e}"
    return None


def enable(flag_value: str | None = None, log=logging.warning) -> Path | None:
    """Points JAX's persistent compilation cache at `resolve(flag_value)` and caches every
    program, however small or quick to compile.

    Safe to call before `jax.distributed.initialize` (it starts no backend). Sets
    `PHINAV_COMPILATION_CACHE` so that subprocesses use the same folder.

    Args:
      flag_value: `--compilation_cache`'s value (None: the environment or the default).
      log: where the one-line notes go (an unwritable folder, another jax's entries).

    Returns:
      The folder in use, or None when off or unwritable (the run goes on without a cache).
    """
    directory = resolve(flag_value)
    if directory is None:
        os.environ[ENV_VAR] = "off"
        jax.config.update("jax_enable_compilation_cache", False)
        return None
    why = _writable(directory)
    if why is not None:
        with _lock:
            first = not _state["warned"]
            _state["warned"] = True
        if first:
            msg = (f"compilation cache {directory} cannot be written ({why}): running without "
                   f"it; pass --compilation_cache=DIR or set {ENV_VAR}=DIR to a writable folder "
                   f"(or {ENV_VAR}=off)")
            warnings.warn(msg, RuntimeWarning, stacklevel=2)
            log(msg)
        jax.config.update("jax_enable_compilation_cache", False)
        return None
    if jax.config.jax_compilation_cache_dir != str(directory):
        # jax opens its cache at the first compile: one made before this (an import-time jnp
        # call) would keep the old folder, so it is reopened at the next compile.
        from jax.experimental.compilation_cache import compilation_cache as jax_cc

        jax_cc.reset_cache()
    jax.config.update("jax_enable_compilation_cache", True)
    jax.config.update("jax_compilation_cache_dir", str(directory))
    # Every program: the defaults skip those compiled in under 1 s, which on a GPU are most of
    # a run's programs and together still tens of seconds.
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
    os.environ[ENV_VAR] = str(directory)
    with _lock:
        _state["dir"], _state["checked"] = directory, False
    _listen(log)
    return directory


def fast_gpu_compiles() -> None:
    """Threefry on the GPU through jax's kernel (`jax_threefry_gpu_kernel_lowering`), unless the
    environment variable `JAX_THREEFRY_GPU_KERNEL_LOWERING` already decides it."""
    if os.environ.get("JAX_THREEFRY_GPU_KERNEL_LOWERING") is None:
        jax.config.update("jax_threefry_gpu_kernel_lowering", True)


def cache_dir() -> Path | None:
    """The folder `enable` set this process to, None before or without one."""
    return _state["dir"]


def _writer() -> dict:
    """This process's jax, jaxlib and first device (the backend has started when this runs)."""
    import jaxlib

    dev = jax.devices()[0]
    return {"jax": jax.__version__, "jaxlib": jaxlib.__version__, "platform": dev.platform,
            "device_kind": dev.device_kind}


def check_writers(directory: Path, log=logging.warning) -> list[dict]:
    """Adds this process's writer to `directory/writers.json` and logs a line when the folder
    also holds entries of another jax version or device (JAX never loads those: they are
    recompiled here, and stay on disk).

    Returns:
      The other writers found (empty when none).
    """
    path = directory / WRITERS_FILE
    me = _writer()
    try:
        known = json.loads(path.read_text()) if path.exists() else []
        if not isinstance(known, list):
            raise ValueError("not a list")
    except (OSError, ValueError) as e:
        log(f"compilation cache: {path} is unreadable ({e}); not checking for other jax "
            "versions' entries")
        return []
    others = [w for w in known if isinstance(w, dict) and w != me]
    if others:
        names = "; ".join(f"jax {w.get('jax')} on {w.get('device_kind')}" for w in others)
        log(f"compilation cache {directory} also holds entries of {names}: this process "
            f"(jax {me['jax']} on {me['device_kind']}) ignores them and compiles its own")
    if me not in known:
        try:  # a file this module made; rewritten atomically with this writer added
            tmp = path.with_suffix(f".tmp{os.getpid()}")
            tmp.write_text(json.dumps(known + [me], indent=1) + "\n")
            tmp.replace(path)
        except OSError:
            pass
    return others


def _listen(log) -> None:
    """Counts the persistent cache's hits and misses; checks the writers at the first one."""
    with _lock:
        if _state["listener"]:
            return
        _state["listener"] = True

    def on_event(event: str, **kwargs) -> None:
        if event not in (HIT_EVENT, MISS_EVENT):
            return
        _totals[event] += 1
        with _lock:
            first = not _state["checked"] and _state["dir"] is not None
            _state["checked"] = True
        if first:
            try:
                check_writers(_state["dir"], log)
            except Exception as e:  # a note only: never fail a compile over it
                log(f"compilation cache: could not check {WRITERS_FILE} ({e})")

    def on_duration(event: str, duration: float, **kwargs) -> None:
        if event in (TRACE_EVENT, LOWER_EVENT, BACKEND_EVENT):
            _totals[event] += 1
            _totals[event + ":s"] += duration

    jax.monitoring.register_event_listener(on_event)
    jax.monitoring.register_event_duration_secs_listener(on_duration)


def totals() -> dict[str, float]:
    """This process's compile work since the first `enable` or `CompileCounter`: `programs`
    (XLA executables built or loaded), `compile_s` (seconds lowering them to MLIR, `lower_s`,
    and compiling or loading them, `backend_s`), `trace_s` (seconds tracing, summed over nested
    jits: an inner jit's time is also in its caller's) and the persistent cache's `cache_hits`
    and `cache_misses` (0 and 0 without a cache)."""
    parts = {name: _totals[ev + ":s"] for name, ev in
             (("trace_s", TRACE_EVENT), ("lower_s", LOWER_EVENT), ("backend_s", BACKEND_EVENT))}
    return {"programs": _totals[BACKEND_EVENT], "compile_s": parts["lower_s"] + parts["backend_s"],
            **parts, "cache_hits": _totals[HIT_EVENT], "cache_misses": _totals[MISS_EVENT]}


def listen() -> None:
    """Starts counting compile work (`totals`) without a cache (`enable` does it too)."""
    _listen(logging.warning)


_COMPILING = re.compile(r"Compiling (\S+) with global shapes and types (.*?)\. Argument", re.S)


class CompileCounter(logging.Handler):
    """Counts the programs compiled while active, by name, from jax's compile log.

    A compile here is a program jax lowered and compiled in this process (a miss of jax's
    in-memory cache), whether XLA then built it or loaded it from the persistent cache.

        with CompileCounter() as c:
            run()
        c.counts  # Counter({'jit(update)': 1, ...})
    """

    def __init__(self):
        super().__init__(logging.DEBUG)
        self.counts: Counter = Counter()
        self.compiled: list[tuple[str, str]] = []  # (name, argument shapes) of each compile
        self._events_at_start: Counter = Counter()
        self._log_compiles = None

    def emit(self, record: logging.LogRecord) -> None:
        m = _COMPILING.match(record.getMessage())
        if m:
            self.counts[m.group(1)] += 1
            self.compiled.append((m.group(1), m.group(2)))

    def shapes(self, name: str) -> list[str]:
        """The argument shapes of each compile of program `name`, in order."""
        return [s for n, s in self.compiled if n == name]

    def __enter__(self) -> CompileCounter:
        listen()
        self._log_compiles = jax.config.jax_log_compiles
        jax.config.update("jax_log_compiles", True)
        logging.getLogger("jax").addHandler(self)
        self._events_at_start = Counter(_totals)
        return self

    def __exit__(self, *exc) -> None:
        logging.getLogger("jax").removeHandler(self)
        jax.config.update("jax_log_compiles", self._log_compiles)

    @property
    def cache(self) -> dict[str, int]:
        """Persistent-cache hits and misses while active (needs `enable` first)."""
        return {"cache_hits": _totals[HIT_EVENT] - self._events_at_start[HIT_EVENT],
                "cache_misses": _totals[MISS_EVENT] - self._events_at_start[MISS_EVENT]}

    @property
    def total(self) -> int:
        return sum(self.counts.values())
