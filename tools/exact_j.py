#!/usr/bin/env python3
"""An exact J(theta) of a path-planning scenario, written apart from the project (NumPy only),
from the documented policy class: to check `dscp eval` and the feature maps from the outside.

    python3 tools/exact_j.py SCENARIO.json [--theta final_theta.json] [--features NAME]

What it implements (docs/FEATURES.md, common/src/model/features.rs):
- the policy: z_j(s, a) = phi_j(s)^T (w theta_j[:, a] + (1 - w) / |M_j| sum_{m in M_j} theta_m[:, a]),
  M_j = the agents within kappa_p hops of j but j (z_j = theta_j when M_j is empty),
  theta_j laid out [f * |A| + a], pi_j(. | s) = softmax(z_j(s, .));
- the feature maps: `one_hot` (phi(s) = e_s), `distance` ((1, h(s) / h_max, [two out-edges]),
  h the fewest moves to the destination), or the scenario's `{"matrix": ...}`;
- path planning (scenarios.md section 1): actions stay / first / second out-edge (an action
  beyond the out-degree stays); reward -r_eps, 0 at a free destination, and -w_c / N for
  each agent j != i within kappa_r hops that moves along the same edge at the same step;
- J = (1/N) sum_i sum_t gamma^t E[r_{i,t}]: each agent's (s, a) chain is its own (its
  policy reads its own state, its transitions its own (s, a)), so the marginals propagate
  exactly and a pairwise reward's expectation is a product of two of them.
"""
import argparse
import json
import sys

import numpy as np


def edges_of(graph):
    kind = graph["kind"]
    if kind == "edges":
        return graph["n"], [tuple(e) for e in graph["edges"]]
    if kind == "line":
        n = graph["n"]
        return n, [(i, i + 1) for i in range(n - 1)]
    if kind == "ring":
        n = graph["n"]
        return n, [(i, (i + 1) % n) for i in range(n)]
    sys.exit(f"exact_j.py: graph kind {kind} is not implemented here (edges, line, ring)")


def k_hop(adj, i, k):
    seen, frontier = {i}, [i]
    for _ in range(k):
        frontier = [m for j in frontier for m in adj[j] if m not in seen]
        seen.update(frontier)
    return sorted(seen)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("scenario")
    ap.add_argument("--theta", help="a final_theta.json (theta = 0 without)")
    ap.add_argument("--features", help="override the scenario's feature map by name")
    a = ap.parse_args()
    sc = json.load(open(a.scenario))
    env = sc["environment"]
    if env["kind"] != "path_planning":
        sys.exit("exact_j.py: only path_planning scenarios")
    n, edges = edges_of(sc["graph"])
    adj = [[] for _ in range(n)]
    for i, j in edges:
        adj[i].append(j)
        adj[j].append(i)
    names = [l["name"] for l in env["locations"]]
    out = [[names.index(t) for t in l["out"]] for l in env["locations"]]
    dest = names.index(env["destination"])
    ns, na = len(names), 3
    nxt = np.array([[s if a == 0 or a > len(out[s]) else out[s][a - 1] for a in range(na)] for s in range(ns)])
    starts = [names.index(x) for x in env["starts"]]
    r_eps, w_c = env["r_eps"], env["w_c"]
    free = env.get("arrival_is_free", True)
    gamma, kp, kr, w = sc["gamma"], sc["kappa_p"], sc["kappa_r"], sc["policy_self_weight"]

    features = a.features or sc.get("features", "one_hot")
    if features == "one_hot":
        phi = np.eye(ns)
    elif features == "distance":
        h = [None] * ns
        h[dest] = 0
        frontier = [dest]
        while frontier:
            new = []
            for t in frontier:
                for s in range(ns):
                    if h[s] is None and t in out[s]:
                        h[s] = h[t] + 1
                        new.append(s)
            frontier = new
        hmax = max([x for x in h if x is not None] + [1])
        phi = np.array([[1.0, min(h[s] if h[s] is not None else hmax, hmax) / hmax, float(len(out[s]) == 2)] for s in range(ns)])
    elif isinstance(features, dict) and "matrix" in features:
        phi = np.array(features["matrix"], dtype=float)
    else:
        sys.exit(f"exact_j.py: feature map {features!r} is not implemented here")
    f = phi.shape[1]
    d = f * na
    if a.theta:
        theta = np.array(json.load(open(a.theta))["theta"], dtype=float)
    else:
        theta = np.zeros((n, d))
    assert theta.shape == (n, d), f"theta is {theta.shape}, expected {(n, d)}"

    # pi_j(a | s)
    pis = []
    for j in range(n):
        others = [m for m in k_hop(adj, j, kp) if m != j]
        mixed = theta[j] if not others else w * theta[j] + (1 - w) / len(others) * theta[others].sum(axis=0)
        z = phi @ mixed.reshape(f, na)
        z = z - z.max(axis=1, keepdims=True)
        e = np.exp(z)
        pis.append(e / e.sum(axis=1, keepdims=True))

    unary = np.full((ns, na), -r_eps)
    if free:
        unary[dest, :] = 0.0
    moves = nxt != np.arange(ns)[:, None]
    # same[z_i, z_j]: i moves and both take the same edge (same location, same next).
    z_s = np.repeat(np.arange(ns), na)
    z_next = nxt.reshape(-1)
    same = (z_s[:, None] == z_s[None, :]) & (z_next[:, None] == z_next[None, :]) & moves.reshape(-1)[:, None]
    pair = np.where(same, -w_c / n, 0.0)
    scopes = [[j for j in k_hop(adj, i, kr) if j != i] for i in range(n)]

    mu = np.zeros((n, ns))
    for k in range(n):
        mu[k, starts[k % len(starts)]] = 1.0
    total, disc, t = 0.0, 1.0, 0
    while disc > 1e-18:
        x = (mu[:, :, None] * np.stack(pis)).reshape(n, ns * na)  # x_j(z)
        for i in range(n):
            r = x[i] @ unary.reshape(-1)
            for j in scopes[i]:
                r += x[i] @ pair @ x[j]
            total += disc * r
        new = np.zeros_like(mu)
        for j in range(n):
            np.add.at(new[j], z_next, x[j])
        mu = new
        disc *= gamma
        t += 1
    print(f"J = {total / n:.15f}")


if __name__ == "__main__":
    main()
