#!/usr/bin/env python3
"""Write a DSCP scenario whose environment is a tabular factored MDP, from NumPy arrays.

The model (paper Section III-A; docs/PROBLEMS.md, "Bring your own problem"): N agents on a graph,
each with |S| local states and |A| local actions,
  rho_i[s]                         initial distribution,
  P_i[s, a, s']                    local transitions (they read agent i's own state and action),
  r_i = u_i[s_i, a_i] + sum over j within kappa_r hops, j != i, of v_ij[s_i, a_i, s_j, a_j].

As a library:

    import numpy as np, tabular
    tabular.write_scenario("my.json", name="my-problem", n=8, edges=[(0, 1), ...],
                           initial=rho, transition=P, unary=u, pairwise=v)

where each of initial / transition / unary is one array for all agents (shape [S], [S, A, S],
[S, A]) or a list of N of them, and pairwise is one [S, A, S, A] array for every ordered pair
of agents within kappa_r hops, or a dict {(i, j): array} for particular pairs. The file is
checked here (shapes, probabilities) and again, field by field, by `dscp` when it loads it.

As a command, it writes the example problem, sensor scheduling with interference:

    python3 tools/tabular.py sensors --out scenarios/sensor-scheduling.json
    target/release/dscp run scenarios/sensor-scheduling.json
"""

import argparse
import json
import sys

import numpy as np


def _per_agent(name, table, n, shape):
    """One array shared by all agents, or a list of n arrays; each of `shape`."""
    arr = np.asarray(table, dtype=float)
    if arr.shape == shape:
        return arr, None
    if arr.shape == (n,) + shape:
        return None, [arr[i] for i in range(n)]
    raise ValueError(f"{name}: shape {arr.shape}, expected {shape} (shared) or {(n,) + shape} (per agent)")


def _check_distribution(name, p):
    if (p < 0).any() or not np.isfinite(p).all():
        raise ValueError(f"{name}: probabilities must be non-negative and finite")
    sums = p.sum(axis=-1)
    bad = np.argwhere(np.abs(sums - 1.0) > 1e-9)
    if len(bad):
        where = tuple(int(x) for x in bad[0])
        raise ValueError(f"{name}{list(where)}: probabilities sum to {sums[where]}, not 1")


def environment(n, initial, transition, unary, pairwise=None):
    """The `environment` object of a tabular scenario."""
    p = np.asarray(transition, dtype=float)  # [S, A, S] or [N, S, A, S]
    if p.ndim not in (3, 4):
        raise ValueError(f"transition: shape {p.shape}, expected [S, A, S] or [N, S, A, S]")
    s, a = p.shape[-1], p.shape[-2]
    env = {"kind": "tabular", "n_states": s, "n_actions": a}
    agents = [{} for _ in range(n)]
    for key, table, shape, dist in [
        ("initial", initial, (s,), True),
        ("transition", transition, (s, a, s), True),
        ("unary", unary, (s, a), False),
    ]:
        shared, own = _per_agent(key, table, n, shape)
        for i, t in enumerate(own or [shared]):
            if dist:
                _check_distribution(f"{key} (agent {i})" if own else key, t)
        if own is None:
            env[key] = shared.tolist()
        else:
            for i, t in enumerate(own):
                agents[i][key] = t.tolist()
    if any(agents):
        env["agents"] = agents
    if isinstance(pairwise, dict):
        env["pairs"] = [
            {"i": int(i), "j": int(j), "v": np.asarray(v, dtype=float).reshape(s, a, s, a).tolist()}
            for (i, j), v in sorted(pairwise.items())
        ]
    elif pairwise is not None:
        env["pairwise"] = np.asarray(pairwise, dtype=float).reshape(s, a, s, a).tolist()
    return env


def write_scenario(path, name, n, edges, initial, transition, unary, pairwise=None,
                   description="", gamma=0.9, kappa_p=1, kappa_r=1, policy_self_weight=0.9,
                   step_size=None, iterations=2000, seed=1):
    scenario = {
        "name": name,
        "description": description,
        "graph": {"kind": "edges", "n": n, "edges": [list(map(int, e)) for e in edges]},
        "environment": environment(n, initial, transition, unary, pairwise),
        "gamma": gamma,
        "kappa_p": kappa_p,
        "kappa_r": kappa_r,
        "policy_self_weight": policy_self_weight,
        "step_size": step_size or {"kind": "harmonic", "a": 50.0, "b": 5000.0},
        "iterations": iterations,
        "seed": seed,
    }
    text = json.dumps(scenario, indent=1) + "\n"
    if path == "-":
        sys.stdout.write(text)
    else:
        with open(path, "w") as f:
            f.write(text)


def sensors(path):
    """Sensor scheduling with interference: 8 battery-powered sensors on a ring share a radio
    channel with their neighbours. Each step a sensor sleeps (harvesting energy) or senses and
    transmits (spending one unit). A transmission with charge delivers a reading (+1); one on
    an empty battery is wasted (-0.2); two neighbours transmitting at once interfere, which
    costs each of them 0.6. Sensors differ in how much sun they get (harvest probability)."""
    n, levels = 8, 4  # battery 0..3
    sleep, send = 0, 1
    harvest = np.linspace(0.3, 0.8, n)  # per sensor
    P = np.zeros((n, levels, 2, levels))
    for i in range(n):
        for b in range(levels):
            up = min(b + 1, levels - 1)
            P[i, b, sleep, up] += harvest[i]
            P[i, b, sleep, b] += 1 - harvest[i]
            if b > 0:
                P[i, b, send, b - 1] += 0.9
                P[i, b, send, b] += 0.1
            else:
                P[i, b, send, b] = 1.0
    rho = np.array([0.0, 0.0, 0.5, 0.5])
    u = np.zeros((levels, 2))
    u[1:, send] = 1.0
    u[0, send] = -0.2
    v = np.zeros((levels, 2, levels, 2))
    v[1:, send, 1:, send] = -0.6  # both transmit with charge: interference
    write_scenario(
        path,
        name="sensor-scheduling",
        description=" ".join(sensors.__doc__.split()) + " Written by tools/tabular.py sensors.",
        n=n,
        edges=[(i, (i + 1) % n) for i in range(n)],
        initial=rho,
        transition=P,
        unary=u,
        pairwise=v,
        kappa_p=1,
    )


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("example", choices=["sensors"], help="the example problem to write")
    ap.add_argument("--out", default="-", help="scenario file to write (default: stdout)")
    args = ap.parse_args()
    {"sensors": sensors}[args.example](args.out)


if __name__ == "__main__":
    main()
