#!/usr/bin/env python3
"""Faults in combination (issue 34): a nemesis and a checker, in the manner of Jepsen.

Each trial deploys the paper scenario (the env-server and 10 agent processes on localhost)
and, while it runs, injects a random schedule drawn from the trial's seed:

  kill     SIGKILL of 1-3 agents at once (with the env-server in a quarter of them), each
           restarted from its checkpoint 0.1-0.8 s later (less than --evict-after)
  env      SIGKILL of the env-server alone, restarted 0.1-0.8 s later
  pause    SIGSTOP of 1-3 processes (the env-server among the candidates) for 0.3-1.2 s, then
           SIGCONT: longer than the resend timer, shorter than an eviction
  evict    SIGKILL of one agent for good: `--evict-after` removes it, the iteration in flight is
           redone without it
  join     agent 10 joins live (`agent --join`) between two members
  leave    one agent leaves gracefully (`--leave-at T`, drawn at the start)
  move     in 40% of the trials one agent of a process of its own (not the leaver) asks to
           change its neighbours (`--move-at T --move-to ...`, drawn at the start from its own
           stream, so the other draws of a seed are as before): one of its paper-graph
           neighbours replaced by another agent
  faults   every process loses, copies and delays messages (`--fault-*`, seeded) in half of
           the trials
  hosts    with --hosts, in half the trials two agent hosts of 3 agents each (`agent --ids`)
           beside single-agent processes: a kill, pause or eviction of one of their agents
           is one of the whole host

From streams of their own (the draws above stay what they were for a seed):

  leaver   in two thirds of the trials with a leaver: it dies after its last iteration,
           before its final status (the test fault DSCP_FAULT_EXIT_BEFORE_FINAL_STATUS: exit
           9), restarted 0.1-0.8 s later or gone for good (the env-server gives its status up
           after --evict-after: summary.json's final_status_missing names it); or it is
           SIGKILLed just after it left and restarted (not if it ended cleanly first)
  joiner   in half the trials with a join: the joiner SIGKILLed 0.1-2 s after its start (while
           it asks, once admitted, or a member) and restarted
  partition  with --partitions (root): every process on a network host of its own namespace
           (launch/netns.sh's layout: the env-server on host 0, agent processes on hosts 1-3
           by their first id), and 1-2 times one agent host's link taken down for 0.3-1.2 s
  model    with --served: the paper's tables served by tools/serve_model.py (the env-server
           asks it every step), SIGKILLed 1-2 times and restarted 0.1-0.8 s later; no live
           join then (a tabular model serves the agents of its file)
  script   in 30% of the trials a membership schedule in the scenario: one agent no other
           draw touches leaves at iteration A and comes back at B with its edges (where the
           graph stays connected), so that kills, pauses and partitions land under a schedule
  tls      with --tls: every link TLS with mutual authentication and the ACL of `dscp-acl --tls
           --spares 1 --movable --hosts 3` (written per trial); agent hosts are then two of the
           placement's three (their identities)

The checker, per trial: every process still running at the end exits 0 (a leaver gone for good
with 9; an agent the schedule killed, paused or cut off and that the env-server still saw gone
for --evict-after, as a restart under a partition is, evicted and refused with 1: "also
evicted"; any other eviction fails the trial); the run folder is complete; membership.jsonl records exactly the changes the schedule
made (the leave, the eviction, the join, with the right ids; a move decided is an epoch whose
cause names it, a move refused is named in the env-server's log); the final status given up
is exactly the leaver's that died for good; the final theta of every agent but the evicted one
(and a leaver gone for good) and every metrics.csv row (but wall time; with --served also J and
grad_norm, which do not exist for a served model) are bit-identical to `dscp run --membership`
of the recorded log with the built-in model (one row fewer is allowed after an eviction: a
monitor point whose report the evicted agent never sent); no input was rejected but those the
schedule explains (none here). One line per trial, a summary, and for a failing trial the
command that runs it again. The schedule replays exactly; the moment each fault lands in the
run does not (it is wall time), so a failure may need a few runs of its seed to show again.

Not drawn: --tls with --served (dscp-acl writes no identity for a served model).

  python3 tools/nemesis.py --trials K [--seed S] [--first T] [--iterations I] [--out DIR]
                           [--hosts] [--tls | --served] [--partitions] [--keep]
"""

import argparse
import json
import os
import random
import re
import shutil
import signal
import socket
import subprocess
import sys
import time

