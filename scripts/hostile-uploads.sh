#!/usr/bin/env bash
# What rejected uploads cost the service, on loopback only.
#
# Builds the release binary, starts `jouleplan serve` with a throw-away in-memory store, and
# sends bodies just under the default 16 MiB body limit that are rejected (422), COPIES at once
# (default 2), each kind in turn:
#   csv-columns   one CSV header line of 8 million empty column names,
#   csv-names     one CSV header line of 16 MiB of unknown column names,
#   json-key      a JSON dataset whose one unknown member has a 16 MiB name,
#   plan-key      a plan body whose one unknown member has a 16 MiB name,
#   robot-name    a robot document whose joint name is 16 MiB long.
# For each kind it prints the statuses, the largest answer in bytes, the slowest answer in
# seconds and the service's peak resident memory so far (VmHWM from /proc, KiB), after an idle
# baseline.
#
# Settings (environment): COPIES (default 2), PORT (default 18091). Needs curl and python3.
set -euo pipefail

cd "$(dirname "$0")/.."
COPIES=${COPIES:-2}
PORT=${PORT:-18091}
ADDR="127.0.0.1:${PORT}"
BASE="http://$ADDR"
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

python3 - "$work" <<'EOF'
import json, sys
work = sys.argv[1]
size = 16 * 1024 * 1024 - 4096
open(f"{work}/csv-columns", "w").write("," * (size // 2) + "\n")
open(f"{work}/csv-names", "w").write(",".join(["x" * 60] * (size // 61)) + "\n")
open(f"{work}/json-key", "w").write('{"samples": [], "' + "k" * (size - 64) + '": 1}')
plan = {"start": [0] * 6, "goal": [0.5] * 6, "duration_s": 3}
text = json.dumps(plan)[:-1]
open(f"{work}/plan-key", "w").write(text + ', "' + "k" * (size - 200) + '": 1}')
robot = json.load(open("fixtures/robots/food-robot-6dof.json"))
robot["joints"][0]["name"] = "n" * (size - 8192)
open(f"{work}/robot-name", "w").write(json.dumps({"id": "huge", "robot": robot}))
EOF

RUST_LOG=error "$BIN" serve --addr "$ADDR" --db :memory: 2>"$work/server.log" &
server=$!
for _ in $(seq 1 200); do
  "$BIN" healthcheck --addr "$ADDR" --timeout 0.5 >/dev/null 2>&1 && break
  sleep 0.05
done
hwm() { awk '/^VmHWM:/ {print $2}' "/proc/$server/status"; }
echo "idle: peak resident memory $(hwm) KiB"

send() {
  local kind=$1 copy=$2 path type
  case $kind in
    csv-*) path=/v1/robots/food-robot-6dof/datasets; type=text/csv ;;
    json-key) path=/v1/robots/food-robot-6dof/datasets; type=application/json ;;
    plan-key) path=/v1/robots/food-robot-6dof/plans; type=application/json ;;
    robot-name) path=/v1/robots; type=application/json ;;
  esac
  curl -s -o "$work/answer-$copy" -w '%{http_code} %{size_download} %{time_total}\n' \
    -H "content-type: $type" --data-binary "@$work/$kind" "$BASE$path" >"$work/result-$copy"
}

printf '%-11s %-12s %12s %10s %16s\n' kind statuses "answer (B)" "time (s)" "peak RSS (KiB)"
for kind in csv-columns csv-names json-key plan-key robot-name; do
  pids=()
  for copy in $(seq 1 "$COPIES"); do
    send "$kind" "$copy" &
    pids+=($!)
  done
  wait "${pids[@]}"
  statuses=$(cat "$work"/result-* | awk '{print $1}' | sort -u | paste -sd, -)
  size=$(cat "$work"/result-* | awk '{if ($2 > m) m = $2} END {print m}')
  time=$(cat "$work"/result-* | awk '{if ($3 > m) m = $3} END {print m}')
  printf '%-11s %-12s %12s %10s %16s\n' "$kind" "$statuses" "$size" "$time" "$(hwm)"
  rm -f "$work"/result-* "$work"/answer-*
done
