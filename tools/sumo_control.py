#!/usr/bin/env python3
"""The controllers of a SUMO scenario and what they are measured by (docs/TRAFFIC.md): the
classical ones (the network's own fixed-time programme, max-pressure, greedy, each of the
last two with ties to the current or to the first phase), a DSCP run's
policy, all driven through the whole demand and judged by SUMO's tripinfo; the report table
and the linear-policy form of the classical rules. Called through `tools/sumo_model.py
control | judge | report | linear`; the network as a problem, the served model and the pool
are in sumo_model.py."""

import json
import os
import shutil
import sys
import tempfile
import xml.etree.ElementTree as ET

from sumo_model import Control, scenario_params, signals_of, start, sumo_modules


def best_phase(values, current, first):
    """The phase of largest value. A tie goes to the current phase (no needless yellow), or
    with `first` to the first green phase of the programme, as RESCO's max-pressure and
    greedy break it (their first maximum; `numpy.argmax` too, so a linear policy's most
    likely phase). Zero values are common in light traffic: the rule is worth several % of
    the delay (docs/TRAFFIC.md)."""
    if first:
        return max(range(len(values)), key=lambda k: values[k])
    return max(range(len(values)), key=lambda k: (values[k], k == current))


def max_pressure(ctl, i, first=False):
    """The green phase of largest pressure: sum over its movements of queue(in) - queue(out)."""
    s, h = ctl.sig[i], ctl.ls.lane.getLastStepHaltingNumber
    return best_phase([sum(h(a) - h(b) for a, b in m) for m in s.moves], ctl.phase[i], first)


def greedy(ctl, i, first=False):
    """The green phase whose incoming lanes hold the most halting vehicles."""
    s, h = ctl.sig[i], ctl.ls.lane.getLastStepHaltingNumber
    return best_phase([sum(h(l) for l in dict.fromkeys(a for a, _ in m)) for m in s.moves], ctl.phase[i], first)


# The classical rules by name: `-first` breaks ties to the first green phase (RESCO's rule).
RULES = {
    "max-pressure": max_pressure,
    "greedy": greedy,
    "max-pressure-first": lambda ctl, i: max_pressure(ctl, i, first=True),
    "greedy-first": lambda ctl, i: greedy(ctl, i, first=True),
}
CLASSICAL = ("fixed", *RULES)


class Policy:
    """pi_i(. | phi) of a DSCP run (docs/FEATURES.md): z = phi^T (w theta_i + (1 - w) mean of the
    kappa_p-ball's other theta_m), softmax over the valid actions."""

    def __init__(self, sc, theta_file, greedy_policy, seed):
        import numpy as np

        self.np = np
        theta = np.array(json.load(open(theta_file))["theta"], dtype=float)
        n, na = sc["graph"]["n"], sc["environment"]["n_actions"]
        f = sc["environment"]["n_features"]
        d = dim(sc)
        if theta.shape != (n, d):
            raise SystemExit(f"{theta_file}: theta is {theta.shape}, the scenario needs {(n, d)}")
        adj = [[] for _ in range(n)]
        for a, b in sc["graph"]["edges"]:
            adj[a].append(b)
            adj[b].append(a)
        w, kp = sc["policy_self_weight"], sc["kappa_p"]
        self.mixed = []
        for j in range(n):
            seen, frontier = {j}, [j]
            for _ in range(kp):
                frontier = [m for v in frontier for m in adj[v] if m not in seen]
                seen.update(frontier)
            others = sorted(seen - {j})
            m = theta[j] if not others else w * theta[j] + (1 - w) / len(others) * theta[others].sum(axis=0)
            # With action features phi is |A| blocks and m one block: z = blocks @ m.
            self.mixed.append(m if sc.get("action_features") else m.reshape(f, na))
        valid = sc["environment"].get("valid_actions") or [list(range(na))] * n
        self.valid = [np.isin(np.arange(na), v) for v in valid]
        self.greedy, self.rng = greedy_policy, np.random.default_rng(seed)

    def act(self, i, phi):
        np = self.np
        m = self.mixed[i]
        z = np.asarray(phi).reshape(-1, m.size) @ m if m.ndim == 1 else np.asarray(phi) @ m
        z = np.where(self.valid[i], z, -np.inf)
        if self.greedy:
            return int(np.argmax(z))
        pr = np.exp(z - z.max())
        return int(self.rng.choice(len(pr), p=pr / pr.sum()))


def dim(sc):
    """d, the length of theta_i: F |A|, or F / |A| with action features."""
    env = sc["environment"]
    f, na = env["n_features"], env["n_actions"]
    return f // na if sc.get("action_features") else f * na


