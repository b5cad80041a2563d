#!/usr/bin/env python3
"""Traffic signals of a SUMO road network as a DSCP problem: one agent per traffic-light
system, served over Zenoh as a model that holds the simulation (docs/TRAFFIC.md).

    python3 tools/sumo_model.py scenario NETWORK --out SCENARIO.json     # write the problem
    launch/local.sh --scenario SCENARIO.json --model "python3 tools/sumo_model.py serve SCENARIO.json"
    python3 tools/sumo_model.py control SCENARIO.json --controller max-pressure --seeds 11,12,13

NETWORK is a RESCO benchmark network by name (`grid4x4`, `arterial4x4`, `cologne8`, ...: read
from the installed sumo-rl package, whose networks keep their own licences), a `.sumocfg`, or
a `.net.xml` with `--routes FILE.rou.xml` (your own city).

The problem (docs/TRAFFIC.md says why each choice):
- agents: the traffic-light systems, sorted by id; graph: two signals are neighbours when a
  road leads from one to the other without a signal between;
- actions: the green phases of the signal's own programme (a mask where a signal has fewer
  than the largest); a change of phase inserts `yellow` seconds of yellow, and a phase stays
  at least `min_green` seconds after its yellow (sumo-rl's rule); a decision every `delta` s;
- features phi_i (F numbers, zero-padded to the largest signal): 1, the current green phase
  one-hot, the time since the last change / 60 s (at most 1), then per incoming lane its
  density and its queue (vehicles and halting vehicles over the lane's capacity, at most 1);
- reward r_i: minus the halting vehicles on the signal's incoming lanes (each lane's count at
  most its capacity), averaged over the delta seconds of the decision, in units of
  `queue_unit` = 10 vehicles; R = the largest capacity of a signal's incoming lanes over 10;
  `--reward time-loss`: minus the seconds those vehicles lose a second (SUMO's time loss);
- the estimator: every step, the linear baseline and Adam 0.01 (`--paper-estimator`: the
  paper's eq. (18) with SGD 0.05, which collapses the policy here);
- rho: a pool of simulator states saved (SUMO's saveState, with its random generators, and
  loaded into a new simulation: `--load-state`) under the network's own fixed-time programme
  (or `--pool-controller max-pressure`, `greedy`) at seeded random times after a warm-up;
  reset draws one by the first offered uniform (`used` = 1), so an episode is a function of
  the env-server's keyed stream: same seed, same bits. Steps use no uniforms.

`control` drives the whole demand from its begin (an hour for RESCO) with a controller, on
SUMO seeds of your choice, and reports SUMO's tripinfo: average time loss (delay) per
vehicle, waiting time, depart delay and trips completed. Controllers: `fixed` (the network's
own programme), `max-pressure`, `greedy` (longest queue first; both break a tie towards the
current phase, and as `max-pressure-first`, `greedy-first` towards the first phase, RESCO's
rule), `dscp` (a final_theta.json
of a run, the policy as docs/FEATURES.md defines it, sampled, or its most likely phase with
`--greedy-policy`).

Dependencies: `eclipse-sumo` (the SUMO binaries in a wheel; SUMO_HOME is set from it),
`libsumo` (SUMO in this process: about 10x faster than traci's socket; one simulation per
process, which is what a model needs), `sumolib` (reads the network for the graph),
`eclipse-zenoh` for `serve`. All 1.28.0 (`pip install eclipse-sumo==1.28.0 libsumo==1.28.0
sumolib==1.28.0`).
"""

import argparse
import json
import os
import random
import shutil
import sys
import tempfile
import time
import xml.etree.ElementTree as ET

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

INSTALL = "pip install eclipse-sumo==1.28.0 libsumo==1.28.0 sumolib==1.28.0"
VEHICLE_SPACE = 7.5  # metres per vehicle of a queue (5 m of car, 2.5 m of gap): sumo-rl's


def sumo_modules():
    """libsumo and sumolib, SUMO_HOME set from the eclipse-sumo wheel; a clear error without."""
    try:
        import sumo

        os.environ.setdefault("SUMO_HOME", sumo.SUMO_HOME)
        import libsumo
        import sumolib
    except ImportError as e:
        raise SystemExit(f"sumo_model: SUMO is not installed ({e}); install it with: {INSTALL}")
    return libsumo, sumolib


# ---------------------------------------------------------------- the network and its demand


def resco_dir():
    import importlib.util

    spec = importlib.util.find_spec("sumo_rl")  # found, not imported: its import needs more
    if spec is None or not spec.submodule_search_locations:
        return None
    return os.path.join(list(spec.submodule_search_locations)[0], "nets", "RESCO")


