#!/usr/bin/env bash
# Readiness of `gssc serve` on the bundled default models, cold and warm:
#   bash deploy/readiness.sh [OUT]      (default OUT: docs/results/readiness; needs .venv from `make test`)
# Starts the server with every setting at its default and an empty compile cache in a temporary folder
# (cold: the time includes every compilation), records the seconds until /v2/health/ready answers 200,
# stops it and starts it once more on the now filled cache (warm). Writes OUT/ready.txt and both logs.
# The same two figures as deploy/walkthrough.sh, without its walk-through.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-docs/results/readiness}
PORT=${GSSC_READINESS_PORT:-8020}
mkdir -p "$OUT"
WORK=$(mktemp -d /tmp/gssc-readiness.XXXXXX)
export GSSC_COMPILE_CACHE_DIR="$WORK/compile-cache"
# shellcheck source=deploy/server_lib.sh
source deploy/server_lib.sh
trap 'stop_server; rm -rf "$WORK"' EXIT
start_server "$OUT/serve_cold.log" --grpc-port 0
echo "ready after ${READY_S} s (cold compile cache)" | tee "$OUT/ready.txt"
curl -s "http://127.0.0.1:$PORT/v1/models" > "$OUT/models.json"
stop_server
start_server "$OUT/serve_warm.log" --grpc-port 0
echo "ready after ${READY_S} s (warm compile cache, second start)" | tee -a "$OUT/ready.txt"
