"""The router-by-router protocol (what the ROS nodes run) against the batched simulator."""

import numpy as np
import pytest

from dgn_routing.distributed import run_lockstep
from dgn_routing.observation import observe
from dgn_routing.policies import make_policy
from dgn_routing.rollout import policy_rng
from dgn_routing.sim import BatchedRoutingSim, Scenario
from dgn_routing.topology import load_topology


def sim_ended(topo, scenario, policy, ticks, seed, spec=None):
    sim = BatchedRoutingSim(topo, scenario, batch=1, seed=seed)
    rng = policy_rng(seed)
    out = []
    for _ in range(ticks):
        pid = sim.packet_id.copy()
        res = sim.step(policy.act(observe(sim, spec), rng))
        for slot in np.flatnonzero(res.done[0]):
            out.append((sim.t, int(slot), int(pid[0, slot]), int(res.delays[0, slot]) if res.delivered[0, slot] else -1))
    return out


def lockstep_ended(topo, scenario, decide, ticks, seed, spec=None):
    res = run_lockstep(topo, scenario, decide, ticks, seed, spec)
    return [(e.tick, e.slot, e.pid, e.delay if e.reason == "delivered" else -1) for e in res.ended]


@pytest.mark.parametrize("scenario", [
    Scenario(packets=20), Scenario(packets=40), Scenario(packets=30, arrival="dispatch"),
    Scenario(packets=30, ttl=12), Scenario(packets=30, arrival="dispatch", ttl=9),
])
def test_shortest_bl_by_neighbour_messages_equals_the_batched_simulator(scenario):
    topo = load_topology("dgn20")
    expected = sim_ended(topo, scenario, make_policy("shortest-bl", topo), 300, seed=3)
    got = lockstep_ended(topo, scenario, lambda r, table: None, 300, seed=3)
    assert len(expected) > 100
    assert got == expected


@pytest.mark.parametrize("name,packets", [("dgn:dgn20", 40), ("dgn:general", 30)])
def test_dgn_from_two_hop_local_tables_equals_the_batched_simulator(name, packets):
    topo = load_topology("dgn20")
    policy = make_policy(name, topo)
    scenario = Scenario(packets=packets, neighbours=policy.spec.neighbours)

    def decide(router, table):
        return policy.act(table.observation(router, topo), None)[0, : table.n_own]

    expected = sim_ended(topo, scenario, policy, 250, seed=5, spec=policy.spec)
    got = lockstep_ended(topo, scenario, decide, 250, seed=5, spec=policy.spec)
    assert len(expected) > 100
    assert got == expected


def test_a_generated_graph_of_mixed_degree_also_matches():
    topo = load_topology("waxman:n=25,alpha=0.5,beta=0.4,seed=2", largest_component=True)
    scenario = Scenario(packets=35)
    expected = sim_ended(topo, scenario, make_policy("shortest-bl", topo), 200, seed=1)
    assert lockstep_ended(topo, scenario, lambda r, t: None, 200, seed=1) == expected
