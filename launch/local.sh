#!/usr/bin/env bash
# Runs one distributed DSCP experiment on this machine: the env-server (holding the Zenoh
# router) and one agent process per agent, all on localhost.
#
#   launch/local.sh [--scenario FILE] [--run NAME] [--out DIR] [--monitor-every K]
#                   [--port P] [--resume] [--restart-failed] [--evict-after S] [--tls DIR]
#                   [--agent-bin FILE --env-server-bin FILE] [--model "COMMAND"] [--hosts H]
#                   [any scenario override: --iterations N --seed S ...]
#
# Every process keeps its checkpoint in <out>/state/; a fresh run clears it first. With
# --resume (after the launcher or the machine went down, or any set of processes was killed)
# every process continues from its own checkpoint and the run ends as if uninterrupted.
# When a process fails, the launcher stops the others, names the failed one and prints the
# command that resumes; with --restart-failed it restarts the failed process instead (up to
# 20 restarts), which resumes from its checkpoint while the others wait for it (--patience).
# With --evict-after S an agent that fails is not waited for: the env-server removes it once
# its process has been gone for S seconds, the others redo the iteration in flight without it
# and the run goes on (docs/MEMBERSHIP.md); <out>/membership.jsonl records the decision, and
# `dscp run --membership <out>/membership.jsonl` replays the run bit-identically.
#
# With --tls DIR every link is TLS with mutual authentication (tls/127.0.0.1:P), with
# user/password and the ACL on top: the processes use the configs `dscp-acl --tls` wrote in
# DIR (env-server.json5, agent-<i>.json5, with --hosts host-<h>.json5, tls/); if DIR has none, they are written there
# first for this run (a new certificate authority and a certificate per process).
#
# --agent-bin and --env-server-bin run other builds of the two programs, e.g. those of a crate
# with its own environment (examples/traffic: target/release/traffic-agent, ...).
#
# --model "COMMAND" starts a served transition model (a scenario with "kind": "served") beside
# them, e.g. --model "python3 tools/serve_model.py tabular FILE"; it finds the router and the
# run in DSCP_CONNECT, DSCP_RUN and DSCP_PREFIX, logs to <out>/logs/model.log, and is stopped
# when the run ends. A model that answers with an error makes the env-server stop the run with
# it; a model process that dies is started again (3 times at most), and the env-server asks it
# the episode in flight again from its reset. A SUMO scenario (tools/sumo_model.py, with
# environment.params.sumo) starts its model without --model: tools/sumo_model.py serve FILE.
#
# --hosts H runs the agents in H agent hosts instead of a process each (`agent --ids`, placed
# by `dscp hosts`: regions of the graph, so most edges stay inside a host): one Zenoh session
# per host, edges inside a host in memory, one env message per host per step.
#
# With no arguments: the paper scenario (N = 10, kappa_p = 2, 20,000 iterations).
# Writes every process's log and the results into results/<run>/ (metrics.csv, plots,
# final_theta.json, summary.json), prints a summary, and stops all children on Ctrl-C.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
cd "$root"

scenario="scenarios/paper-path-planning.json"
run=""
out=""
monitor_every=100
port=7447
resume=0
restart_failed=0
evict_after=""
tls=""
agent_bin=""
env_bin=""
model_cmd=""
model_pid=""
hosts=0
given=("$@")
overrides=()
while [ $# -gt 0 ]; do
  case "$1" in
    --scenario) scenario="$2"; shift 2 ;;
    --run) run="$2"; shift 2 ;;
    --out) out="$2"; shift 2 ;;
    --monitor-every) monitor_every="$2"; shift 2 ;;
    --port) port="$2"; shift 2 ;;
    --resume) resume=1; shift ;;
    --restart-failed) restart_failed=1; shift ;;
    --evict-after) evict_after="$2"; shift 2 ;;
    --tls) tls="$2"; shift 2 ;;
    --agent-bin) agent_bin="$2"; shift 2 ;;
    --env-server-bin) env_bin="$2"; shift 2 ;;
    --model) model_cmd="$2"; shift 2 ;;
    --hosts) hosts="$2"; shift 2 ;;
    --iterations|--seed|--kappa-p|--kappa-r|--step-size|--estimates|--q-baseline|--gradient-estimator|--optimizer|--features|--critic) overrides+=("$1" "$2"); shift 2 ;;
    -h|--help) sed -n '2,37p' "$0"; exit 0 ;;
    *) echo "local.sh: unknown argument $1 (see --help)" >&2; exit 2 ;;
  esac
