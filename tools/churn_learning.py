#!/usr/bin/env python3
"""Learning under churn (docs/MEMBERSHIP.md): ring-100 with the localized push-sum and the
variance-reduced DSCP (reward profiles, eta 0.08), undisturbed against 10% of the agents
replaced over the run (agent 10k+3 leaves, a new id 100+k joins between its two former
neighbours, k = 0..9), per seed: the exact J at the end (over the final members), and the
estimation error over the used pairs just before and right after each replacement with the
iterations it needs to come back within 1.5x (metrics every iteration around the changes).

    python3 tools/churn_learning.py [--iterations 2000] [--seeds 1,2,3] [--dscp target/release/dscp]
"""
import argparse, csv, json, os, subprocess, tempfile

ap = argparse.ArgumentParser()
ap.add_argument("--iterations", type=int, default=2000)
ap.add_argument("--seeds", default="1,2,3")
ap.add_argument("--dscp", default="target/release/dscp")
a = ap.parse_args()

base = json.load(open("scenarios/ring-100.json"))
base["estimates"] = {"kind": "local_push_sum"}
base["q_baseline"] = {"kind": "reward_profiles", "rate": 0.003}
base["step_size"] = {"kind": "constant", "value": 0.08}
base["iterations"] = a.iterations
step = a.iterations // 11
changes = [{"at": step * (k + 1), "leave": [10 * k + 3],
            "join": [{"id": 100 + k, "edges": [[100 + k, 10 * k + 2], [100 + k, 10 * k + 4]]}]}
           for k in range(10)]

def run(spec, tag, every):
    d = tempfile.mkdtemp(prefix=f"churn-{tag}-")
    p = os.path.join(d, "scenario.json")
    json.dump(spec, open(p, "w"))
    subprocess.run([a.dscp, "run", p, "--eval-every", str(every), "--out", os.path.join(d, "run")],
                   check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    rows = list(csv.DictReader(open(os.path.join(d, "run", "metrics.csv"))))
    return {int(r["iteration"]): r for r in rows}

print(f"ring-100, localized push-sum, DSCP-VR (reward profiles 0.003, eta 0.08), {a.iterations} iterations, "
      f"10 replacements at {', '.join(str(c['at']) for c in changes)}")
print("| seed | J undisturbed | J with churn | difference | error before -> right after (median) | iterations back within 1.5x (median, max) |")
print("|---|---|---|---|---|---|")
for seed in [int(s) for s in a.seeds.split(",")]:
    still = dict(base, seed=seed)
    churn = dict(still, membership=changes)
    r0 = run(still, "still", a.iterations)
    r1 = run(churn, "churn", 1)
    j0, j1 = float(r0[a.iterations]["J"]), float(r1[a.iterations]["J"])
    ups, backs = [], []
    for c in changes:
        t = c["at"]
        before = float(r1[t - 1]["estimation_error_used"])
        after = float(r1[t]["estimation_error_used"])
        back = next((u - t for u in range(t, a.iterations + 1)
                     if float(r1[u]["estimation_error_used"]) <= 1.5 * before), None)
        ups.append((before, after))
        backs.append(back if back is not None else float("inf"))
    ups.sort(key=lambda x: x[1] / x[0])
    med = ups[len(ups) // 2]
    backs.sort()
    print(f"| {seed} | {j0:.4f} | {j1:.4f} | {j1 - j0:+.4f} | {med[0]:.2e} -> {med[1]:.2e} | {backs[len(backs) // 2]}, {backs[-1]} |")
