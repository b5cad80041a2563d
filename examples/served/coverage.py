#!/usr/bin/env python3
"""A transition model written in Python and served to DSCP over Zenoh: sensor coverage.

Each agent is a battery-powered sensor watching its own region; the regions of graph
neighbours overlap. Local state: the charge, 0..3. Actions: 0 = sleep (recharges one level
with probability `recharge`), 1 = sense (uses one level; with no charge it senses nothing).
Region i is covered when at least one sensor of N_i (i and its neighbours) senses with
charge; the reward of agent i is 1 if its region is covered, minus `cost` if it sensed:

    r_i = 1[some j in N_i senses with s_j > 0] - cost * 1[a_i = sense]

The coverage term is an OR over the neighbourhood, which no sum of pairwise terms expresses
(so the tabular kind cannot), while the transitions stay local, as the paper's model asks.

    launch/local.sh --scenario examples/served/coverage.json \\
        --model "python3 examples/served/coverage.py"
"""

import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "tools"))
import serve_model  # noqa: E402


class Coverage:
    def info(self, hello):
        p = hello["params"] or {}
        self.recharge, self.cost = p.get("recharge", 0.5), p.get("cost", 0.3)
        self.hello = (hello["n_agents"], hello["edges"])
        self._graph(*self.hello)
        return {"n_agents": self.n, "n_states": 4, "n_actions": 2}

    def _graph(self, n, edges):
        self.n = n
        self.around = [[i] for i in range(self.n)]
        for i, j in edges:
            self.around[i].append(j)
            self.around[j].append(i)

    def _epoch(self, q):
        # Under membership changes each query says its epoch's edges and the number of ids.
        e = q.get("epoch")
        self._graph(*((q["universe"], e["edges"]) if e else self.hello))

    def reset(self, q):
        self._epoch(q)
        d = serve_model.Draws(q["uniforms"])
        # Charge drawn uniformly from 0..3.
        start = [(s, 0.25) for s in range(4)]
        return {"next": [d.outcome(start) for _ in range(self.n)], "used": d.used}

    def step(self, q):
        self._epoch(q)
        s, a, d = q["states"], q["actions"], serve_model.Draws(q["uniforms"])
        sensing = [a[j] == 1 and s[j] > 0 for j in range(self.n)]
        rewards = [
            float(any(sensing[j] for j in self.around[i])) - self.cost * a[i] for i in range(self.n)
        ]
        nxt = []
        for i in range(self.n):
            if a[i] == 1:
                nxt.append(max(s[i] - 1, 0))
            elif s[i] < 3:
                nxt.append(d.outcome([(s[i], 1 - self.recharge), (s[i] + 1, self.recharge)]))
            else:
                nxt.append(3)
        return {"rewards": rewards, "next": nxt, "used": d.used}


if __name__ == "__main__":
    # The router and the run come from the launcher (DSCP_CONNECT, DSCP_RUN, DSCP_PREFIX).
    serve_model.serve(
        Coverage(),
        connect=[os.environ.get("DSCP_CONNECT", "tcp/127.0.0.1:7447")],
        prefix=os.environ.get("DSCP_PREFIX", "dscp"),
        run=os.environ.get("DSCP_RUN", "coverage"),
    )
