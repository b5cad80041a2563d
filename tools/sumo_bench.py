#!/usr/bin/env python3
"""The performance figure of a SUMO scenario (docs/TRAFFIC.md, "Performance"; issue 32 item
6): `python3 tools/sumo_model.py bench SCENARIO --iterations K` runs SUMO alone under the
network's fixed-time programme, then K training iterations deployed (launch/local.sh) and in
one process (`dscp run`), and reads the model's own counters (its `sumo_model: stats` lines)."""

import json
import os
import time

from sumo_model import scenario_params, start, sumo_modules


def sumo_alone(scenario_path, seed):
    """Simulated seconds per wall second of SUMO alone (libsumo, no queries) under the
    network's fixed-time programme over the whole demand."""
    ls, _ = sumo_modules()
    _, _, where = scenario_params(scenario_path)
    start(ls, where, seed, ["--end", str(where["end"])])
    try:
        t0 = time.monotonic()
        ls.simulation.step(float(where["end"]))
        wall = time.monotonic() - t0
    finally:
        ls.close()
    return (where["end"] - where["begin"]) / wall, wall


def last_stats(log):
    try:
        lines = [l for l in open(log) if l.startswith("sumo_model: stats ")]
    except OSError as e:
        raise SystemExit(f"bench: cannot read {log}: {e}")
    if not lines:
        raise SystemExit(f"bench: {log} has no stats line of the model (did the run start?)")
    return json.loads(lines[-1].split("stats ", 1)[1])


def bench(args):
    """Issue 32's performance figure: simulated seconds per wall second of a training run, in
    the deployment (launch/local.sh: env-server, one process per signal, the model) and in one
    process (`dscp run`), against SUMO alone under fixed-time, measured in this invocation.
    The model's own counters give the run's rate (from its first reset to its last report) and
    where its wall time went: SUMO's steps (with the model's lane queries), loading rho's
    states, and the rest (DSCP, Zenoh, the agents)."""
    import subprocess

    repo = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    os.makedirs(args.out, exist_ok=True)
    alone, wall = sumo_alone(args.scenario, args.seed)
    print(f"bench: SUMO alone under fixed-time: {alone:.0f} simulated s per wall s ({wall:.2f} s for the demand)", flush=True)
    rows = {"sumo_alone": {"simulated_per_wall": alone, "wall_s": wall}}
    runs = {
        "deployed": (["bash", os.path.join(repo, "launch/local.sh"), "--scenario", args.scenario, "--iterations", str(args.iterations),
                      "--out", os.path.join(args.out, "deployed"), "--port", str(args.port)], os.path.join(args.out, "deployed", "logs", "model.log")),
        "in_process": ([os.path.join(repo, "target/release/dscp"), "run", args.scenario, "--iterations", str(args.iterations), "--policy-eval", "none",
                        "--out", os.path.join(args.out, "in_process"), "--model-listen", f"tcp/127.0.0.1:{args.port + 1}"], os.path.join(args.out, "in_process", "model.log")),
    }
    for name, (cmd, log) in runs.items():
        t0 = time.monotonic()
        done = subprocess.run(cmd, cwd=repo, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        if done.returncode != 0:
            raise SystemExit(f"bench: {name} failed ({' '.join(cmd)}):\n{done.stdout[-2000:]}")
        st = last_stats(log)
        rate = st["simulated_s"] / st["wall_s"]
        rest = st["wall_s"] - st["step_wall_s"] - st["load_wall_s"]
        rows[name] = dict(st, simulated_per_wall=rate, ratio=alone / rate, command_wall_s=time.monotonic() - t0)
        print(f"bench: {name}: {args.iterations} iterations, {st['steps']} steps of {st['simulated_s'] / max(st['steps'], 1):.0f} s; "
              f"{rate:.0f} simulated s per wall s: {alone / rate:.2f}x slower than SUMO alone; of its {st['wall_s']:.1f} s: "
              f"SUMO steps with the model's queries {st['step_wall_s']:.1f} s, loading states {st['load_wall_s']:.1f} s ({st['resets']}), the rest {rest:.1f} s", flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)
