#!/usr/bin/env python3
"""Serve a PettingZoo parallel environment as a DSCP model over Zenoh: each agent's
observation, flattened, is its feature vector phi_i (the scenario's `"n_features": F`), each
action a discrete choice. docs/PROBLEMS.md, "A PettingZoo environment".

    python3 tools/pettingzoo_model.py scenario ENV --reward-bound R --out SCENARIO.json
    launch/local.sh --scenario SCENARIO.json --model "python3 tools/pettingzoo_model.py serve ENV"

ENV names a function that returns a `pettingzoo.ParallelEnv`: `path/to/file.py:make` or
`package.module:make`, with keyword arguments from `--kwargs JSON`. The agents of DSCP are
`env.possible_agents` in order (id i = the i-th); every observation space must be a
gymnasium Box (flattened: F numbers, the same F for all) and every action space a Discrete of
the same size. The graph is the scenario's (`--graph` writes a line, a ring or the edges of a
JSON file, [["agent_0", "agent_1"], ...] by name or id): the environment does not know it, so the rewards and transitions must respect
it (r_i a function of the states and actions of N^{kappa_r}_i, Assumption 1), which only you
can check.

How the episodes of DSCP map onto the environment:
- reset: `env.reset(seed=...)` with a seed made of the first offered uniform (`used` = 1), so
  an episode is a deterministic function of its queries: the same seed, the same run;
- step: the actions of the agents still in `env.agents`; r_i as the environment gives it;
- an agent that terminated or was truncated before the episode of DSCP ends (its length is
  T1 + T2 + 1, geometric) stays in an absorbing state: reward 0 and its last observation, as
  an episodic task is written as a discounted infinite-horizon one. Make the environment's
  own time limit (`max_cycles` and the like) long against 1 / (1 - gamma) so that this is rare.
"""

import argparse
import importlib
import importlib.util
import json
import math
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from serve_model import endpoints, network_args, serve  # noqa: E402 (beside this file)


def load_factory(name):
    """`file.py:func` or `module:func` -> the function."""
    where, _, func = name.rpartition(":")
    if not where or not func:
        raise SystemExit(f"{name!r}: expected FILE.py:FUNCTION or MODULE:FUNCTION")
    if where.endswith(".py"):
        spec = importlib.util.spec_from_file_location(os.path.basename(where)[:-3], where)
        if spec is None or not os.path.exists(where):
            raise SystemExit(f"{where}: no such file")
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
    else:
        module = importlib.import_module(where)
    if not hasattr(module, func):
        raise SystemExit(f"{where} has no function {func!r}")
    return getattr(module, func)


class ParallelModel:
    """A `pettingzoo.ParallelEnv` answering the model queries with feature vectors."""

    def __init__(self, make, kwargs):
        from gymnasium import spaces

        self.spaces = spaces
        self.env = make(**kwargs)
        self.agents = list(self.env.possible_agents)
        if not self.agents:
            raise SystemExit("the environment has no possible_agents")
        sizes, actions = set(), set()
        for i, a in enumerate(self.agents):
            obs, act = self.env.observation_space(a), self.env.action_space(a)
            if not isinstance(obs, spaces.Box):
                raise SystemExit(f"agent {i} ({a!r}): observation space {obs} is not a Box: DSCP reads it as a feature vector")
            if not isinstance(act, spaces.Discrete) or act.start != 0:
                raise SystemExit(f"agent {i} ({a!r}): action space {act} is not a Discrete(n) from 0")
            sizes.add(spaces.flatdim(obs))
            actions.add(int(act.n))
        if len(sizes) != 1 or len(actions) != 1:
            raise SystemExit(f"the agents' observations flatten to {sorted(sizes)} numbers and their action spaces have {sorted(actions)} actions: DSCP needs one F and one |A|")
        self.F, self.A = sizes.pop(), actions.pop()
        self.last = None

    def info(self, hello):
        if hello["n_agents"] != len(self.agents):
            raise ValueError(f"the scenario has {hello['n_agents']} agents, the environment {len(self.agents)} (possible_agents {self.agents})")
        return {"n_agents": len(self.agents), "n_features": self.F, "n_actions": self.A}

    def _phi(self, i, obs):
        a = self.agents[i]
        x = self.spaces.flatten(self.env.observation_space(a), obs).astype(float)
        if not all(math.isfinite(v) for v in x):
            raise ValueError(f"agent {i} ({a!r}): a non-finite observation {list(x)}")
        return [float(v) for v in x]

    def _refuse_epochs(self, q):
        if q.get("epoch") is not None:
            raise ValueError("a PettingZoo environment has a fixed set of agents: membership changes are not supported")

    def reset(self, q):
        self._refuse_epochs(q)
        seed = int(q["uniforms"][0] * 2**31)
        obs, _ = self.env.reset(seed=seed)
        self.last = [self._phi(i, obs[a]) for i, a in enumerate(self.agents)]
        return {"features": list(self.last), "used": 1}

    def step(self, q):
        self._refuse_epochs(q)
        live = set(self.env.agents)
        acts = {a: int(q["actions"][i]) for i, a in enumerate(self.agents) if a in live}
        rewards = [0.0] * len(self.agents)
        if acts:
            obs, rew, _, _, _ = self.env.step(acts)
            for i, a in enumerate(self.agents):
                if a in acts:
                    rewards[i] = float(rew.get(a, 0.0))
                if a in obs:
                    self.last[i] = self._phi(i, obs[a])
        # Agents that are done stay absorbed: reward 0, their last observation.
        # A copy: the next step replaces entries of self.last.
        return {"rewards": rewards, "features": list(self.last), "used": 0}


