#!/usr/bin/env bash
# Benchmark of several replicas on one PostgreSQL database (issue 19), on loopback only and
# bounded in time.
#
# 1. Throughput. Creates a scratch database on the PostgreSQL server of DB_URL, starts replica
#    A (`jouleplan serve --db DB_URL/<scratch> --plan-workers PLAN_WORKERS --api-key ...` on a
#    free loopback port) and checks that one plan request is answered 200. Then CLIENTS
#    threads of a Python client (stdlib only, one keep-alive connection per thread and
#    replica) send plan requests for the seeded reference robot (quartic family, a small
#    optimiser budget, a new seed each time) for SECONDS_PER_RUN seconds, REPEATS times,
#    through A alone; then replica B is started on the same database and the same runs spread
#    the requests round-robin over A and B. Prints plans per second of every run, the medians,
#    totals, latency percentiles, and the ratio of the medians two/one.
# 2. Takeover, only if the binary has `--job-lease` (`serve --help` lists it): restarts both
#    replicas with `--job-lease LEASE_S --train-workers 1`, uploads a simulated dataset through
#    A with the training settings TRAIN_QUERY, waits until the job runs and KILL_AFTER_S more
#    seconds, finds the replica that runs it (its log says `job started` with the job's id),
#    SIGKILLs it, then polls the job through the survivor: prints the time from the kill until
#    the survivor runs the job again (against the target, the lease + 5 s) and until the job
#    has succeeded, and checks that the job stored exactly one model version. Without
#    `--job-lease` the part is skipped and says so (TAKEOVER=always runs it anyway, without the
#    flag: the mechanics of the script, with a job that is then expected not to be taken over).
#
# The client and both replicas share this machine's cores. --plan-workers bounds the plans a
# replica computes at once, not its cores: each plan evaluates its optimiser's population in
# parallel on rayon's global pool, which has a thread per core unless RAYON_NUM_THREADS says
# otherwise (the replicas inherit it). So with the defaults one replica uses more than one
# core (1.3 of 2 in a debug build), and a second one on the same machine adds less than a
# replica's worth; RAYON_NUM_THREADS=1 with PLAN_WORKERS=1 keeps each replica to about one core
# (one replica per core). Every run
# prints the cores each replica used (its CPU time over the run's wall time). The absolute
# figures depend on the build (say BUILD=debug or BUILD=release when BIN's path does not show
# it).
#
# Settings (environment): BIN (default target/release/jouleplan if present, else
# target/debug/jouleplan), BUILD (debug or release; default guessed from BIN's path),
# SECONDS_PER_RUN (default 20), REPEATS (default 3), CLIENTS (default 4), PLAN_WORKERS (per
# replica, default 1), DB_URL (the server, without a database: default
# postgres://postgres@127.0.0.1:5432; its user must be allowed to create databases), ADMIN_DB
# (the database to connect to for CREATE/DROP DATABASE, default postgres), TAKEOVER (auto,
# always or never; default auto), LEASE_S (default 5), KILL_AFTER_S (default 8), TRAIN_SAMPLES
# (default 2000), TRAIN_QUERY (default method=grey-box&seed=7&activate=false: the default
# preset, which the README puts at 25 to 35 s for 2000 samples on 2 cores in a release build,
# longer on the one training thread here; a debug build takes minutes), TAKEOVER_TIMEOUT_S (default 1800), KEEP_LOGS (1 keeps the replicas' logs and prints
# where), RAYON_NUM_THREADS (passed to the replicas; unset by default). Needs bash, curl,
# python3 and psql.
set -euo pipefail

cd "$(dirname "$0")/.."
if [ -z "${BIN:-}" ]; then
  if [ -x target/release/jouleplan ]; then
    BIN=target/release/jouleplan
  else
    BIN=target/debug/jouleplan
  fi
