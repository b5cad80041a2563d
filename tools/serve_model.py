#!/usr/bin/env python3
"""Serve a DSCP transition model over Zenoh (eclipse-zenoh), for an env-server whose scenario
says `"environment": {"kind": "served", ...}`. docs/PROBLEMS.md, "Bring your own problem".

The env-server keeps the protocol (join barrier, lockstep, resends, checkpoints, results) and
every random draw; the model answers three queries on `<prefix>/<run>/model/<kind>`:

  info   {run, scenario, n_agents, edges, kappa_r, params} -> {n_agents, n_states, n_actions}
  reset  {iteration, step: 0, states: [], actions: [], uniforms}
         -> {next: s_0, used}
  step   {iteration, step, states: s_tau, actions: a_tau, uniforms}
         -> {rewards: r_tau, next: s_{tau+1}, used}

A model over states that are not enumerable (the scenario gives `"n_features": F` instead of
`n_states`) holds its states: it answers info with `n_features` instead of `n_states`, gets no
`states` in step queries, and answers `features` (phi_i(s_i), F numbers per agent) instead of
`next`. `tabular --vectors FILE` serves FILE so, answering the rows of FILE's feature matrix
(`features`: {"matrix": ...} or {"matrices": ...}) for the states it holds.

Under membership changes every reset and step also carries `epoch` ({first, members, edges})
and `universe` (U, the number of ids): the reward scopes come from those edges, and states,
actions and the answer cover ids 0..U (an id that is not a member is isolated).

`uniforms` are the next draws of the env-server's keyed random stream, in [0, 1); the model
uses a prefix of them, in order, and says how many (`used`). With them the model is
deterministic: a crash of the env-server replays the same answers, and a model that spends
one uniform per random outcome by inverse CDF (below) is bit-identical to the built-in one.

A model is any object with `info(hello)`, `reset(query)` and `step(query)` returning those
dicts; `serve(model, ...)` answers for it. Raise an exception to answer with an error (the
env-server stops the run and prints it).

    python3 tools/serve_model.py --connect tcp/127.0.0.1:7447 --run RUN tabular FILE
    launch/local.sh --scenario SERVED.json --model "python3 tools/serve_model.py tabular FILE"

serves the tabular scenario FILE (`dscp tabular` writes any built-in pairwise scenario so;
tools/tabular.py writes one from NumPy arrays). `--misbehave` makes it fail on purpose, for
tests: `late:SECONDS` (answers steps that late), `short` (one reward missing), `error`,
`crash:K` (the process dies at its K-th step question, unanswered), `crash-reset:K` (at its K-th
reset question), `drop:K` and `drop-reset:K` (that question is dropped unanswered, as by a model
killed while it answers, and the process serves on).
"""

import argparse
import json
import os
import sys
import threading
import time


def inverse_cdf(u, dist):
    """The outcome of uniform u over [(outcome, probability), ...] in order: rng::inverse_cdf."""
    acc = 0.0
    for o, p in dist:
        acc += p
        if u < acc:
            return o
    return dist[-1][0]


class Draws:
    """Hands out the offered uniforms in order and counts them (the reply's `used`)."""

    def __init__(self, uniforms):
        self.uniforms, self.used = uniforms, 0

    def outcome(self, dist):
        # A single outcome spends no draw, as the built-in models do.
        if len(dist) == 1:
            return dist[0][0]
        u = self.uniforms[self.used]
        self.used += 1
        return inverse_cdf(u, dist)


def _nonzero(row):
    return [(s, float(p)) for s, p in enumerate(row) if p > 0.0]


