#!/usr/bin/env bash
# Soak test of fault tolerance: the paper scenario on localhost with seeded message faults on
# every process (loss 0.2 %, duplication 0.5 %, delay 0.5 %), and every 20-40 s a random
# process (an agent, or one time in four the env-server) killed with SIGKILL and restarted
# with the same arguments. At the end the final theta is compared with the uninterrupted
# in-process run.
#
#   launch/soak.sh [ITERATIONS (default 3000)] [OUT (default results/soak)]
set -uo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
cd "$root"
it="${1:-3000}"; out="${2:-results/soak}"; port="${SOAK_PORT:-7495}"
bin="${CARGO_TARGET_DIR:-$root/target}/release"
[ -x "$bin/env-server" ] && [ -x "$bin/agent" ] && [ -x "$bin/dscp" ] || cargo build --release -p agent -p env-server -p dscp
rm -rf "$out"; mkdir -p "$out/logs"
export ZENOH_RUNTIME="${ZENOH_RUNTIME:-(rx:(worker_threads:1),app:(worker_threads:1))}"
common=(--scenario scenarios/paper-path-planning.json --run soak --iterations "$it")
faults=(--fault-drop 0.002 --fault-duplicate 0.005 --fault-delay 0.005 --resend-after 0.2 --patience 120)
declare -a pid
start_env() {
  "$bin/env-server" "${common[@]}" "${faults[@]}" --fault-seed "$RANDOM" --listen "tcp/127.0.0.1:$port" \
    --out "$out" --monitor-every 100 >> "$out/logs/env-server.log" 2>&1 &
  env_pid=$!
}
start_agent() {
  "$bin/agent" --id "$1" "${common[@]}" "${faults[@]}" --fault-seed "$RANDOM" --connect "tcp/127.0.0.1:$port" \
    --state "$out/state/agent-$1.json" >> "$out/logs/agent-$1.log" 2>&1 &
  pid[$1]=$!
}
start_env
for i in $(seq 0 9); do start_agent "$i"; done
kills=0; env_kills=0; t0=$(date +%s)
while kill -0 "$env_pid" 2>/dev/null; do
  sleep $(( 20 + RANDOM % 20 ))
  kill -0 "$env_pid" 2>/dev/null || break
  if [ $((RANDOM % 4)) = 0 ]; then
    kill -9 "$env_pid"; wait "$env_pid" 2>/dev/null; start_env; env_kills=$((env_kills + 1))
    echo "soak.sh: killed the env-server at $(( $(date +%s) - t0 )) s"
  else
    i=$((RANDOM % 10)); kill -9 "${pid[$i]}"; wait "${pid[$i]}" 2>/dev/null; start_agent "$i"
    echo "soak.sh: killed agent $i at $(( $(date +%s) - t0 )) s"
  fi
  kills=$((kills + 1))
done
wait
echo "soak.sh: $it iterations, $kills kills ($env_kills of the env-server), $(( $(date +%s) - t0 )) s"
grep -h "iterations in\|faults injected" "$out/logs/env-server.log" | tail -2
# Exact totals over every process and all its restarts: each injected fault is a line of the
# process's fault journal (<state>.faults), written before the fault takes effect.
for fate in lost duplicated delayed; do
  printf '%s %s\n' "$fate" "$(cat "$out"/state/*.faults 2>/dev/null | grep -c "^$fate ")"
done | awk '{t[$1]=$2} END {print "soak.sh: faults injected by all processes over all restarts: lost", t["lost"], "duplicated", t["duplicated"], "delayed", t["delayed"]}'
"$bin/dscp" run scenarios/paper-path-planning.json --iterations "$it" --out "$out/reference" > /dev/null 2>&1
python3 -c 'import json,sys; a,b=(json.load(open(p))["theta"] for p in sys.argv[1:]); print("soak.sh: final theta bit-identical to the in-process run" if a==b else "soak.sh: final theta DIFFERS"); sys.exit(a!=b)' \
  "$out/final_theta.json" "$out/reference/final_theta.json"
