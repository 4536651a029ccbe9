#!/usr/bin/env bash
# Soak test of the HTTP service, on loopback only and bounded in time.
#
# Builds the release binary, starts `jouleplan serve` on 127.0.0.1 with a throw-away database
# file (seeded with the reference robot and its pre-trained model) and, for DURATION seconds,
# mixes in a loop:
#   - plans (POST /v1/robots/food-robot-6dof/plans, model and known dynamics, varying seeds),
#   - dataset uploads that queue short training jobs (CSV, `time_budget_s` of a few seconds),
#     some of which are refused with 429 while the queue is full,
#   - cancels of queued or running jobs,
#   - readiness probes and listings,
#   - restarts of the service every RESTART_EVERY seconds, alternately with SIGTERM and with
#     SIGKILL, on the same database.
# At the end it waits for the job queue to drain and prints: requests by kind and status, every
# 5xx or unexpected status (an error), jobs by final status (none may stay running), and the
# service's resident memory (VmRSS) after its first requests and at the end of each run.
# Exit status 1 if any error was seen.
#
# Settings (environment): DURATION (default 600), RESTART_EVERY (default 90), PORT (default
# 18090). Needs curl.
set -euo pipefail

cd "$(dirname "$0")/.."
DURATION=${DURATION:-600}
RESTART_EVERY=${RESTART_EVERY:-90}
PORT=${PORT:-18090}
ADDR="127.0.0.1:${PORT}"
BASE="http://$ADDR"
ROBOT=food-robot-6dof
BIN=./target/release/jouleplan

echo "building the release binary..." >&2
cargo build --release --quiet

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

: >"$work/statuses"   # one line per request: KIND STATUS
: >"$work/errors"     # one line per unexpected answer
: >"$work/rss"        # one line per server run: START_KIB END_KIB

rss_kib() { awk '/^VmRSS:/ {print $2}' "/proc/$server/status" 2>/dev/null || echo 0; }

start_server() {
  RUST_LOG=warn "$BIN" serve --addr "$ADDR" --db "$work/jouleplan.sqlite3" \
    --train-workers 1 --max-queued-jobs 4 --plan-workers 1 2>>"$work/server.log" &
  server=$!
  for _ in $(seq 1 200); do
    if "$BIN" healthcheck --addr "$ADDR" --timeout 0.5 >/dev/null 2>&1; then
      return 0
    fi
    sleep 0.05
  done
  echo "the service did not come up" >&2
  tail -20 "$work/server.log" >&2
  exit 1
}

stop_server() {
  local signal=$1
  kill "-$signal" "$server" 2>/dev/null || true
  wait "$server" 2>/dev/null || true
  server=""
}

# request KIND EXPECTED METHOD PATH [curl options...]: one request; records its status and
# whether it was one of the EXPECTED ones (a |-separated list).
request() {
  local kind=$1 expected=$2 method=$3 path=$4
  shift 4
  local status
  status=$(curl -s -o "$work/body" -w '%{http_code}' -X "$method" --max-time 60 "$@" "$BASE$path" || true)
  echo "$kind $status" >>"$work/statuses"
  if ! [[ "|$expected|" == *"|$status|"* ]]; then
    echo "$kind $method $path -> $status: $(head -c 300 "$work/body")" >>"$work/errors"
  fi
}

plan_body() {
  local seed=$1 dynamics=$2
  printf '{"start": [0, 0, 0, 0, 0, 0], "goal": [0.6, -0.4, 0.5, 0.3, 0.6, 0.4], "duration_s": 3, "dynamics": "%s", "optimizer": {"seed": %d}}' \
    "$dynamics" "$seed"
}

"$BIN" simulate --robot fixtures/robots/food-robot-6dof.json --samples 300 --period 0.25 \
  --noise-tau 0.1 --seed 3 -o "$work/data.csv" >/dev/null

