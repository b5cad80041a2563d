"""A PettingZoo parallel environment for tools/pettingzoo_model.py: signals on an arterial.

N intersections on a line, traffic flowing from 0 towards N - 1. Intersection i holds a
queue q_i <= CAP of vehicles. Each step a vehicle arrives at the head of the line with
probability `arrival`, and at every other intersection with probability `side`; then each
intersection either holds (action 0) or gives green (action 1): green lets up to 2 vehicles
through, each of which goes on to the queue of intersection i + 1 with probability `through`
(else it turns off the arterial, or leaves it after N - 1), and costs `switch` (lost time of
the yellow). r_i = -q_i / CAP - switch [a_i = 1]: a function of
i's own state and action, while the next state of i depends on i - 1's action (Assumption 1
with kappa_r = 0 rewards and one-hop transitions; a line graph).

Observation of i, a Box of 3: (1, q_i / CAP, q_{i-1} / CAP) (0 for the first): a bias and two
queue lengths, the features a signal sees. Not a real traffic model: a small problem whose
state the agents see only as vectors.
"""

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

CAP = 10


class Queues(ParallelEnv):
    metadata = {"name": "queues_v0"}

    def __init__(self, n=4, arrival=0.7, side=0.2, through=0.5, switch=0.05, max_cycles=1000):
        self.n, self.arrival, self.side, self.switch = n, arrival, side, switch
        self.through = through
        self.max_cycles = max_cycles
        self.possible_agents = [f"signal_{i}" for i in range(n)]
        self.agents = []
        # One space object per kind (the API test wants the same object each time).
        self._obs_space = spaces.Box(0.0, 1.0, shape=(3,), dtype=np.float64)
        self._act_space = spaces.Discrete(2)

    def observation_space(self, agent):
        return self._obs_space

    def action_space(self, agent):
        return self._act_space

    def _obs(self):
        q = self.q / CAP
        return {a: np.array([1.0, q[i], q[i - 1] if i > 0 else 0.0]) for i, a in enumerate(self.agents)}

    def reset(self, seed=None, options=None):
        self.rng = np.random.default_rng(seed)
        self.q = self.rng.integers(0, CAP // 2, size=self.n).astype(float)
        self.t = 0
        self.agents = list(self.possible_agents)
        return self._obs(), {a: {} for a in self.agents}

    def step(self, actions):
        green = np.array([actions.get(a, 0) for a in self.possible_agents])
        moved = np.minimum(self.q, 2.0) * green
        rewards = {a: float(-self.q[i] / CAP - self.switch * green[i]) for i, a in enumerate(self.agents)}
        arrivals = (self.rng.random(self.n) < self.side).astype(float)
        arrivals[0] = float(self.rng.random() < self.arrival)
        onward = self.rng.binomial(moved.astype(int), self.through).astype(float)
        inflow = np.concatenate([[0.0], onward[:-1]])
        self.q = np.minimum(self.q - moved + inflow + arrivals, CAP)
        self.t += 1
        done = self.t >= self.max_cycles
        obs = self._obs()
        terms = {a: False for a in self.agents}
        truncs = {a: done for a in self.agents}
        infos = {a: {} for a in self.agents}
        if done:
            self.agents = []
        return obs, rewards, terms, truncs, infos


def parallel_env(**kwargs):
    return Queues(**kwargs)