fi
SECONDS_PER_RUN=${SECONDS_PER_RUN:-20}
REPEATS=${REPEATS:-3}
CLIENTS=${CLIENTS:-4}
PLAN_WORKERS=${PLAN_WORKERS:-1}
DB_URL=${DB_URL:-postgres://postgres@127.0.0.1:5432}
DB_URL=${DB_URL%/}
ADMIN_DB=${ADMIN_DB:-postgres}
TAKEOVER=${TAKEOVER:-auto}
LEASE_S=${LEASE_S:-5}
KILL_AFTER_S=${KILL_AFTER_S:-8}
TRAIN_SAMPLES=${TRAIN_SAMPLES:-2000}
TRAIN_QUERY=${TRAIN_QUERY:-method=grey-box&seed=7&activate=false}
TAKEOVER_TIMEOUT_S=${TAKEOVER_TIMEOUT_S:-1800}
KEEP_LOGS=${KEEP_LOGS:-0}
KEY=bench-replicas-key
ROBOT=food-robot-6dof

if [ -z "${BUILD:-}" ]; then
  case "$BIN" in
    *release*) BUILD=release ;;
    *debug*) BUILD=debug ;;
    *) BUILD=unknown ;;
  esac
fi
for tool in curl python3 psql; do
  command -v "$tool" >/dev/null 2>&1 || { echo "$tool is not installed" >&2; exit 1; }
done
[ -x "$BIN" ] || { echo "no service binary at $BIN (set BIN)" >&2; exit 1; }
case "$TAKEOVER" in auto | always | never) ;; *) echo "TAKEOVER must be auto, always or never" >&2; exit 1 ;; esac

work=$(mktemp -d)
scratch="jouleplan_bench_$$_$(date +%s)"
created=""
declare -A pid=() port=() log=()
starts=0

admin() { psql "$DB_URL/$ADMIN_DB" -v ON_ERROR_STOP=1 -qAtc "$1"; }

stop_replica() { # NAME SIGNAL
  local name=$1 signal=$2 p=${pid[$1]:-}
  [ -n "$p" ] || return 0
  kill "-$signal" "$p" 2>/dev/null || true
  for _ in $(seq 1 100); do
    kill -0 "$p" 2>/dev/null || break
    sleep 0.1
  done
  kill -KILL "$p" 2>/dev/null || true
  wait "$p" 2>/dev/null || true
  pid[$name]=""
}

cleanup() {
  local status=$?
  for name in "${!pid[@]}"; do
    stop_replica "$name" TERM
  done
  if [ -n "$created" ]; then
    admin "DROP DATABASE IF EXISTS \"$scratch\" WITH (FORCE)" || echo "could not drop database $scratch" >&2
  fi
  if [ "$status" -ne 0 ] || [ "$KEEP_LOGS" = 1 ]; then
    echo "replica logs kept in $work" >&2
  else
    rm -rf "$work"
  fi
}
trap cleanup EXIT
trap 'exit 130' INT TERM

free_port() {
  python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])'
}