def locate(network, routes=None, begin=None, end=None):
    """NETWORK -> {"net", "routes", "begin", "end"} with absolute paths."""
    if network.startswith("resco:") or not os.path.sep in network and not network.endswith(".xml") and not network.endswith(".sumocfg"):
        name = network.removeprefix("resco:")
        root = resco_dir()
        if root is None:
            raise SystemExit(f"{network!r}: the RESCO networks come with sumo-rl (pip install sumo-rl==1.4.5 pettingzoo==1.24.3), which is not installed; or give a .sumocfg or a .net.xml")
        cfg = os.path.join(root, name, f"{name}.sumocfg")
        if not os.path.exists(cfg):
            raise SystemExit(f"{network!r}: no such RESCO network (there are {sorted(os.listdir(root))})")
        return locate(cfg, routes, begin, end)
    if not os.path.exists(network):
        raise SystemExit(f"{network}: no such file")
    if network.endswith(".sumocfg"):
        try:
            root = ET.parse(network).getroot()
        except ET.ParseError as e:
            raise SystemExit(f"{network}: not a SUMO configuration ({e})")
        here = os.path.dirname(os.path.abspath(network))
        val = lambda tag: next((x.get("value") for x in root.iter(tag)), None)
        net = val("net-file")
        if net is None:
            raise SystemExit(f"{network}: names no net-file")
        rou = routes or [os.path.join(here, r.strip()) for r in (val("route-files") or "").split(",") if r.strip()]
        b, e = val("begin"), val("end")
        return located(os.path.join(here, net), rou, begin if begin is not None else float(b or 0), end if end is not None else float(e or 3600), network)
    if not routes:
        raise SystemExit(f"{network}: a .net.xml needs its demand: --routes FILE.rou.xml")
    return located(os.path.abspath(network), routes, begin or 0.0, end or 3600.0, network)


def located(net, routes, begin, end, what):
    routes = [os.path.abspath(r) for r in ([routes] if isinstance(routes, str) else routes)]
    for f in [net] + routes:
        if not os.path.exists(f):
            raise SystemExit(f"{what}: {f}: no such file")
    if not routes:
        raise SystemExit(f"{what}: no route files: a network without demand has nothing to control")
    if not end > begin:
        raise SystemExit(f"{what}: end {end} is not after begin {begin}")
    return {"net": net, "routes": routes, "begin": float(begin), "end": float(end)}


def sumo_command(where, seed, extra=()):
    """The SUMO command line of one simulation of `where` (deterministic given `seed`)."""
    return [
        "sumo", "-n", where["net"], "-r", ",".join(where["routes"]),
        "--begin", str(where["begin"]), "--seed", str(seed),
        "--no-step-log", "true", "--no-warnings", "true", "--duration-log.disable", "true",
        "--time-to-teleport", "300", "--waiting-time-memory", "10000",
        *extra,
    ]


def start(ls, where, seed, extra=()):
    try:
        ls.start(sumo_command(where, seed, extra))
    except Exception as e:  # libsumo raises its own TraCIException with SUMO's message
        raise SystemExit(f"sumo_model: SUMO refused {where['net']} with {where['routes']}: {e}")


# ---------------------------------------------------------------- the signals


class Signal:
    """One traffic-light system: its green phases, lanes and movements."""

    def __init__(self, ls, tls):
        self.id = tls
        program = ls.trafficlight.getProgram(tls)
        logic = next(l for l in ls.trafficlight.getAllProgramLogics(tls) if l.programID == program)
        self.program = [p.state for p in logic.phases]
        self.greens = list(dict.fromkeys(s for s in self.program if "y" not in s.lower() and any(c in "Gg" for c in s)))
        links = ls.trafficlight.getControlledLinks(tls)
        self.links = [(l[0][0], l[0][1]) if l else None for l in links]
        self.in_lanes = list(dict.fromkeys(l[0] for l in self.links if l))
        self.out_lanes = list(dict.fromkeys(l[1] for l in self.links if l))
        self.capacity = {l: max(1.0, ls.lane.getLength(l) / VEHICLE_SPACE) for l in self.in_lanes + self.out_lanes}
        self.limit = {l: ls.lane.getMaxSpeed(l) for l in self.in_lanes}
        # Per green phase, its movements (in lane, out lane) with right of way.
        self.moves = [[self.links[k] for k, c in enumerate(g) if c in "Gg" and self.links[k]] for g in self.greens]

    def yellow(self, g, h):
        """The yellow state from green phase g to h: what loses its green turns yellow."""
        a, b = self.greens[g], self.greens[h]
        return "".join("y" if x in "Gg" and y in "rs" else x for x, y in zip(a, b))

    def green_of_program(self, ls):
        """The green phase the fixed-time programme shows now (or the one it showed last)."""
        i = ls.trafficlight.getPhase(self.id)
        for k in range(len(self.program)):
            s = self.program[(i - k) % len(self.program)]
            if s in self.greens:
                return self.greens.index(s)
        return 0


