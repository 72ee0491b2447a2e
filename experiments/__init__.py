"""Experiment entry points (absl scripts); run as `python -m experiments.<name>`.

Importing the package first silences third-party noise (experiments/cli.py:
`silence_third_party`), before any script imports jax or mujoco. Every script then runs with the
persistent XLA compilation cache (phinav_jax/compile_cache.py): `--compilation_cache=DIR` (or
`PHINAV_COMPILATION_CACHE=DIR`) moves it, `off` turns it off; on a GPU
the threefry PRNG compiles through jax's kernel (`compile_cache.fast_gpu_compiles`).
"""

from absl import app, flags

from experiments.cli import silence_third_party

silence_third_party()

from phinav_jax import compile_cache  # noqa: E402  (after the silencing)

_CACHE = flags.DEFINE_string(
    "compilation_cache", None,
    "Persistent XLA compilation cache folder (default: $PHINAV_COMPILATION_CACHE, then "
    "$JAX_COMPILATION_CACHE_DIR, then ~/.cache/phinav_jax/xla); 'off' for none.")


def _enable() -> None:
    compile_cache.enable(_CACHE.value if flags.FLAGS.is_parsed() else None)
    compile_cache.fast_gpu_compiles()


# After the flags are parsed, before any main (and so before jax.distributed.initialize).
app.call_after_init(_enable)