done
[ -f "$scenario" ] || { echo "local.sh: no scenario file $scenario" >&2; exit 2; }

bin="${CARGO_TARGET_DIR:-$root/target}/release"
# A program is stale when a source it is built from is newer (each against its own crates:
# an edit of env-server/ does not relink the agent, so one check against the agent alone
# rebuilt at every launch after such an edit).
stale() {  # stale BINARY DIR...
  local b="$bin/$1"; shift
  [ ! -x "$b" ] || [ -n "$(find "$@" Cargo.toml Cargo.lock -newer "$b" -type f 2>/dev/null | head -1)" ]
}
if stale agent common net agent || stale env-server common net env-server \
   || stale dscp common dscp || stale dscp-acl common net; then
  echo "local.sh: building (release)..."
  cargo build --release -p agent -p env-server -p dscp -p dscp-net
fi

agent_bin="${agent_bin:-$bin/agent}"
env_bin="${env_bin:-$bin/env-server}"
for b in "$agent_bin" "$env_bin"; do
  [ -x "$b" ] || { echo "local.sh: no program $b (build it first)" >&2; exit 2; }
done
name=$(python3 -c 'import json,sys; print(json.load(open(sys.argv[1]))["name"])' "$scenario" 2>/dev/null || basename "$scenario" .json)
# A SUMO scenario of tools/sumo_model.py (docs/TRAFFIC.md) brings its model: the simulation
# served beside the run, with SUMO installed (pinned) into this python3 when it is missing.
if [ -z "$model_cmd" ] && python3 -c 'import json,sys; sys.exit("sumo" not in json.load(open(sys.argv[1]))["environment"].get("params", {}))' "$scenario" 2>/dev/null; then
  if ! python3 -c 'import sumo, libsumo, sumolib, zenoh' 2>/dev/null; then
    echo "local.sh: installing SUMO and Zenoh for python3: python3 -m pip install eclipse-sumo==1.28.0 libsumo==1.28.0 sumolib==1.28.0 eclipse-zenoh==1.10.2"
    python3 -m pip install --quiet eclipse-sumo==1.28.0 libsumo==1.28.0 sumolib==1.28.0 eclipse-zenoh==1.10.2 \
      || { echo "local.sh: could not install SUMO; install it with the command above (docs/TRAFFIC.md)" >&2; exit 2; }
  fi
  model_cmd="python3 tools/sumo_model.py serve $scenario"
  sumo=1
fi
n=$("$bin/dscp" agents "$scenario")
[ -n "$n" ] || { echo "local.sh: cannot read the number of agents of $scenario" >&2; exit 2; }
run="${run:-$name}"
out="${out:-results/$run}"
# The processes after the env-server: one per agent, or one per host (--hosts).
procs=()
if [ "$hosts" -gt 0 ]; then
  mapfile -t procs < <("$bin/dscp" hosts "$scenario" --hosts "$hosts")
  [ "${#procs[@]}" = "$hosts" ] || { echo "local.sh: cannot place $n agents on $hosts hosts" >&2; exit 2; }
else
  for ((i = 0; i < n; i++)); do procs+=("$i"); done