def signals_of(ls):
    ids = sorted(ls.trafficlight.getIDList())
    if not ids:
        raise SystemExit("sumo_model: the network has no traffic lights: nothing to control")
    out = [Signal(ls, t) for t in ids]
    for s in out:
        if len(s.greens) < 2:
            raise SystemExit(f"sumo_model: signal {s.id!r} has {len(s.greens)} green phase in its programme {s.program}: nothing to decide (remove its traffic light, or make it a priority junction)")
        if not s.in_lanes:
            raise SystemExit(f"sumo_model: signal {s.id!r} controls no lanes")
    return out


def neighbour_edges(sumolib, net_file, signals):
    """Signal pairs joined by a road without a signal between: from the edges a signal lets
    vehicles into, follow the roads downstream through unsignalled junctions until an edge
    that enters a signal."""
    net = sumolib.net.readNet(net_file)
    edge_of = lambda lane: lane.rsplit("_", 1)[0]
    entering = {}
    for i, s in enumerate(signals):
        for l in s.in_lanes:
            entering.setdefault(edge_of(l), set()).add(i)
    pairs = set()
    for i, s in enumerate(signals):
        seen, frontier = set(), [edge_of(l) for l in s.out_lanes]
        while frontier:
            e = frontier.pop()
            if e in seen:
                continue
            seen.add(e)
            if e in entering:
                pairs.update(tuple(sorted((i, j))) for j in entering[e] if j != i)
                continue
            frontier.extend(x.getID() for x in net.getEdge(e).getOutgoing())
    return sorted(pairs)


def components(n, edges):
    adj = [[] for _ in range(n)]
    for i, j in edges:
        adj[i].append(j)
        adj[j].append(i)
    seen, out = set(), []
    for r in range(n):
        if r in seen:
            continue
        comp, stack = [], [r]
        seen.add(r)
        while stack:
            v = stack.pop()
            comp.append(v)
            for w in adj[v]:
                if w not in seen:
                    seen.add(w)
                    stack.append(w)
        out.append(sorted(comp))
    return out


# ---------------------------------------------------------------- control of one simulation


