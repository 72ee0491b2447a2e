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
"""

import os
from pathlib import Path

os.environ.setdefault("JAX_COMPILATION_CACHE_DIR",
                      str(Path(__file__).resolve().parents[1] / ".pytest_cache" / "jax"))
