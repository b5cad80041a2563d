"""J of fixed policies on queues.py, by Monte Carlo: the yardsticks for a DSCP run on it.

J = E[sum_tau gamma^tau (1/N) sum_i r_{i,tau}] (DSCP's objective, gamma = 0.9), over
`--episodes` episodes of 80 steps (gamma^80 < 3e-4), seeded 0, 1, ...

    python3 examples/pettingzoo/fixed_policies.py
"""

import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import queues  # noqa: E402

POLICIES = {
    "hold": lambda o, rng: 0,
    "uniform (theta = 0)": lambda o, rng: int(rng.random() < 0.5),
    "always green": lambda o, rng: 1,
    "green iff a queue": lambda o, rng: int(o[1] > 0),
}


def j_of(policy, episodes, gamma, horizon=80):
    env, rng, returns = queues.parallel_env(), np.random.default_rng(12345), []
    for e in range(episodes):
        obs, _ = env.reset(seed=e)
        g, w = 0.0, 1.0
        for _ in range(horizon):
            obs, rew, *_ = env.step({a: policy(obs[a], rng) for a in env.agents})
            g += w * np.mean(list(rew.values()))
            w *= gamma
        returns.append(g)
    return np.mean(returns), np.std(returns) / np.sqrt(episodes)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=4000)
    ap.add_argument("--gamma", type=float, default=0.9)
    args = ap.parse_args()
    for name, p in POLICIES.items():
        j, se = j_of(p, args.episodes, args.gamma)
        print(f"{name:22s} J = {j:.4f} +- {se:.4f}")


if __name__ == "__main__":
    main()
