#!/usr/bin/env bash
# The README's "Using the service" request and its walk-through, run as pasted, with every output kept:
#   bash deploy/walkthrough.sh [OUT]      (default OUT: docs/results/walkthrough; needs .venv from `make test`)
# Starts `gssc serve` on the bundled default models (every setting at its default, a cold compile
# cache in a temporary folder), records the seconds until /v2/health/ready answers 200, sends the
# README's curl request, runs the walk-through (synth, dump-base, refine, eval, render, describe, dwiou,
# bench), stops the server and starts it once more on the now warm compile cache (readiness, warm).
# The README's walk-through figures come from the files written here.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-docs/results/walkthrough}
PORT=${GSSC_WALKTHROUGH_PORT:-8000}
mkdir -p "$OUT"
WORK=$(mktemp -d /tmp/gssc-walkthrough.XXXXXX)
export GSSC_COMPILE_CACHE_DIR="$WORK/compile-cache"   # cold: the ready time includes the compilation
SWEEP=../shared/data/real/semantickitti_mini_v1.0/sequences/08/voxels/000000.bin

# shellcheck source=deploy/server_lib.sh
source deploy/server_lib.sh
trap 'stop_server; rm -rf "$WORK"' EXIT
start_server "$OUT/serve.log"
echo "ready after ${READY_S} s (cold compile cache)" | tee "$OUT/ready.txt"
curl -s "http://127.0.0.1:$PORT/v1/models" > "$OUT/models.json"

# "Using the service": one request, headers kept
curl -s -X POST "http://127.0.0.1:$PORT/v1/complete?encoding=raw" \
  -H 'Content-Type: application/octet-stream' --data-binary @"$SWEEP" \
  -D "$OUT/headers.txt" -o "$WORK/labels.u16"
cat "$OUT/headers.txt"

# the walk-through
D="$WORK/demo"
{
  set -x
  .venv/bin/gssc synth --scenes 2 --seed 123 --out "$D/ps3" --split-name valid
  .venv/bin/gssc dump-base --root "$D/ps3" --split valid --out "$D/base"
  .venv/bin/gssc refine --dataset "$D/ps3" --base-predictions "$D/base" --base-layout semantickitti \
      --output "$D/refined" --split valid --zip "$D/submission.zip"
  .venv/bin/gssc eval --dataset "$D/ps3" --predictions "$D/refined" --split valid --json "$OUT/scores_refined.json" --output "$D"
  .venv/bin/gssc eval --dataset "$D/ps3" --predictions "$D/base" --split valid --json "$OUT/scores_base.json" --output "$D/base-scores"
  .venv/bin/gssc render --dataset "$D/ps3" --frame 08/000000 --base-predictions "$D/base" \
      --predictions "$D/refined" --out "$OUT/render"
  .venv/bin/gssc describe s2d2-full --json > "$OUT/describe_s2d2-full.json"
  .venv/bin/gssc dwiou --iou 23.2 23.3 12.4 --rate 3.23
  .venv/bin/gssc bench --server "http://127.0.0.1:$PORT" --concurrency 1 --requests 4 --out "$OUT/bench"
  set +x
} 2>&1 | tee "$OUT/walkthrough.log"

stop_server
start_server "$OUT/serve_warm.log"
echo "ready after ${READY_S} s (warm compile cache, second start)" | tee -a "$OUT/ready.txt"