import nemesis_net

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
N = 10  # agents of the paper scenario
JOINER = 10
HOSTS = 3  # network hosts of the agents with --partitions (and agent hosts of dscp-acl with --tls)
EXIT_BEFORE_STATUS = "DSCP_FAULT_EXIT_BEFORE_FINAL_STATUS"  # a test fault: docs/TESTING.md
EVICT_AFTER = 3.0
MONITOR_EVERY = 20
FAULTS = ["--fault-drop", "0.005", "--fault-duplicate", "0.01", "--fault-delay", "0.01", "--resend-after", "0.1"]


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Proc:
    """One process of the deployment; `restart` starts the same command again (a new log).
    `command` is the whole command line (with `ip netns exec NS` in front on a network host);
    `env` what it gets besides RUST_LOG and ZENOH_RUNTIME (changeable between incarnations)."""

    def __init__(self, name, command, folder, env=None):
        self.name, self.command, self.folder = name, command, folder
        self.env = dict(env or {})
        self.incarnation = 0
        self.ids = []
        self.start()

    def start(self):
        self.log = os.path.join(self.folder, f"{self.name.replace(' ', '-')}.{self.incarnation}.log")
        env = dict(os.environ, RUST_LOG="info", ZENOH_RUNTIME="(rx:(worker_threads:1),app:(worker_threads:1))", **self.env)
        with open(self.log, "w") as f:
            self.p = subprocess.Popen(self.command, stdout=f, stderr=subprocess.STDOUT,
                                      stdin=subprocess.DEVNULL, env=env, cwd=ROOT)
        self.incarnation += 1

    def alive(self):
        return self.p.poll() is None

    def signal(self, sig):
        if self.alive():
            self.p.send_signal(sig)

    def kill(self):
        self.signal(signal.SIGKILL)
        self.p.wait()

    def logs(self):
        text = ""
        for k in range(self.incarnation):
            path = os.path.join(self.folder, f"{self.name.replace(' ', '-')}.{k}.log")
            text += open(path, errors="replace").read() if os.path.exists(path) else ""
        return text

    def this_log(self):
        """The log of the incarnation running (or last run)."""
        return open(self.log, errors="replace").read() if os.path.exists(self.log) else ""


