#!/usr/bin/env bash
# Throughput under message faults: the paper scenario deployed on localhost (env-server and
# 10 agent processes) once clean and once with seeded loss, duplication and delay of P on
# every outgoing data message of every process, in the same invocation; both runs are checked
# bit-identical to the in-process run, and the ratio of their iterations/s is printed.
#
#   launch/faults-bench.sh [--iterations I (500)] [--p P (0.01)] [--resend-after S (1)] [--resend-min S]
#                          [--only drop|duplicate|delay (one kind of fault)]
#                          [--scenario FILE] [--port PORT] [--out DIR] [--hosts H]
#
# --hosts H: the agents run in H agent hosts (placed by `dscp hosts`, as local.sh --hosts H),
# so the faults hit the host batches and the edges between hosts.
set -uo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
cd "$root"
it=500; p=0.01; resend_after=1; resend_min=(); only=""; scenario=scenarios/paper-path-planning.json; port=7497; hosts=0
out=results/faults-bench
while [ $# -gt 0 ]; do
  case "$1" in
    --iterations) it="$2"; shift 2 ;;
    --p) p="$2"; shift 2 ;;
    --resend-after) resend_after="$2"; shift 2 ;;
    --resend-min) resend_min=(--resend-min "$2"); shift 2 ;;
    --only) only="$2"; shift 2 ;;
    --scenario) scenario="$2"; shift 2 ;;
    --port) port="$2"; shift 2 ;;
    --out) out="$2"; shift 2 ;;
    --hosts) hosts="$2"; shift 2 ;;
    -h|--help) sed -n '2,12p' "$0"; exit 0 ;;
    *) echo "faults-bench.sh: unknown argument $1 (see --help)" >&2; exit 2 ;;
  esac
done
bin="${CARGO_TARGET_DIR:-$root/target}/release"
[ -x "$bin/env-server" ] && [ -x "$bin/agent" ] && [ -x "$bin/dscp" ] || cargo build --release -p agent -p env-server -p dscp
export ZENOH_RUNTIME="${ZENOH_RUNTIME:-(rx:(worker_threads:1),app:(worker_threads:1))}"
rm -rf "$out"; mkdir -p "$out"
n=$("$bin/dscp" agents "$scenario")
"$bin/dscp" run "$scenario" --iterations "$it" --eval-every "$it" --out "$out/reference" > /dev/null 2>&1

# deploy NAME [process flags...]: one run; prints its iterations/s.
deploy() {
  local name=$1; shift
  local dir="$out/$name" pids=() k status=0
  mkdir -p "$dir/logs"
  local common=(--scenario "$scenario" --run "fb-$name" --iterations "$it" --resend-after "$resend_after" "${resend_min[@]}" "$@")
  "$bin/env-server" "${common[@]}" --fault-seed 1 --listen "tcp/127.0.0.1:$port" --out "$dir" --monitor-every 0 \
    > "$dir/logs/env-server.log" 2>&1 &
  pids+=($!)
  if [ "$hosts" -gt 0 ]; then
    k=0
    while read -r name ids; do
      "$bin/agent" --ids "$ids" --host-name "$name" "${common[@]}" --fault-seed $((k + 2)) \
        --connect "tcp/127.0.0.1:$port" --state "$dir/state" > "$dir/logs/host-$name.log" 2>&1 &
      pids+=($!); k=$((k + 1))
    done < <("$bin/dscp" hosts "$scenario" --hosts "$hosts" 2>/dev/null)
  else
    for ((k = 0; k < n; k++)); do
      "$bin/agent" --id "$k" "${common[@]}" --fault-seed $((k + 2)) --connect "tcp/127.0.0.1:$port" \
        --state "$dir/state/agent-$k.json" > "$dir/logs/agent-$k.log" 2>&1 &
      pids+=($!)
    done
  fi
  for k in "${pids[@]}"; do wait "$k" || status=1; done
  [ "$status" = 0 ] || { echo "faults-bench.sh: run $name failed (see $dir/logs)" >&2; return 1; }
  python3 -c 'import json,sys; a,b=(json.load(open(p))["theta"] for p in sys.argv[1:3]); sys.exit(a!=b)' \
    "$dir/final_theta.json" "$out/reference/final_theta.json" \
    || { echo "faults-bench.sh: run $name DIFFERS from the in-process run" >&2; return 1; }
  python3 -c 'import json,sys; print(json.load(open(sys.argv[1]))["iterations_per_s"])' "$dir/summary.json"
}
clean=$(deploy clean) || exit 1
if [ -n "$only" ]; then kinds=("--fault-$only" "$p"); else kinds=(--fault-drop "$p" --fault-duplicate "$p" --fault-delay "$p"); fi
faulty=$(deploy faulty "${kinds[@]}") || exit 1
injected=$(grep -h "faults injected" "$out"/faulty/logs/*.log | sed 's/.*faults injected: //' \
  | awk -F'[ ,]+' '{l+=$1; d+=$3; y+=$5} END {print l " lost, " d " duplicated, " y " delayed"}')
python3 - "$clean" "$faulty" "$p" "$it" "$injected" <<'EOF'
import sys
clean, faulty, p, it, injected = float(sys.argv[1]), float(sys.argv[2]), sys.argv[3], sys.argv[4], sys.argv[5]
print(f"faults-bench.sh: {it} iterations; clean {clean:.1f} it/s; with faults of {p} "
      f"on every process ({injected}) {faulty:.1f} it/s: {100 * faulty / clean:.0f}% of clean; both bit-identical")
EOF
