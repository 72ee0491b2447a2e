"""The test package. pytest imports it before `conftest.py`, so this is where the suite points
JAX's persistent compilation cache at one directory before anything imports jax.

Both pytest-xdist workers and every subprocess a test starts (the experiment scripts, the
notebooks' kernels, the 4-device check) inherit `JAX_COMPILATION_CACHE_DIR`, so a program one of
them compiled is loaded from disk by the others instead of compiled again (XLA's CPU compiles are
most of the suite's time). The cache lives in `.pytest_cache/jax` (git-ignored) and so also
carries over between local runs; a fresh clone starts empty. Set `JAX_COMPILATION_CACHE_DIR`
yourself to use another directory. JAX keys every entry by the program's HLO, the compile
options, the backend and the jax version, so a stale entry is never loaded; but old entries stay
(a cold run writes about 60 MB): `rm -rf .pytest_cache/jax`, or set
`JAX_COMPILATION_CACHE_MAX_SIZE` (bytes; JAX then evicts the least recently used entries).

It also adds `TEST_XLA_FLAGS` to `XLA_FLAGS`: LLVM's optimisation level 0 and no expensive LLVM
passes for XLA's CPU code. The suite's programs run on batches of a few episodes, so compiling them
is most of their cost, and these flags cut cold compiles by about a quarter (tests/test_cma.py with
tests/test_env.py, empty cache: 130 s -> 99 s on this 2-core CPU; with conftest's one tiny dataset
build per process, the suite from a fresh clone went from 23-28 min to 19.7 min). XLA's HLO passes
stay as they are; LLVM may fuse fewer multiply-adds, which can move the last bits of a float result
(the suite passes under both settings). A test whose cost is running, not compiling, starts a
subprocess with `conftest.optimised_env()`. Set `PHINAV_TEST_XLA_OPT=1` to run the whole suite with
XLA's default optimisation.
"""

import os
from pathlib import Path

os.environ.setdefault("JAX_COMPILATION_CACHE_DIR",
                      str(Path(__file__).resolve().parents[1] / ".pytest_cache" / "jax"))

TEST_XLA_FLAGS = "--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true"
if os.environ.get("PHINAV_TEST_XLA_OPT") != "1" and TEST_XLA_FLAGS not in os.environ.get(
        "XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {TEST_XLA_FLAGS}".strip()