class TabularModel:
    """A `"kind": "tabular"` environment (env::tabular), answered the way the Rust one draws."""

    def __init__(self, scenario_path, vectors=False):
        with open(scenario_path) as f:
            sc = json.load(f)
        env = sc["environment"]
        if env.get("kind") != "tabular":
            raise SystemExit(f"{scenario_path}: environment.kind is {env.get('kind')!r}, expected 'tabular'")
        self.env, self.path = env, scenario_path
        self.S, self.A = env["n_states"], env["n_actions"]
        # --vectors: answer phi_i(s_i), rows of the scenario's feature matrices, and hold s.
        self.phi, self.held = (feature_matrices(sc, scenario_path) if vectors else None), None

    def _answer(self, reply):
        if self.phi is None:
            return reply
        self.held = reply.pop("next")
        phi = self.phi
        reply["features"] = [phi[i if len(phi) > 1 else 0][s] for i, s in enumerate(self.held)]
        return reply

    def _table(self, i, key):
        agents = self.env.get("agents") or []
        own = agents[i].get(key) if i < len(agents) else None
        table = own if own is not None else self.env.get(key)
        if table is None and key != "pairwise":
            raise ValueError(f"{self.path}: no table `{key}` for agent {i} (its file has agents 0..{len(agents) - 1}"
                             f" and no shared `{key}`): a tabular model serves the agents of its file")
        return table

    def info(self, hello):
        self.kr, self.hello = hello["kappa_r"], (hello["n_agents"], hello["edges"])
        self.key = None
        self._graph(None, *self.hello)
        if self.phi is not None:
            return {"n_agents": self.n, "n_features": len(self.phi[0][0]), "n_actions": self.A}
        return {"n_agents": self.n, "n_states": self.S, "n_actions": self.A}

    def _epoch(self, q):
        # Under membership changes every query says its epoch (members, edges) and the number
        # of ids U; otherwise the graph is the one of `info`.
        e = q.get("epoch")
        if e is None:
            self._graph(None, *self.hello)
        else:
            self._graph((q["universe"], tuple(map(tuple, e["edges"]))), q["universe"], e["edges"])

    def _graph(self, key, n, edges):
        if key == self.key and hasattr(self, "scope"):
            return
        self.key, kr = key, self.kr
        adj = [[] for _ in range(n)]
        for i, j in edges:
            adj[i].append(j)
            adj[j].append(i)
        # N^{kappa_r}_i, sorted: the order in which env::pairwise_reward adds the terms.
        self.scope = []
        for i in range(n):
            seen, frontier = {i}, [i]
            for _ in range(kr):
                frontier = [k for v in frontier for k in adj[v] if k not in seen]
                seen.update(frontier)
            self.scope.append(sorted(seen))
        self.initial = [_nonzero(self._table(i, "initial")) for i in range(n)]
        self.transition = [
            [[_nonzero(row) for row in by_a] for by_a in self._table(i, "transition")] for i in range(n)
        ]
        self.unary = [self._table(i, "unary") for i in range(n)]
        pairs = {(p["i"], p["j"]): p["v"] for p in self.env.get("pairs", [])}
        shared = self.env.get("pairwise")
        self.pair = [{j: pairs.get((i, j), shared) for j in self.scope[i] if j != i} for i in range(n)]
        self.n = n

    def reset(self, q):
        self._epoch(q)
        d = Draws(q["uniforms"])
        return self._answer({"next": [d.outcome(self.initial[i]) for i in range(self.n)], "used": d.used})

    def step(self, q):
        self._epoch(q)
        s = q["states"] if self.phi is None else self.held
        a, d = q["actions"], Draws(q["uniforms"])
        rewards = []
        for i in range(self.n):
            r = self.unary[i][s[i]][a[i]]
            for j in self.scope[i]:
                if j != i:
                    v = self.pair[i][j]
                    # An absent table adds 0.0, as the Rust one does (it keeps the sign of zero).
                    r += v[s[i]][a[i]][s[j]][a[j]] if v is not None else 0.0
            rewards.append(r)
        nxt = [d.outcome(self.transition[i][s[i]][a[i]]) for i in range(self.n)]
        return self._answer({"rewards": rewards, "next": nxt, "used": d.used})


def feature_matrices(sc, path):
    """The scenario's `features`: one |S| x F matrix per agent, or one shared ([matrix])."""
    f = sc.get("features")
    if isinstance(f, dict) and "matrix" in f:
        return [f["matrix"]]
    if isinstance(f, dict) and "matrices" in f:
        return f["matrices"]
    raise SystemExit(f"{path}: --vectors needs a field `features` with a `matrix` or `matrices`, got {f!r}")


def serve(model, connect, prefix="dscp", run="paper", config=None, misbehave=None, quiet=False, open_timeout=30.0):
    """Answers the env-server's model queries for `model` until interrupted."""
    import zenoh  # here: the rest of this module (network_args, Draws) works without it
    conf = zenoh.Config.from_file(config) if config else zenoh.Config()
    if not config:
        conf.insert_json5("mode", json.dumps("client"))
        conf.insert_json5("scouting/multicast/enabled", "false")
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(connect))
    key = f"{prefix}/{run}/model/*"
    answered, steps, resets, greeted = [0], [0], [0], [False]

    def on_query(query):
        kind = str(query.key_expr).rsplit("/", 1)[-1]
        try:
            body = json.loads(bytes(query.payload.to_bytes())) if query.payload is not None else {}
            if kind != "info" and not greeted[0]:
                # Restarted since the hello: the env-server greets this process and asks it the
                # episode again (common::protocol::served::NOT_GREETED).
                print(f"serve_model: asked {kind} before model/info (not greeted): answered so", flush=True)
                query.reply_err(f"not greeted: this model process has not been asked model/info yet (asked {kind})")
                return
            if kind == "info":
                reply = model.info(body)
                greeted[0] = True
            elif kind == "reset":
                resets[0] += 1
                if misbehave and misbehave.startswith("crash-reset:") and resets[0] == int(misbehave.split(":", 1)[1]):
                    print(f"serve_model: crashing on purpose at reset question {resets[0]} (--misbehave)", flush=True)
                    os._exit(3)
                if misbehave == f"drop-reset:{resets[0]}":
                    print(f"serve_model: dropping reset question {resets[0]} unanswered (--misbehave)", flush=True)
                    return
                reply = model.reset(body)
            elif kind == "step":
                if misbehave == f"drop:{steps[0] + 1}":
                    steps[0] += 1
                    print(f"serve_model: dropping step question {steps[0]} unanswered (--misbehave)", flush=True)
                    return
                reply = model.step(body)
                steps[0] += 1
                if misbehave and misbehave.startswith("crash:") and steps[0] == int(misbehave.split(":", 1)[1]):
                    print(f"serve_model: crashing on purpose at step question {steps[0]} (--misbehave)", flush=True)
                    os._exit(3)
                if misbehave == "short":
                    reply["rewards"] = reply["rewards"][:-1]
                elif misbehave == "error":
                    raise ValueError("the model failed on purpose (--misbehave error)")
                elif misbehave and misbehave.startswith("late:"):
                    time.sleep(float(misbehave.split(":", 1)[1]))
            else:
                raise ValueError(f"unknown query kind {kind!r}")
            query.reply(query.key_expr, json.dumps(reply))
            answered[0] += 1
        except Exception as e:  # the env-server prints it and stops the run
            query.reply_err(f"{type(e).__name__}: {e}")

    # The router may not be up yet (or restarting): try for `open_timeout` seconds, as the
    # env-server and the agents do.
    deadline = time.time() + open_timeout
    while True:
        try:
            session = zenoh.open(conf)
            break
        except Exception as e:
            if time.time() >= deadline:
                raise SystemExit(f"serve_model: cannot open a Zenoh session within {open_timeout:.0f} s: {e}")
            time.sleep(0.1)
    queryable = session.declare_queryable(key, on_query)
    if not quiet:
        print(f"serve_model: serving {key} via {connect or config}", flush=True)
    try:
        threading.Event().wait()
    except KeyboardInterrupt:
        pass
    finally:
        queryable.undeclare()
        session.close()
        if not quiet:
            print(f"serve_model: {answered[0]} queries answered", flush=True)


