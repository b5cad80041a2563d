"""A sumo-rl traffic network as a PettingZoo parallel environment for tools/pettingzoo_model.py.

    parallel_env(net="2x2grid", **kwargs) -> sumo_rl.parallel_env on the network that sumo-rl
    ships under sumo_rl/nets/<net>/ (its .net.xml and .rou.xml), without GUI.

Needs `sumo-rl` (1.4.5, which needs pettingzoo 1.24.x), `eclipse-sumo` (the SUMO binaries in
a wheel) and SUMO_HOME (`python3 -c "import sumo; print(sumo.SUMO_HOME)"`). The graph of the
2x2 grid by agent name is examples/pettingzoo/2x2grid-edges.json. kwargs go to
sumo_rl.parallel_env (num_seconds, delta_time, reward_fn, ...).
"""

import glob
import os

import sumo_rl


def parallel_env(net="2x2grid", **kwargs):
    folder = os.path.join(os.path.dirname(sumo_rl.__file__), "nets", net)
    nets = sorted(glob.glob(os.path.join(folder, "*.net.xml")))
    routes = sorted(glob.glob(os.path.join(folder, "*.rou.xml")))
    if not nets or not routes:
        raise SystemExit(f"{folder}: no .net.xml and .rou.xml (sumo-rl's networks: {sorted(os.listdir(os.path.dirname(folder)))})")
    kwargs.setdefault("use_gui", False)
    kwargs.setdefault("sumo_warnings", False)
    return sumo_rl.parallel_env(net_file=nets[0], route_file=routes[0], **kwargs)
