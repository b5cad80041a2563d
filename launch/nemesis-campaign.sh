#!/usr/bin/env bash
# A nemesis campaign on one build: rounds of launch/nemesis.sh's four mixes, interleaved, and
# the sum of their figures (the README's campaign line comes from this script).
#
#   launch/nemesis-campaign.sh [--rounds R (7)] [--seed S (90)] [--out DIR (results/nemesis-campaign)]
#
# A round runs 10 trials of `--hosts --tls --partitions` (seed S), 9 of `--hosts` (S+1), 5 of
# `--served --partitions` (S+2) and 5 of `--served --hosts` (S+3): 29 trials; round r takes
# trials 10r.. (9r.., 5r..) of each seed, so R rounds are the first trials of four campaigns.
# Without root the mixes run without --partitions. The binaries, tools/ and the scenario are
# copied into DIR/bin first and the trials run those, so editing or rebuilding the workspace
# meanwhile changes nothing (a failing trial's command is then run from DIR/bin). Each trial's
# line goes to DIR/log.txt; a failing trial's line names the command that runs it again.
# Exits non-zero if a trial failed.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
cd "$root"
rounds=7 seed=90 out="$root/results/nemesis-campaign"
while [ $# -gt 0 ]; do
  case "$1" in
    --rounds) rounds="$2"; shift 2 ;;
    --seed) seed="$2"; shift 2 ;;
    --out) out="$2"; shift 2 ;;
    -h|--help) sed -n '2,13p' "$0"; exit 0 ;;
    *) echo "nemesis-campaign: unknown argument $1 (see --help)" >&2; exit 2 ;;
  esac
done
target="${CARGO_TARGET_DIR:-$root/target}"
[ -x "$target/release/env-server" ] && [ -x "$target/release/agent" ] && [ -x "$target/release/dscp" ] \
  && [ -x "$target/release/dscp-acl" ] || cargo build --release -p agent -p env-server -p dscp -p dscp-net
# The build under test, frozen: the binaries, the tools (the checker, the served model) and
# the scenario, so that editing or rebuilding the workspace meanwhile changes nothing.
rm -rf "$out/bin"
mkdir -p "$out/bin/release" "$out/bin/tools" "$out/bin/scenarios"
for b in agent env-server dscp dscp-acl; do cp "$target/release/$b" "$out/bin/release/$b"; done
cp tools/*.py "$out/bin/tools/"
cp scenarios/paper-path-planning.json "$out/bin/scenarios/"
part=""; [ "$(id -u)" = 0 ] && part=" --partitions"
mixes=("10:--hosts --tls$part" "9:--hosts" "5:--served$part" "5:--served --hosts")
: > "$out/log.txt"
status=0
started=$(date +%s)
for ((r = 0; r < rounds; r++)); do
  for i in "${!mixes[@]}"; do
    n="${mixes[$i]%%:*}" flags="${mixes[$i]#*:}"
    # shellcheck disable=SC2086 # the flags are words
    python3 "$out/bin/tools/nemesis.py" --seed $((seed + i)) --first $((r * n)) --trials "$n" $flags \
      --target "$out/bin" --out "$out/mix-$i" 2>&1 | tee -a "$out/log.txt" || status=1
  done
done
python3 - "$out/log.txt" $(( $(date +%s) - started )) <<'EOF'
import re, sys
lines = open(sys.argv[1]).read().splitlines()
trials = [l for l in lines if l.startswith("trial ")]
failed = [l.split(":")[0] for l in trials if "FAILED" in l]
total = {}
for l in lines:
    if l.startswith("nemesis: "):
        for n, key in re.findall(r"(\d+) (\w+)", l.split("faults: ", 1)[1].split(" (")[0]):
            total[key] = total.get(key, 0) + int(n)
faults = sum(v for k, v in total.items() if k not in ("restarts", "env_restarts", "leaver_faults", "also_evicted"))
print(f"campaign: {len(trials)} trials in {sys.argv[2]} s, {len(failed)} failed {failed}; faults: "
      + ", ".join(f"{v} {k}" for k, v in total.items()) + f" ({faults} in all)")
EOF
exit $status