def served_scenario(tabular_path, out_path, vectors=False):
    """The scenario that runs `tabular_path` as a served model: the same fields, with the
    environment replaced by `{"kind": "served", ...}` (sizes and a reward bound from the tables).
    `vectors`: a model that answers the feature vectors (`n_features`, no `features` field)."""
    with open(tabular_path) as f:
        sc = json.load(f)
    m = TabularModel(tabular_path, vectors)
    env = m.env
    tables = [env.get("unary")] + [a.get("unary") for a in env.get("agents", [])]
    u = max(max(abs(x) for row in t for x in row) for t in tables if t is not None)
    pair_tables = [env.get("pairwise")] + [p["v"] for p in env.get("pairs", [])]
    flat = lambda t: [abs(x) for a in t for b in a for c in b for x in c]
    v = max([max(flat(t)) for t in pair_tables if t is not None] or [0.0])
    n = sc["graph"].get("n") or 1000
    # |r_i| <= max|u| + (N - 1) max|v|: loose, but the env-server checks every answer by it.
    bound = u + max(n - 1, 0) * v
    sc["environment"] = {"kind": "served", "n_states": m.S, "n_actions": m.A,
                         "reward_bound": float(bound) if bound > 0 else 1.0}
    if vectors:
        del sc["environment"]["n_states"], sc["features"]
        sc["environment"]["n_features"] = len(m.phi[0][0])
    sc["description"] = f"The tables of scenario {sc['name']!r} as a served model (tools/serve_model.py tabular)"
    with open(out_path, "w") as f:
        json.dump(sc, f, indent=1)
        f.write("\n")


def network_args(ap):
    """The network flags of a model server (the env-server's and the agents' are the same)."""
    ap.add_argument("--connect", action="append", default=[], help="Zenoh endpoint, e.g. tcp/127.0.0.1:7447")
    ap.add_argument("--config", help="a Zenoh JSON5 config file (instead of the defaults)")
    ap.add_argument("--prefix", default=os.environ.get("DSCP_PREFIX", "dscp"))
    ap.add_argument("--run", default=os.environ.get("DSCP_RUN", "paper"))


def endpoints(args):
    """--connect, or (neither it nor --config given) the router launch/local.sh names."""
    if not args.connect and not args.config:
        return [os.environ.get("DSCP_CONNECT", "tcp/127.0.0.1:7447")]
    return args.connect


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    network_args(ap)
    ap.add_argument("--misbehave", help="late:SECONDS, short, error, crash:K, crash-reset:K, drop:K or drop-reset:K (tests)")
    sub = ap.add_subparsers(dest="model", required=True)
    tab = sub.add_parser("tabular", help="serve a tabular scenario file")
    tab.add_argument("file")
    tab.add_argument("--vectors", action="store_true", help="answer the rows of its feature matrix, not states")
    sc = sub.add_parser("scenario", help="write the served scenario of a tabular one, and exit")
    sc.add_argument("file")
    sc.add_argument("--out", required=True)
    sc.add_argument("--vectors", action="store_true", help="for a model that answers feature vectors")
    args = ap.parse_args()
    if args.model == "scenario":
        return served_scenario(args.file, args.out, args.vectors)
    model = TabularModel(args.file, args.vectors)
    serve(model, endpoints(args), args.prefix, args.run, args.config, args.misbehave)


if __name__ == "__main__":
    sys.exit(main())