def draw_schedule(rng, iterations, hosts, placement=None):
    """What a trial does: the faults flag, the agent hosts, the leaver, and the timed events.
    `placement`: the parts an agent host may hold (with --tls: those `dscp-acl --hosts 3` has
    identities for), else any 3 agents."""
    plan = {"faults": rng.random() < 0.5, "hosts": [], "leaver": None, "events": []}
    if hosts and rng.random() < 0.5:
        order = rng.sample(range(N), N)
        plan["hosts"] = [sorted(order[0:3]), sorted(order[3:6])]
        if placement:
            plan["hosts"] = [placement[j] for j in sorted(rng.sample(range(len(placement)), 2))]
    hosted = {i for h in plan["hosts"] for i in h}
    process_of = lambda i: next((h for h in plan["hosts"] if i in h), [i])
    if rng.random() < 0.4:
        plan["leaver"] = (rng.choice([i for i in range(N) if i not in hosted]), rng.randint(iterations // 10, iterations // 2))
    spared = {plan["leaver"][0]} if plan["leaver"] else set()
    at = 0.3
    evictee = None
    for _ in range(rng.randint(2, 6)):
        at += rng.uniform(0.0, 2.5)
        kinds = ["kill", "kill", "env", "pause", "pause"]
        if evictee is None:
            kinds.append("evict")
        if not any(e["kind"] == "join" for e in plan["events"]):
            kinds.append("join")
        kind = rng.choice(kinds)
        e = {"kind": kind, "at": round(at, 3)}
        candidates = [i for i in range(N) if i not in spared]
        if kind == "kill":
            e["agents"] = sorted(rng.sample(candidates, rng.randint(1, min(3, len(candidates)))))
            e["env"] = rng.random() < 0.25
            e["down"] = round(rng.uniform(0.1, 0.8), 3)
        elif kind == "env":
            e["down"] = round(rng.uniform(0.1, 0.8), 3)
        elif kind == "pause":
            e["agents"] = sorted(rng.sample(candidates, rng.randint(1, min(3, len(candidates)))))
            e["env"] = rng.random() < 0.3
            e["for"] = round(rng.uniform(0.3, 1.2), 3)
        elif kind == "evict":
            evictee = rng.choice(candidates)
            e["agent"] = evictee
            spared |= set(process_of(evictee))  # a host goes with all its agents
        elif kind == "join":
            e["neighbours"] = sorted(rng.sample(candidates, 2))
        plan["events"].append(e)
    # A joiner's neighbour evicted before the join is decided is refused by design: keep the
    # evicted process's agents out of the joiner's neighbours.
    for e in plan["events"]:
        if e["kind"] == "join" and spared & set(e["neighbours"]):
            e["neighbours"] = sorted(rng.sample([i for i in range(N) if i not in spared], 2))
    return plan


def draw_move(rng, plan, iterations, edges):
    """The mover (id, after iteration T, its new neighbours) or None: an agent of a process of
    its own, not the leaver, one of its neighbours replaced by a non-neighbour."""
    hosted = {i for h in plan["hosts"] for i in h}
    leaver = plan["leaver"][0] if plan["leaver"] else None
    if rng.random() >= 0.4:
        return None
    i = rng.choice([i for i in range(N) if i not in hosted and i != leaver])
    ns = sorted({b for a, b in edges if a == i} | {a for a, b in edges if b == i})
    others = [j for j in range(N) if j != i and j not in ns]
    ns[rng.randrange(len(ns))] = rng.choice(others)
    return (i, rng.randint(iterations // 10, iterations // 2), sorted(ns))


def draw_extras(args, k, plan):
    """The faults of the options and of the leaver and the joiner, each from a stream of its
    own (so the draws of draw_schedule for a seed stay what they were): timed events merged
    into plan["events"], and what happens to the leaver (plan["leaver_fate"])."""
    extra = []
    if args.partitions:
        rng = random.Random(f"nemesis-partition-{args.seed}-{k}")
        for _ in range(rng.randint(1, 2)):
            extra.append({"kind": "partition", "at": round(rng.uniform(0.3, 8.0), 3), "host": rng.randint(1, HOSTS),
                          "for": round(rng.uniform(0.3, 1.2), 3)})
    if args.served:
        # A tabular model serves the agents of its file: a new id has no tables (refused by
        # the model, naming the agent), so no live join with --served.
        plan["events"] = [e for e in plan["events"] if e["kind"] != "join"]
        rng = random.Random(f"nemesis-model-{args.seed}-{k}")
        for _ in range(rng.randint(1, 2)):
            extra.append({"kind": "model", "at": round(rng.uniform(0.3, 8.0), 3), "down": round(rng.uniform(0.1, 0.8), 3)})
    rng = random.Random(f"nemesis-lj-{args.seed}-{k}")
    plan["leaver_fate"] = None
    if plan["leaver"]:
        # dies: exits after its last iteration, before its final status (the test fault
        # DSCP_FAULT_EXIT_BEFORE_FINAL_STATUS), restarted or gone for good (the env-server
        # gives its status up after --evict-after); killed: SIGKILLed just after it left
        # (its status sent or not), restarted.
        fate = rng.choice([None, "dies", "killed"])
        if fate == "dies":
            plan["leaver_fate"] = {"kind": "dies", "restart": rng.random() < 0.5, "down": round(rng.uniform(0.1, 0.8), 3)}
        elif fate == "killed":
            plan["leaver_fate"] = {"kind": "killed", "after": round(rng.uniform(0.0, 0.03), 3), "down": round(rng.uniform(0.1, 0.8), 3)}
    for e in [e for e in plan["events"] if e["kind"] == "join"]:
        if rng.random() < 0.5:
            extra.append({"kind": "joiner", "at": round(e["at"] + rng.uniform(0.1, 2.0), 3), "down": round(rng.uniform(0.1, 0.8), 3)})
    plan["events"] = sorted(plan["events"] + extra, key=lambda e: e["at"])


def connected(edges, gone):
    """Whether the paper graph without the agents `gone` is connected."""
    left = [i for i in range(N) if i not in gone]
    seen, todo = {left[0]}, [left[0]]
    while todo:
        v = todo.pop()
        for a, b in edges:
            for x, y in ((a, b), (b, a)):
                if x == v and y not in gone and y not in seen:
                    seen.add(y)
                    todo.append(y)
    return len(seen) == len(left)


def draw_script(args, k, plan, edges):
    """A membership schedule in the scenario (its own stream; in 30% of the trials): one agent
    of a process of its own, touched by no other draw, leaves at iteration A and comes back at
    B with its edges, so the kills, pauses and partitions land under a schedule. Only where
    the graph stays connected without it, the leaver and the evicted agent."""
    rng = random.Random(f"nemesis-script-{args.seed}-{k}")
    if rng.random() >= 0.3:
        return None
    busy = {i for h in plan["hosts"] for i in h}
    busy |= {plan["leaver"][0]} if plan["leaver"] else set()
    busy |= {plan["mover"][0]} | set(plan["mover"][2]) if plan["mover"] else set()
    for e in plan["events"]:
        busy |= set(e.get("neighbours", [])) | ({e["agent"]} if e["kind"] == "evict" else set())
    free = [i for i in range(N) if i not in busy]
    if not free:
        return None
    x = rng.choice(free)
    gone = {x} | ({plan["leaver"][0]} if plan["leaver"] else set())
    gone |= {e["agent"] for e in plan["events"] if e["kind"] == "evict"}
    if not connected(edges, gone):
        return None
    out = rng.randint(args.iterations // 10, args.iterations // 3)
    back = out + rng.randint(10, args.iterations // 4)
    mine = [[a, b] for a, b in edges if x in (a, b)]
    return {"agent": x, "changes": [{"at": out, "leave": [x]}, {"at": back, "join": [{"id": x, "edges": mine}]}]}


def parse_ids(text):
    """`dscp hosts`' ids (`0-1,4-5`) as a list."""
    ids = []
    for part in text.split(","):
        a, _, b = part.partition("-")
        ids += list(range(int(a), int(b or a) + 1))
    return ids


def tls_placement(bins, scenario):
    """The agent hosts `dscp-acl --hosts HOSTS` writes identities for (`dscp hosts`)."""
    out = subprocess.run([os.path.join(bins, "dscp"), "hosts", scenario, "--hosts", str(HOSTS)],
                         capture_output=True, text=True, check=True).stdout
    return [parse_ids(line.split()[1]) for line in out.splitlines() if line.strip()]


def run_trial(args, k, folder):
    rng = random.Random(f"nemesis-{args.seed}-{k}")
    shutil.rmtree(folder, ignore_errors=True)
    os.makedirs(os.path.join(folder, "state"))
    bins = os.path.join(args.target, "release")
    paper = os.path.join(ROOT, "scenarios/paper-path-planning.json")
    plan = draw_schedule(rng, args.iterations, args.hosts, tls_placement(bins, paper) if args.tls else None)
    sc = json.load(open(paper))
    sc["iterations"] = args.iterations
    plan["mover"] = draw_move(random.Random(f"nemesis-move-{args.seed}-{k}"), plan, args.iterations, sc["graph"]["edges"])
    draw_extras(args, k, plan)
    plan["script"] = draw_script(args, k, plan, sc["graph"]["edges"])
    if plan["script"]:
        sc["membership"] = plan["script"]["changes"]
    scenario = os.path.join(folder, "scenario.json")
    json.dump(sc, open(scenario, "w"), indent=1)
    fault_seed = rng.randrange(1 << 30)
    net = nemesis_net.Hosts(f"nm{os.getpid() % 1000}", HOSTS, 20 + os.getpid() % 200) if args.partitions else None
    try:
        return deploy(args, k, folder, plan, fault_seed, scenario, net)
    finally:
        if net:
            net.close()


def deploy(args, k, folder, plan, fault_seed, scenario, net):
    """Runs the trial's deployment under its schedule, then checks it."""
    bins = os.path.join(args.target, "release")
    run = f"nemesis-{k}"
    on = (lambda h: net.prefix(h)) if net else (lambda h: [])
    host_of = lambda ids: 1 + ids[0] % HOSTS  # the network host of an agent process
    endpoint = f"{'tls' if args.tls else 'tcp'}/{net.address(0) if net else '127.0.0.1'}:{7447 if net else free_port()}"
    deployed = scenario
    if args.served:
        tables, deployed = os.path.join(folder, "tables.json"), os.path.join(folder, "served.json")
        subprocess.run([os.path.join(bins, "dscp"), "tabular", scenario, "--out", tables], check=True, capture_output=True)
        subprocess.run([sys.executable, os.path.join(ROOT, "tools/serve_model.py"), "scenario", tables, "--out", deployed],
                       check=True, capture_output=True)
    common = ["--scenario", deployed, "--run", run]
    config = lambda name: []
    if args.tls:
        acl = os.path.join(folder, "acl")
        subprocess.run([os.path.join(bins, "dscp-acl"), "--scenario", deployed, "--run", run, "--listen", endpoint,
                        "--connect", endpoint, "--tls", "--spares", "1", "--movable", "--hosts", str(HOSTS), "--out", acl],
                       check=True, capture_output=True)
        config = lambda name: ["--config", os.path.join(acl, f"{name}.json5")]
    faults = (lambda s: FAULTS + ["--fault-seed", str(fault_seed + s)]) if plan["faults"] else (lambda s: [])
    results = os.path.join(folder, "results")
    env = Proc("env-server", on(0) + [os.path.join(bins, "env-server")] + common +
               ["--listen", endpoint, "--out", results, "--monitor-every", str(MONITOR_EVERY),
                "--evict-after", str(EVICT_AFTER)] + config("env-server") + faults(0), folder)
    model = None
    if args.served:
        model = Proc("model", on(0) + [sys.executable, os.path.join(ROOT, "tools/serve_model.py"), "--connect", endpoint,
                                       "--run", run, "tabular", tables], folder)

    def agent_proc(i, extra, env_vars=None):
        command = on(host_of([i])) + [os.path.join(bins, "agent"), "--id", str(i)] + common + [
            "--connect", endpoint, "--state", os.path.join(folder, "state", f"agent-{i}.json")] + extra + config(f"agent-{i}") + faults(100 + i)
        p = Proc(f"agent {i}", command, folder, env_vars)
        p.ids = [i]
        return p
    agents = {}  # id -> its process (an agent host's for each of its agents)
    for h in plan["hosts"]:
        ids = ",".join(map(str, h))
        host = Proc(f"agent host {ids}", on(host_of(h)) + [os.path.join(bins, "agent"), "--ids", ids] + common +
                    ["--connect", endpoint, "--state", os.path.join(folder, "state")] + config(f"host-h{h[0]}") + faults(100 + h[0]), folder)
        host.ids = h
        for i in h:
            agents[i] = host
    lf = plan["leaver_fate"]
    for i in (i for i in range(N) if i not in agents):
        extra, env_vars = [], {}
        if plan["leaver"] and plan["leaver"][0] == i:
            extra = ["--leave-at", str(plan["leaver"][1])]
            if lf and lf["kind"] == "dies":
                env_vars[EXIT_BEFORE_STATUS] = "1"
        if plan["mover"] and plan["mover"][0] == i:
            extra += ["--move-at", str(plan["mover"][1]), "--move-to", ",".join(map(str, plan["mover"][2]))]
        agents[i] = agent_proc(i, extra, env_vars)
    unique = lambda ps: list({id(p): p for p in ps}.values())
    fates = {"kills": 0, "restarts": 0, "env_restarts": 0, "pauses": 0, "evicted": None, "joined": None,
             "left": plan["leaver"][0] if plan["leaver"] else None, "skipped": 0, "moved": None,
             "restarted": set(), "partitions": 0, "model_restarts": 0, "leaver": None, "missing": []}
    leaver = agents[plan["leaver"][0]] if plan["leaver"] else None
    watching = [lf is not None]

    def watch_leaver():
        """The leaver's fate, once its moment has come (it is not timed: it follows the leave)."""
        if not watching[0]:
            return
        if lf["kind"] == "dies":
            if leaver.alive():
                return
            watching[0] = False
            fates["leaver"] = f"died before its final status (exit {leaver.p.returncode})"
            if lf["restart"]:
                time.sleep(lf["down"])
                del leaver.env[EXIT_BEFORE_STATUS]
                if env.alive():
                    leaver.start()
                    fates["leaver"] += ", restarted"
                    fates["restarted"].add(leaver.ids[0])
            else:
                fates["missing"] = list(leaver.ids)
        elif "leaves the run after iteration" in leaver.this_log():
            watching[0] = False
            time.sleep(lf["after"])
            if not leaver.alive():
                # Released and ended cleanly (its checkpoint removed): a process that ended is
                # not started again (that would be a new agent in a run that has begun).
                fates["leaver"] = f"ended (exit {leaver.p.returncode}) before the kill"
                return
            leaver.kill()
            fates["kills"] += 1
            time.sleep(lf["down"])
            if env.alive():  # once the run is over there is nobody to resume for
                leaver.start()
                fates["restarts"] += 1
                fates["restarted"].add(leaver.ids[0])
            fates["leaver"] = "killed after leaving" + (", restarted" if leaver.alive() else "")

    def wait_until(when):
        while time.time() < when:
            watch_leaver()
            time.sleep(0.02)

    # The schedule's clock starts with the run's first progress line.
    deadline = time.time() + 60
    while "env-server: iteration" not in env.logs():
        if time.time() > deadline or not env.alive():
            return plan, fates, ["the run did not start"], folder
        time.sleep(0.05)
    t0 = time.time()
    for e in plan["events"]:
        wait_until(t0 + e["at"])
        if not env.alive() and e["kind"] != "env":
            fates["skipped"] += 1  # the run is over
            continue
        kind = e["kind"]
        if kind in ("kill", "env"):
            victims = unique(agents[i] for i in e.get("agents", []) if agents[i].alive())
            if kind == "env" or e.get("env"):
                victims.append(env)
            if not victims or not env.alive():
                fates["skipped"] += 1
                continue
            for p in victims:
                p.signal(signal.SIGKILL)
            for p in victims:
                p.p.wait()
            time.sleep(e["down"])
            for p in victims:
                p.start()
            fates["kills"] += len(victims)
            fates["restarts"] += len(victims)
            fates["restarted"] |= {i for p in victims for i in p.ids}
            fates["env_restarts"] += int(env in victims)
        elif kind == "pause":
            victims = unique(agents[i] for i in e["agents"] if agents[i].alive()) + ([env] if e["env"] else [])
            for p in victims:
                p.signal(signal.SIGSTOP)
            time.sleep(e["for"])
            for p in victims:
                p.signal(signal.SIGCONT)
            fates["pauses"] += len(victims)
        elif kind == "evict":
            agents[e["agent"]].kill()
            fates["evicted"] = agents[e["agent"]].ids
            fates["kills"] += 1
        elif kind == "join":
            agents[JOINER] = agent_proc(JOINER, ["--join", "--neighbours", ",".join(map(str, e["neighbours"]))])
            fates["joined"] = JOINER
        elif kind == "joiner":
            if JOINER not in agents or not agents[JOINER].alive():
                fates["skipped"] += 1
                continue
            agents[JOINER].kill()
            time.sleep(e["down"])
            agents[JOINER].start()
            fates["kills"] += 1
            fates["restarts"] += 1
            fates["restarted"].add(JOINER)
        elif kind == "partition":
            net.cut(e["host"])
            time.sleep(e["for"])
            net.heal(e["host"])
            fates["partitions"] += 1
        elif kind == "model":
            model.kill()
            time.sleep(e["down"])
            model.start()
            fates["model_restarts"] += 1
    end = time.time() + args.timeout
    while watching[0] and env.alive() and time.time() < end:
        wait_until(time.time() + 0.1)
    failures = []
    try:
        env.p.wait(timeout=max(0.1, end - time.time()))
    except subprocess.TimeoutExpired:
        pass  # (reported below)
    # An agent the schedule took away otherwise (killed and restarted, paused, its host cut
    # off) may have been gone for --evict-after all the same, as the env-server saw it (a
    # restart during a partition connects after TCP's backoff): evicted, it is refused when
    # it comes back (exit 1). Any other eviction is a failure.
    exposed = set(fates["restarted"])
    for e in plan["events"]:
        if e["kind"] == "pause":
            exposed |= set(e["agents"])
        elif e["kind"] == "partition":
            exposed |= {i for i, p in agents.items() if host_of(p.ids) == e["host"]}
    fates["also_evicted"] = []
    for i in sorted(evictions(results) - set(fates["evicted"] or [])):
        if i in exposed:
            fates["also_evicted"].append(i)
        else:
            failures.append(f"the env-server evicted agent {i}, which the schedule never killed, paused or cut off")
    gone = (fates["evicted"] or []) + fates["missing"] + fates["also_evicted"]
    if leaver is not None and not leaver.alive() and fates["leaver"] == "killed after leaving":
        gone.append(leaver.ids[0])  # killed when the run was over: no exit status to check
    procs = [env] + unique(p for i, p in agents.items() if i not in gone)
    want = {id(leaver): 9} if fates["missing"] else {}
    refused = {id(agents[i]) for i in fates["also_evicted"]}
    want.update({k: 1 for k in refused})
    for p in [env] + unique(agents.values()):
        if id(p) in want or p in procs:
            try:
                code = p.p.wait(timeout=max(0.1, end - time.time()))
            except subprocess.TimeoutExpired:
                failures.append(f"{p.name} still runs {args.timeout} s after the schedule (a hang)")
                continue
            if code != want.get(id(p), 0):
                failures.append(f"{p.name} exited {code}, not {want.get(id(p), 0)}: {last_error(p.logs())}")
            elif id(p) in refused and "a comeback under this id is refused" not in p.logs():
                failures.append(f"{p.name} exited 1, but not refused as evicted: {last_error(p.logs())}")
    for p in [env] + unique(agents.values()) + ([model] if model else []):
        if p.alive():
            p.kill()
    if failures:
        return plan, fates, failures, folder
    return plan, fates, check(args, plan, fates, scenario, results, folder, [env] + unique(agents.values())), folder


def evictions(results):
    """The ids the env-server evicted (the causes of membership.jsonl's epochs)."""
    log = os.path.join(results, "membership.jsonl")
    out = set()
    for line in (open(log).read().splitlines() if os.path.exists(log) else []):
        for ids in re.findall(r"evicted \[([\d, ]+)\]", json.loads(line).get("cause", "")):
            out |= {int(i) for i in ids.split(",")}
    return out


def last_error(text):
    lines = [l for l in text.splitlines() if "ERROR" in l or "error" in l.lower()]
    return (lines[-1] if lines else (text.splitlines() or [""])[-1])[-300:]


def check(args, plan, fates, scenario, results, folder, procs):
    failures = []
    for f in ("config.json", "metrics.csv", "final_theta.json", "summary.json"):
        if not os.path.exists(os.path.join(results, f)):
            failures.append(f"the run folder lacks {f}")
    if failures:
        return failures
    log = os.path.join(results, "membership.jsonl")
    epochs = [json.loads(l) for l in open(log)] if os.path.exists(log) else []
    removed, added = set(), set()
    for a, b in zip(epochs, epochs[1:]):
        removed |= set(a["members"]) - set(b["members"])
        added |= set(b["members"]) - set(a["members"])
    scripted = {plan["script"]["agent"]} if plan["script"] else set()  # out, then back
    want_removed = (set(fates["evicted"] or []) | set(fates["also_evicted"]) | scripted
                    | ({fates["left"]} if fates["left"] is not None else set()))
    want_added = ({fates["joined"]} if fates["joined"] is not None else set()) | scripted
    if removed != want_removed or added != want_added:
        failures.append(f"membership.jsonl removes {sorted(removed)} and adds {sorted(added)}; the schedule "
                        f"removed {sorted(want_removed)} and added {sorted(want_added)}")
    if plan["mover"]:
        i = plan["mover"][0]
        decided = any("changed their neighbours" in e.get("cause", "") and f"[{i}]" in e["cause"] for e in epochs)
        text = procs[0].logs()
        refused = f"refused agent {i}'s request to change its neighbours" in text
        fates["moved"] = i if decided else ("refused" if refused else "not asked")
        # Not asked: the mover was evicted, or the run ended, before its iteration T. A mover
        # restarted after its move asks again (its --move-at), which may be refused then.
        if decided and refused and i not in fates["restarted"]:
            failures.append(f"agent {i}'s move was both decided and refused, and it was never restarted")
    replay = os.path.join(folder, "replay")
    cmd = [os.path.join(args.target, "release", "dscp"), "run", scenario, "--eval-every", str(MONITOR_EVERY), "--out", replay]
    if epochs:
        cmd += ["--membership", log]
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    if r.returncode != 0:
        return failures + [f"the replay failed: {r.stderr.strip()[-300:]}"]
    bits = lambda path: [[float.hex(x) for x in row] for row in json.load(open(os.path.join(path, "final_theta.json")))["theta"]]
    deployed, local = bits(results), bits(replay)
    gone = (fates["evicted"] or []) + fates["missing"] + fates["also_evicted"]
    differ = [i for i in range(len(local)) if i not in gone and (i >= len(deployed) or deployed[i] != local[i])]
    if differ:
        failures.append(f"final theta of agents {differ} differs from the replay's")
    missing = json.load(open(os.path.join(results, "summary.json"))).get("final_status_missing", [])
    if sorted(missing) != sorted(fates["missing"]):
        failures.append(f"summary.json gives up the final status of {missing}; the schedule killed {fates['missing']} before it")
    # Every column but the wall time; with a served model J and grad_norm too (the exact J
    # and gradient of a served model do not exist: NaN, while the replay runs the built-in one).
    skip = {1, 2, 4} if args.served else {4}
    rows = lambda path: {l.split(",")[0]: [x for c, x in enumerate(l.split(",")) if c not in skip]
                         for l in open(os.path.join(path, "metrics.csv")).read().splitlines()[1:]}
    dm, lm = rows(results), rows(replay)
    bad = [t for t, row in dm.items() if lm.get(t) != row]
    if bad:
        failures.append(f"metrics.csv rows of iterations {bad[:5]} differ from the replay's")
    if len(dm) + (1 if fates["evicted"] is not None or fates["also_evicted"] else 0) < len(lm):
        failures.append(f"{len(dm)} metrics rows deployed, {len(lm)} replayed")
    fates["rows"] = len(dm)
    rejected = [l for p in procs for l in p.logs().splitlines() if "rejected input" in l]
    dropped = json.load(open(os.path.join(results, "summary.json"))).get("dropped", 0)
    if rejected or dropped:
        failures.append(f"{max(len(rejected), dropped)} inputs rejected, e.g. {rejected[0][-200:] if rejected else ''}")
    fates["injected"] = injected(procs)
    return failures


def injected(procs):
    """The message faults the processes report (`faults injected: L lost, D duplicated, H delayed`)."""
    total = [0, 0, 0]
    for p in procs:
        for line in p.logs().splitlines():
            if "faults injected: " not in line:
                continue
            rest = line.split("faults injected: ")[1]
            for k, what in enumerate(("lost", "duplicated", "delayed")):
                for part in rest.replace(";", ",").split(","):
                    if what in part and part.split()[0].isdigit():
                        total[k] += int(part.split()[0])
    return total


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--first", type=int, default=0, help="the first trial's number (to run one again)")
    ap.add_argument("--iterations", type=int, default=300)
    ap.add_argument("--timeout", type=float, default=240.0, help="seconds the processes get to end after the schedule")
    ap.add_argument("--out", default=os.path.join(ROOT, "results", "nemesis"))
    ap.add_argument("--target", default=os.environ.get("CARGO_TARGET_DIR", os.path.join(ROOT, "target")))
    ap.add_argument("--keep", action="store_true", help="keep the folders of trials that pass")
    ap.add_argument("--hosts", action="store_true", help="in half the trials two agent hosts of 3 agents each (`agent --ids`) beside single-agent processes")
    ap.add_argument("--tls", action="store_true", help="every link TLS with mutual authentication and ACL (`dscp-acl --tls` per trial)")
    ap.add_argument("--served", action="store_true", help="the model served by tools/serve_model.py, SIGKILLed and restarted")
    ap.add_argument("--partitions", action="store_true", help="processes on network hosts (namespaces, root), one cut off for a while")
    args = ap.parse_args()
    if args.tls and args.served:
        ap.error("--tls and --served: dscp-acl writes no identity for a served model (run them apart)")
    if args.partitions and os.geteuid() != 0:
        ap.error("--partitions needs root (network namespaces: ip netns)")
    total = {"kills": 0, "restarts": 0, "env_restarts": 0, "pauses": 0, "evictions": 0, "joins": 0, "leaves": 0,
             "moves": 0, "scripted": 0, "partitions": 0, "model_restarts": 0, "leaver_faults": 0, "also_evicted": 0,
             "lost": 0, "duplicated": 0, "delayed": 0}
    failed = []
    started = time.time()
    for k in range(args.first, args.first + args.trials):
        folder = os.path.join(args.out, f"trial-{k}")
        t = time.time()
        plan, fates, failures, folder = run_trial(args, k, folder)
        inj = fates.get("injected", [0, 0, 0])
        for key in ("kills", "restarts", "env_restarts", "pauses", "partitions", "model_restarts"):
            total[key] += fates[key]
        total["leaver_faults"] += fates["leaver"] is not None
        total["scripted"] += plan["script"] is not None
        total["evictions"] += fates["evicted"] is not None
        total["also_evicted"] += len(fates.get("also_evicted", []))
        total["joins"] += fates["joined"] is not None
        total["leaves"] += fates["left"] is not None
        total["moves"] += isinstance(fates["moved"], int)
        for key, n in zip(("lost", "duplicated", "delayed"), inj):
            total[key] += n
        what = ((f"hosts {plan['hosts']}, " if plan["hosts"] else "") +
                f"{fates['kills']} killed ({fates['env_restarts']} env-server restarts), {fates['pauses']} paused, "
                f"evicted {fates['evicted']}, "
                + (f"also evicted {fates['also_evicted']} (gone --evict-after), " if fates.get("also_evicted") else "")
                + f"joined {fates['joined']}, left {fates['left']}, moved {fates['moved']}, "
                + (f"leaver {fates['leaver']}, " if fates["leaver"] else "")
                + (f"scripted {plan['script']['changes'][0]['leave']} out {plan['script']['changes'][0]['at']}-"
                   f"{plan['script']['changes'][1]['at']}, " if plan["script"] else "")
                + (f"{fates['partitions']} partitions, " if args.partitions else "")
                + (f"model restarted {fates['model_restarts']}x, " if args.served else "") +
                f"messages {inj[0]} lost {inj[1]} copied {inj[2]} delayed")
        verdict = "ok" if not failures else "FAILED: " + "; ".join(failures)
        print(f"trial {k} (seed {args.seed}): {what}; {time.time() - t:.1f} s: {verdict}", flush=True)
        if failures:
            failed.append(k)
            flags = "".join(f" --{f}" for f in ("hosts", "tls", "served", "partitions") if getattr(args, f))
            print(f"  again: launch/nemesis.sh --seed {args.seed} --first {k} --trials 1 --iterations {args.iterations}{flags}"
                  f" (folder {folder})", flush=True)
        elif not args.keep:
            shutil.rmtree(folder, ignore_errors=True)
    faults = sum(total[k] for k in ("kills", "pauses", "evictions", "joins", "leaves", "moves", "scripted", "partitions", "model_restarts",
                                    "lost", "duplicated", "delayed"))
    print(f"nemesis: {args.trials} trials in {time.time() - started:.0f} s, {len(failed)} failed {failed}; faults: "
          + ", ".join(f"{v} {k}" for k, v in total.items()) + f" ({faults} in all)", flush=True)
    sys.exit(1 if failed else 0)


if __name__ == "__main__":
    main()
