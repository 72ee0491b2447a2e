#!/usr/bin/env bash
# One device-machine call (see /work/.library/device): install the carried mujoco wheels, record
# versions, run the env benchmarks on the GPU into $OUT, then the env/render/metric tests there.
set -uo pipefail
ls .whl/*.whl >/dev/null || { echo "no .whl/ here: run scripts/fetch_wheels.sh and carry .whl"; exit 1; }
python -m pip install --no-deps --no-index .whl/*.whl 2>&1 | tail -3
python -c "import mujoco, mujoco.mjx" || { echo "mujoco did not install"; exit 1; }
export PYTHONPATH=$PWD PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
python -c "import jax, flax, optax, orbax.checkpoint as oc, mujoco, scipy; print('jax', jax.__version__, 'flax', flax.__version__, 'optax', optax.__version__, 'mujoco', mujoco.__version__, 'scipy', scipy.__version__, jax.devices())"
cp docs/benchmarks.md docs/benchmarks.json "$OUT"/
B=${BATCHES:-1,64,512,2048,4096,8192,16384}
python -m experiments.benchmark --what=env --device=gpu --preset=r2r --batch_sizes=$B \
  --out="$OUT"/benchmarks.md --json="$OUT"/benchmarks.json 2>&1 | grep -v "^I1\|^W1" | tee "$OUT"/gpu_env.log
python -m experiments.benchmark --what=env --device=gpu --preset=r2r --views=pano \
  --batch_sizes=${PANO_BATCHES:-1,64,512,2048,4096} \
  --out="$OUT"/benchmarks.md --json="$OUT"/benchmarks.json 2>&1 | grep -v "^I1\|^W1" | tee "$OUT"/gpu_pano.log
if [ "${RUN_TESTS:-1}" = 1 ]; then
  python -m pytest -q -p no:cacheprovider tests/test_render.py tests/test_env.py tests/test_metrics.py 2>&1 | tail -5 | tee "$OUT"/gpu_tests.log
fi