class Control:
    """The signals of a running simulation under phase decisions every `delta` seconds."""

    def __init__(self, ls, signals, p):
        self.ls, self.sig, self.p = ls, signals, p
        self.features_of = p.get("features", "lanes")
        if self.features_of not in FEATURE_SETS:
            raise SystemExit(f"sumo_model: params.sumo.features is {self.features_of!r}: one of {', '.join(FEATURE_SETS)}")
        self.A = max(len(s.greens) for s in signals)
        self.L = max(len(s.in_lanes) for s in signals)
        lanes = 2 * self.L if "lanes" in self.features_of else 0
        phases = 2 * self.A if "phases" in self.features_of else 0
        self.F = ACTION_BLOCK * self.A if self.features_of == ACTION_FEATURES else 2 + self.A + lanes + phases
        # R of Assumption 2: no signal holds more halting vehicles than its lanes' capacity.
        # The time-loss reward is bounded alike (each vehicle loses at most 1 s a second).
        self.R = max(sum(s.capacity[l] for l in s.in_lanes) for s in signals) / p["queue_unit"]
        self.load = self.queues if p.get("reward", "queue") == "queue" else self.time_loss
        self.phase = [0] * len(signals)
        self.since = [0.0] * len(signals)

    def program_now(self):
        """Per signal, (its green phase, seconds in it) under the fixed-time programme."""
        tl = self.ls.trafficlight
        return [(s.green_of_program(self.ls), float(tl.getSpentDuration(s.id))) for s in self.sig]

    def take_over(self, program):
        """Each signal keeps the green of `program_now` (SUMO's own clock of a phase is not
        kept across loadState once a signal is under control, so the pool records it)."""
        for i, s in enumerate(self.sig):
            self.phase[i], self.since[i] = program[i]
            self.ls.trafficlight.setRedYellowGreenState(s.id, s.greens[self.phase[i]])

    def queues(self, s):
        h = self.ls.lane.getLastStepHaltingNumber
        return sum(min(h(l), s.capacity[l]) for l in s.in_lanes)

    def time_loss(self, s):
        """The seconds lost this second by the vehicles on the incoming lanes against their
        lane's limit: n (1 - mean speed / limit) per lane, what SUMO's timeLoss sums (up to a
        vehicle's own maximum speed and speed factor), each lane at most its capacity."""
        n, v = self.ls.lane.getLastStepVehicleNumber, self.ls.lane.getLastStepMeanSpeed
        return sum(min(max(0.0, n(l) * (1.0 - v(l) / s.limit[l])), s.capacity[l]) for l in s.in_lanes)

    def decide(self, actions):
        """One decision: yellow where the phase changes (if min green allows), then green
        until the next decision. Returns r_i (minus the mean halting on incoming lanes, or
        with `reward` "time-loss" the mean seconds lost a second there, in queue units)."""
        p, ls = self.p, self.ls
        change = []
        for i, (s, a) in enumerate(zip(self.sig, actions)):
            a = int(a)
            if not 0 <= a < len(s.greens):
                raise ValueError(f"agent {i} ({s.id}): action {a} is not one of its {len(s.greens)} green phases")
            ok = a != self.phase[i] and self.since[i] >= p["yellow"] + p["min_green"]
            change.append(a if ok else None)
            if ok:
                ls.trafficlight.setRedYellowGreenState(s.id, s.yellow(self.phase[i], a))
                self.since[i] = 0.0
        halting = [0.0] * len(self.sig)
        for t in range(int(p["delta"])):
            if t == int(p["yellow"]):
                for i, a in enumerate(change):
                    if a is not None:
                        self.phase[i] = a
                        ls.trafficlight.setRedYellowGreenState(self.sig[i].id, self.sig[i].greens[a])
            ls.simulationStep()
            for i, s in enumerate(self.sig):
                halting[i] += self.load(s)
        for i in range(len(self.sig)):
            self.since[i] += p["delta"]
        return [-h / (p["delta"] * p["queue_unit"]) for h in halting]

    def features(self):
        """phi_i: 1, the green one-hot, the time since the change / 60 s, then the feature
        set's blocks (FEATURE_SETS), each padded to the largest signal."""
        ls = self.ls
        veh, halt = ls.lane.getLastStepVehicleNumber, ls.lane.getLastStepHaltingNumber
        unit = self.p["queue_unit"]
        if self.features_of == ACTION_FEATURES:
            return [self.action_features(i, s, halt, unit) for i, s in enumerate(self.sig)]
        out = []
        for i, s in enumerate(self.sig):
            x = [0.0] * self.F
            x[0] = 1.0
            x[1 + self.phase[i]] = 1.0
            k = 1 + self.A
            x[k] = min(self.since[i] / 60.0, 1.0)
            k += 1
            if "lanes" in self.features_of:
                for m, l in enumerate(s.in_lanes):
                    c = s.capacity[l]
                    x[k + 2 * m] = min(veh(l) / c, 1.0)
                    x[k + 1 + 2 * m] = min(halt(l) / c, 1.0)
                k += 2 * self.L
            if "phases" in self.features_of:
                # Per green phase g its pressure and queue (phase_load): max-pressure and
                # greedy are then linear policies, theta = c I on one block.
                for g, moves in enumerate(s.moves):
                    x[k + g], x[k + self.A + g] = phase_load(moves, halt, unit)
            out.append(x)
        return out

    def action_features(self, i, s, halt, unit):
        """phi_i(s, g) per green phase g, ACTION_BLOCK numbers each (the scenario's
        `action_features`: one theta shared by the phases): its pressure and its queue (as in
        "phases"), [g is the current green], and that times the time in it / 60 s. The
        padding of a signal with fewer phases is zeros (masked). max-pressure is theta =
        (c, 0, 0, 0), greedy (0, c, 0, 0)."""
        x = [0.0] * self.F
        since = min(self.since[i] / 60.0, 1.0)
        for g, moves in enumerate(s.moves):
            k = ACTION_BLOCK * g
            x[k], x[k + 1] = phase_load(moves, halt, unit)
            if g == self.phase[i]:
                x[k + 2], x[k + 3] = 1.0, since
        return x


def phase_load(moves, halt, unit):
    """A green phase's (pressure, queue) in queue units: max-pressure's sum over its movements
    of halting in - halting out, and the halting vehicles on its incoming lanes (each lane
    once: greedy's)."""
    pressure = sum(halt(a) - halt(b) for a, b in moves) / unit
    queue = sum(halt(a) for a in dict.fromkeys(a for a, _ in moves)) / unit
    return pressure, queue


# ---------------------------------------------------------------- the problem and its model


# The feature sets of `scenario --features` (docs/TRAFFIC.md): "lanes" (per incoming lane its
# density and queue), "phases" (per green phase its pressure and queue), or both.
# "phase-actions": per green phase a block of ACTION_BLOCK features, with parameters shared by
# the phases (FEATURES.md, action features): 4 numbers per signal instead of F |A|.
ACTION_FEATURES, ACTION_BLOCK = "phase-actions", 4
FEATURE_SETS = ("lanes", "phases", "lanes+phases", ACTION_FEATURES)
# r_i (`params.sumo.reward`): minus the halting vehicles on the incoming lanes (the default),
# or minus the seconds they lose (SUMO's time loss, what the report's delay averages).
REWARDS = ("queue", "time-loss")
DEFAULTS = {"delta": 5.0, "yellow": 3.0, "min_green": 5.0, "seed": 1, "pool": 32, "warm_up": 300.0, "margin": 600.0, "queue_unit": 10.0}


