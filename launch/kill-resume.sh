#!/usr/bin/env bash
# Correlated failures through the launcher, as a user meets them, each trial checked
# bit-identical to the uninterrupted in-process run:
#
#   launch/kill-resume.sh [--trials N (20)] [--mode all|groups|both (both)] [--iterations I (150)]
#                         [--scenario FILE] [--port P] [--out DIR] [--seed S] [--hosts H]
#
# all:    `launch/local.sh` runs the scenario; at a random moment its whole process group
#         (the env-server and every agent, as in a power cut) gets SIGKILL; then the same
#         command with --resume must finish the run.
# groups: `launch/local.sh --restart-failed`; at a random moment a connected group of agents
#         (a ball of radius 0-2 around a random agent; with the env-server in every other
#         trial) gets SIGKILL at once, and the launcher restarts them.
# --hosts H: the agents run in H agent hosts (launch/local.sh --hosts); in `groups` a random
#         host (all its agents at once) is the group killed.
# Trials alternate between the modes with `both`. Prints a line per trial and a total; exits
# non-zero if any trial fails or differs. The graph must be of kind edges, ring or line.
set -uo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
cd "$root"
trials=20; mode=both; it=150; scenario=scenarios/paper-path-planning.json; port=7496
out=results/kill-resume; seed=1; hosts=0
while [ $# -gt 0 ]; do
  case "$1" in
    --trials) trials="$2"; shift 2 ;;
    --mode) mode="$2"; shift 2 ;;
    --iterations) it="$2"; shift 2 ;;
    --scenario) scenario="$2"; shift 2 ;;
    --port) port="$2"; shift 2 ;;
    --out) out="$2"; shift 2 ;;
    --seed) seed="$2"; shift 2 ;;
    --hosts) hosts="$2"; shift 2 ;;
    -h|--help) sed -n '2,18p' "$0"; exit 0 ;;
    *) echo "kill-resume.sh: unknown argument $1 (see --help)" >&2; exit 2 ;;
  esac
done
case "$mode" in all|groups|both) ;; *) echo "kill-resume.sh: --mode must be all, groups or both" >&2; exit 2 ;; esac
bin="${CARGO_TARGET_DIR:-$root/target}/release"
[ -x "$bin/env-server" ] && [ -x "$bin/agent" ] && [ -x "$bin/dscp" ] || cargo build --release -p agent -p env-server -p dscp
rm -rf "$out"; mkdir -p "$out"
RANDOM=$seed
run=kill-resume

"$bin/dscp" run "$scenario" --iterations "$it" --eval-every "$it" --out "$out/reference" > /dev/null 2>&1 \
  || { echo "kill-resume.sh: the in-process reference run failed" >&2; exit 1; }
same() {
  python3 -c 'import json,sys; a,b=(json.load(open(p))["theta"] for p in sys.argv[1:]); sys.exit(a!=b)' \
    "$1/final_theta.json" "$out/reference/final_theta.json" 2>/dev/null
}
# A connected group: the agents within `radius` hops of `centre` (BFS over the scenario's graph).
group() {
  python3 - "$scenario" "$1" "$2" <<'EOF'
import json, sys
g = json.load(open(sys.argv[1]))["graph"]; centre, radius = int(sys.argv[2]), int(sys.argv[3])
if g["kind"] == "edges": edges = g["edges"]
elif g["kind"] in ("ring", "line"): edges = [[i, i + 1] for i in range(g["n"] - 1)] + ([[g["n"] - 1, 0]] if g["kind"] == "ring" else [])
else: sys.exit(f"kill-resume.sh: graph kind {g['kind']} is not supported (edges, ring, line)")
adj = {}
for a, b in edges: adj.setdefault(a, set()).add(b); adj.setdefault(b, set()).add(a)
ball, frontier = {centre}, {centre}
for _ in range(radius):
    frontier = {l for k in frontier for l in adj.get(k, ())} - ball; ball |= frontier
print(" ".join(map(str, sorted(ball))))
EOF
}
n=$("$bin/dscp" agents "$scenario")
# A random moment in the run: within the time it takes at 50 it/s (a run here takes 40 it/s).
pause() { python3 -c "import random; random.seed($RANDOM); print(round(random.uniform(0.05, $it / 50), 2))"; }
# The iterations of the checkpoints a kill left ("9 at 57, 2 at 58": 9 processes had completed 57).
spread() {
  python3 - "$1" "$bin/agent" <<'EOF'
import collections, glob, json, subprocess, sys
c = collections.Counter()
for f in glob.glob(sys.argv[1] + "/*.json") + glob.glob(sys.argv[1] + "/*.msgpack"):
    try:
        if f.endswith(".msgpack"):  # a host's (binary): read by `agent --show-checkpoint`
            s = json.loads(subprocess.run([sys.argv[2], "--show-checkpoint", f], capture_output=True, check=True).stdout)
        else:
            s = json.load(open(f))
    except (OSError, ValueError, subprocess.CalledProcessError): continue
    for a in s.get("agents") or [s]:  # a host's file holds its agents'
        c[(a.get("core") or a.get("env") or {}).get("completed", -1)] += 1
print(", ".join(f"{n} at {k}" for k, n in sorted(c.items())))
EOF
}
wait_start() {
  for _ in $(seq 1 600); do grep -q "starting" "$1/logs/env-server.log" 2>/dev/null && return 0; sleep 0.05; done
  return 1
}

