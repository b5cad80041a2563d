#!/usr/bin/env bash
# Faults in combination: a nemesis and a checker (tools/nemesis.py has the whole description).
#
#   launch/nemesis.sh [--trials K (20)] [--seed S (1)] [--first T] [--iterations I (300)]
#                     [--out DIR (results/nemesis)] [--hosts] [--keep]
#
# Each trial deploys the paper scenario on localhost under a random schedule of kills and
# restarts (agents and the env-server), pauses (SIGSTOP/SIGCONT), an eviction, a live join,
# a graceful leave, a move (--move-at) and lost, copied and delayed messages; the checker compares the run with
# `dscp run --membership` of its recorded log, bit for bit. One line per trial, a summary;
# exits non-zero if a trial fails, printing the command that runs it again.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
cd "$root"
case "${1:-}" in -h|--help) sed -n '2,11p' "$0"; exit 0 ;; esac
bin="${CARGO_TARGET_DIR:-$root/target}/release"
[ -x "$bin/env-server" ] && [ -x "$bin/agent" ] && [ -x "$bin/dscp" ] || cargo build --release -p agent -p env-server -p dscp
exec python3 tools/nemesis.py "$@"
