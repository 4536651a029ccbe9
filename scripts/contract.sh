#!/usr/bin/env bash
# The API contract check (issue 20): the OpenAPI document is what the service does, and what
# clients generated from it can use. `.ci/run` runs it after the tests.
#
# 1. openapi-python-client generates a client from `openapi/openapi.json`; any warning fails.
# 2. `tools/contract_workflow.py` drives every operation through that client (a CSV upload and
#    the SVG figure included) against a fresh service and checks the answers.
# 3. schemathesis (all checks, with the key, bounded examples and time) against a second fresh
#    service's served document: every generated case must pass, and at least MIN_CASES must
#    have run (a check that ran out of time before testing enough fails too).
#
# Each service is the debug binary (`target/debug/jouleplan`, brought up to date with
# `cargo build` unless BIN is given) on a free loopback port with an API key and its own
# throw-away SQLite file, so what one tool deletes (schemathesis deletes the seeded reference
# robot) never reaches the other; one training worker and a short job queue (beyond it
# uploads are answered 429).
#
# Both tools are installed with pip into a virtual environment under target/contract (reused
# on the next run). Settings (environment): EXAMPLES (schemathesis examples per operation,
# default 40), ST_SECONDS (schemathesis wall-time bound, default 240), MIN_CASES (default
# 2000), ST_WORKERS (default 1: with more, schemathesis's coverage phase can hit CPython
# 3.11's "AST constructor recursion depth mismatch" in its threads, a runtime error of the
# tool, not of the service), BIN (the service binary), WORK (the working directory).
#
# Loopback only: nothing leaves the machine but pip's downloads.
set -euo pipefail

cd "$(dirname "$0")/.."
ROOT=$PWD
WORK=${WORK:-$ROOT/target/contract}
EXAMPLES=${EXAMPLES:-40}
ST_SECONDS=${ST_SECONDS:-240}
ST_WORKERS=${ST_WORKERS:-1}
MIN_CASES=${MIN_CASES:-2000}
KEY=contract-check-key
SCHEMATHESIS=${SCHEMATHESIS:-schemathesis==4.32.5}
GENERATOR=${GENERATOR:-openapi-python-client==0.29.1}

mkdir -p "$WORK"
start=$(date +%s)
step() { echo "== $* ($(($(date +%s) - start)) s)"; }

step "virtual environment"
if [ ! -x "$WORK/venv/bin/st" ] || [ ! -x "$WORK/venv/bin/openapi-python-client" ]; then
    python3 -m venv "$WORK/venv"
    "$WORK/venv/bin/pip" install -q "$SCHEMATHESIS" "$GENERATOR"
fi

if [ -z "${BIN:-}" ]; then
    step "building the service"
    cargo build --locked -q
    BIN=$ROOT/target/debug/jouleplan
fi
[ -x "$BIN" ] || { echo "no service binary at $BIN"; exit 1; }

# The running service: its pid, its database's directory, its base URL.
service=""
db=""
base=""
stop_service() {
    if [ -n "$service" ]; then
        kill "$service" 2>/dev/null || true
        wait "$service" 2>/dev/null || true
        service=""
    fi
    if [ -n "$db" ]; then
        rm -rf "$db"
        db=""
    fi
}
trap stop_service EXIT
# Starts a service on a fresh database; its log goes to $WORK/service-$1.log.
start_service() {
    stop_service
    local port
    port=$(python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
    db=$(mktemp -d)
    "$BIN" serve --addr "127.0.0.1:$port" --db "$db/contract.sqlite3" --api-key "$KEY" \
        --train-workers 1 --max-queued-jobs 4 --request-timeout 20s \
        >"$WORK/service-$1.log" 2>&1 &
    service=$!
    base="http://127.0.0.1:$port"
    for _ in $(seq 300); do
        curl -sf "$base/healthz" >/dev/null && return 0
        kill -0 "$service" 2>/dev/null || break
        sleep 0.1
    done
    echo "the service did not start: $WORK/service-$1.log"
    tail -n 20 "$WORK/service-$1.log"
    exit 1
}

step "openapi-python-client"
rm -rf "$WORK/client"
mkdir -p "$WORK/client"
"$WORK/venv/bin/openapi-python-client" generate --path "$ROOT/openapi/openapi.json" \
    --config "$ROOT/scripts/openapi-python-client.yaml" \
    --output-path "$WORK/client/jouleplan_client" --meta none >"$WORK/generator.log" 2>&1
cat "$WORK/generator.log"
if grep -qi "warning\|error" "$WORK/generator.log"; then
    echo "the generator warned: $WORK/generator.log"
    exit 1
fi

step "the workflow through the generated client (a fresh service)"
start_service workflow
PYTHONPATH="$WORK/client" "$WORK/venv/bin/python" "$ROOT/tools/contract_workflow.py" \
    --url "$base" --key "$KEY"

step "schemathesis ($EXAMPLES examples per operation, at most $ST_SECONDS s, a fresh service)"
start_service schemathesis
rm -rf "$WORK/schemathesis"
status=0
"$WORK/venv/bin/st" --no-color --config-file "$ROOT/scripts/schemathesis.toml" \
    run "$base/openapi.json" \
    --url "$base" \
    --checks all \
    --header "Authorization: Bearer $KEY" \
    --max-examples "$EXAMPLES" \
    --max-time "$ST_SECONDS" \
    --workers "$ST_WORKERS" \
    --seed 1 \
    --report junit --report-dir "$WORK/schemathesis" \
    >"$WORK/schemathesis.log" 2>&1 || status=$?
stop_service
tail -n 40 "$WORK/schemathesis.log"
[ "$status" = 0 ] || { echo "schemathesis failed (status $status): $WORK/schemathesis.log"; exit 1; }
# The summary line: "Test cases:" then "N generated, N passed" (schemathesis 4).
cases=$(grep -Eo '[0-9,]+ generated' "$WORK/schemathesis.log" | tail -n 1 | tr -d ', generated' || true)
if [ -z "$cases" ] || [ "$cases" -lt "$MIN_CASES" ]; then
    echo "schemathesis ran ${cases:-an unknown number of} cases, fewer than $MIN_CASES:" \
        "raise ST_SECONDS or EXAMPLES"
    exit 1
fi

step "contract check passed ($cases schemathesis cases)"
