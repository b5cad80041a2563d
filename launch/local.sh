#!/usr/bin/env bash
# Runs one distributed DSCP experiment on this machine: the env-server (holding the Zenoh
# router) and one agent process per agent, all on localhost.
#
#   launch/local.sh [--scenario FILE] [--run NAME] [--out DIR] [--monitor-every K]
#                   [--port P] [--resume] [any scenario override: --iterations N --seed S ...]
#
# Every process keeps its checkpoint in <out>/state/; a fresh run clears it first. With
# --resume (after the launcher or the machine went down) every process continues from its
# checkpoint. A single crashed process can also be restarted by hand with its own command
# line (see the logs' first line); the others wait for it (--patience).
#
# With no arguments: the paper scenario (N = 10, kappa_p = 2, 20,000 iterations).
# Writes every process's log and the results into results/<run>/ (metrics.csv, plots,
# final_theta.json, summary.json), prints a summary, and stops all children on Ctrl-C or on
# the failure of any of them.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
cd "$root"

scenario="scenarios/paper-path-planning.json"
run=""
out=""
monitor_every=100
port=7447
resume=0
overrides=()
while [ $# -gt 0 ]; do
  case "$1" in
    --scenario) scenario="$2"; shift 2 ;;
    --run) run="$2"; shift 2 ;;
    --out) out="$2"; shift 2 ;;
    --monitor-every) monitor_every="$2"; shift 2 ;;
    --port) port="$2"; shift 2 ;;
    --resume) resume=1; shift ;;
    --iterations|--seed|--kappa-p|--kappa-r|--step-size|--estimates) overrides+=("$1" "$2"); shift 2 ;;
    -h|--help) sed -n '2,17p' "$0"; exit 0 ;;
    *) echo "local.sh: unknown argument $1 (see --help)" >&2; exit 2 ;;
  esac
done
[ -f "$scenario" ] || { echo "local.sh: no scenario file $scenario" >&2; exit 2; }

bin="${CARGO_TARGET_DIR:-$root/target}/release"
if [ ! -x "$bin/env-server" ] || [ ! -x "$bin/agent" ] || [ ! -x "$bin/dscp" ] \
   || [ -n "$(find common net agent env-server dscp Cargo.toml Cargo.lock -newer "$bin/agent" -type f 2>/dev/null | head -1)" ]; then
  echo "local.sh: building (release)..."
  cargo build --release -p agent -p env-server -p dscp
fi

name=$(python3 -c 'import json,sys; print(json.load(open(sys.argv[1]))["name"])' "$scenario" 2>/dev/null || basename "$scenario" .json)
n=$("$bin/dscp" eval "$scenario" | sed -n 's/.*(N = \([0-9]*\),.*/\1/p')
[ -n "$n" ] || { echo "local.sh: cannot read the number of agents of $scenario" >&2; exit 2; }
run="${run:-$name}"
out="${out:-results/$run}"
[ "$resume" = 1 ] || rm -rf "$out/state" "$out/logs"
mkdir -p "$out/logs" "$out/state"
endpoint="tcp/127.0.0.1:$port"
# One thread per Zenoh pool: the cost of waking threads dominates latency on 2 cores with
# 11+ processes (zenoh-notes.md). rx keeps its own thread (handing it over can deadlock a
# blocking publisher). Measured here: 29 it/s against 24-26 with other settings.
export ZENOH_RUNTIME="${ZENOH_RUNTIME:-(rx:(worker_threads:1),app:(worker_threads:1))}"
export RUST_LOG="${RUST_LOG:-info}"

pids=()
cleanup() {
  for p in "${pids[@]:-}"; do kill "$p" 2>/dev/null || true; done
  wait 2>/dev/null || true
}
trap 'echo "local.sh: interrupted, stopping all processes" >&2; cleanup; exit 130' INT TERM

common_args=(--scenario "$scenario" --run "$run" "${overrides[@]}")
"$bin/env-server" "${common_args[@]}" --listen "$endpoint" --out "$out" --monitor-every "$monitor_every" \
  >> "$out/logs/env-server.log" 2>&1 &
env_pid=$!
pids+=("$env_pid")
for ((i = 0; i < n; i++)); do
  "$bin/agent" --id "$i" "${common_args[@]}" --connect "$endpoint" --state "$out/state/agent-$i.json" \
    >> "$out/logs/agent-$i.log" 2>&1 &
  pids+=("$!")
done
echo "local.sh: run $run: env-server and $n agents on $endpoint; logs in $out/logs/"

# Show the env-server's progress lines while waiting; stop everything if any child fails.
tail -n +1 -F "$out/logs/env-server.log" 2>/dev/null | grep --line-buffered '^env-server:' &
tail_pid=$!
status=0
while :; do
  if ! kill -0 "$env_pid" 2>/dev/null; then
    wait "$env_pid" || status=$?
    break
  fi
  for p in "${pids[@]:1}"; do
    if ! kill -0 "$p" 2>/dev/null; then
      if ! wait "$p"; then
        echo "local.sh: an agent process failed (pid $p); stopping the run" >&2
        status=1
      fi
    fi
  done
  [ "$status" -ne 0 ] && break
  sleep 0.2
done
if [ "$status" -ne 0 ]; then
  cleanup
  kill "$tail_pid" 2>/dev/null || true
  echo "local.sh: run failed; errors:" >&2
  grep -h "ERROR" "$out"/logs/*.log | head -20 >&2 || true
  exit "$status"
fi
for p in "${pids[@]:1}"; do wait "$p" || status=1; done
kill "$tail_pid" 2>/dev/null || true
[ "$status" -eq 0 ] || { echo "local.sh: an agent ended with an error (see $out/logs)" >&2; exit 1; }
if [ "$monitor_every" != 0 ]; then
  "$bin/dscp" plot "$out"
fi
python3 - "$out/summary.json" <<'EOF'
import json, sys
s = json.load(open(sys.argv[1]))
print(f"local.sh: {s['scenario']}: {s['iterations']} iterations, {s['wall_time_s']:.1f} s, "
      f"{s['iterations_per_s']:.1f} it/s; J: {s['initial_j']} -> {s['final_j']}; "
      f"rejected inputs: {s['dropped']}; results in {s['run_dir']}")
EOF