def drive(scenario_path, controller, seed, theta=None, greedy_policy=False, out_dir=None):
    """The whole demand from its begin to its end under `controller`, SUMO seed `seed`; SUMO's
    tripinfo read back: {delay, waiting, depart_delay, trips, vehicles}."""
    ls, _ = sumo_modules()
    sc, p, where = scenario_params(scenario_path)
    folder = out_dir or tempfile.mkdtemp(prefix="dscp-sumo-control-")
    trip = os.path.join(folder, f"tripinfo-{controller}{'-most-likely' if greedy_policy else ''}-{seed}.xml")
    start(ls, where, seed, ["--end", str(where["end"]), "--tripinfo-output", trip, "--tripinfo-output.write-unfinished", "true"])
    try:
        sig = signals_of(ls)
        ctl = Control(ls, sig, p)
        rule = RULES.get(controller)
        policy = Policy(sc, theta, greedy_policy, seed) if controller == "dscp" else None
        if controller not in (*CLASSICAL, "dscp"):
            raise SystemExit(f"unknown controller {controller!r} ({', '.join(CLASSICAL)}, dscp)")
        if controller != "fixed":
            ctl.take_over(ctl.program_now())
        while ls.simulation.getTime() + p["delta"] <= where["end"]:
            if controller == "fixed":
                ls.simulation.step(ls.simulation.getTime() + p["delta"])
            elif policy is not None:
                phi = ctl.features()
                ctl.decide([policy.act(i, phi[i]) for i in range(len(sig))])
            else:
                ctl.decide([rule(ctl, i) for i in range(len(sig))])
    finally:
        ls.close()
    try:
        return tripinfo(trip, where["end"])
    finally:
        if out_dir is None:
            shutil.rmtree(folder, ignore_errors=True)


def tripinfo(path, end):
    """Mean time loss, waiting time, depart delay and their sum (total_delay) per vehicle that
    entered the network (unfinished trips with what they lost by `end`), and the trips
    completed. Vehicles still waiting to enter at `end` are in none of them."""
    rows = [t.attrib for t in ET.parse(path).getroot().iter("tripinfo")]
    if not rows:
        raise SystemExit(f"{path}: no vehicle entered the network")
    mean = lambda k: sum(float(r[k]) for r in rows) / len(rows)
    done = sum(1 for r in rows if float(r.get("arrival", -1)) >= 0 and float(r["arrival"]) <= end)
    delay, depart = mean("timeLoss"), mean("departDelay")
    return {"delay": delay, "waiting": mean("waitingTime"), "depart_delay": depart, "total_delay": delay + depart, "trips": done, "vehicles": len(rows)}


def control(args):
    seeds = [int(s) for s in args.seeds.split(",")]
    out = []
    for seed in seeds:
        m = drive(args.scenario, args.controller, seed, args.theta, args.greedy_policy, args.out_dir)
        if args.also_most_likely and args.controller == "dscp" and not args.greedy_policy:
            # The deployed controller (the most likely phase) beside the sampled policy that
            # training improves: the two can differ by 15% (docs/TRAFFIC.md).
            ml = drive(args.scenario, args.controller, seed, args.theta, True, args.out_dir)
            m.update({f"most_likely_{k}": ml[k] for k in ("delay", "waiting", "trips")})
        m.update(controller=args.controller, seed=seed)
        out.append(m)
        print(f"sumo_model: {args.controller} seed {seed}: delay {m['delay']:.2f} s, waiting {m['waiting']:.2f} s, depart delay {m['depart_delay']:.2f} s, trips {m['trips']} of {m['vehicles']}"
              + (f"; most likely phase: delay {m['most_likely_delay']:.2f} s" if "most_likely_delay" in m else ""), flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)


def judge(args):
    """A run's policy against the uniform one (theta = 0) on the whole demand: the summary line
    of launch/local.sh for a SUMO scenario."""
    sc = json.load(open(args.scenario))
    zero = os.path.join(tempfile.mkdtemp(prefix="dscp-sumo-judge-"), "zero.json")
    with open(zero, "w") as f:
        json.dump({"theta": [[0.0] * dim(sc)] * sc["graph"]["n"]}, f)
    seeds = [int(x) for x in args.seeds.split(",")]
    rows = {}
    try:
        for label, theta in (("uniform", zero), ("final", args.theta)):
            rows[label] = [drive(args.scenario, "dscp", seed, theta) for seed in seeds]
    finally:
        shutil.rmtree(os.path.dirname(zero), ignore_errors=True)
    mean = lambda label, k: sum(r[k] for r in rows[label]) / len(seeds)
    print(f"sumo_model: delay on the whole demand (SUMO seeds {args.seeds}): {mean('uniform', 'delay'):.2f} s with theta = 0 -> "
          f"{mean('final', 'delay'):.2f} s with {args.theta}; trips {mean('uniform', 'trips'):.0f} -> {mean('final', 'trips'):.0f} "
          f"(the classical controllers: tools/sumo_model.py report)", flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"seeds": seeds, **rows}, f, indent=1)