fi
np=${#procs[@]}
[ "$resume" = 1 ] || rm -rf "$out/state" "$out/logs"
mkdir -p "$out/logs" "$out/state"
endpoint="tcp/127.0.0.1:$port"
env_config=()
if [ -n "$tls" ]; then
  endpoint="tls/127.0.0.1:$port"
  if [ ! -f "$tls/env-server.json5" ]; then
    "$bin/dscp-acl" --scenario "$scenario" --run "$run" "${overrides[@]}" --tls --hosts "$hosts" \
      --listen "$endpoint" --connect "$endpoint" --out "$tls"
  fi
  need=(env-server.json5 "agent-$((n - 1)).json5" tls/ca.pem)
  for p in "${procs[@]}"; do [ "$hosts" = 0 ] || need+=("host-${p%% *}.json5"); done
  for f in "${need[@]}"; do
    [ -f "$tls/$f" ] || { echo "local.sh: --tls $tls has no $f (write the folder with dscp-acl --tls, or give an empty one)" >&2; exit 2; }
  done
  grep -q "/$run/" "$tls/env-server.json5" \
    || { echo "local.sh: --tls $tls holds the configs of another run (its ACL has no keys of run $run)" >&2; exit 2; }
  env_config=(--config "$tls/env-server.json5")
fi
# One thread per Zenoh pool: the cost of waking threads dominates latency on 2 cores with
# 11+ processes (zenoh-notes.md). rx keeps its own thread (handing it over can deadlock a
# blocking publisher). Measured here: 29 it/s against 24-26 with other settings.
export ZENOH_RUNTIME="${ZENOH_RUNTIME:-(rx:(worker_threads:1),app:(worker_threads:1))}"
export RUST_LOG="${RUST_LOG:-info}"

# pids[0]: the env-server, pids[i + 1]: agent i; an entry is emptied once it ended well.
pids=()
tail_pid=""
stop_children() {
  [ -z "$tail_pid" ] || kill "$tail_pid" 2>/dev/null || true
  [ -z "$model_pid" ] || kill "$model_pid" 2>/dev/null || true
  # SIGKILL, not SIGTERM: an agent takes SIGTERM as a request to leave the run for good,
  # while a stop must keep every process's checkpoint for --resume (they are written
  # atomically, so a kill is safe); background jobs of a script ignore SIGINT.
  for p in "${pids[@]}"; do [ -z "$p" ] || kill -KILL "$p" 2>/dev/null || true; done
  # Wait for our own children only (a bare `wait` would also wait for the progress display),
  # at most 10 s, then SIGKILL.
  for _ in $(seq 1 50); do
    local alive=0
    for p in "${pids[@]}"; do [ -n "$p" ] && kill -0 "$p" 2>/dev/null && alive=1; done
    [ "$alive" = 0 ] && break
    sleep 0.2
  done
  for p in "${pids[@]}"; do [ -z "$p" ] || kill -9 "$p" 2>/dev/null || true; done
}
resume_hint() {
  local args=("${given[@]}")
  [ "$resume" = 1 ] || args+=(--resume)
  echo "local.sh: every process keeps its checkpoint in $out/state/; to continue the run: launch/local.sh ${args[*]}" >&2
}
trap 'echo "local.sh: interrupted, stopping all processes" >&2; stop_children; resume_hint; exit 130' INT TERM

common_args=(--scenario "$scenario" --run "$run" "${overrides[@]}")
start_process() { # k: 0 for the env-server, i + 1 for agent i
  local k=$1
  if [ "$k" = 0 ]; then
    local evict=() snap=()
    [ -z "$evict_after" ] || evict=(--evict-after "$evict_after")
    # A SUMO run's theta at every monitor point, judged on the whole demand after the run.
    [ "${sumo:-0}" = 0 ] || [ "$monitor_every" = 0 ] || snap=(--theta-snapshots)
    "$env_bin" "${common_args[@]}" --listen "$endpoint" --out "$out" --monitor-every "$monitor_every" \
      "${evict[@]}" "${snap[@]}" "${env_config[@]}" >> "$out/logs/env-server.log" 2>&1 &
  elif [ "$hosts" -gt 0 ]; then
    local h ids
    read -r h ids <<< "${procs[k - 1]}"
    local own=()
    [ -z "$tls" ] || own=(--config "$tls/host-$h.json5")
    "$agent_bin" --ids "$ids" --host-name "$h" "${common_args[@]}" --connect "$endpoint" --state "$out/state" \
      "${own[@]}" >> "$out/logs/host-$h.log" 2>&1 &
  else
    local own=()
    [ -z "$tls" ] || own=(--config "$tls/agent-$((k - 1)).json5")
    "$agent_bin" --id "$((k - 1))" "${common_args[@]}" --connect "$endpoint" --state "$out/state/agent-$((k - 1)).json" \
      "${own[@]}" >> "$out/logs/agent-$((k - 1)).log" 2>&1 &
  fi
  pids[k]=$!
}
name_of() {
  if [ "$1" = 0 ]; then echo "the env-server"
  elif [ "$hosts" -gt 0 ]; then echo "agent host ${procs[$1 - 1]}"
  else echo "agent $(( $1 - 1 ))"; fi
}
log_of() {
  if [ "$1" = 0 ]; then echo "$out/logs/env-server.log"
  elif [ "$hosts" -gt 0 ]; then echo "$out/logs/host-${procs[$1 - 1]%% *}.log"
  else echo "$out/logs/agent-$(( $1 - 1 )).log"; fi
}
for ((k = 0; k <= np; k++)); do start_process "$k"; done
if [ -n "$model_cmd" ]; then
  [ -z "$tls" ] || { echo "local.sh: --model with --tls is not supported yet (the model would need its own certificate and config)" >&2; stop_children; exit 2; }
  # A model that dies is started again (3 times at most): the env-server asks the new one the
  # questions of the episode in flight from its reset (a model may hold state).
  DSCP_CONNECT="$endpoint" DSCP_RUN="$run" DSCP_PREFIX=dscp bash -c '
    trap "kill \$child 2>/dev/null; exit 0" TERM
    for attempt in 0 1 2 3; do
      bash -c "exec $0" & child=$!
      wait $child; code=$?
      [ "$code" -ne 0 ] || exit 0
      echo "local.sh: the model exited with status $code; starting it again"
    done' "$model_cmd" >> "$out/logs/model.log" 2>&1 &
  model_pid=$!
  echo "local.sh: served model: $model_cmd (pid $model_pid, log $out/logs/model.log)"
fi
if [ "$hosts" -gt 0 ]; then
  echo "local.sh: run $run: env-server and $n agents in $hosts hosts on $endpoint; logs in $out/logs/"
else
  echo "local.sh: run $run: env-server and $n agents on $endpoint; logs in $out/logs/"
fi
# How a user adds a new agent to the running deployment (docs/MEMBERSHIP.md, "A live join").
join_cmd=("${common_args[@]}" --connect "$endpoint" --state "$out/state/agent-K.json")
[ -z "$tls" ] || join_cmd+=(--config "$tls/agent-K.json5")
echo "local.sh: to add an agent while it runs (K a new id, I,J members it connects to): $(printf '%q' "$agent_bin") --id K --join --neighbours I,J $(printf '%q ' "${join_cmd[@]}")"

# The env-server's progress lines (every tenth of the run, and every 2 s): on a terminal a bar
# with the rate, the time left and the latest exact J; otherwise the lines as they are.
progress() {
  # "(R it/s, M members)" under membership changes.
  local re='^env-server: iteration ([0-9]+)/([0-9]+) \(([0-9.]+) it/s(, ([0-9]+) members)?\)(, (J\(theta_[0-9]+\)|J_mc\(iterations to [0-9]+\)) = (.*))?$'
  local drawn=0 line
  while IFS= read -r line; do
    if [ -t 1 ] && [[ $line =~ $re ]]; then
      local t=${BASH_REMATCH[1]} total=${BASH_REMATCH[2]} rate=${BASH_REMATCH[3]} members=${BASH_REMATCH[5]} j=${BASH_REMATCH[8]}
      local fill=$(( 30 * t / total )) bar eta
      bar=$(printf '%*s' "$fill" '' | tr ' ' '#')$(printf '%*s' $(( 30 - fill )) '' | tr ' ' '.')
      eta=$(awk -v t="$t" -v n="$total" -v r="$rate" 'BEGIN { s = r > 0 ? (n - t) / r : 0; printf "%dm%02ds", s / 60, s % 60 }')
      printf '\r[%s] %d/%d  %s it/s  eta %s%s%s   ' "$bar" "$t" "$total" "$rate" "$eta" "${members:+  $members members}" "${j:+  J = $j}"
      drawn=1
    else
      [ "$drawn" = 0 ] || echo
      drawn=0
      echo "$line"
    fi
  done
  [ "$drawn" = 0 ] || echo
}
tail -n +1 -F "$out/logs/env-server.log" 2>/dev/null > >(grep --line-buffered '^env-server:' | progress) &
tail_pid=$!
restarts=0
while :; do
  running=0
  for ((k = 0; k <= np; k++)); do
    p="${pids[k]}"
    [ -n "$p" ] || continue
    if kill -0 "$p" 2>/dev/null; then running=1; continue; fi
    code=0
    wait "$p" || code=$?
    if [ "$code" = 0 ]; then pids[k]=""; continue; fi
    how="exited with status $code"
    [ "$code" -gt 128 ] && how="was killed by signal $((code - 128))"
    echo "local.sh: $(name_of "$k") (pid $p) $how; its log: $(log_of "$k")" >&2
    if [ -n "$evict_after" ] && [ "$k" -gt 0 ]; then
      echo "local.sh: not restarting it: the env-server removes it after ${evict_after} s (--evict-after) and the others go on" >&2
      pids[k]=""
      continue
    fi
    if [ "$restart_failed" = 1 ] && [ "$restarts" -lt 20 ]; then
      restarts=$((restarts + 1))
      echo "local.sh: restarting $(name_of "$k") from its checkpoint (restart $restarts of at most 20)" >&2
      start_process "$k"
      running=1
      continue
    fi
    echo "local.sh: stopping the run" >&2
    stop_children
    grep -h "ERROR" "$out"/logs/*.log 2>/dev/null | head -20 >&2 || true
    resume_hint
    exit 1
  done
  # The env-server ends last (after every agent confirmed the end).
  [ "$running" = 1 ] || break
  sleep 0.2
done
kill "$tail_pid" 2>/dev/null || true
[ -z "$model_pid" ] || kill "$model_pid" 2>/dev/null || true
# With telemetry off metrics.csv still has the Monte Carlo J of the env-server's episodes.
[ ! -s "$out/metrics.csv" ] || "$bin/dscp" plot "$out"
python3 - "$out/summary.json" "$n" <<'EOF'
import json, sys
s = json.load(open(sys.argv[1]))
n = int(sys.argv[2])
end = s['final_j']
start = s['initial_j'] if s['initial_j'] is not None else "not evaluated"
if end is None and s.get('final_j_mc') is not None:
    why = "served model" if s.get('monitor_every', 1) else "telemetry off"
    end = f"{s['final_j_mc']:.4f} +- {s['final_j_mc_se'] or 0:.4f} (Monte Carlo, {why})"
elif end is None:
    end = "not evaluated"
members = s.get('final_members')
members = f"; {members} members at the end" if members is not None and members != n else ""
print(f"local.sh: {s['scenario']}: {s['iterations']} iterations, {s['wall_time_s']:.1f} s, "
      f"{s['iterations_per_s']:.1f} it/s; J: {start} -> {end}{members}; "
      f"rejected inputs: {s['dropped']}; results in {s['run_dir']}")
EOF
# A SUMO run's policy judged on the whole demand at every monitor point, theta = 0 the first
# (docs/TRAFFIC.md): policy_eval.csv and its plots; without telemetry only the final theta.
if [ "${sumo:-0}" = 1 ] && [ -d "$out/policy_eval" ]; then
  "$bin/dscp" policy-eval "$out"
  python3 - "$out/policy_eval.csv" <<'EOF2'
import csv, sys
rows = list(csv.DictReader(open(sys.argv[1])))
a, b = rows[0], rows[-1]
print(f"local.sh: delay on the whole demand (SUMO seeds 901,902): {float(a['delay']):.2f} s at iteration {a['iteration']} -> "
      f"{float(b['delay']):.2f} s at iteration {b['iteration']}; trips {float(a['trips']):.0f} -> {float(b['trips']):.0f} "
      f"(policy_eval.csv; the classical controllers: tools/sumo_model.py report)")
EOF2
elif [ "${sumo:-0}" = 1 ] && [ -s "$out/final_theta.json" ]; then
  python3 tools/sumo_model.py judge "$scenario" "$out/final_theta.json" --json "$out/judged.json"
fi
