#!/usr/bin/env bash
# The prepared GPU check of the paper preset (benchmarks/bench_gpu.py): planning steps at the robot and paper
# budgets and a training step, bf16, eager and compiled, on one GPU in a few minutes. It needs neither ManiSkill
# nor SAPIEN; the other packages the GPU image lacks travel as wheels (cp312, manylinux x86-64):
#
#   bash benchmarks/gpu_check.sh download      # here, once: the wheels into .whl/ (ignored by git; about 14 MB)
#   bash benchmarks/gpu_check.sh               # on the GPU machine, from the repository root (writes $OUT or /tmp)
#
# The versions are this project's (make setup's environment); torch is the GPU machine's own.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
WHEELS=(tensordict==0.15.7 torchrl==0.15.0 pyvers==0.2.3 hoptorch==0.1.4 diffusers==0.43.0 importlib_metadata==10.2.0
        gymnasium==1.4.0 farama-notifications==0.0.4)

if [ "${1:-}" = download ]; then
  grep -qx "/.whl/" .git/info/exclude 2>/dev/null || echo "/.whl/" >> .git/info/exclude
  python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
    --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 --platform manylinux_2_17_x86_64 \
    --platform manylinux2014_x86_64 -d .whl "${WHEELS[@]}"
  ls -la .whl
  exit 0
fi

out=${OUT:-/tmp}
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target /tmp/site .whl/*.whl
# this package itself, without its dependencies (the simulator among them)
python3 -m pip install -q --no-deps --no-build-isolation --no-compile --target /tmp/site .
export PYTHONPATH=/tmp/site PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$out/gpu.csv"
python3 benchmarks/bench_gpu.py --out "$out/bench_gpu.json" 2>&1 | tee "$out/bench_gpu.log"