def write_scenario(args):
    action = args.features == ACTION_FEATURES
    args.gamma = args.gamma if args.gamma is not None else (0.9 if action else 0.95)
    args.iterations = args.iterations if args.iterations is not None else (6000 if action else 1000)
    ls, sumolib = sumo_modules()
    where = locate(args.network, args.routes, args.begin, args.end)
    start(ls, where, 1)
    try:
        sig = signals_of(ls)
        ctl = Control(ls, sig, dict(DEFAULTS, features=args.features))
    finally:
        ls.close()
    edges = neighbour_edges(sumolib, where["net"], sig)
    comps = components(len(sig), edges)
    if len(comps) > 1:
        names = [[sig[i].id for i in c] for c in comps]
        raise SystemExit(f"sumo_model: the signals form {len(comps)} groups that no road joins without a signal between: {names}; DSCP's push-sum needs a connected graph (Assumption 1): control each group as its own problem (a scenario of its own)")
    na = max(len(s.greens) for s in sig)
    name = args.name or "sumo-" + os.path.basename(where["net"]).removesuffix(".net.xml")
    network = args.network if not os.path.exists(args.network) else os.path.relpath(os.path.abspath(args.network), os.path.dirname(os.path.abspath(args.out)))
    params = dict(DEFAULTS, features=args.features, network=network, routes=[os.path.relpath(r, os.path.dirname(os.path.abspath(args.out))) for r in args.routes] if args.routes else None,
                  begin=args.begin, end=args.end, signals=[s.id for s in sig])
    if args.pool_controller != "fixed":
        params["pool_controller"] = args.pool_controller
    if args.reward != "queue":
        params["reward"] = args.reward
    sc = {
        "name": name,
        "description": f"The {len(sig)} traffic signals of {args.network} in SUMO, served by tools/sumo_model.py (docs/TRAFFIC.md)",
        "graph": {"kind": "edges", "n": len(sig), "edges": [list(e) for e in edges]},
        "environment": {
            "kind": "served", "n_features": ctl.F, "n_actions": na, "reward_bound": ctl.R, "uniforms": 1,
            "valid_actions": [list(range(len(s.greens))) for s in sig] if any(len(s.greens) < na for s in sig) else None,
            "params": {"sumo": params},
        },
        "gamma": args.gamma, "kappa_p": 1, "kappa_r": 1, "policy_self_weight": 0.9,
        "step_size": {"kind": "constant", "value": args.eta},
        "iterations": args.iterations, "seed": 1,
    }
    if args.features == ACTION_FEATURES:
        sc["action_features"] = True
        if not args.paper_estimator:
            # What learned on grid4x4 and arterial4x4 (docs/TRAFFIC.md, 2026-12-25): independent
            # policies (kappa_p = 0: Q-hat over the 1-ball, 5 signals, instead of 13) and
            # lambda-returns with a linear critic (lambda 0.5: the pressure weight grew 2.4x
            # faster than without it in 1,000 iterations); gamma 0.9.
            sc.update({"kappa_p": 0, "critic": {"lambda": 0.5, "rate": 0.01}})
    if not args.paper_estimator:
        # The paper's estimator with SGD collapses the policy here (Q-hat sums ~20 rewards of
        # several vehicles each: theta reached |5.6| in 10 iterations and the network
        # gridlocked); the every-step estimator with the linear baseline and Adam learns
        # (docs/TRAFFIC.md). Both are unbiased (docs/VARIANCE_REDUCTION.md, FEATURES.md).
        sc.update({"step_size": {"kind": "constant", "value": args.eta if args.eta is not None else 0.01},
                   "q_baseline": {"kind": "linear_values", "rate": 0.01}, "gradient_estimator": "every_step",
                   "optimizer": {"kind": "adam", "beta1": 0.9, "beta2": 0.999, "epsilon": 1e-08}})
    elif args.eta is None:
        sc["step_size"]["value"] = 0.05
    if sc["environment"]["valid_actions"] is None:
        del sc["environment"]["valid_actions"]
    with open(args.out, "w") as f:
        json.dump(sc, f, indent=1)
        f.write("\n")
    print(f"sumo_model: wrote {args.out}: {len(sig)} signals, {len(edges)} edges, F = {ctl.F}, |A| = {na}")


def scenario_params(path):
    """The `params.sumo` of a scenario written by `scenario`, paths resolved beside it."""
    try:
        with open(path) as f:
            sc = json.load(f)
        p = sc["environment"]["params"]["sumo"]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise SystemExit(f"{path}: not a scenario of tools/sumo_model.py (environment.params.sumo: {e})")
    for field, choices in (("reward", REWARDS), ("pool_controller", POOL_CONTROLLERS)):
        if p.get(field, choices[0]) not in choices:
            raise SystemExit(f"{path}: environment.params.sumo.{field} is {p[field]!r}: one of {', '.join(choices)}")
    here = os.path.dirname(os.path.abspath(path))
    net = p["network"]
    if os.path.exists(os.path.join(here, net)):
        net = os.path.join(here, net)
    routes = [os.path.join(here, r) for r in p["routes"]] if p.get("routes") else None
    return sc, p, locate(net, routes, p.get("begin"), p.get("end"))


