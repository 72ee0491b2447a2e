"""Where a figure came from: the commit, the code's fingerprint and the host CPU, recorded in
every run's `run.json`, the suite's `done.json` files and the benchmark's metadata.

The host matters on the CPU: the same stage measured ~20% apart on two 2-core hosts (an Intel Xeon
and an AMD EPYC; docs/results.md, Table 7), so a rate without its host cannot be compared. Only
the standard library here: `experiments/reproduce.py` imports this without starting JAX.
"""

from __future__ import annotations

import hashlib
import os
import platform
import subprocess
from collections.abc import Sequence
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
CPUINFO = Path("/proc/cpuinfo")
# What makes a run's result: the library, the experiment scripts and their configs, and the
# pinned packages. README, docs and results are not in it.
CODE_DIRS = ("phinav_jax", "experiments")
CODE_FILES = ("pyproject.toml",)


def commit(dirty: bool = False, root: Path = ROOT) -> str:
    """The checkout's short commit, with "+dirty" when `dirty` and the tree has changes.

    $PHINAV_COMMIT overrides it: a copied tree whose .git is stale, as on the device machine
    (scripts/gpu_run.sh sets it from .gpu/commit). "unknown" outside a git checkout.
    """
    if os.environ.get("PHINAV_COMMIT"):
        return os.environ["PHINAV_COMMIT"]
    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                             text=True, check=True, cwd=root).stdout.strip() or "unknown"
        if dirty and subprocess.run(["git", "status", "--porcelain"], capture_output=True,
                                    text=True, check=True, cwd=root).stdout.strip():
            out += "+dirty"
        return out
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def code_version(root: Path = ROOT, exclude: Sequence[str] = ()) -> str:
    """A fingerprint of the code: 16 hex digits of a SHA-256 over the path and bytes of every
    `*.py` under CODE_DIRS and of CODE_FILES, but the paths (relative, as `experiments/x.py`) in
    `exclude`. Two checkouts with the same fingerprint run the same experiments whatever their
    commits, so a suite resumes across commits that change only docs or results (committing a
    partial RESULTS.md, say), and in a copied tree without .git (the device machine's). A file
    outside git (a scratch `.py` under experiments/) counts too."""
    h = hashlib.sha256()
    files = [root / f for f in CODE_FILES if (root / f).is_file()]
    for d in CODE_DIRS:
        files += sorted((root / d).rglob("*.py"))
    for f in files:
        rel = f.relative_to(root).as_posix()
        if rel in exclude:
            continue
        h.update(f"{rel}\0{f.stat().st_size}\0".encode())
        h.update(f.read_bytes())
    return h.hexdigest()[:16]


def host_cpu(cpuinfo: Path = CPUINFO) -> str:
    """The host CPU's model name ("AMD EPYC"), from /proc/cpuinfo where there is one, else what
    `platform` says, else "unknown"."""
    try:
        for line in cpuinfo.read_text().splitlines():
            key, _, value = line.partition(":")
            if key.strip() == "model name" and value.strip():
                return value.strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


def host() -> dict:
    """The host's CPU model and core count, as run records store them."""
    return {"host_cpu": host_cpu(), "cpu_count": os.cpu_count()}
