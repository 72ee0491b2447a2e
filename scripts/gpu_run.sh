#!/usr/bin/env bash
# One device-machine call (see /work/.library/device): install the carried mujoco wheels, record
# versions, then run the parts named in PARTS (default: env,policy,tests) with outputs in $OUT:
#   env     the env benchmarks (mono and pano) on the GPU
#   policy  the rollout/train benchmarks with the full CMA policy
#   dagger  CMA-DAgger on the carried data/r2r (sized by R2R_DAGGER, see below), evaluated
#   ss      CMA with scheduled sampling on data/r2r (sized by R2R_SS), evaluated
#   tests   the env/render/metric tests
# Carry .whl (scripts/fetch_wheels.sh) and, for dagger/ss, data/r2r.
set -uo pipefail
ls .whl/*.whl >/dev/null || { echo "no .whl/ here: run scripts/fetch_wheels.sh and carry .whl"; exit 1; }
python -m pip install --no-deps --no-index .whl/*.whl 2>&1 | tail -3
python -c "import mujoco, mujoco.mjx" || { echo "mujoco did not install"; exit 1; }
export PYTHONPATH=$PWD PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
python -c "import jax, flax, optax, orbax.checkpoint as oc, mujoco, scipy; print('jax', jax.__version__, 'flax', flax.__version__, 'optax', optax.__version__, 'mujoco', mujoco.__version__, 'scipy', scipy.__version__, jax.devices())"
cp docs/benchmarks.md docs/benchmarks.json "$OUT"/
PARTS=${PARTS:-env,policy,tests}
has() { [[ ",$PARTS," == *",$1,"* ]]; }
bench() { python -m experiments.benchmark --device=gpu --preset=r2r \
  --out="$OUT"/benchmarks.md --json="$OUT"/benchmarks.json "$@" 2>&1 | grep -v "^I1\|^W1"; }
if has env; then
  bench --what=env --batch_sizes=${BATCHES:-1,64,512,2048,4096,8192,16384} | tee "$OUT"/gpu_env.log
  bench --what=env --views=pano --batch_sizes=${PANO_BATCHES:-1,64,512,2048,4096} | tee "$OUT"/gpu_pano.log
fi
if has policy; then
  bench --what=rollout,train --batch_sizes=${POLICY_BATCHES:-5,32,128,512} --repeats=3 | tee "$OUT"/gpu_policy.log
fi
train() {  # name config timeout overrides...
  local name=$1 config=$2 limit=$3; shift 3
  timeout "$limit" python -m experiments.train --config="$config" --workdir="$OUT/$name" \
    --config.trainer.progress_bar=False "$@" 2>&1 | grep -v "^I1\|^W1" | tee "$OUT/$name.log"
  rm -rf "$OUT/$name/checkpoints"  # too large to bring back; config, metrics, evals stay
}
# Sized for one 10-minute call (VLN-CE's own 10 x 5000 x 4 epochs at batch 5 is ~220k updates).
if has dagger; then
  train r2r_cma_dagger experiments/configs/cma_dagger.py:r2r ${DAGGER_LIMIT:-420} \
    ${R2R_DAGGER:---config.trainer.iterations=3 --config.trainer.update_size=1000 --config.trainer.batch_size=32 --config.trainer.epochs=2 --config.trainer.collect_batch=500 --config.trainer.rollout_steps=200 --config.eval.batch_size=1024}
fi
if has ss; then
  train r2r_cma_ss experiments/configs/cma_scheduled_sampling.py:r2r ${SS_LIMIT:-420} \
    ${R2R_SS:---config.trainer.updates=200 --config.trainer.decay_every=50 --config.trainer.batch_size=32 --config.trainer.collect_batch=32 --config.trainer.rollout_steps=200 --config.eval.batch_size=1024 --config.trainer.log_every=25}
fi
if has tests; then
  python -m pytest -q -p no:cacheprovider tests/test_render.py tests/test_env.py tests/test_metrics.py 2>&1 | tail -5 | tee "$OUT"/gpu_tests.log
fi