class SumoModel:
    """The served model: one simulation in this process, reset from the pool of rho."""

    def __init__(self, scenario_path):
        self.ls, _ = sumo_modules()
        self.sc, self.p, self.where = scenario_params(scenario_path)
        sweep_stale_pools()
        self.dir = tempfile.mkdtemp(prefix=f"dscp-sumo-pool-{os.getpid()}-")
        start(self.ls, self.where, self.p["seed"], ["--save-state.rng", "true"])
        self.sig = signals_of(self.ls)
        if [s.id for s in self.sig] != self.p["signals"]:
            raise SystemExit(f"{scenario_path}: the network's signals {[s.id for s in self.sig]} are not the scenario's {self.p['signals']}")
        self.ctl = Control(self.ls, self.sig, self.p)
        self.pool = build_pool(self.ls, self.where, self.p, self.dir, self.ctl)
        # What `bench` reads: simulated seconds stepped, and wall seconds in SUMO's steps and
        # in loading the pool's states, from the first reset on.
        self.stats = {"resets": 0, "steps": 0, "simulated_s": 0.0, "step_wall_s": 0.0, "load_wall_s": 0.0, "wall_s": 0.0}
        self.first_reset, self.reported = None, 0.0

    def report_stats(self, every=2.0):
        now = time.monotonic()
        if self.first_reset is not None and (every == 0 or now - self.reported >= every):
            self.stats["wall_s"] = now - self.first_reset
            self.reported = now
            print("sumo_model: stats " + json.dumps(self.stats), flush=True)

    def close(self):
        self.report_stats(every=0)
        shutil.rmtree(self.dir, ignore_errors=True)

    def info(self, hello):
        if hello.get("epoch") is not None or hello["n_agents"] != len(self.sig):
            raise ValueError(f"the scenario has {hello['n_agents']} agents, the network {len(self.sig)} signals")
        env = self.sc["environment"]
        return {"n_agents": len(self.sig), "n_features": self.ctl.F, "n_actions": env["n_actions"]}

    def reset(self, q):
        if q.get("epoch") is not None:
            raise ValueError("the signals of a road network are fixed: membership changes are not supported")
        k = min(int(q["uniforms"][0] * len(self.pool)), len(self.pool) - 1)
        t0 = time.monotonic()
        if self.first_reset is None:
            self.first_reset = t0
        self.report_stats()
        try:
            # A new simulation from the saved state (loadState within the running one does
            # not restore the random generators: two loads of one state then differ).
            self.ls.load(sumo_command(self.where, self.p["seed"], ["--load-state", self.pool[k][0]])[1:])
        except Exception as e:
            raise ValueError(f"SUMO could not load the pooled state {k}: {e}")
        self.ctl.take_over(self.pool[k][1])
        self.stats["resets"] += 1
        self.stats["load_wall_s"] += time.monotonic() - t0
        return {"features": self.ctl.features(), "used": 1}

    def step(self, q):
        try:
            t0 = time.monotonic()
            rewards = self.ctl.decide(q["actions"])
            self.stats["step_wall_s"] += time.monotonic() - t0
            self.stats["steps"] += 1
            self.stats["simulated_s"] += self.p["delta"]
        except ValueError:
            raise
        except Exception as e:
            raise ValueError(f"SUMO failed at t = {self.ls.simulation.getTime()}: {e}")
        return {"rewards": rewards, "features": self.ctl.features(), "used": 0}


def sweep_stale_pools():
    """Removes the pools of models that are gone: a model killed with SIGKILL (dscp run's
    PR_SET_PDEATHSIG) cannot remove its own (`dscp-sumo-pool-<pid>-*`, the pid its owner's)."""
    tmp = tempfile.gettempdir()
    for name in os.listdir(tmp):
        parts = name.split("-")
        if not name.startswith("dscp-sumo-pool-") or len(parts) < 5 or not parts[3].isdigit():
            continue
        if not os.path.exists(f"/proc/{parts[3]}"):
            shutil.rmtree(os.path.join(tmp, name), ignore_errors=True)


# Who drives the demand while rho's states are recorded (`params.sumo.pool_controller`): the
# network's fixed-time programme (the default, as the issue asks), or a classical controller,
# whose states resemble what a learnt controller meets: on arterial4x4 the fixed-time programme
# jams (twice max-pressure's halting vehicles from 900 s on, docs/TRAFFIC.md).
POOL_CONTROLLERS = ("fixed", "max-pressure", "greedy")


