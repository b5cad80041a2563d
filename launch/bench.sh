#!/usr/bin/env bash
# Benchmark of the distributed deployment on this machine (prints figures; not a test).
# For each case, in the same invocation and with the same N + 1 processes and session
# settings: the communication floor (dscp-floor: a bare step barrier, neighbour rounds with
# the real payload sizes, and the neighbour one-way time), then the real run (launch/local.sh,
# telemetry off). Reports iterations per second, peak RSS per agent process, and the ratio
# (time per iteration) / (floor of that iteration's rounds: its lockstep steps plus its mix,
# relay and delta rounds). Also the in-process runner's figure for the record.
#
# Cases: the paper scenario (N = 10, global push-sum), and rings of 20, 50 and 100 robots with
# the localized push-sum (--estimates local_push_sum); every run's final theta is compared
# bit for bit with the in-process runner's on the same scenario and overrides.
#
#   launch/bench.sh [ITERATIONS]        (default 500 for N = 10; fewer for N = 20, 50, 100)
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
cd "$root"
iters="${1:-500}"
cargo build --release -p agent -p env-server -p dscp -p dscp-net >/dev/null
bin="${CARGO_TARGET_DIR:-$root/target}/release"
export ZENOH_RUNTIME="${ZENOH_RUNTIME:-(rx:(worker_threads:1),app:(worker_threads:1))}"
export RUST_LOG=warn
out="results/bench"
mkdir -p "$out"

floor() { # scenario run port [overrides] -> JSON line
  local scenario=$1 run=$2 port=$3 n
  shift 3
  n=$("$bin/dscp" agents "$scenario")
  "$bin/dscp-floor" --role env --scenario "$scenario" --run "$run" "$@" --listen "tcp/127.0.0.1:$port" --steps 1000 --rounds 200 > "$out/$run-floor.json" &
  local env=$!
  for ((i = 0; i < n; i++)); do
    "$bin/dscp-floor" --role agent --id "$i" --scenario "$scenario" --run "$run" "$@" --connect "tcp/127.0.0.1:$port" &
  done
  wait
  cat "$out/$run-floor.json"
}

printf "%-30s %4s %9s %10s %9s %9s %11s %12s %8s\n" case N it/s "ms/iter" "floor ms" "step ms" "round ms" "agent RSS" ratio
for spec in "scenarios/paper-path-planning.json:$iters:push_sum" "scenarios/ring-20.json:$((iters / 2)):local_push_sum" \
            "scenarios/ring-50.json:$((iters / 5)):local_push_sum" "scenarios/ring-100.json:$((iters * 2 / 5)):local_push_sum"; do
  IFS=: read -r scenario k estimates <<< "$spec"
  name="$(basename "$scenario" .json)-$estimates"
  f=$(floor "$scenario" "floor-$name" 7451 --estimates "$estimates")
  launch/local.sh --scenario "$scenario" --iterations "$k" --estimates "$estimates" --monitor-every 0 --run "bench-$name" --out "$out/$name" --port 7452 > "$out/$name.log" 2>&1 \
    || { echo "bench: the run of $name failed, see $out/$name.log" >&2; exit 1; }
  # The same algorithm: bit-identical to the in-process runner.
  "$bin/dscp" run "$scenario" --iterations "$k" --estimates "$estimates" --eval-every "$k" --out "$out/$name-inprocess" > /dev/null 2>&1
  python3 -c 'import json,sys; a,b=(json.load(open(p))["theta"] for p in sys.argv[1:]); sys.exit(a!=b)' \
    "$out/$name/final_theta.json" "$out/$name-inprocess/final_theta.json" \
    && echo "  $name: final theta bit-identical to the in-process runner" \
    || { echo "bench: $name: the distributed final theta differs from the in-process one" >&2; exit 1; }
  python3 - "$name" "$f" "$out/$name/summary.json" <<'EOF'
import json, sys
name, floor, summary = sys.argv[1], json.loads(sys.argv[2]), json.load(open(sys.argv[3]))
ms = 1e3 * summary["wall_time_s"] / summary["iterations"]
steps = summary["mean_steps_per_iteration"]
relays = summary["neighbour_rounds_per_iteration"] - 2
f = steps * floor["step_ms"] + floor["mix_round_ms"] + relays * floor["relay_round_ms"] + floor["delta_round_ms"]
rounds = (floor["mix_round_ms"] + floor["relay_round_ms"] + floor["delta_round_ms"]) / 3
rss = summary["agent_peak_rss_mib"]
print(f"{name:<30} {floor['n']:>4} {summary['iterations_per_s']:>9.1f} {ms:>10.2f} {f:>9.2f} {floor['step_ms']:>9.3f} {rounds:>11.3f} "
      f"{rss['mean']:>7.1f}/{rss['max']:.1f} {ms / f:>8.2f}")
print(f"  floor: {json.dumps(floor)}; mean steps/iteration {steps:.1f}, relay rounds {relays}")
EOF
done
echo "in-process runner, same machine:"
"$bin/dscp" run scenarios/paper-path-planning.json --iterations 20000 --eval-every 20000 --out "$out/inprocess" 2>/dev/null | sed 's/^/  /'
