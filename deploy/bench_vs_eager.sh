#!/usr/bin/env bash
# The default request (base + refiner N = 1, bundled models) on a server with every setting at its
# default against the same request on a server with GSSC_EXECUTION_PATH=eager (exact float32 for every
# stage), sent one at a time and interleaved by `gssc bench --reference`:
#   bash deploy/bench_vs_eager.sh [OUT] [PAIRS]   (default OUT: docs/results/bench_vs_eager, PAIRS 6)
# CANDIDATE_PATH=NAME (optional) pins the candidate's refiner path (GSSC_EXECUTION_PATH=NAME; its base
# stays on auto), e.g. fast_compile for the exact float32 paths only on a CPU where auto takes bf16.
# Both servers use torch's default threads and never compute at the same time (the client waits for
# each answer); the requests are real sweeps of sequence 08. Writes OUT/paired.json, the bench output
# (OUT/bench.txt) and both server logs.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-docs/results/bench_vs_eager}
PAIRS=${2:-6}
mkdir -p "$OUT"
SWEEPS=(../shared/data/real/semantickitti_mini_v1.0/sequences/08/voxels/0000{00,05,10}.bin)
PIDS=()
trap 'for p in "${PIDS[@]}"; do kill -TERM "$p" 2>/dev/null || true; done; wait 2>/dev/null || true' EXIT
if [[ -n "${CANDIDATE_PATH:-}" ]]; then export GSSC_EXECUTION_PATH=$CANDIDATE_PATH; fi
.venv/bin/gssc serve --port 8010 --grpc-port 0 > "$OUT/serve_default.log" 2>&1 &
unset GSSC_EXECUTION_PATH
PIDS+=($!)
GSSC_EXECUTION_PATH=eager .venv/bin/gssc serve --port 8011 --grpc-port 0 > "$OUT/serve_eager.log" 2>&1 &
PIDS+=($!)
.venv/bin/gssc bench --server http://127.0.0.1:8010 --reference http://127.0.0.1:8011 --requests "$PAIRS" \
    --sweep "${SWEEPS[@]}" --out "$OUT" | tee "$OUT/bench.txt"