# start_replica NAME [serve options...]: starts a replica on a free port, logging to a file of
# its own per start, and waits (at most 60 s) until /readyz answers 200.
start_replica() {
  local name=$1
  shift
  starts=$((starts + 1))
  port[$name]=$(free_port)
  log[$name]="$work/replica-$name-$starts.log"
  RUST_LOG=info "$BIN" serve --db "$DB_URL/$scratch" --addr "127.0.0.1:${port[$name]}" \
    --api-key "$KEY" --plan-workers "$PLAN_WORKERS" --log-format text "$@" \
    >"${log[$name]}" 2>&1 &
  pid[$name]=$!
  for _ in $(seq 1 600); do
    if [ "$(curl -s -o /dev/null -w '%{http_code}' --max-time 2 "http://127.0.0.1:${port[$name]}/readyz")" = 200 ]; then
      return 0
    fi
    kill -0 "${pid[$name]}" 2>/dev/null || break
    sleep 0.1
  done
  echo "replica $name did not become ready" >&2
  tail -20 "${log[$name]}" >&2
  exit 1
}

base() { echo "http://127.0.0.1:${port[$1]}"; }

# api NAME METHOD PATH OUT [curl options...]: one request to a replica; prints the status.
api() {
  local name=$1 method=$2 path=$3 out=$4
  shift 4
  curl -s -o "$out" -w '%{http_code}' -X "$method" --max-time 60 \
    -H "authorization: Bearer $KEY" "$@" "$(base "$name")$path" || true
}

# json FILE PATH: a member of a JSON document (PATH like result.model_version), or nothing.
json() {
  python3 - "$1" "$2" <<'EOF'
import json, sys
try:
    value = json.load(open(sys.argv[1]))
    for key in sys.argv[2].split("."):
        value = value[int(key)] if isinstance(value, list) else value[key]
except (ValueError, KeyError, IndexError, TypeError, OSError):
    value = None
if value is not None:
    print(value if not isinstance(value, (dict, list)) else json.dumps(value))
EOF
}

now() { date +%s.%N; }
ticks_per_s=$(getconf CLK_TCK)
# cpu_ticks PID: the process's user + system CPU time so far, in clock ticks.
cpu_ticks() { sed 's/.*) //' "/proc/$1/stat" | awk '{ print $12 + $13 }'; }
# busy_ticks: the machine's busy CPU time so far (all cores, idle and iowait left out).
busy_ticks() { awk '$1 == "cpu" { print $2 + $3 + $4 + $7 + $8 + $9 }' /proc/stat; }
since() { awk -v a="$1" -v b="$(now)" 'BEGIN { printf "%.1f", b - a }'; }

# The plan request: the README's first move, quartic family (the default degree), a small
# optimiser budget; the client puts a new seed into every request.
PLAN_BODY='{"start":[0,0.2,-0.8,-0.5,0.3,-1.0],"goal":[1.2,1.0,0.0,0.6,1.2,1.5],"duration_s":3.0,"optimizer":{"algorithm":"iwoa","population":10,"iterations":10,"seed":SEED}}'

check_plan() { # NAME: one plan through the replica must be answered 200
  local status
  status=$(api "$1" POST "/v1/robots/$ROBOT/plans" "$work/check.json" \
    -H 'content-type: application/json' -d "${PLAN_BODY/SEED/0}")
  if [ "$status" != 200 ]; then
    echo "the check plan through replica $1 was answered $status: $(head -c 500 "$work/check.json")" >&2
    exit 1
  fi
}

cat >"$work/client.py" <<'EOF'
# Closed-loop plan client: THREADS threads send plan requests for DURATION seconds, round-robin
# over the TARGETS (NAME=host:port); prints one JSON line with what completed inside the window.
import http.client, itertools, json, sys, threading, time

duration, threads, key, seed0, body_template, path = (
    float(sys.argv[1]), int(sys.argv[2]), sys.argv[3], int(sys.argv[4]), sys.argv[5], sys.argv[6])
targets = [t.split("=", 1) for t in sys.argv[7:]]
counter = itertools.count()
lock = threading.Lock()
latencies, errors, per_target = [], {}, {name: 0 for name, _ in targets}
start = time.monotonic()
deadline = start + duration

def worker():
    conns = {}
    while True:
        n = next(counter)
        if time.monotonic() >= deadline:
            break
        name, target = targets[n % len(targets)]
        body = body_template.replace("SEED", str(seed0 + n))
        headers = {"content-type": "application/json", "authorization": "Bearer " + key,
                   "x-request-id": "bench-%d" % (seed0 + n)}
        t0 = time.monotonic()
        try:
            conn = conns.get(target)
            if conn is None:
                host, port = target.rsplit(":", 1)
                conn = conns[target] = http.client.HTTPConnection(host, int(port), timeout=120)
            conn.request("POST", path, body, headers)
            response = conn.getresponse()
            data = response.read()
            outcome = response.status
            if outcome == 200 and b'"stored":true' not in data:
                outcome = "200-not-stored"
            if response.getheader("connection", "").lower() == "close":
                conns.pop(target).close()
        except Exception as e:  # a broken connection counts as an error; reconnect next time
            outcome = type(e).__name__
            if target in conns:
                conns.pop(target).close()
        t1 = time.monotonic()
        if t1 > deadline:
            break  # finished after the window: neither counted nor an error
        with lock:
            if outcome == 200:
                latencies.append(t1 - t0)
                per_target[name] += 1
            else:
                errors[str(outcome)] = errors.get(str(outcome), 0) + 1
    for conn in conns.values():
        conn.close()

pool = [threading.Thread(target=worker) for _ in range(threads)]
for t in pool:
    t.start()
for t in pool:
    t.join()
latencies.sort()
pct = lambda p: latencies[min(len(latencies) - 1, int(p * len(latencies)))] if latencies else None
print(json.dumps({"seconds": duration, "ok": len(latencies), "plans_per_s": len(latencies) / duration,
                  "errors": errors, "p50_s": pct(0.5), "p90_s": pct(0.9),
                  "per_target": per_target}))
EOF

# phase NAME LABEL REPLICA...: REPEATS runs of the client over the replicas; JSON lines to
# $work/NAME.jsonl, one line per run printed.
phase() {
  local name=$1 label=$2
  shift 2
  local targets=() r
  for r in "$@"; do targets+=("$r=127.0.0.1:${port[$r]}"); done
  : >"$work/$name.jsonl"
  for i in $(seq 1 "$REPEATS"); do
    local before=() cores=""
    for r in "$@"; do before+=("$(cpu_ticks "${pid[$r]}")"); done
    local t0 busy0
    t0=$(now)
    busy0=$(busy_ticks)
    python3 "$work/client.py" "$SECONDS_PER_RUN" "$CLIENTS" "$KEY" "$((i * 1000000 + ${#targets[@]} * 100000000))" \
      "$PLAN_BODY" "/v1/robots/$ROBOT/plans" "${targets[@]}" >>"$work/$name.jsonl"
    local wall
    wall=$(since "$t0")
    local k=0
    for r in "$@"; do
      cores+="$r $(awk -v a="${before[$k]}" -v b="$(cpu_ticks "${pid[$r]}")" -v t="$ticks_per_s" -v w="$wall" \
        'BEGIN { printf "%.2f", (b - a) / t / w }') "
      k=$((k + 1))
    done
    cores="${cores% }; machine $(awk -v a="$busy0" -v b="$(busy_ticks)" -v t="$ticks_per_s" -v w="$wall" \
      'BEGIN { printf "%.2f", (b - a) / t / w }')"
    python3 - "$work/$name.jsonl" "$label" "$i" "$cores" <<'EOF'
import json, sys
run = [json.loads(l) for l in open(sys.argv[1])][-1]
print("  %s, run %s: %6.2f plans/s (%d plans in %g s, %d errors, latency p50 %.3f s, p90 %.3f s; cores used: %s)"
      % (sys.argv[2], sys.argv[3], run["plans_per_s"], run["ok"], run["seconds"],
         sum(run["errors"].values()), run["p50_s"] or 0, run["p90_s"] or 0, sys.argv[4]))
EOF
  done
}

admin "CREATE DATABASE \"$scratch\""
created=yes

echo "bench-replicas: $BIN ($BUILD build), $(nproc) cores, PostgreSQL $(admin 'SHOW server_version'), scratch database $scratch"
case "$BUILD" in
  debug) echo "NOTE: a debug build: the absolute numbers are for a debug build (much slower than release); the ratio is the figure to read." ;;
  unknown) echo "NOTE: build profile unknown (set BUILD=debug or BUILD=release): read the ratio, not the absolute numbers." ;;
