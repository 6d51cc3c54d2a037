"""The shipped pretrained policies load by name and route."""

import json

import pytest

from dgn_routing.core.rollout import run_policy
from dgn_routing.core.sim import Scenario
from dgn_routing.core.topology import dgn20, load_topology
from dgn_routing.learn.registry import SHIPPED_DIR, shipped_checkpoints
from dgn_routing.learn.registry import make_policy


def test_both_shipped_policies_are_there():
    assert {"dgn20", "general"} <= set(shipped_checkpoints())


@pytest.mark.parametrize("name", ["dgn20", "general"])
def test_shipped_policy_routes_on_dgn20_at_40_packets(name):
    topo = dgn20()
    policy = make_policy(f"dgn:{name}", topo)
    learned = run_policy(topo, Scenario(40), policy, steps=1500, warmup=300, batch=2, seed=424242).as_dict()
    random = run_policy(topo, Scenario(40), make_policy("random", topo), steps=1500, warmup=300, batch=2,
                        seed=424242).as_dict()
    assert learned["mean_delay"] < random["mean_delay"]
    assert learned["injected"] == learned["delivered"] + learned["in_flight"] + learned["dropped"]
    sidecar = json.loads((SHIPPED_DIR / f"{name}.json").read_text())
    assert sidecar["command"].startswith("dgn-routing train")


def test_general_policy_runs_on_an_unseen_zoo_network(zoo):
    topo = load_topology(str(zoo / "Aarnet.graphml"))
    policy = make_policy("dgn:general", topo)
    r = run_policy(topo, Scenario(38), policy, steps=600, warmup=100, batch=1, seed=5).as_dict()
    assert r["delivered"] > 0


def test_general_policy_runs_on_every_topology_zoo_network(zoo):
    # one model for any degree: the Zoo's routers go up to degree 20 and more, the model
    # was trained on graphs of degree 6 at most; every network runs and its packets move
    import numpy as np

    from dgn_routing.core.observation import observe
    from dgn_routing.core.sim import BatchedRoutingSim

    files = sorted(zoo.glob("*.graphml"))
    assert len(files) > 250
    rng = np.random.default_rng(0)
    degrees = []
    for f in files:
        topo = load_topology(str(f), largest_component=True)
        policy = make_policy("dgn:general", topo)
        sim = BatchedRoutingSim(topo, Scenario(min(2 * topo.n_routers, 400)), batch=1, seed=1)
        for _ in range(4):
            sim.step(policy.act(observe(sim, policy.spec), rng))  # the sim refuses an action a router lacks
        assert sim.hops.sum() > 0 or sim.stats.delivered.sum() > 0, f.name
        degrees.append(topo.max_degree)
    assert max(degrees) >= 20 and sum(d > 6 for d in degrees) > 100