start_server
for i in 1 2 3; do
  request plan 200 POST "/v1/robots/$ROBOT/plans" -H 'content-type: application/json' \
    -d "$(plan_body "$i" model)"
done
run_start_rss=$(rss_kib)
first_rss=$run_start_rss

began=$(date +%s)
last_restart=$began
restarts=0
i=0
while [ $(( $(date +%s) - began )) -lt "$DURATION" ]; do
  i=$((i + 1))
  dynamics=model
  [ $((i % 3)) -eq 0 ] && dynamics=known
  request plan 200 POST "/v1/robots/$ROBOT/plans" -H 'content-type: application/json' \
    -d "$(plan_body "$i" "$dynamics")"
  if [ $((i % 4)) -eq 0 ]; then
    request upload '202|429' POST \
      "/v1/robots/$ROBOT/datasets?method=grey-box&seed=$i&time_budget_s=3&activate=false" \
      -H 'content-type: text/csv' --data-binary "@$work/data.csv"
    job=$(sed -n 's/.*"id":"\(job_[^"]*\)".*/\1/p' "$work/body" | head -1)
    if [ -n "$job" ] && [ $((i % 8)) -eq 0 ]; then
      request cancel '200|202|409' POST "/v1/jobs/$job/cancel"
    fi
  fi
  if [ $((i % 5)) -eq 0 ]; then
    request ready 200 GET /readyz
    request list 200 GET "/v1/robots/$ROBOT/plans?limit=10"
    request jobs 200 GET "/v1/jobs?robot_id=$ROBOT&limit=20"
  fi
  if [ $(( $(date +%s) - last_restart )) -ge "$RESTART_EVERY" ]; then
    echo "$run_start_rss $(rss_kib)" >>"$work/rss"
    signal=TERM
    [ $((restarts % 2)) -eq 1 ] && signal=KILL
    stop_server "$signal"
    restarts=$((restarts + 1))
    echo "restart $restarts ($signal) after $(( $(date +%s) - began )) s" >&2
    start_server
    request ready 200 GET /readyz
    run_start_rss=$(rss_kib)
    last_restart=$(date +%s)
  fi
done

# Let the queue drain (bounded), then no job may be left running or queued.
for _ in $(seq 1 120); do
  curl -s "$BASE/v1/jobs?robot_id=$ROBOT&limit=100" >"$work/jobs.json"
  if ! grep -q '"status":"\(queued\|running\)"' "$work/jobs.json"; then
    break
  fi
  sleep 1
done
echo "$run_start_rss $(rss_kib)" >>"$work/rss"
curl -s "$BASE/v1/jobs?robot_id=$ROBOT&limit=100" >"$work/jobs.json"
request ready 200 GET /readyz

echo
echo "soak: $(( $(date +%s) - began )) s, $restarts restarts, $(wc -l <"$work/statuses") requests"
echo "requests by kind and status:"
sort "$work/statuses" | uniq -c | awk '{printf "  %-8s %s  %6d\n", $2, $3, $1}'
echo "jobs by status (last 100):"
grep -o '"status":"[a-z]*"' "$work/jobs.json" | sort | uniq -c | awk '{printf "  %s %6d\n", $2, $1}'
if grep -q '"status":"\(queued\|running\)"' "$work/jobs.json"; then
  echo "job left queued or running after the drain" >>"$work/errors"
fi
echo "resident memory per run (KiB, after the first requests -> at its end):"
awk '{printf "  run %d: %s -> %s\n", NR, $1, $2}' "$work/rss"
echo "  first run at start: $first_rss KiB; last run at end: $(rss_kib) KiB"
if grep -qi 'panicked' "$work/server.log"; then
  echo "a panic in the server log" >>"$work/errors"
fi
errors=$(wc -l <"$work/errors")
echo "errors: $errors"
if [ "$errors" -gt 0 ]; then
  head -20 "$work/errors"
  exit 1
fi
