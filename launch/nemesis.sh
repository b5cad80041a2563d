#!/usr/bin/env bash
# Faults in combination: a nemesis and a checker (tools/nemesis.py has the whole description).
#
#   launch/nemesis.sh [--trials K (20)] [--seed S (1)] [--first T] [--iterations I (300)]
#                     [--out DIR (results/nemesis)] [--hosts] [--tls | --served]
#                     [--partitions] [--keep]
#
# Each trial deploys the paper scenario on localhost under a random schedule of kills and
# restarts (agents, the env-server, the leaver, the joiner), pauses (SIGSTOP/SIGCONT), an
# eviction, a live join, a graceful leave, a move (--move-at) and lost, copied and delayed
# messages; --tls runs it over mutual TLS with ACL, --served with a served model that is killed
# and restarted, --partitions (root) on network namespaces with one host cut off for a while.
# The checker compares the run with `dscp run --membership` of its recorded log, bit for bit.
# One line per trial, a summary; exits non-zero if a trial fails, printing the command that
# runs it again.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
cd "$root"
case "${1:-}" in -h|--help) sed -n '2,15p' "$0"; exit 0 ;; esac
bin="${CARGO_TARGET_DIR:-$root/target}/release"
[ -x "$bin/env-server" ] && [ -x "$bin/agent" ] && [ -x "$bin/dscp" ] && [ -x "$bin/dscp-acl" ] \
  || cargo build --release -p agent -p env-server -p dscp -p dscp-net
exec python3 tools/nemesis.py "$@"
