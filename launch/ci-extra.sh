#!/usr/bin/env bash
# Checks that .ci/run ran until its 30 minutes grew short (2026-12-23): groups of agents and
# whole agent hosts killed and restarted by --restart-failed, and agents lost for good or
# leaving during a launch (launch/churn.sh), each bit-identical to the in-process replay.
# Run from the repository root after a release build: launch/ci-extra.sh
set -euo pipefail
cd "$(dirname "$0")/.."
out=$(mktemp -d)
launch/kill-resume.sh --mode groups --trials 2 --seed 2 --out "$out/kill-groups" --port 7486
# A whole agent host (its agents at once) killed and restarted by --restart-failed.
launch/kill-resume.sh --mode groups --hosts 3 --trials 1 --seed 4 --out "$out/kill-hosts" --port 7497
launch/churn.sh --trials 1 --kills 2 --leaves 1 --iterations 300 --out "$out/churn-kills" --port 7494
echo "ci-extra: ok"
