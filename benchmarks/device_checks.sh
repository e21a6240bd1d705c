#!/usr/bin/env bash
# The checks that need a GPU machine, in one short run (about 8 minutes): the CUDA tests, the CUDA
# throughput lines of the training benchmark and of BeamRider's convolutional members, and the
# engine's tests on that machine's CPU (our operators at its best capability, AVX-512 where it has
# it). Run from the repository root there;
# it writes its logs under $OUT (default /tmp/device_checks).
#
# The GPU machine has PyTorch but no index to install from: carry the wheels of the packages it
# lacks in .whl/ (kept out of git by .git/info/exclude), fetched here once with
#   python3 -m pip download --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
#     --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 \
#     -d .whl gymnasium==1.4.0 farama-notifications omegaconf==2.3.1 stable-baselines3==2.9.2 ale-py==0.12.1
#   python3 -m pip wheel --no-deps -w .whl antlr4-python3-runtime==4.9.3
set -uo pipefail
OUT=${OUT:-/tmp/device_checks}
mkdir -p "$OUT"
PY=${PYTHON:-python3}
if ! "$PY" -c "import gymnasium, omegaconf, stable_baselines3" 2>/dev/null; then
  "$PY" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target /tmp/site .whl/*.whl || exit 1
  export PYTHONPATH=/tmp/site
fi
export PYTHONPATH=$PWD/src:$PWD/tests${PYTHONPATH:+:$PYTHONPATH} PYTHONUNBUFFERED=1 MPLBACKEND=Agg
{
  nvidia-smi -L 2>&1
  lscpu | grep -E "^Model name|^CPU\(s\)"
  "$PY" -c "import torch; print('torch', torch.__version__, 'capability', torch.backends.cpu.get_cpu_capability(),
'cuda', torch.cuda.is_available() and torch.cuda.get_device_name(0))"
} > "$OUT/machine.txt" 2>&1
cat "$OUT/machine.txt"

echo "== CUDA tests (every method on frames, on the GPU)"
timeout 240 "$PY" -m pytest -q -p no:cacheprovider tests/test_image_networks.py 2>&1 | tee "$OUT/cuda_tests.log" | tail -4

echo "== training benchmark (CPU ratios and cuda_member_iterations_per_s)"
timeout 300 "$PY" benchmarks/train_throughput.py --methods bc icil --iterations 300 --rounds 1 \
  --sequential-sample 2 --icil-iterations 300 --cuda-iterations 500 2>&1 | tee "$OUT/benchmark.log" \
  | grep -E "^cpu_capability|^operators|speedup|cuda_member|same results"

echo "== BeamRider's convolutional members on the GPU (cnn_member_iterations_per_s)"
timeout 120 "$PY" benchmarks/cnn_throughput.py --iterations 20 --device cuda 2>&1 | tee "$OUT/cnn_benchmark.log" \
  | grep -E "^machine|cnn_member"

echo "== the engine's tests on this CPU (our operators where they build)"
timeout 300 "$PY" -m pytest -q -p no:cacheprovider -n 8 tests/test_accel.py tests/test_methods_contract.py \
  tests/test_baselines.py tests/test_icil.py tests/test_optim.py 2>&1 | tee "$OUT/engine_tests.log" | tail -4