ok=0; bad=0; missed=0; groups=0; split=0; t0=$(date +%s)
for ((k = 1; k <= trials; k++)); do
  m=$mode
  [ "$mode" = both ] && { [ $((k % 2)) = 1 ] && m=all || m=groups; }
  dir="$out/trial-$k"
  args=(--scenario "$scenario" --iterations "$it" --monitor-every 0 --run "$run" --out "$dir" --port "$port")
  [ "$hosts" = 0 ] || args+=(--hosts "$hosts")
  at=$(pause)
  if [ "$m" = all ]; then
    setsid launch/local.sh "${args[@]}" > "$dir.launch.log" 2>&1 &
    launcher=$!
    wait_start "$dir" || { echo "kill-resume.sh: trial $k: the run did not start" >&2; bad=$((bad + 1)); kill -9 -- -"$launcher" 2>/dev/null; continue; }
    sleep "$at"
    if ! kill -0 "$launcher" 2>/dev/null; then
      what="the run ended before the kill at ${at} s"; missed=$((missed + 1))
    else
      pgid=$(ps -o pgid= "$launcher" | tr -d ' ')
      kill -9 -- -"$pgid" 2>/dev/null
      sleep 0.1
      at_kill=$(spread "$dir/state")
      case "$at_kill" in *,*) split=$((split + 1)) ;; esac
      what="whole process group killed at ${at} s (checkpoints: $at_kill)"
    fi
    wait "$launcher" 2>/dev/null
    sleep 0.2
    pkill -9 -f -- "--run $run " 2>/dev/null
    if [ -n "${pgid:-}" ]; then
      timeout 300 launch/local.sh "${args[@]}" --resume > "$dir.resume.log" 2>&1 \
        || { echo "kill-resume.sh: trial $k ($what): the resumed run failed: $(tail -3 "$dir.resume.log" | tr '\n' ' ')" >&2; bad=$((bad + 1)); pgid=; continue; }
    fi
    pgid=
  else
    launch/local.sh "${args[@]}" --restart-failed > "$dir.launch.log" 2>&1 &
    launcher=$!
    wait_start "$dir" || { echo "kill-resume.sh: trial $k: the run did not start" >&2; bad=$((bad + 1)); kill "$launcher"; continue; }
    sleep "$at"
    victims=()
    if [ "$hosts" = 0 ]; then
      ids=$(group $((RANDOM % n)) $((RANDOM % 3)))
      for i in $ids; do victims+=($(pgrep -f -- "/agent --id $i --scenario .* --run $run " || true)); done
      who="agents [$ids]"
    else
      mapfile -t parts < <("$bin/dscp" hosts "$scenario" --hosts "$hosts" 2>/dev/null)
      read -r h ids <<< "${parts[$((RANDOM % hosts))]}"
      victims+=($(pgrep -f -- "/agent --ids $ids --host-name $h .*--run $run " || true))
      who="agent host $h (agents $ids)"
    fi
    groups=$((groups + 1))
    if [ $((groups % 2)) = 0 ]; then
      victims+=($(pgrep -f -- "/env-server .*--run $run " || true)); who="$who and the env-server"
    fi
    if [ ${#victims[@]} = 0 ] || ! kill -0 "$launcher" 2>/dev/null; then
      what="the run ended before the kill at ${at} s"; missed=$((missed + 1))
    else
      kill -9 "${victims[@]}" 2>/dev/null
      what="$who killed together at ${at} s"
    fi
    if ! timeout 300 tail --pid="$launcher" -f /dev/null || ! wait "$launcher"; then
      echo "kill-resume.sh: trial $k ($what): the launcher failed: $(tail -3 "$dir.launch.log" | tr '\n' ' ')" >&2
      bad=$((bad + 1)); kill -9 "$launcher" 2>/dev/null; pkill -9 -f -- "--run $run " 2>/dev/null; continue
    fi
  fi
  if same "$dir"; then
    ok=$((ok + 1)); echo "kill-resume.sh: trial $k ($m): $what: bit-identical"
  else
    bad=$((bad + 1)); echo "kill-resume.sh: trial $k ($m): $what: final theta DIFFERS" >&2
  fi
done
echo "kill-resume.sh: $trials trials ($mode, $it iterations of $(basename "$scenario")): $ok bit-identical, $bad failed, $missed ended before the kill, $split whole-deployment kills left checkpoints of two iterations; $(( $(date +%s) - t0 )) s"
[ "$bad" = 0 ]
