#!/usr/bin/env bash
# Fuzzing at scale (issue 34; docs/TESTING.md, "Fuzzing at scale"). Two parts:
#  1. `dscp fuzz cores`: mutated payloads of every key kind (observations, host batches both
#     ways, edge messages of each kind, resend requests both ways, ctl/go, membership
#     decisions on ctl/members, actions, statuses, join requests, telemetry, served-model
#     replies) through the decoders, the shells' checks and the cores, mixed into real runs
#     of four scenarios; prints inputs per second and every outcome with its count. Fails on
#     any panic or core error.
#  2. `dscp fuzz wire`: during a deployment (launch/local.sh, the paper scenario, an agent
#     process each, then 2 agent hosts), mutants the receivers must refuse published on the
#     run's own keys; the run must end bit-identical to `dscp run` and the env-server's count
#     of rejected inputs must equal what was sent (each receiving process counts once).
#
#   launch/fuzz.sh [--inputs N (1000000)] [--messages M (20000)] [--rate R (2000)]
#                  [--iterations I (400)] [--seed S (1)] [--port P (7530)] [--out DIR]
set -uo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
cd "$root"
inputs=1000000; messages=20000; rate=2000; it=400; seed=1; port=7530; out=results/fuzz
while [ $# -gt 0 ]; do
  case "$1" in
    --inputs) inputs="$2"; shift 2 ;;
    --messages) messages="$2"; shift 2 ;;
    --rate) rate="$2"; shift 2 ;;
    --iterations) it="$2"; shift 2 ;;
    --seed) seed="$2"; shift 2 ;;
    --port) port="$2"; shift 2 ;;
    --out) out="$2"; shift 2 ;;
    -h|--help) sed -n '2,16p' "$0"; exit 0 ;;
    *) echo "fuzz.sh: unknown argument $1 (see --help)" >&2; exit 2 ;;
  esac
done
bin="${CARGO_TARGET_DIR:-$root/target}/release"
[ -x "$bin/agent" ] && [ -x "$bin/env-server" ] && [ -x "$bin/dscp" ] \
  || cargo build --release -p agent -p env-server -p dscp
rm -rf "$out"; mkdir -p "$out"
failed=0

# 1. The cores: a quarter of the inputs on each scenario.
per=$(( inputs / 4 ))
total=0
for case in "paper scenarios/paper-path-planning.json" "power scenarios/power-control.json" \
            "ring100-local scenarios/ring-100.json --estimates local_push_sum" \
            "served examples/served/sensor-scheduling-served.json --reference scenarios/sensor-scheduling.json"; do
  set -- $case
  name=$1; shift; scenario=$1; shift
  "$bin/dscp" fuzz cores --scenario "$scenario" "$@" --inputs "$per" --fuzz-seed "$seed" --reasons > "$out/cores-$name.txt" 2> /dev/null
  rc=$?
  head -1 "$out/cores-$name.txt"; sed -n 2p "$out/cores-$name.txt"
  [ "$rc" -eq 0 ] || { echo "fuzz.sh: dscp fuzz cores failed on $scenario (rc $rc; $out/cores-$name.txt)"; failed=1; }
  total=$(( total + $(sed -n 2p "$out/cores-$name.txt" | awk '{print $1}') ))
done
echo "fuzz.sh: cores: $total mutated inputs, per-kind outcomes and reasons in $out/cores-*.txt"

# 2. The processes: a deployment with the fuzzer publishing into it, then the same with hosts.
"$bin/dscp" run scenarios/paper-path-planning.json --iterations "$it" --eval-every "$it" --out "$out/reference" > /dev/null 2>&1
for hosts in 0 2; do
  name=wire-hosts$hosts
  flags=(); fuzz_flags=(); [ "$hosts" -gt 0 ] && { flags=(--hosts "$hosts"); fuzz_flags=(--hosts); }
  p=$(( port + hosts ))
  launch/local.sh --iterations "$it" --monitor-every 20 "${flags[@]}" --run "fuzz-$name" --out "$out/$name" --port "$p" > "$out/$name.log" 2>&1 &
  launcher=$!
  "$bin/dscp" fuzz wire --connect "tcp/127.0.0.1:$p" --run "fuzz-$name" --messages "$messages" --rate "$rate" \
    --fuzz-seed "$seed" --iterations "$it" "${fuzz_flags[@]}" --stop-at $(( it - 30 )) > "$out/$name-fuzzer.txt" 2> "$out/$name-fuzzer.err"
  rc=$?
  wait "$launcher"; lrc=$?
  cat "$out/$name-fuzzer.txt"
  if [ "$rc" -ne 0 ] || [ "$lrc" -ne 0 ]; then
    echo "fuzz.sh: $name: fuzzer rc $rc, launcher rc $lrc ($out/$name.log): $(grep -v "^  published" "$out/$name-fuzzer.err" | tail -3)"; failed=1; continue
  fi
  expected=$(sed -n 's/.*expected rejections: \([0-9]*\).*/\1/p' "$out/$name-fuzzer.txt")
  rejected=$(sed -n 's/.*; \([0-9]*\) inputs rejected.*/\1/p' "$out/$name/logs/env-server.log" | tail -1)
  same=$(python3 -c 'import json,sys; a,b=(json.load(open(p))["theta"] for p in sys.argv[1:]); print("bit-identical" if a==b else "DIFFERENT")' \
    "$out/reference/final_theta.json" "$out/$name/final_theta.json")
  echo "fuzz.sh: $name: the processes rejected ${rejected:-?} inputs, the fuzzer expected $expected; final theta $same to dscp run"
  [ "$same" = bit-identical ] && [ "${rejected:-x}" = "$expected" ] || failed=1
done
[ "$failed" -eq 0 ] && echo "fuzz.sh: ok" || { echo "fuzz.sh: FAILED"; exit 1; }
