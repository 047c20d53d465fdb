# Sourced by deploy/walkthrough.sh and deploy/readiness.sh: start and stop one `gssc serve` on $PORT.
# start_server LOG [ARGS...]: starts `gssc serve --port $PORT ARGS...` with its output in LOG, waits
# until /v2/health/ready answers 200 (exits if the server dies first); READY_S: the seconds it took.
# stop_server: SIGTERM, then waits for it.
SERVER=
stop_server() {
  if [ -n "$SERVER" ]; then kill -TERM "$SERVER" 2>/dev/null || true; wait "$SERVER" 2>/dev/null || true; SERVER=; fi
}
start_server() {
  local log=$1 start
  shift
  start=$(date +%s.%N)
  .venv/bin/gssc serve --port "$PORT" "$@" > "$log" 2>&1 &
  SERVER=$!
  until curl -sf "http://127.0.0.1:$PORT/v2/health/ready" > /dev/null; do
    kill -0 "$SERVER" 2>/dev/null || { echo "the server exited; see $log" >&2; exit 1; }
    sleep 1
  done
  READY_S=$(python3 -c "import sys; print(f'{float(sys.argv[2]) - float(sys.argv[1]):.1f}')" "$start" "$(date +%s.%N)")
}
