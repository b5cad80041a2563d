#!/usr/bin/env bash
# Agents lost for good, leaving and joining during a run, as a user meets it, each trial
# checked bit-identical to the in-process replay of the membership log the run recorded:
#
#   launch/churn.sh [--trials N (3)] [--kills K (2)] [--leaves L (1)] [--joins J (1)] [--iterations I (400)]
#                   [--evict-after S (1)] [--scenario FILE] [--port P] [--out DIR] [--seed S]
#
# Each trial runs `launch/local.sh --evict-after S` and, at K random moments, SIGKILLs a random
# agent that is still running and never restarts it. The env-server removes each after S
# seconds and the others go on. Then L random agents get SIGTERM: each asks to leave and is
# removed at the next boundary, sends its final theta and exits 0. Then J new agents (ids N,
# N + 1, ...) join, each between two random agents still running, started with the command
# local.sh prints for that ("to add an agent while it runs"). When the run ends:
# membership.jsonl must remove exactly the agents killed and those that left and add the new
# ones, each new agent must exit 0, and `dscp run --membership <run>/membership.jsonl` must
# give every survivor, leaver and new agent the same final theta, bit for bit, and every
# metrics.csv row of the deployment (wall time aside) must be the replay's. Prints a line per
# trial and a total; exits non-zero if any trial fails or differs.
set -uo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
cd "$root"
trials=3; kills=2; leaves=1; joins=1; it=400; evict=1; scenario=scenarios/paper-path-planning.json; port=7498
out=results/churn; seed=1
while [ $# -gt 0 ]; do
  case "$1" in
    --trials) trials="$2"; shift 2 ;;
    --kills) kills="$2"; shift 2 ;;
    --leaves) leaves="$2"; shift 2 ;;
    --joins) joins="$2"; shift 2 ;;
    --iterations) it="$2"; shift 2 ;;
    --evict-after) evict="$2"; shift 2 ;;
    --scenario) scenario="$2"; shift 2 ;;
    --port) port="$2"; shift 2 ;;
    --out) out="$2"; shift 2 ;;
    --seed) seed="$2"; shift 2 ;;
    -h|--help) sed -n '2,20p' "$0"; exit 0 ;;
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
  python3 - "$1" "$2" "$3" "$4" "$5" <<'EOF'
import json, sys
dep, rep = sys.argv[1], sys.argv[2]
killed, left, new = (set(map(int, a.split())) for a in sys.argv[3:6])
log = [json.loads(l) for l in open(dep + "/membership.jsonl") if l.strip()]
removed = set(log[0]["members"]) - set(log[-1]["members"])
if removed != killed | left:
    sys.exit(f"membership.jsonl removes {sorted(removed)}, the agents killed were {sorted(killed)}, those that left {sorted(left)}")
added = set(log[-1]["members"]) - set(log[0]["members"])
if added != new:
    sys.exit(f"membership.jsonl adds {sorted(added)}, the new agents were {sorted(new)}")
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
print(f"epochs from iterations {[e['first'] for e in log]}; {len(log[-1]['members']) - len(new)} survivors', {len(left)} leavers' and {len(new)} new agents' final theta "
      f"and {len(da)} of {len(db)} metrics rows bit-identical to the replay")
EOF
}

# The agents 0..N-1 not killed and not left: into `alive`.
alive_agents() {
  alive=()
  for ((i = 0; i < n; i++)); do
    case " $killed $left " in *" $i "*) continue ;; esac
    alive+=("$i")
  done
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
    alive_agents
    id=${alive[$((RANDOM % ${#alive[@]}))]}
    pid=$(pgrep -f -- "/agent --id $id --scenario .* --run $run " || true)
    [ -n "$pid" ] || continue
    if [ "$j" -lt "$kills" ]; then
      kill -9 $pid 2>/dev/null && killed="$killed $id"
    else
      kill -TERM $pid 2>/dev/null && left="$left $id"
    fi
  done
  # New agents, as a user adds one: the command local.sh printed, with an id and two members.
  added=""; joiners=()
  cmd=$(grep -m1 "to add an agent while it runs" "$dir.launch.log" | sed 's/^[^:]*: [^:]*: //')
  for ((j = 0; j < joins; j++)); do
    sleep "$(python3 -c "import random; random.seed($RANDOM); print(round(random.uniform(0.3, 1.5), 2))")"
    kill -0 "$launcher" 2>/dev/null || break
    alive_agents
    a=${alive[$((RANDOM % ${#alive[@]}))]}; b=$a
    [ ${#alive[@]} -lt 2 ] || while [ "$b" = "$a" ]; do b=${alive[$((RANDOM % ${#alive[@]}))]}; done
    id=$((n + j))
    line=${cmd//--id K /--id $id }; line=${line//--neighbours I,J /--neighbours $a,$b }; line=${line//agent-K./agent-$id.}
    eval "$line" > "$dir/logs/agent-$id.log" 2>&1 &
    joiners+=($!); added="$added $id"
  done
  failed=""
  for ((j = 0; j < ${#joiners[@]}; j++)); do
    wait "${joiners[j]}" || failed="$failed $((n + j))"
  done
  if [ -n "$failed" ]; then
    echo "churn.sh: trial $k: new agents [${failed# }] failed: $(for i in $failed; do tail -1 "$dir/logs/agent-$i.log"; done | tr '\n' ' ')" >&2
    bad=$((bad + 1)); kill -9 "$launcher" 2>/dev/null; pkill -9 -f -- "--run $run " 2>/dev/null; continue
  fi
  if ! timeout 600 tail --pid="$launcher" -f /dev/null || ! wait "$launcher"; then
    echo "churn.sh: trial $k (killed:$killed, left:$left): the launcher failed: $(tail -3 "$dir.launch.log" | tr '\n' ' ')" >&2
    bad=$((bad + 1)); kill -9 "$launcher" 2>/dev/null; pkill -9 -f -- "--run $run " 2>/dev/null; continue
  fi
  "$bin/dscp" run "$scenario" --iterations "$it" --eval-every 20 --membership "$dir/membership.jsonl" \
    --out "$dir/replay" > "$dir.replay.log" 2>&1 \
    || { echo "churn.sh: trial $k: the replay failed: $(tail -3 "$dir.replay.log" | tr '\n' ' ')" >&2; bad=$((bad + 1)); continue; }
  what="agents [${killed# }] killed for good, [${left# }] left on SIGTERM, [${added# }] joined"
  if found=$(compare "$dir" "$dir/replay" "$killed" "$left" "$added" 2>&1); then
    ok=$((ok + 1)); echo "churn.sh: trial $k: $what: $found"
  else
    bad=$((bad + 1)); echo "churn.sh: trial $k: $what: $found" >&2
  fi
done
echo "churn.sh: $trials trials ($kills kills, $leaves leaves and $joins joins each, $it iterations of $(basename "$scenario"), --evict-after $evict): $ok bit-identical, $bad failed; $(( $(date +%s) - t0 )) s"
[ "$bad" = 0 ]
