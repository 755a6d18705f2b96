#!/bin/sh
# GPU benchmark: the same bench.json as `mtled bench`, with float32 kernels on CUDA (or Vulkan).
# On a machine with a GPU, from a checkout whose .venv exists (or that can reach the package registry once):
#     sh bench/gpu.sh [OUT_DIR]          # default out/bench-gpu; its time on a GPU is not measured yet
set -e
cd "$(dirname "$0")/.."
[ -x .venv/bin/mtled ] || make .venv/.installed
export TI_SKIP_VERSION_CHECK=ON ENABLE_TAICHI_HEADER_PRINT=0
.venv/bin/mtled bench --arch gpu --precision f32 --out "${1:-out/bench-gpu}"