def linear(args):
    """max-pressure or greedy as the parameters of a linear softmax policy over the "phases"
    features: z_g = scale * (block value of phase g) + 1e-3 * [g is the current phase], so
    the most likely phase is the controller's own choice (ties to the current phase as it
    breaks them; without the 1e-3 for the `-first` rules, to the first phase as argmax
    does), and with a large scale the sampled one is too. What the policy class holds,
    checked exactly by the tests; a point of comparison, not a trained policy."""
    sc, p, _ = scenario_params(args.scenario)
    feats = p.get("features", "lanes")
    pressure = args.controller.startswith("max-pressure")
    tie = 0.0 if args.controller.endswith("-first") else 1e-3
    if feats == "phase-actions":
        # The block (pressure, queue, current, current x time): one theta shared by the phases.
        theta = [args.scale, 0.0, tie, 0.0] if pressure else [0.0, args.scale, tie, 0.0]
        return write_linear(args, sc, theta)
    if "phases" not in feats:
        raise SystemExit(f"{args.scenario}: its features are {feats!r}: the classical controllers are linear policies over the per-phase features only (write it with `scenario --features phases`)")
    env = sc["environment"]
    F, A = env["n_features"], env["n_actions"]
    lanes = F - 2 - 3 * A  # what the lane block takes, if any
    block = 2 + A + lanes + (0 if pressure else A)
    theta = [0.0] * (F * A)
    for g in range(A):
        theta[(block + g) * A + g] = args.scale
        theta[(1 + g) * A + g] = tie
    write_linear(args, sc, theta)


def write_linear(args, sc, theta):
    """`theta` for every signal: a final_theta.json, or the scenario starting from it."""
    n = sc["graph"]["n"]
    with open(args.out, "w") as f:
        if args.as_scenario:
            # The scenario itself, starting from this theta (`initial_theta`, beyond the
            # paper's theta = 0): DSCP then learns from the controller on.
            start = dict(sc, initial_theta=[theta] * n)
            start["name"] = sc["name"] + f"-from-{args.controller}"
            json.dump(start, f, indent=1)
            f.write("\n")
        else:
            json.dump({"theta": [theta] * n}, f)
    what = "a scenario starting from" if args.as_scenario else "as theta"
    print(f"sumo_model: wrote {args.out}: {what} {args.controller} (scale {args.scale}) for {n} signals")


def report(args):
    """Every controller on every scenario over the same SUMO seeds: a markdown table of mean
    +- sd (sample sd over the seeds) of delay, waiting time, depart delay and trips, and the
    raw rows."""
    import statistics

    seeds = [int(s) for s in args.seeds.split(",")]
    policies = {}
    for spec in args.policy or []:
        try:
            who, file = spec.split("=", 1)
            name, label = who.split(":", 1)
        except ValueError:
            raise SystemExit(f"--policy {spec!r}: expected SCENARIO_NAME:LABEL=final_theta.json")
        policies.setdefault(name, []).append((label, file))
    rows, lines = [], ["| network | controller | delay (s) | waiting (s) | depart delay (s) | delay + depart delay (s) | trips completed | vehicles |", "|---|---|---|---|---|---|---|---|"]
    sd = lambda xs: statistics.stdev(xs) if len(xs) > 1 else 0.0
    for path in args.scenarios:
        sc, _, _ = scenario_params(path)
        runs = [(c, c, None, False) for c in CLASSICAL]
        runs += [(label, "dscp", f, g) for label, f in policies.get(sc["name"], []) for g in (False, True)]
        for label, controller, theta, g in runs:
            ms = []
            for seed in seeds:
                m = drive(path, controller, seed, theta, g, args.out_dir)
                m.update(network=sc["name"], controller=label + (" (most likely phase)" if g else ""), seed=seed)
                ms.append(m)
                print(f"sumo_model: {m['network']} {m['controller']} seed {seed}: delay {m['delay']:.2f} s, trips {m['trips']} of {m['vehicles']}", file=sys.stderr, flush=True)
            rows += ms
            f = lambda k, d=2: f"{statistics.mean(m[k] for m in ms):.{d}f} +- {sd([m[k] for m in ms]):.{d}f}"
            lines.append(f"| {sc['name']} | {ms[0]['controller']} | {f('delay')} | {f('waiting')} | {f('depart_delay')} | {f('total_delay')} | {f('trips', 0)} | {f('vehicles', 0)} |")
    text = "\n".join(lines) + f"\n\nSUMO seeds {args.seeds}; mean +- sample sd over the seeds; delay = SUMO's timeLoss per vehicle that entered (unfinished trips included with their loss so far); depart delay = what they waited to enter (a controller that holds vehicles at the network's edge lowers the delay and raises this, and fewer vehicles enter).\n"
    print(text)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=1)
    if args.markdown:
        with open(args.markdown, "w") as fh:
            fh.write(text)
