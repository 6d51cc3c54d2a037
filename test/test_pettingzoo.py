import numpy as np
from pettingzoo.test import parallel_api_test

from dgn_routing.core.sim import Scenario
from dgn_routing.core.topology import load_topology
from dgn_routing.envs.pettingzoo_env import RoutingParallelEnv


def test_parallel_api_dgn20():
    parallel_api_test(RoutingParallelEnv(scenario=Scenario(20), max_cycles=300), num_cycles=400)


def test_parallel_api_variable_degree():
    topo = load_topology("waxman:n=30,alpha=0.4,beta=0.4,seed=0")
    parallel_api_test(RoutingParallelEnv(topo, Scenario(25), max_cycles=200), num_cycles=250)


def test_env_delivers_with_shortest_paths_and_flags_invalid_actions():
    env = RoutingParallelEnv(scenario=Scenario(10), max_cycles=200)
    obs, _ = env.reset(seed=3)
    topo = env.topology
    delivered = 0
    for _ in range(200):
        sim = env._sim
        actions = {a: int(topo.next_action[sim.node[0, i], sim.target[0, i]]) for i, a in enumerate(env.agents)}
        obs, rewards, term, trunc, infos = env.step(actions)
        delivered += sum(i["delivered"] for i in infos.values())
    assert delivered > 50 and env.agents == []
    env.reset(seed=3)
    _, _, _, _, infos = env.step({a: 99 for a in env.agents})
    assert all(i["invalid_action"] for i in infos.values())


def test_reset_is_deterministic_by_seed():
    env = RoutingParallelEnv(max_cycles=10)
    a, _ = env.reset(seed=5)
    b, _ = env.reset(seed=5)
    assert all(np.array_equal(a[k]["observation"], b[k]["observation"]) for k in a)
