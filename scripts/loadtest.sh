#!/usr/bin/env bash
# Load test of the HTTP service, on loopback only and bounded in time.
#
# Builds the release binary, starts `jouleplan serve` on 127.0.0.1 with a throw-away database
# (seeded with the reference robot and its pre-trained model), and runs wrk for DURATION each
# against:
#   1. POST /v1/robots/food-robot-6dof/plans  (default settings, dynamics "model")
#   2. POST /v1/robots/food-robot-6dof/plans  (dynamics "known")
#   3. GET  /healthz
# then prints p50, p99, requests per second and failed requests of each, and the service's
# resident memory (VmRSS from /proc) when idle after start and after the runs.
#
# Settings (environment): DURATION (default 10s), PORT (default 18089), PLAN_CONNECTIONS
# (default 4: the plan endpoints are CPU-bound, more connections only queue), HEALTH_CONNECTIONS
# (default 64), THREADS (wrk threads, default 2), BIN (a jouleplan binary to test instead of
# building this checkout's release binary, e.g. an older build to compare with). Needs wrk
# (`apt-get install -y wrk`).
set -euo pipefail

cd "$(dirname "$0")/.."
DURATION=${DURATION:-10s}
PORT=${PORT:-18089}
PLAN_CONNECTIONS=${PLAN_CONNECTIONS:-4}
HEALTH_CONNECTIONS=${HEALTH_CONNECTIONS:-64}
THREADS=${THREADS:-2}
ADDR="127.0.0.1:${PORT}"
BIN=${BIN:-}

if ! command -v wrk >/dev/null 2>&1; then
  echo "wrk is not installed: apt-get install -y wrk" >&2
  exit 1
fi

if [ -z "$BIN" ]; then
  echo "building the release binary..." >&2
  cargo build --release --quiet
  BIN=./target/release/jouleplan
fi

work=$(mktemp -d)
server=""
cleanup() {
  if [ -n "$server" ] && kill -0 "$server" 2>/dev/null; then
    kill -TERM "$server" 2>/dev/null || true
    wait "$server" 2>/dev/null || true
  fi
  rm -rf "$work"
}
trap cleanup EXIT

RUST_LOG=warn "$BIN" serve --addr "$ADDR" --db "$work/jouleplan.sqlite3" 2>"$work/server.log" &
server=$!

# Wait (at most 10 s) until it answers.
for _ in $(seq 1 100); do
  if "$BIN" healthcheck --addr "$ADDR" --timeout 0.5 >/dev/null 2>&1; then
    break
  fi
  sleep 0.1
done
"$BIN" healthcheck --addr "$ADDR" >/dev/null || { cat "$work/server.log" >&2; exit 1; }

rss_kib() { awk '/^VmRSS:/ {print $2}' "/proc/$server/status"; }
idle_rss=$(rss_kib)

# One request of each kind first: the model is parsed once, then cached.
for dynamics in model known; do
  DYNAMICS=$dynamics timeout 30 wrk -t1 -c1 -d1s -s scripts/loadtest-plan.lua \
    "http://$ADDR/v1/robots/food-robot-6dof/plans" >/dev/null 2>&1 || true
done

# run NAME CONNECTIONS URL [wrk options...]: runs wrk, prints one result line.
run() {
  local name=$1 connections=$2 url=$3
  shift 3
  local out="$work/$name.txt"
  timeout 120 wrk -t"$THREADS" -c"$connections" -d"$DURATION" --latency "$@" "$url" >"$out" 2>&1 || true
  local p50 p99 rps failed total
  p50=$(awk '$1 == "50%" {print $2}' "$out")
  p99=$(awk '$1 == "99%" {print $2}' "$out")
  rps=$(awk '$1 == "Requests/sec:" {print $2}' "$out")
  total=$(awk '/requests in/ {print $1}' "$out")
  failed=$(awk '/Non-2xx or 3xx responses:/ {n += $NF} /Socket errors:/ {gsub(",", ""); n += $4 + $6 + $8 + $10} END {print n + 0}' "$out")
  printf '%-22s %6s conns  p50 %9s  p99 %9s  %10s req/s  %8s requests  %s failed\n' \
    "$name" "$connections" "${p50:-?}" "${p99:-?}" "${rps:-?}" "${total:-?}" "$failed"
}

echo "service on $ADDR, wrk -t$THREADS -d$DURATION (client and server share this machine's $(nproc) cores)"
DYNAMICS=model run plan-model "$PLAN_CONNECTIONS" "http://$ADDR/v1/robots/food-robot-6dof/plans" \
  -s scripts/loadtest-plan.lua
DYNAMICS=known run plan-known "$PLAN_CONNECTIONS" "http://$ADDR/v1/robots/food-robot-6dof/plans" \
  -s scripts/loadtest-plan.lua
run healthz "$HEALTH_CONNECTIONS" "http://$ADDR/healthz"

sleep 1
echo "resident memory: idle after start $((idle_rss / 1024)) MiB ($idle_rss KiB), after the runs $(( $(rss_kib) / 1024 )) MiB"