def build_pool(ls, where, p, folder, ctl):
    """rho: `pool` states of the demand under `pool_controller` (its fixed-time programme by
    default), saved at seeded random times in [begin + warm_up, end - margin], each with the
    signal's green phase and time in it. Fixed-time: whole seconds; a controller: decision
    boundaries (begin + k delta), where no yellow is under way. `ls` runs the demand from its
    begin (SUMO seed `p["seed"]`)."""
    lo, hi = where["begin"] + p["warm_up"], where["end"] - p["margin"]
    if hi <= lo:
        raise SystemExit(f"sumo_model: the demand from {where['begin']} to {where['end']} s is too short for a warm-up of {p['warm_up']} s and a margin of {p['margin']} s")
    who = p.get("pool_controller", "fixed")  # checked by scenario_params
    rng = random.Random(p["seed"])
    if who == "fixed":
        times = sorted(rng.sample(range(int(lo), int(hi) + 1), p["pool"]))

        def reach(t):
            ls.simulation.step(float(t))
            return ctl.program_now()
    else:
        from sumo_control import RULES  # here: sumo_control imports this module

        rule = RULES[who]
        first, last = -int(-(lo - where["begin"]) // p["delta"]), int((hi - where["begin"]) // p["delta"])
        times = [where["begin"] + k * p["delta"] for k in sorted(rng.sample(range(first, last + 1), p["pool"]))]
        ctl.take_over(ctl.program_now())

        def reach(t):
            while ls.simulation.getTime() + p["delta"] <= t + 1e-6:
                ctl.decide([rule(ctl, i) for i in range(len(ctl.sig))])
            return list(zip(ctl.phase, ctl.since))
    out = []
    for k, t in enumerate(times):
        now = reach(t)
        f = os.path.join(folder, f"state-{k}.xml.gz")
        ls.simulation.saveState(f)
        out.append((f, now))
    return out


def tiny(args):
    """A 2 x 2 grid of signalled junctions (netgenerate) with 30 minutes of random trips
    (SUMO's randomTrips.py, seeded): the network of the tests, generated, not stored."""
    import subprocess

    sumo_modules()
    home = os.environ["SUMO_HOME"]
    os.makedirs(args.out, exist_ok=True)
    net, rou = os.path.join(args.out, "tiny.net.xml"), os.path.join(args.out, "tiny.rou.xml")
    quiet = {"stdout": subprocess.DEVNULL, "stderr": subprocess.DEVNULL, "check": True}
    subprocess.run([os.path.join(home, "bin", "netgenerate"), "--grid", "--grid.number", "2", "--grid.length", "150",
                    "--grid.attach-length", "150", "--default-junction-type", "traffic_light", "--tls.default-type", "static",
                    "--no-turnarounds", "true", "--seed", "1", "-o", net], **quiet)
    subprocess.run([sys.executable, os.path.join(home, "tools", "randomTrips.py"), "-n", net, "-r", rou, "-b", "0", "-e", "1800",
                    "-p", "2.5", "--fringe-factor", "10", "--seed", "1", "--validate", "-o", os.path.join(args.out, "tiny.trips.xml")], **quiet)
    with open(os.path.join(args.out, "tiny.sumocfg"), "w") as f:
        f.write('<configuration>\n  <input>\n    <net-file value="tiny.net.xml"/>\n    <route-files value="tiny.rou.xml"/>\n'
                '  </input>\n  <time>\n    <begin value="0"/>\n    <end value="1800"/>\n  </time>\n</configuration>\n')
    print(f"sumo_model: wrote {args.out}/tiny.sumocfg (netgenerate 2 x 2, randomTrips.py 30 min)")


def serve_scenario(args):
    from serve_model import endpoints, serve

    import signal

    # SIGTERM (the launcher or dscp run stopping the model) cleans up like an exit.
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
    model = SumoModel(args.scenario)
    try:
        serve(model, endpoints(args), args.prefix, args.run, args.config, args.misbehave)
    finally:
        model.close()


def main():
    from serve_model import network_args

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    network_args(ap)
    ap.add_argument("--misbehave", help="crash:K and the rest of tools/serve_model.py (tests)")
    sub = ap.add_subparsers(dest="command", required=True)
    sc = sub.add_parser("scenario", help="write the DSCP scenario of a road network, and exit")
    sc.add_argument("network", help="a RESCO name (grid4x4, ...), a .sumocfg, or a .net.xml with --routes")
    sc.add_argument("--routes", action="append", help="route files of a .net.xml (repeat for more)")
    sc.add_argument("--begin", type=float)
    sc.add_argument("--end", type=float)
    sc.add_argument("--out", required=True)
    sc.add_argument("--name")
    sc.add_argument("--gamma", type=float, help="default 0.95 (an effective horizon of 20 decisions, 100 s of traffic); 0.9 with --features phase-actions")
    sc.add_argument("--eta", type=float, help="the constant step size (default 0.01 with Adam, 0.05 with --paper-estimator)")
    sc.add_argument("--paper-estimator", action="store_true", help="the paper's eq. (18) with SGD, instead of the every-step estimator, the linear baseline and Adam")
    sc.add_argument("--iterations", type=int, help="default 1000; 6000 with --features phase-actions")
    sc.add_argument("--features", choices=FEATURE_SETS, default="lanes", help="per incoming lane density and queue (lanes), per green phase pressure and queue (phases), both, or per green phase a block of its own with parameters shared by the phases (phase-actions)")
    sc.add_argument("--pool-controller", choices=POOL_CONTROLLERS, default="fixed", help="who drives the demand while rho's states are recorded: the network's fixed-time programme, or max-pressure or greedy (states like those a good controller meets)")
    sc.add_argument("--reward", choices=REWARDS, default="queue", help="r_i: minus the halting vehicles on the signal's incoming lanes, or minus the seconds they lose (time-loss: the report's delay)")
    sv = sub.add_parser("serve", help="serve a scenario written by `scenario`")
    sv.add_argument("scenario")
    ct = sub.add_parser("control", help="drive the whole demand with a controller and report SUMO's tripinfo")
    ct.add_argument("scenario")
    ct.add_argument("--controller", default="fixed", help="fixed, max-pressure, greedy, max-pressure-first, greedy-first (ties to the first phase, as RESCO) or dscp (with --theta)")
    ct.add_argument("--theta", help="a run's final_theta.json (controller dscp)")
    ct.add_argument("--greedy-policy", action="store_true", help="dscp: the most likely phase, not a sample")
    ct.add_argument("--also-most-likely", action="store_true", help="dscp: each seed driven twice, sampled and by the most likely phase (most_likely_delay, _waiting, _trips in --json)")
    ct.add_argument("--seeds", default="101", help="SUMO seeds, comma-separated (training uses the scenario's pool seed)")
    ct.add_argument("--out-dir", help="where the tripinfo files go (a temporary folder without)")
    ct.add_argument("--json", help="write the figures here too")
    rp = sub.add_parser("report", help="every controller on every scenario, same seeds: a markdown table")
    rp.add_argument("scenarios", nargs="+")
    rp.add_argument("--seeds", default="101,102,103")
    rp.add_argument("--policy", action="append", help="SCENARIO_NAME:LABEL=final_theta.json: a DSCP run's policy, sampled and most likely phase (repeat)")
    rp.add_argument("--out-dir", help="where the tripinfo files go")
    rp.add_argument("--json", help="the raw rows")
    rp.add_argument("--markdown", help="the table")
    jd = sub.add_parser("judge", help="a run's final theta against theta = 0 on the whole demand")
    jd.add_argument("scenario")
    jd.add_argument("theta", help="a run's final_theta.json")
    jd.add_argument("--seeds", default="901,902", help="SUMO seeds (901,902: used by neither training nor report)")
    jd.add_argument("--json", help="the rows")
    ln = sub.add_parser("linear", help="max-pressure or greedy as a theta of the phase features (a final_theta.json)")
    ln.add_argument("scenario")
    ln.add_argument("--controller", choices=("max-pressure", "greedy", "max-pressure-first", "greedy-first"), required=True)
    ln.add_argument("--scale", type=float, default=100.0, help="the weight of the controller's feature")
    ln.add_argument("--out", required=True)
    ln.add_argument("--as-scenario", action="store_true", help="write the scenario with this theta as its initial_theta (paths stay relative to the scenario's folder: write it beside it)")
    bn = sub.add_parser("bench", help="a training run's simulated seconds per wall second, deployed and in one process, against SUMO alone")
    bn.add_argument("scenario")
    bn.add_argument("--iterations", type=int, default=100)
    bn.add_argument("--seed", type=int, default=101, help="SUMO seed of the run alone")
    bn.add_argument("--port", type=int, default=7460, help="the deployment's port (the in-process run's model listens on the next)")
    bn.add_argument("--out", default="results/sumo-bench")
    bn.add_argument("--json", help="the figures")
    tn = sub.add_parser("tiny", help="generate the tiny network of the tests (netgenerate, randomTrips.py)")
    tn.add_argument("--out", required=True, help="a folder")
    args = ap.parse_args()
    if args.command == "tiny":
        return tiny(args)
    if args.command == "scenario":
        return write_scenario(args)
    if args.command == "serve":
        return serve_scenario(args)
    # The controllers and their measures: tools/sumo_control.py.
    import sumo_control

    if args.command == "report":
        return sumo_control.report(args)
    if args.command == "judge":
        return sumo_control.judge(args)
    if args.command == "linear":
        return sumo_control.linear(args)
    if args.command == "bench":
        from sumo_bench import bench

        return bench(args)
    if args.controller == "dscp" and not args.theta:
        raise SystemExit("--controller dscp needs --theta FILE")
    return sumo_control.control(args)


if __name__ == "__main__":
    sys.exit(main())
