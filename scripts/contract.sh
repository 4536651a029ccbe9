#!/usr/bin/env bash
# The API contract check (issue 20): the OpenAPI document is what the service does, and what
# clients generated from it can use. `.ci/run` runs it after the tests.
#
# 1. openapi-python-client generates a client from `openapi/openapi.json`; any warning fails.
# 2. `tools/contract_workflow.py` drives every operation through that client (a CSV upload and
#    the SVG figure included) against a fresh service and checks the answers.
# 3. schemathesis (all checks, with the key) against a second fresh service's served document:
#    its fixed phases (examples, coverage) to the end, then fuzzing and stateful testing within
#    a time bound; every generated case must pass, and at least MIN_CASES must have run (a check
#    that ran out of time before testing enough fails too).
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
# tool, not of the service), ST_SEED (schemathesis's seed, default 1; another seed explores
# other cases), BIN (the service binary), WORK (the working directory).
#
# Loopback only: nothing leaves the machine but pip's downloads.
set -euo pipefail

cd "$(dirname "$0")/.."
ROOT=$PWD
WORK=${WORK:-$ROOT/target/contract}
EXAMPLES=${EXAMPLES:-40}
ST_SECONDS=${ST_SECONDS:-240}
ST_WORKERS=${ST_WORKERS:-1}
ST_SEED=${ST_SEED:-1}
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

# Two runs on the same fresh service. The examples and coverage phases are a fixed set of cases
# (every operation, its boundaries and its invalid values): they run to the end, without a time
# bound, so what they find never depends on the machine's speed. Fuzzing and stateful testing
# then repeat until ST_SECONDS is spent.
start_service schemathesis
rm -rf "$WORK/schemathesis"
total=0
schemathesis() {
    local name=$1
    shift
    local log="$WORK/schemathesis-$name.log"
    local status=0
    "$WORK/venv/bin/st" --no-color --config-file "$ROOT/scripts/schemathesis.toml" \
        run "$base/openapi.json" \
        --url "$base" \
        --checks all \
        --header "Authorization: Bearer $KEY" \
        --max-examples "$EXAMPLES" \
        --workers "$ST_WORKERS" \
        --seed "$ST_SEED" \
        --report junit --report-dir "$WORK/schemathesis" \
        "$@" >"$log" 2>&1 || status=$?
    if [ "$status" != 0 ]; then
        # The failures (each with its curl reproduction), then the summary.
        sed -n '/^=* FAILURES =*$/,/^=* WARNINGS =*$/p' "$log"
        tail -n 40 "$log"
        echo "schemathesis ($name) failed (status $status): $log"
        stop_service
        exit 1
    fi
    tail -n 12 "$log"
    # The summary line: "Test cases:" then "N generated, N passed" (schemathesis 4).
    local cases
    cases=$(grep -Eo '[0-9,]+ generated' "$log" | tail -n 1 | tr -d ', generated' || true)
    total=$((total + ${cases:-0}))
}
step "schemathesis: the examples and coverage phases, to the end (a fresh service)"
schemathesis fixed --phases examples,coverage
step "schemathesis: fuzzing and stateful, $EXAMPLES examples per operation, at most $ST_SECONDS s"
schemathesis timed --phases fuzzing,stateful --max-time "$ST_SECONDS"
stop_service
if [ "$total" -lt "$MIN_CASES" ]; then
    echo "schemathesis ran $total cases, fewer than $MIN_CASES: raise ST_SECONDS or EXAMPLES"
    exit 1
fi
cases=$total

step "contract check passed ($cases schemathesis cases)"
