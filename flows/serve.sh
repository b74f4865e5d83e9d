#!/usr/bin/env bash
# `make serve`: a local Prefect server with its UI, and the three deployments of prefect.yaml
# served from this checkout (the nightly schedule included). Ctrl-C stops both.
#   PORT (default 4200), HOST (default 127.0.0.1), CONFIG (default: the project's line_config.yaml)
set -euo pipefail
cd "$(dirname "$0")/.."
PY=.venv/bin/python
PORT="${PORT:-4200}"
HOST="${HOST:-127.0.0.1}"
export PREFECT_SERVER_ANALYTICS_ENABLED=false
export PREFECT_API_URL="http://${HOST}:${PORT}/api"

.venv/bin/prefect server start --host "$HOST" --port "$PORT" &
SERVER=$!
trap 'kill "$SERVER" 2>/dev/null; wait "$SERVER" 2>/dev/null' EXIT INT TERM
for _ in $(seq 1 240); do
  if $PY -c "import urllib.request,sys; urllib.request.urlopen(sys.argv[1], timeout=2)" "$PREFECT_API_URL/health" 2>/dev/null; then
    break
  fi
  kill -0 "$SERVER" 2>/dev/null || { echo "error: prefect server exited; see its log above" >&2; exit 2; }
  sleep 1
done
echo "Prefect UI: http://${HOST}:${PORT}   (deployments: expand-library/nightly, augment-build-job/build-job, sort-and-pack/operator)"
$PY -m flows.serve ${CONFIG:+--config "$CONFIG"}
