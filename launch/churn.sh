#!/usr/bin/env bash
# Agents lost for good during a run, as a user meets it, each trial checked bit-identical to
# the in-process replay of the membership log the run recorded:
#
#   launch/churn.sh [--trials N (3)] [--kills K (2)] [--leaves L (1)] [--iterations I (400)] [--evict-after S (1)]
#                   [--scenario FILE] [--port P] [--out DIR] [--seed S]
#
# Each trial runs `launch/local.sh --evict-after S` and, at K random moments, SIGKILLs a random
# agent that is still running and never restarts it. The env-server removes each after S
# seconds and the others go on. Then L random agents get SIGTERM: each asks to leave and is
# removed at the next boundary, sends its final theta and exits 0. When the run ends:
# membership.jsonl must remove exactly the agents killed and those that left, and
# `dscp run --membership <run>/membership.jsonl` must give every survivor and every leaver the
# same final theta, bit for bit, and every metrics.csv row of the deployment (wall time
# aside) must be the replay's. Prints a line per trial and a total; exits non-zero if any
# trial fails or differs. (New agents joining a running deployment are not covered yet.)
set -uo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
cd "$root"
trials=3; kills=2; leaves=1; it=400; evict=1; scenario=scenarios/paper-path-planning.json; port=7498
out=results/churn; seed=1
while [ $# -gt 0 ]; do
  case "$1" in
    --trials) trials="$2"; shift 2 ;;
    --kills) kills="$2"; shift 2 ;;
    --leaves) leaves="$2"; shift 2 ;;
    --iterations) it="$2"; shift 2 ;;
    --evict-after) evict="$2"; shift 2 ;;
    --scenario) scenario="$2"; shift 2 ;;
    --port) port="$2"; shift 2 ;;
    --out) out="$2"; shift 2 ;;
    --seed) seed="$2"; shift 2 ;;
    -h|--help) sed -n '2,17p' "$0"; exit 0 ;;
    *) echo "churn.sh: unknown argument $1 (see --help)" >&2; exit 2 ;;
  esac
done
bin="${CARGO_TARGET_DIR:-$root/target}/release"
[ -x "$bin/env-server" ] && [ -x "$bin/agent" ] && [ -x "$bin/dscp" ] || cargo build --release -p agent -p env-server -p dscp
rm -rf "$out"; mkdir -p "$out"
RANDOM=$seed
run=churn
n=$("$bin/dscp" agents "$scenario")
[ $((kills + leaves)) -lt "$n" ] || { echo "churn.sh: --kills $kills and --leaves $leaves must leave at least one of the $n agents" >&2; exit 2; }
wait_start() {
  for _ in $(seq 1 600); do grep -q "starting" "$1/logs/env-server.log" 2>/dev/null && return 0; sleep 0.05; done
  return 1
}
# Compares a trial's deployment with its replay; prints what it found, fails if they differ.
compare() {
  python3 - "$1" "$2" "$3" "$4" <<'EOF'
import json, sys
dep, rep = sys.argv[1], sys.argv[2]
killed, left = set(map(int, sys.argv[3].split())), set(map(int, sys.argv[4].split()))
log = [json.loads(l) for l in open(dep + "/membership.jsonl") if l.strip()]
removed = set(log[0]["members"]) - set(log[-1]["members"])
if removed != killed | left:
    sys.exit(f"membership.jsonl removes {sorted(removed)}, the agents killed were {sorted(killed)}, those that left {sorted(left)}")
a, b = (json.load(open(d + "/final_theta.json"))["theta"] for d in (dep, rep))
diff = [i for i in log[-1]["members"] + sorted(left) if a[i] != b[i]]
if diff:
    sys.exit(f"final theta of agents {diff} DIFFERS from the replay")
def rows(d):
    out = {}
    for line in open(d + "/metrics.csv").read().splitlines()[1:]:
        c = line.split(","); del c[4]; out[c[0]] = c
    return out
da, db = rows(dep), rows(rep)
bad = [t for t in da if da[t] != db.get(t)]
if bad:
    sys.exit(f"metrics.csv rows {bad[:5]} DIFFER from the replay")
print(f"epochs from iterations {[e['first'] for e in log]}; {len(a) - len(removed)} survivors' and {len(left)} leavers' final theta "
      f"and {len(da)} of {len(db)} metrics rows bit-identical to the replay")
EOF
}

ok=0; bad=0; t0=$(date +%s)
for ((k = 1; k <= trials; k++)); do
  dir="$out/trial-$k"
  args=(--scenario "$scenario" --iterations "$it" --monitor-every 20 --run "$run" --out "$dir" --port "$port" --evict-after "$evict")
  launch/local.sh "${args[@]}" > "$dir.launch.log" 2>&1 &
  launcher=$!
  wait_start "$dir" || { echo "churn.sh: trial $k: the run did not start" >&2; bad=$((bad + 1)); kill "$launcher"; continue; }
  killed=""; left=""
  for ((j = 0; j < kills + leaves; j++)); do
    sleep "$(python3 -c "import random; random.seed($RANDOM); print(round(random.uniform(0.5, $it / 60 / ($kills + $leaves)), 2))")"
    kill -0 "$launcher" 2>/dev/null || break
    alive=()
    for ((i = 0; i < n; i++)); do
      case " $killed $left " in *" $i "*) continue ;; esac
      alive+=("$i")
    done
    id=${alive[$((RANDOM % ${#alive[@]}))]}
    pid=$(pgrep -f -- "/agent --id $id --scenario .* --run $run " || true)
    [ -n "$pid" ] || continue
    if [ "$j" -lt "$kills" ]; then
      kill -9 $pid 2>/dev/null && killed="$killed $id"
    else
      kill -TERM $pid 2>/dev/null && left="$left $id"
    fi
  done
  if ! timeout 600 tail --pid="$launcher" -f /dev/null || ! wait "$launcher"; then
    echo "churn.sh: trial $k (killed:$killed, left:$left): the launcher failed: $(tail -3 "$dir.launch.log" | tr '\n' ' ')" >&2
    bad=$((bad + 1)); kill -9 "$launcher" 2>/dev/null; pkill -9 -f -- "--run $run " 2>/dev/null; continue
  fi
  "$bin/dscp" run "$scenario" --iterations "$it" --eval-every 20 --membership "$dir/membership.jsonl" \
    --out "$dir/replay" > "$dir.replay.log" 2>&1 \
    || { echo "churn.sh: trial $k: the replay failed: $(tail -3 "$dir.replay.log" | tr '\n' ' ')" >&2; bad=$((bad + 1)); continue; }
  what="agents [${killed# }] killed for good, [${left# }] left on SIGTERM"
  if found=$(compare "$dir" "$dir/replay" "$killed" "$left" 2>&1); then
    ok=$((ok + 1)); echo "churn.sh: trial $k: $what: $found"
  else
    bad=$((bad + 1)); echo "churn.sh: trial $k: $what: $found" >&2
  fi
done
echo "churn.sh: $trials trials ($kills kills and $leaves leaves each, $it iterations of $(basename "$scenario"), --evict-after $evict): $ok bit-identical, $bad failed; $(( $(date +%s) - t0 )) s"
[ "$bad" = 0 ]
