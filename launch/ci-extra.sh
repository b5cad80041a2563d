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
# Agents lost for good (--evict-after) and leaving on purpose: two random agents SIGKILLed
# during a launch and never restarted, a third sent SIGTERM; the run completes without them
# and matches the in-process replay of the membership.jsonl it recorded (the final theta of
# survivors and leaver, every metrics row).
launch/churn.sh --trials 1 --kills 2 --leaves 1 --iterations 300 --out "$out/churn-kills" --port 7494
./target/release/dscp run scenarios/ring-100.json --estimates local_push_sum --iterations 10 --eval-every 10 --out "$out/ring100-inprocess" > /dev/null 2>&1
# The same 100 agents in 4 agent hosts (agent --ids, placed by dscp hosts), bit-identical too.
launch/local.sh --scenario scenarios/ring-100.json --estimates local_push_sum --hosts 4 --iterations 10 --monitor-every 0 --run ci-hosts --out "$out/hosts" --port 7495
python3 -c 'import json,sys; a,b=(json.load(open(p))["theta"] for p in sys.argv[1:]); sys.exit(a!=b)' \
  "$out/hosts/final_theta.json" "$out/ring100-inprocess/final_theta.json" || { echo "ci: 100 agents in 4 hosts differ from in-process" >&2; exit 1; }
test -s "$out/hosts/logs/host-h0.log" || { echo "ci: the hosts launch lacks logs/host-h0.log" >&2; exit 1; }
# The agent-hosts benchmark, small (the full one: launch/bench.sh --hosts, figures in the
# docs/SCALING.md, "Thousands of agents"): its runs bit-identical, its table and summary printed.
launch/bench.sh --hosts --ns 100 --hs 2 --iterations 20 --repeats 2 | tee "$out/bench-hosts.txt"
grep -Eq "^ring-100-h2 +2 runs: it/s median" "$out/bench-hosts.txt" || { echo "ci: launch/bench.sh --hosts printed no summary of its repeats" >&2; exit 1; }
echo "ci-extra: ok"
