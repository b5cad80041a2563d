#!/usr/bin/env bash
# A multi-host deployment on one Linux machine: separate network hosts made of network
# namespaces, joined by veth pairs on a bridge (10.231.<net>.0/24). The env-server (holding the
# router) runs on host 0; the agents are spread over hosts 1..K. Only the endpoints differ
# from a localhost run: --listen tcp/<host0>:7447 on the env-server, --connect on the agents.
#
#   sudo launch/netns.sh [--hosts K] [--agent-hosts] [--out DIR] [--net N] [--monitor-every K]
#                        [--tls DIR] [-- flags for every process: --scenario F --run R ...]
#
# With --agent-hosts each of hosts 1..K runs one agent host process (`agent --ids`, the
# regions of `dscp hosts SCENARIO --hosts K`) instead of a process per agent (with --tls,
# each with its own identity: `dscp-acl --hosts K`).
#
# With --tls DIR the links are TLS with mutual authentication (tls/<host0>:7447) plus
# user/password and ACL: the configs of `dscp-acl --tls` in DIR, written there first (for
# host 0's address) if DIR has none.
#
# Needs root (ip netns, ip link). Cleans up its namespaces and links on exit. Prints the
# results folder; exits non-zero if any process fails.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
cd "$root"
hosts=2
out=""
net=$(( ($$ % 200) + 20 ))
extra=()
monitor_every=100
tls=""
agent_hosts=0
while [ $# -gt 0 ]; do
  case "$1" in
    --hosts) hosts="$2"; shift 2 ;;
    --out) out="$2"; shift 2 ;;
    --net) net="$2"; shift 2 ;;
    --monitor-every) monitor_every="$2"; shift 2 ;;
    --tls) tls="$2"; shift 2 ;;
    --agent-hosts) agent_hosts=1; shift ;;
    --) shift; extra=("$@"); break ;;
    -h|--help) sed -n '2,19p' "$0"; exit 0 ;;
    *) echo "netns.sh: unknown argument $1 (see --help)" >&2; exit 2 ;;
  esac
done
[ "$(id -u)" = 0 ] || { echo "netns.sh: needs root (network namespaces)" >&2; exit 77; }
command -v ip >/dev/null || { echo "netns.sh: needs iproute2 (ip)" >&2; exit 77; }
bin="${CARGO_TARGET_DIR:-$root/target}/release"
[ -x "$bin/env-server" ] && [ -x "$bin/agent" ] && [ -x "$bin/dscp" ] && [ -x "$bin/dscp-acl" ] \
  || cargo build --release -p agent -p env-server -p dscp -p dscp-net
scenario=scenarios/paper-path-planning.json
acl_args=() # what dscp-acl needs of the processes' flags: the scenario, the run, the graph
for ((k = 0; k < ${#extra[@]}; k++)); do
  [ "${extra[$k]}" = --scenario ] && scenario="${extra[$((k + 1))]}"
  case "${extra[$k]}" in
    --scenario|--run|--prefix|--iterations|--seed|--kappa-p|--kappa-r|--step-size|--estimates|--q-baseline|--gradient-estimator|--optimizer|--features)
      acl_args+=("${extra[$k]}" "${extra[$((k + 1))]}") ;;
  esac
done
n=$("$bin/dscp" agents "$scenario")
tag="d$$"
out="${out:-results/netns-$tag}"
mkdir -p "$out/logs"
export ZENOH_RUNTIME="${ZENOH_RUNTIME:-(rx:(worker_threads:1),app:(worker_threads:1))}"
export RUST_LOG="${RUST_LOG:-info}"

br="br$tag"
cleanup() {
  for p in $(jobs -p); do kill -KILL "$p" 2>/dev/null || true; done  # SIGTERM would be a leave
  wait 2>/dev/null || true
  for ((h = 0; h <= hosts; h++)); do ip netns del "$tag-h$h" 2>/dev/null || true; done
  ip link del "$br" 2>/dev/null || true
}
trap cleanup EXIT
ip link add "$br" type bridge
ip link set "$br" up
for ((h = 0; h <= hosts; h++)); do
  ns="$tag-h$h"
  ip netns add "$ns"
  ip link add "v$tag$h" type veth peer name "p$tag$h"
  ip link set "v$tag$h" master "$br" up
  ip link set "p$tag$h" netns "$ns"
  ip -n "$ns" link set lo up
  ip -n "$ns" link set "p$tag$h" name eth0
  ip -n "$ns" addr add "10.231.$net.$((h + 1))/24" dev eth0
  ip -n "$ns" link set eth0 up
done
server="10.231.$net.1"
endpoint="tcp/$server:7447"
env_config=()
if [ -n "$tls" ]; then
  endpoint="tls/$server:7447"
  [ -f "$tls/env-server.json5" ] \
    || "$bin/dscp-acl" "${acl_args[@]}" --tls --hosts "$(( agent_hosts * hosts ))" \
         --listen "$endpoint" --connect "$endpoint" --out "$tls"
  [ -f "$tls/tls/ca.pem" ] || { echo "netns.sh: --tls $tls has no tls/ca.pem (write it with dscp-acl --tls)" >&2; exit 2; }
  env_config=(--config "$tls/env-server.json5")
fi
echo "netns.sh: $((hosts + 1)) hosts on 10.231.$net.0/24: env-server on $server (host 0), $n agents on hosts 1..$hosts"

ip netns exec "$tag-h0" "$bin/env-server" "${extra[@]}" --listen "$endpoint" --out "$out" \
  --monitor-every "$monitor_every" "${env_config[@]}" \
  > "$out/logs/env-server.log" 2>&1 &
env_pid=$!
agent_pids=()
if [ "$agent_hosts" = 1 ]; then
  mapfile -t parts < <("$bin/dscp" hosts "$scenario" --hosts "$hosts")
  [ "${#parts[@]}" = "$hosts" ] || { echo "netns.sh: cannot place $n agents on $hosts hosts" >&2; exit 2; }
  n=0 # (no process per agent below)
  for ((h = 1; h <= hosts; h++)); do
    read -r name ids <<< "${parts[h - 1]}"
    own=()
    [ -z "$tls" ] || own=(--config "$tls/host-$name.json5")
    [ -z "$tls" ] || [ -f "${own[1]}" ] || { echo "netns.sh: --tls $tls has no host-$name.json5 (write it with dscp-acl --hosts $hosts)" >&2; exit 2; }
    ip netns exec "$tag-h$h" "$bin/agent" --ids "$ids" --host-name "$name" "${extra[@]}" --connect "$endpoint" \
      --state "$out/state" "${own[@]}" > "$out/logs/host-$name.log" 2>&1 &
    agent_pids+=("$!")
  done
fi
for ((i = 0; i < n; i++)); do
  h=$(( i % hosts + 1 ))
  own=()
  [ -z "$tls" ] || own=(--config "$tls/agent-$i.json5")
  ip netns exec "$tag-h$h" "$bin/agent" --id "$i" "${extra[@]}" --connect "$endpoint" \
    --state "$out/state/agent-$i.json" "${own[@]}" > "$out/logs/agent-$i.log" 2>&1 &
  agent_pids+=("$!")
done
status=0
wait "$env_pid" || status=$?
for p in "${agent_pids[@]}"; do wait "$p" || status=1; done
if [ "$status" -ne 0 ]; then
  echo "netns.sh: the run failed; errors:" >&2
  grep -h ERROR "$out"/logs/*.log | head -20 >&2 || true
  exit 1
fi
grep -h "^env-server: .* iterations in" "$out/logs/env-server.log" || true
echo "netns.sh: results in $out"
