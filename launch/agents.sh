#!/usr/bin/env bash
# Starts some of a run's agent processes on this machine, connected to an env-server (or any
# Zenoh router) elsewhere: the multi-machine form of launch/local.sh.
#
#   On the env-server's machine:
#     target/release/env-server --scenario scenarios/paper-path-planning.json --run paper \
#         --listen tcp/0.0.0.0:7447 --out results/paper
#   On each agent machine:
#     launch/agents.sh --connect tcp/ENV_HOST:7447 --ids 0-4 [--scenario FILE] [--run NAME] [overrides]
#                      [--acl DIR: each agent uses DIR/agent-<i>.json5 from dscp-acl]
#                      [--tls DIR: the same from dscp-acl --tls: mutual TLS, needs a tls/ --connect]
#   or, in agent hosts (many agents per process, one Zenoh session each):
#     launch/agents.sh --connect tcp/ENV_HOST:7447 --hosts K [--part h0,h250] [...]
#   places all the agents on K hosts as `dscp hosts SCENARIO --hosts K` does (the placement of
#   launch/local.sh --hosts K) and starts the parts named by --part (default: all K) on this
#   machine, each one `agent --ids IDS --host-name H` (with --acl/--tls: DIR/host-<H>.json5,
#   from dscp-acl --hosts K); run it on each machine with the parts that machine holds.
#
# A crashed agent can be restarted by running this again for its id: it resumes from
# results/<run>/state/agent-<i>.json (a host: results/<run>/state/host-<H>.msgpack).
# Every process must get the same scenario file and overrides (the env-server checks the hash).
# Logs go to results/<run>/logs/agent-<i>.log; the script waits for its agents and fails if any does.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
cd "$root"
connect=""; ids=""; hosts=0; parts=""; scenario="scenarios/paper-path-planning.json"; run="paper"; acl=""; tls=0; extra=()
while [ $# -gt 0 ]; do
  case "$1" in
    --connect) connect="$2"; shift 2 ;;
    --ids) ids="$2"; shift 2 ;;
    --hosts) hosts="$2"; shift 2 ;;
    --part) parts="$2"; shift 2 ;;
    --scenario) scenario="$2"; shift 2 ;;
    --run) run="$2"; shift 2 ;;
    --acl) acl="$2"; shift 2 ;;
    --tls) acl="$2"; tls=1; shift 2 ;;
    --iterations|--seed|--kappa-p|--kappa-r|--step-size|--estimates|--q-baseline|--gradient-estimator|--optimizer|--features|--critic|--config|--prefix) extra+=("$1" "$2"); shift 2 ;;
    -h|--help) sed -n '2,25p' "$0"; exit 0 ;;
    *) echo "agents.sh: unknown argument $1" >&2; exit 2 ;;
  esac
done
[ -n "$connect" ] && { [ -n "$ids" ] || [ "$hosts" != 0 ]; } || { echo "agents.sh: --connect and --ids (or --hosts) are required (see --help)" >&2; exit 2; }
[ -z "$ids" ] || [ "$hosts" = 0 ] || { echo "agents.sh: give --ids or --hosts, not both" >&2; exit 2; }
[ -z "$parts" ] || [ "$hosts" != 0 ] || { echo "agents.sh: --part names parts of --hosts K" >&2; exit 2; }
if [ "$tls" = 1 ]; then
  case "$connect" in tls/*) ;; *) echo "agents.sh: --tls needs a tls/ endpoint, --connect is $connect" >&2; exit 2 ;; esac
  [ -f "$acl/tls/ca.pem" ] || { echo "agents.sh: --tls $acl has no tls/ca.pem (write it with dscp-acl --tls)" >&2; exit 2; }
fi
bin="${CARGO_TARGET_DIR:-$root/target}/release"
[ -x "$bin/agent" ] || cargo build --release -p agent
export ZENOH_RUNTIME="${ZENOH_RUNTIME:-(rx:(worker_threads:1),app:(worker_threads:1))}"
mkdir -p "results/$run/logs"
pids=()
# SIGKILL, not SIGTERM: an agent takes SIGTERM as a request to leave the run for good (its
# checkpoint, written atomically, survives a kill; background jobs ignore SIGINT).
trap 'for p in "${pids[@]}"; do kill -KILL "$p" 2>/dev/null || true; done' INT TERM EXIT
if [ "$hosts" != 0 ]; then
  [ -x "$bin/dscp" ] || cargo build --release -p dscp
  mapfile -t placed < <("$bin/dscp" hosts "$scenario" --hosts "$hosts")
  [ "${#placed[@]}" = "$hosts" ] || { echo "agents.sh: cannot place the agents of $scenario on $hosts hosts" >&2; exit 2; }
  names=" "
  for p in "${placed[@]}"; do names+="${p%% *} "; done
  for h in ${parts//,/ }; do
    [[ "$names" == *" $h "* ]] || { echo "agents.sh: --part $h: the parts of $hosts hosts are${names% }" >&2; exit 2; }
  done
  started=()
  for p in "${placed[@]}"; do
    read -r h host_ids <<< "$p"
    [ -z "$parts" ] || [[ ",$parts," == *",$h,"* ]] || continue
    own=()
    [ -n "$acl" ] && own=(--config "$acl/host-$h.json5")
    "$bin/agent" --ids "$host_ids" --host-name "$h" --scenario "$scenario" --run "$run" --connect "$connect" "${extra[@]}" "${own[@]}" \
      >> "results/$run/logs/host-$h.log" 2>&1 &
    pids+=("$!")
    started+=("$h ($host_ids)")
  done
  echo "agents.sh: agent hosts ${started[*]} of run $run connected to $connect"
else
first="${ids%-*}"; last="${ids#*-}"
for ((i = first; i <= last; i++)); do
  own=()
  [ -n "$acl" ] && own=(--config "$acl/agent-$i.json5")
  "$bin/agent" --id "$i" --scenario "$scenario" --run "$run" --connect "$connect" "${extra[@]}" "${own[@]}" \
    >> "results/$run/logs/agent-$i.log" 2>&1 &
  pids+=("$!")
done
echo "agents.sh: agents $first..$last of run $run connected to $connect"
fi
status=0
for p in "${pids[@]}"; do wait "$p" || status=1; done
trap - EXIT
[ "$status" -eq 0 ] || { echo "agents.sh: an agent failed; see results/$run/logs" >&2; grep -h ERROR "results/$run"/logs/*.log | head >&2; }
exit "$status"
