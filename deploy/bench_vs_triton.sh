#!/usr/bin/env bash
# gssc serve against the real Triton Inference Server serving the same export (gssc export triton
# --pipeline), the same tritonclient requests on real sweeps: labels, one at a time interleaved,
# concurrency 4 in alternating rounds (8 with --concurrency 4 8), and each server's overhead beyond its
# compute (deploy/bench_vs_triton.py). About 30 minutes on a 2-vCPU CPU.
#   bash deploy/bench_vs_triton.sh [OUT] [PAIRS] [ROUNDS]   (default OUT: docs/results/bench_vs_triton, PAIRS 25, ROUNDS 4)
set -euo pipefail
cd "$(dirname "$0")/.."
exec .venv/bin/python deploy/bench_vs_triton.py --out "${1:-docs/results/bench_vs_triton}" --pairs "${2:-25}" --concurrency 4 --rounds "${3:-4}"
