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
#
# Agent hosts (`agent --ids`, launch/local.sh --hosts H):
#
#   launch/bench.sh --hosts [--ns 100,1000] [--hs 1,2,4] [--graphs ring,rgg] [--iterations K]
#                           [--repeats R]
#
# For each graph (ring; rgg: a random geometric graph of mean degree about 4 in the unit
# square, seed 1, bridged, the one of `dscp scale`), each N (the paper map, localized
# push-sum; N = 10,000 when asked) and each number of hosts H: the deployment of H host
# processes and the env-server (telemetry off; 200 iterations, 30 at N = 10,000: the rate is
# over the whole run from the start signal, and the first iterations, while the resend timers
# learn the run's gaps, are slower), and the in-process runner on the same scenario in the same invocation (its rate from
# `dscp scale`, its final theta from `dscp run` of the same iterations);
# prints iterations/s, the ratio to the in-process rate, the peak RSS per host and in all,
# the host checkpoint bytes per iteration, the payloads published per iteration by the
# env-server and all hosts (MB and messages, before Zenoh's framing: what crosses the wire;
# edges inside a host stay in memory), and checks the final theta bit for bit. With --repeats R
# each deployment runs R times, each repeat after the first with the in-process rate measured
# again just before it (this machine's speed drifts by up to 2x over hours, so a ratio is only
# meaningful against a rate of the same minutes), then a line with the median, the least and
# the most of the R rates and ratios.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
cd "$root"
if [ "${1:-}" = "--hosts" ]; then
  shift
  ns="100,1000"; hs="1,2,4"; graphs="ring"; k=""; repeat=1
  while [ $# -gt 0 ]; do
    case "$1" in
      --ns) ns="$2"; shift 2 ;;
      --hs) hs="$2"; shift 2 ;;
      --graphs) graphs="$2"; shift 2 ;;
      --iterations) k="$2"; shift 2 ;;
      --repeats) repeat="$2"; shift 2 ;;
      *) echo "bench.sh --hosts: unknown argument $1" >&2; exit 2 ;;
    esac
  done
  case "$repeat" in ''|*[!0-9]*|0) echo "bench.sh --hosts: --repeats wants a positive whole number, not '$repeat'" >&2; exit 2 ;; esac
  # (The workspace selection: a narrower one unifies features differently and rebuilds zenoh.)
  cargo build --release --workspace --all-targets >/dev/null
  bin="${CARGO_TARGET_DIR:-$root/target}/release"
  touch "$bin"/{agent,env-server,dscp,dscp-acl}
  out="results/bench-hosts"
  mkdir -p "$out"
  printf "%-16s %6s %3s %6s %8s %11s %7s %14s %14s %10s %10s %9s\n" case N H iters "it/s" "in-process" ratio "RSS/host MiB" "all hosts MiB" "ckpt MB/it" "wire MB/it" "msgs/it"
  for graph in ${graphs//,/ }; do
  case "$graph" in ring|rgg) ;; *) echo "bench.sh --hosts: unknown graph $graph (ring, rgg)" >&2; exit 2 ;; esac
  for n in ${ns//,/ }; do
    scenario="$out/$graph-$n.json"
    # The case's own scenario (dscp scale's graph: the ring, or the random geometric graph of
    # mean degree about 4), so that the deployment and the in-process rate run the same graph.
    "$bin/dscp" scale --case "$graph-local-$n" --scenario scenarios/ring-1000.json --write-scenario "$scenario" \
      || { echo "bench: cannot write the scenario of $graph-$n" >&2; exit 1; }
    iters="${k:-$(( n >= 10000 ? 30 : 200 ))}"
    "$bin/dscp" run "$scenario" --iterations "$iters" --estimates local_push_sum --eval-every 1000000 --out "$out/$graph-$n-inprocess" > /dev/null 2>&1
    # The in-process rate of the same work: dscp scale's clean measure (iterations until 3 s
    # have passed; dscp run's wall time also holds its exact evaluations).
    in_process_rate() {
      "$bin/dscp" scale --case "$graph-local-$n" --scenario "$scenario" --seconds 3 | python3 -c 'import json,sys; print(json.loads(sys.stdin.read())["iterations_per_s"])'
    }
    local_rate=$(in_process_rate)
    for h in ${hs//,/ }; do
      name="$graph-$n-h$h"
      rates="$out/$name.rates"
      : > "$rates"
      for r in $(seq 1 "$repeat"); do
        [ "$r" = 1 ] || local_rate=$(in_process_rate)
        RUST_LOG=info launch/local.sh --scenario "$scenario" --hosts "$h" --iterations "$iters" --estimates local_push_sum --monitor-every 0 \
          --run "bench-$name" --out "$out/$name" --port 7453 > "$out/$name.log" 2>&1 \
          || { echo "bench: the run of $name failed, see $out/$name.log" >&2; exit 1; }
        python3 -c 'import json,sys; a,b=(json.load(open(p))["theta"] for p in sys.argv[1:]); sys.exit(a!=b)' \
          "$out/$name/final_theta.json" "$out/$graph-$n-inprocess/final_theta.json" \
          || { echo "bench: $name: the final theta differs from the in-process one" >&2; exit 1; }
        python3 - "$name" "$n" "$h" "$out/$name" "$local_rate" "$rates" <<'EOF'
import glob, json, re, sys
name, n, h, run, local, rates = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4], float(sys.argv[5]), sys.argv[6]
s = json.load(open(f"{run}/summary.json"))
rss = s["agent_peak_rss_mib"]
mb = 0.0
wire = [0, 0.0]  # payloads published by the env-server and every host (messages, MB)
for log in glob.glob(f"{run}/logs/*.log"):
    text = open(log).read()
    m = re.search(r"host checkpoints written \(([0-9.]+) MB\)", text)
    mb += float(m.group(1)) if m else 0.0
    m = re.search(r"published ([0-9]+) messages, ([0-9.]+) MB of payloads", text)
    if m:
        wire[0] += int(m.group(1)); wire[1] += float(m.group(2))
it = s["iterations"]
rate = s["iterations_per_s"]
print(f"{name:<16} {n:>6} {h:>3} {it:>6} {rate:>8.2f} {local:>11.1f} {rate / local:>7.3f} "
      f"{rss['mean']:>7.1f}/{rss['max']:.1f} {rss['mean'] * h:>14.0f} {mb / it:>10.1f} {wire[1] / it:>10.2f} {wire[0] / it:>9.0f}")
with open(rates, "a") as f:
    f.write(f"{rate} {rate / local}\n")
EOF
      done
      if [ "$repeat" -gt 1 ]; then
        python3 - "$name" "$rates" <<'EOF'
import statistics, sys
name, rates = sys.argv[1], sys.argv[2]
rows = [tuple(map(float, line.split())) for line in open(rates) if line.strip()]
its, ratios = [r[0] for r in rows], [r[1] for r in rows]
print(f"{name:<16} {len(rows)} runs: it/s median {statistics.median(its):.2f} (least {min(its):.2f}, most {max(its):.2f}); "
      f"ratio median {statistics.median(ratios):.3f} (least {min(ratios):.3f}, most {max(ratios):.3f})")
EOF
      fi
    done
  done
  done
  echo "  (every run's final theta bit-identical to the in-process runner's)"
  exit 0
fi
iters="${1:-500}"
cargo build --release -p agent -p env-server -p dscp -p dscp-net -p dscp-floor --features dscp-floor/bench >/dev/null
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
