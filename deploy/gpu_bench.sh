#!/usr/bin/env bash
# GPU benchmark of the S2D2 refiner on a fresh machine WITHOUT network access.
#
#   deploy/gpu_bench.sh WHEEL_DIR [gpu_bench.py options, e.g. --json gpu.json --weights DIR]
#
# WHEEL_DIR holds the wheels to install offline: a CUDA build of torch (matching the driver) and its
# nvidia-* dependencies, numpy, scipy, safetensors, pyyaml, tqdm, onnx and optionally onnxruntime-gpu
# (for the ort_cuda / ort_tensorrt paths) and tensorrt. Everything is installed with --no-index into a
# fresh virtual environment; the repository itself is used from this checkout (PYTHONPATH), not
# installed. Prints the card's name, the refiner N = 1 time per GPU path and the base + refiner rate.
# On a machine without a GPU, `--dry-run` runs every stage on the CPU (small grid; not GPU numbers):
#   GSSC_BENCH_VENV=.venv deploy/gpu_bench.sh EMPTY_DIR --dry-run --model s2d2-tiny
# (tests/unit/test_gpu_bench_dry_run.py does exactly that).
set -euo pipefail
WHEELS="${1:?usage: deploy/gpu_bench.sh WHEEL_DIR [options]}"
shift
[ -d "$WHEELS" ] || { echo "error: wheel directory $WHEELS does not exist" >&2; exit 2; }
REPO="$(cd "$(dirname "$0")/.." && pwd)"
VENV="${GSSC_BENCH_VENV:-/tmp/gssc-gpu-bench-venv}"
PY="${PYTHON:-python3}"
command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv || true
if [ ! -x "$VENV/bin/python" ]; then
    "$PY" -m venv "$VENV"
fi
PIP=("$VENV/bin/python" -m pip install -q --no-index --find-links "$WHEELS")
"${PIP[@]}" torch numpy scipy safetensors pyyaml tqdm
"${PIP[@]}" onnx || echo "note: no onnx wheel; the onnxruntime paths will be skipped"
"${PIP[@]}" onnxruntime-gpu || echo "note: no onnxruntime-gpu wheel; ort_cuda / ort_tensorrt will be skipped"
"${PIP[@]}" tensorrt 2>/dev/null || true
cd "$REPO"
# a hard wall-clock cap: the whole run must stay under 10 minutes
PYTHONPATH="$REPO" timeout 590 "$VENV/bin/python" deploy/gpu_bench.py "$@"