esac
echo "clients $CLIENTS, $REPEATS runs of $SECONDS_PER_RUN s per setting, --plan-workers $PLAN_WORKERS per replica, RAYON_NUM_THREADS ${RAYON_NUM_THREADS:-unset}, load average before: $(cut -d' ' -f1-3 /proc/loadavg)"
echo "request: POST /v1/robots/$ROBOT/plans $PLAN_BODY"
echo

# ---- throughput ------------------------------------------------------------------------
start_replica A
check_plan A
echo "one replica (A on port ${port[A]}):"
phase one "one replica " A

start_replica B
check_plan B
check_plan A
echo "two replicas (A on port ${port[A]}, B on port ${port[B]}, round-robin):"
phase two "two replicas" A B
echo

python3 - "$work/one.jsonl" "$work/two.jsonl" <<'EOF'
import json, statistics, sys
def load(path):
    return [json.loads(l) for l in open(path)]
one, two = load(sys.argv[1]), load(sys.argv[2])
def summary(runs, label):
    rates = [r["plans_per_s"] for r in runs]
    errors = {}
    per = {}
    for r in runs:
        for k, v in r["errors"].items():
            errors[k] = errors.get(k, 0) + v
        for k, v in r["per_target"].items():
            per[k] = per.get(k, 0) + v
    p50 = statistics.median([r["p50_s"] for r in runs if r["p50_s"] is not None] or [0])
    total = sum(r["ok"] for r in runs)
    seconds = sum(r["seconds"] for r in runs)
    spread = ", ".join("%s: %d" % (k, v) for k, v in per.items()) if len(per) > 1 else ""
    print("%s median %.2f plans/s over %d runs (min %.2f, max %.2f); total %d plans in %g s "
          "(%.2f plans/s); errors %s; median latency p50 %.3f s%s"
          % (label, statistics.median(rates), len(rates), min(rates), max(rates), total, seconds,
             total / seconds, errors or 0, p50, "; per replica " + spread if spread else ""))
    return statistics.median(rates)