def graph_spec(kind, agents):
    """`line`, `ring`, or a JSON file of edges [[u, v], ...], u and v agent names or ids."""
    n = len(agents)
    if kind == "line":
        return {"kind": "edges", "n": n, "edges": [[i, i + 1] for i in range(n - 1)]}
    if kind == "ring":
        return {"kind": "edges", "n": n, "edges": [[i, (i + 1) % n] for i in range(n)] if n > 2 else [[0, 1]]}
    with open(kind) as f:
        pairs = json.load(f)
    ids = {a: i for i, a in enumerate(agents)}

    def id_of(x, k):
        if isinstance(x, int) and 0 <= x < n:
            return x
        if x in ids:
            return ids[x]
        raise SystemExit(f"{kind}: edge {k}: {x!r} is neither an agent id 0..{n - 1} nor one of {agents}")

    return {"kind": "edges", "n": n, "edges": [[id_of(u, k), id_of(v, k)] for k, (u, v) in enumerate(pairs)]}


def write_scenario(args):
    m = ParallelModel(load_factory(args.env), json.loads(args.kwargs))
    n = len(m.agents)
    sc = {
        "name": args.name or os.path.basename(args.env.rpartition(":")[0]).removesuffix(".py"),
        "description": f"The PettingZoo environment {args.env} ({n} agents, F = {m.F}, |A| = {m.A}) served by tools/pettingzoo_model.py",
        "graph": graph_spec(args.graph, m.agents),
        "environment": {"kind": "served", "n_features": m.F, "n_actions": m.A, "reward_bound": args.reward_bound},
        "gamma": args.gamma,
        "kappa_p": 1,
        "kappa_r": 1,
        "policy_self_weight": 0.9,
        "step_size": {"kind": "constant", "value": args.eta},
        "iterations": args.iterations,
        "seed": 1,
    }
    with open(args.out, "w") as f:
        json.dump(sc, f, indent=1)
        f.write("\n")
    print(f"pettingzoo_model: wrote {args.out}: {n} agents on a {args.graph}, F = {m.F}, |A| = {m.A}")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    network_args(ap)
    sub = ap.add_subparsers(dest="command", required=True)
    sv = sub.add_parser("serve", help="serve the environment")
    sv.add_argument("env", help="FILE.py:FUNCTION or MODULE:FUNCTION returning a ParallelEnv")
    sv.add_argument("--kwargs", default="{}", help="keyword arguments of FUNCTION, JSON")
    sc = sub.add_parser("scenario", help="write a served scenario for the environment, and exit")
    sc.add_argument("env")
    sc.add_argument("--kwargs", default="{}")
    sc.add_argument("--out", required=True)
    sc.add_argument("--reward-bound", type=float, required=True, help="R: every |r_i| <= R (the env-server checks)")
    sc.add_argument("--graph", default="line", help="line, ring, or a JSON file of edges [[u, v], ...] by agent name or id")
    sc.add_argument("--name")
    sc.add_argument("--gamma", type=float, default=0.9)
    sc.add_argument("--eta", type=float, default=0.02, help="a constant step size (0.02: measured on examples/pettingzoo/queues.py)")
    sc.add_argument("--iterations", type=int, default=1000)
    args = ap.parse_args()
    if args.command == "scenario":
        return write_scenario(args)
    model = ParallelModel(load_factory(args.env), json.loads(args.kwargs))
    serve(model, endpoints(args), args.prefix, args.run, args.config)


if __name__ == "__main__":
    sys.exit(main())
