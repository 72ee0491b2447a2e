#!/usr/bin/env bash
# Fetch the wheels the GPU machine lacks (mujoco, mujoco-mjx and their extras) into .whl/,
# for Python 3.12 on x86_64. On the device: pip install --no-deps --no-index .whl/*.whl
set -euo pipefail
cd "$(dirname "$0")/.."
mkdir -p .whl
pip download -q --no-deps --only-binary=:all: --python-version 3.12 \
  --platform manylinux2014_x86_64 --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 \
  -d .whl \
  mujoco==4.0.1 mujoco-core==4.0.1 mujoco-studio==4.0.1 mujoco-studio-wasm==4.0.1 \
  mujoco-mjx==3.17.0 glfw pyopengl websockets trimesh ml-collections tensorboardX
ls -la .whl