a = summary(one, "one replica: ")
b = summary(two, "two replicas:")
print("ratio two/one (medians): %.2f" % (b / a if a else float("nan")))
EOF
echo "load average after: $(cut -d' ' -f1-3 /proc/loadavg)"

# ---- takeover --------------------------------------------------------------------------
echo
serve_help=$("$BIN" serve --help)
lease_flag=()
if grep -q -- '--job-lease' <<<"$serve_help"; then
  lease_flag=(--job-lease "${LEASE_S}s")
elif [ "$TAKEOVER" = always ]; then
  echo "NOTE: this binary has no --job-lease: the takeover part runs without it (TAKEOVER=always); no takeover is expected."
fi
if [ "$TAKEOVER" = never ]; then
  echo "takeover part skipped (TAKEOVER=never)"
elif [ ${#lease_flag[@]} -eq 0 ] && [ "$TAKEOVER" = auto ]; then
  echo "takeover part skipped: this binary has no --job-lease (\`$BIN serve --help\` does not list it)"
else
  failed=0
  target_s=$((LEASE_S + 5))
  echo "takeover: lease ${LEASE_S} s (target: running again on the survivor within $target_s s of the kill), training ${TRAIN_QUERY}, $TRAIN_SAMPLES samples"
  stop_replica A TERM
  stop_replica B TERM
  start_replica A "${lease_flag[@]}" --train-workers 1
  start_replica B "${lease_flag[@]}" --train-workers 1
  "$BIN" simulate --robot fixtures/robots/$ROBOT.json --samples "$TRAIN_SAMPLES" --period 0.25 \
    --noise-tau 0.1 --seed 7 -o "$work/train.csv" >/dev/null
  [ "$(api A GET "/v1/robots/$ROBOT/models" "$work/models.json")" = 200 ] || { echo "cannot list the models" >&2; exit 1; }
  models_before=$(python3 -c 'import json, sys; print(len(json.load(open(sys.argv[1]))["models"]))' "$work/models.json")

  status=$(api A POST "/v1/robots/$ROBOT/datasets?$TRAIN_QUERY" "$work/upload.json" \
    -H 'content-type: text/csv' --data-binary "@$work/train.csv")
  if [ "$status" != 202 ]; then
    echo "the upload was answered $status: $(head -c 500 "$work/upload.json")" >&2
    exit 1
  fi
  job=$(json "$work/upload.json" id)
  echo "  job $job queued through A"

  # Wait until it runs and a replica's log says which one runs it.
  runner=""
  began=$(now)
  while [ -z "$runner" ]; do
    for r in A B; do
      if grep 'job started' "${log[$r]}" | grep -qF "$job"; then runner=$r; fi
    done
    if [ -z "$runner" ]; then
      if awk -v s="$(since "$began")" 'BEGIN { exit !(s > 120) }'; then
        echo "no replica started job $job within 120 s" >&2
        exit 1
      fi
      sleep 0.2
    fi
  done
  survivor=B
  [ "$runner" = B ] && survivor=A
  api "$survivor" GET "/v1/jobs/$job" "$work/job.json" >/dev/null
  echo "  replica $runner runs it (status $(json "$work/job.json" status) through $survivor); killing $runner with SIGKILL in $KILL_AFTER_S s"
  sleep "$KILL_AFTER_S"
  api "$survivor" GET "/v1/jobs/$job" "$work/job.json" >/dev/null
  progress=$(json "$work/job.json" progress)
  echo "  before the kill: status $(json "$work/job.json" status), progress ${progress:-none (still in its first iteration)}"
  killed=$(now)
  kill -KILL "${pid[$runner]}"
  wait "${pid[$runner]}" 2>/dev/null || true
  pid[$runner]=""

  # Poll through the survivor: the statuses it reports, when its log starts the job.
  running_again=""
  last=""
  final=""
  while :; do
    code=$(api "$survivor" GET "/v1/jobs/$job" "$work/job.json")
    st=$(json "$work/job.json" status)
    [ "$code" = 200 ] || st="http-$code"
    if [ "$st" != "$last" ]; then
      echo "  +$(since "$killed") s: status $st through $survivor"
      last=$st
    fi
    if [ -z "$running_again" ] && [ "$st" = running ] \
      && grep 'job started' "${log[$survivor]}" | grep -qF "$job"; then
      running_again=$(since "$killed")
      echo "  +$running_again s: $survivor runs the job (its log: job started)"
    fi
    case "$st" in
      succeeded | failed | canceled) final=$st; break ;;
    esac
    if awk -v s="$(since "$killed")" -v t="$TAKEOVER_TIMEOUT_S" 'BEGIN { exit !(s > t) }'; then
      break
    fi
    if [ -z "$running_again" ] && awk -v s="$(since "$killed")" -v t="$((target_s * 6 + 60))" 'BEGIN { exit !(s > t) }'; then
      break # not taken over long after the target: it will not be
    fi
    sleep 0.25
  done
  done_after=$(since "$killed")

  if [ -n "$running_again" ]; then
    verdict=met
    awk -v s="$running_again" -v t="$target_s" 'BEGIN { exit !(s > t) }' && { verdict=MISSED; failed=1; }
    echo "takeover: running again on the survivor $running_again s after the kill (target $target_s s = lease $LEASE_S s + 5 s: $verdict)"
  else
    echo "takeover: NOT running again on the survivor after $done_after s (target $target_s s)"
    failed=1
  fi
  if [ "$final" = succeeded ]; then
    echo "takeover: succeeded $done_after s after the kill (model version $(json "$work/job.json" result.model_version))"
  else
    echo "takeover: the job did not succeed (status ${final:-$last} after $done_after s; error: $(json "$work/job.json" error))"
    failed=1
  fi
  api "$survivor" GET "/v1/robots/$ROBOT/models" "$work/models.json" >/dev/null
  models_after=$(python3 -c 'import json, sys; print(len(json.load(open(sys.argv[1]))["models"]))' "$work/models.json")
  stored=$((models_after - models_before))
  if [ "$stored" -eq 1 ] || { [ "$final" != succeeded ] && [ "$stored" -eq 0 ]; }; then
    echo "takeover: model versions stored by the job: $stored (ok)"
  else
    echo "takeover: model versions stored by the job: $stored (expected $([ "$final" = succeeded ] && echo 1 || echo 0))"
    failed=1
  fi
  echo "takeover: 'job started' lines for the job: $runner (killed) $(grep 'job started' "${log[$runner]}" | grep -cF "$job"), $survivor $(grep 'job started' "${log[$survivor]}" | grep -cF "$job")"
fi

# ---- the replicas' logs ----------------------------------------------------------------
echo
echo "warnings and errors in the replicas' logs:"
found=0
for f in "$work"/replica-*.log; do
  n=$(grep -cE ' (WARN|ERROR) |panicked' "$f" || true)
  if [ "$n" -gt 0 ]; then
    found=1
    echo "  $(basename "$f"): $n lines, first ones:"
    grep -E ' (WARN|ERROR) |panicked' "$f" | head -5 | cut -c1-300 | sed 's/^/    /'
  fi
done
[ "$found" = 1 ] || echo "  none"
if grep -qs 'took over a job' "$work"/replica-*.log; then
  echo "  (the survivor's 'took over a job whose runner stopped renewing its lease' is the takeover itself)"
fi
exit "${failed:-0}"
