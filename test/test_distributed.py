"""The router-by-router protocol (what the ROS nodes run) against the batched simulator."""

import numpy as np
import pytest

from dgn_routing.core.kernels import ENGINE_VARIABLE
from dgn_routing.core.observation import ObsSpec, observe
from dgn_routing.core.rollout import policy_rng
from dgn_routing.core.sim import LOSS_REASONS, BatchedRoutingSim, Scenario
from dgn_routing.core.topology import load_topology
from dgn_routing.learn.registry import make_policy
from dgn_routing.protocol.distributed import run_lockstep


def sim_ended(topo, scenario, policy, ticks, seed, spec=None, faults=None, reasons=False):
    """(tick, slot, packet id, delay or -1) of every packet that ended, in the order the
    protocol reports them; with ``reasons`` the loss reason is appended."""
    sim = BatchedRoutingSim(topo, scenario, batch=1, seed=seed, faults=faults)
    rng = policy_rng(seed)
    out = []
    for _ in range(ticks):
        pid = sim.packet_id.copy()
        res = sim.step(policy.act(observe(sim, spec), rng))
        for slot in np.flatnonzero(res.done[0]):
            row = (sim.t, int(slot), int(pid[0, slot]), int(res.delays[0, slot]) if res.delivered[0, slot] else -1)
            if reasons:
                lost = int(res.lost[0, slot]) if res.lost is not None else 0
                why = LOSS_REASONS[lost - 1] if lost else "delivered" if res.delivered[0, slot] else "ttl"
                row += (why,)
            out.append(row)
        books = sim.accounting()
        assert books["injected"] == sum(books[k] for k in ("delivered", "dropped", "lost", "at_router", "in_transit"))
    return out


def lockstep_ended(topo, scenario, decide, ticks, seed, spec=None, faults=None, reasons=False):
    res = run_lockstep(topo, scenario, decide, ticks, seed, spec, faults=faults)
    return [(e.tick, e.slot, e.pid, e.delay if e.reason == "delivered" else -1) + ((e.reason,) if reasons else ())
            for e in res.ended]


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

    expected = sim_ended(topo, scenario, policy, 150, seed=5, spec=policy.spec)
    got = lockstep_ended(topo, scenario, decide, 150, seed=5, spec=policy.spec)
    assert len(expected) > 100
    assert got == expected


@pytest.mark.parametrize("topo_spec,packets,faults", [
    ("dgn20", 40, None), ("waxman:n=25,alpha=0.5,beta=0.4,seed=2", 70, {30: ({3}, {4}), 90: (set(), set())})])
def test_relevance_and_relations_from_neighbour_messages_equal_the_batched_observation(topo_spec, packets, faults):
    # every router's own rows (relation codes included) and their neighbourhoods, tick by tick
    topo = load_topology(topo_spec, largest_component=True)
    spec = ObsSpec.for_topology(topo, neighbours=4, neighbourhood="relevance", relations=True)
    scenario = Scenario(packets=packets, neighbours=4)
    sim = BatchedRoutingSim(topo, scenario, batch=1, seed=4, faults=faults)
    policy = make_policy("shortest-bl", topo)
    seen = []
    for _ in range(120):
        obs = observe(sim, spec)
        seen.append((obs.features[0].copy(), [obs.neighbours[0, i][obs.neighbour_mask[0, i]].tolist()
                                               for i in range(packets)]))
        sim.step(policy.act(obs, None))
    tick = [0]
    checked = [0, 0]

    def decide(router, table):
        features, neighbours = seen[tick[0]]
        for i in range(table.n_own):
            slot = int(table.slots[i])
            assert np.array_equal(table.features[i], features[slot]), (tick[0], router, slot)
            assert table.slots[table.neighbours[i][table.neighbour_mask[i]]].tolist() == neighbours[slot]
            checked[0] += 1
            checked[1] += int((table.features[i, spec.relations_start:] % 16 >= 8).any())  # a competitor
        return None

    run_lockstep(topo, scenario, decide, 120, 4, spec, faults=faults,
                 on_tick=lambda t, routers: tick.__setitem__(0, t))
    assert checked[0] > 100 * packets // 2 and checked[1] > checked[0] // 4


@pytest.fixture(scope="module")
def relations_checkpoint(tmp_path_factory):
    """A briefly trained DGN with relations (an untrained one jams the network, and too little is decided)."""
    from dgn_routing.learn.dqn import train
    from dgn_routing.learn.hparams import config_from

    cfg = config_from(packets=40, steps=200, envs=2, hidden=32, heads=4, minibatch=4, buffer_size=500,
                      learning_starts=50, eval_every=200, eval_steps=60, eval_envs=1, threads=1,
                      neighbourhood="relevance", relations=True)
    return train(cfg, tmp_path_factory.mktemp("relations"), progress=False).final_checkpoint


def test_a_network_whose_routers_build_other_rows_than_its_policy_reads_is_refused(relations_checkpoint):
    from dgn_routing.core.config import ConfigError
    from dgn_routing.ros.params import NetworkParams

    policy = f"dgn:{relations_checkpoint}"
    with pytest.raises(ConfigError, match="neighbourhood relevance, the routers use index .*must be the policy's: "
                                          "3, relevance, true"):
        NetworkParams(policy=policy).validate()
    NetworkParams(policy=policy, neighbourhood="relevance", relations=True).validate()
    with pytest.raises(ConfigError, match="relations False, the routers use True"):
        NetworkParams(neighbourhood="index", relations=True).validate()  # (the shipped dgn20 has none)
    with pytest.raises(ConfigError, match="neighbourhood 'nearest': choose one of index, relevance"):
        NetworkParams(neighbourhood="nearest").validate()


def test_a_dgn_with_relations_from_local_tables_equals_the_batched_simulator(relations_checkpoint):
    topo = load_topology("dgn20")
    policy = make_policy(f"dgn:{relations_checkpoint}", topo)
    spec = policy.spec
    assert spec.relations and spec.neighbourhood == "relevance"
    scenario = Scenario(packets=40, neighbours=3)

    def decide(router, table):
        return policy.act(table.observation(router, topo), None)[0, : table.n_own]

    expected = sim_ended(topo, scenario, policy, 150, seed=6, spec=spec)
    assert len(expected) > 50
    assert lockstep_ended(topo, scenario, decide, 150, seed=6, spec=spec) == expected


def test_a_generated_graph_of_mixed_degree_also_matches():
    topo = load_topology("waxman:n=25,alpha=0.5,beta=0.4,seed=2", largest_component=True)
    scenario = Scenario(packets=35)
    expected = sim_ended(topo, scenario, make_policy("shortest-bl", topo), 200, seed=1)
    assert lockstep_ended(topo, scenario, lambda r, t: None, 200, seed=1) == expected


# links cut, routers down (router 5 is cut off while 0-4 are down), some back, all restored
FAULTS = {40: ({3, 5}, set()), 80: ({3}, {0, 1, 2, 3, 4}), 150: (set(), {4}), 200: ({6, 7, 8, 9}, set()),
          230: (set(), set())}


@pytest.mark.parametrize("name,scenario,engine", [
    ("shortest-bl", Scenario(packets=80, arrival="dispatch", ttl=15), "numpy"),  # (P > 64: sorted neighbourhoods)
    ("shortest-bl", Scenario(packets=80, arrival="dispatch", ttl=15), "compiled"),
    ("dgn:dgn20", Scenario(packets=40), "compiled"),
])
def test_under_one_fault_schedule_the_simulator_and_the_protocol_lose_and_deliver_the_same(name, scenario, engine,
                                                                                           monkeypatch):
    monkeypatch.setenv(ENGINE_VARIABLE, engine)
    topo = load_topology("dgn20")
    policy = make_policy(name, topo)
    spec = getattr(policy, "spec", None)
    if spec is None:
        decide = lambda r, table: None  # noqa: E731
    else:
        scenario = scenario.with_(neighbours=spec.neighbours)
        decide = lambda r, table: policy.act(table.observation(r, topo), None)[0, : table.n_own]  # noqa: E731
    expected = sim_ended(topo, scenario, policy, 300, 3, spec, FAULTS, reasons=True)
    got = lockstep_ended(topo, scenario, decide, 300, 3, spec, FAULTS, reasons=True)
    why = {row[-1] for row in expected}
    assert {"delivered", "router_down", "link_down", "target_down"} <= why
    assert got == expected


def test_faulty_batch_every_network_keeps_its_books_and_draws_only_reachable_traffic():
    topo = load_topology("dgn20")
    sim = BatchedRoutingSim(topo, Scenario(packets=50), batch=6, seed=2, faults={20: (set(), {0, 1, 2, 3, 4})})
    policy, rng = make_policy("random", topo), policy_rng(2)
    parts = topo.components((), {0, 1, 2, 3, 4})
    lost = np.zeros(6, np.int64)
    for t in range(1, 120):
        obs = observe(sim, None)
        res = sim.step(policy.act(obs, rng))  # the sim refuses an action on a down link: random keeps to the mask
        lost += (res.lost > 0).sum(axis=1)
        if t >= 20:
            born = sim.born == t
            assert (parts[sim.node[born]] >= 0).all() and (parts[sim.node[born]] == parts[sim.target[born]]).all()
    books = sim.accounting()
    assert (books["lost"] == lost).all() and (lost > 0).all()
    assert (books["injected"] == books["delivered"] + books["dropped"] + books["lost"] + books["at_router"]
            + books["in_transit"]).all()


def test_a_bad_fault_schedule_is_refused_naming_the_entry():
    topo = load_topology("dgn20")
    for faults, words in (({0: (set(), set())}, "step 0"), ({5: ({99}, set())}, "link 99 is not in dgn20"),
                          ({5: (set(), {20})}, "router 20 is not in dgn20"), ({5: "x"}, r"expected \(down links")):
        with pytest.raises(ValueError, match=words):
            BatchedRoutingSim(topo, Scenario(), faults=faults)


@pytest.mark.parametrize("scenario", [Scenario(packets=60), Scenario(packets=80, arrival="dispatch", ttl=15)])
def test_both_ends_of_every_link_keep_the_same_replica_through_faults(scenario):
    """No arbiter: each end settles a link from its own replica, so the two must agree in
    everything after every tick (load and count to the bit, the ghosts still to leave, and
    the packets on it: those one end holds heading to it are the other's outbound)."""
    topo = load_topology("dgn20")
    seen = {"links": 0, "ghosts": 0, "outbound": 0}

    def on_tick(t, routers):
        for r in routers.values():
            for lk in r.links:
                far = routers.get(r.far[lk])
                if lk in r.down_links or far is None:
                    continue
                seen["links"] += 1
                assert (r.load[lk], r.count[lk]) == (far.load[lk], far.count[lk]), (t, lk)
                mine = {tick: v[lk] for tick, v in r.ghosts.items() if v.get(lk)}
                assert mine == {tick: v[lk] for tick, v in far.ghosts.items() if v.get(lk)}, (t, lk)
                seen["ghosts"] += bool(mine)
                out = {s: (q.remaining, q.size, q.born) for s, q in r.outbound.items() if q.link == lk}
                heading = {s: (p.remaining, p.size, p.born) for s, p in far.packets.items()
                           if p.remaining > 0 and p.link == lk}
                assert out == heading, (t, lk)
                seen["outbound"] += len(out)

    run_lockstep(topo, scenario, lambda r, table: None, 260, seed=2, faults=FAULTS, on_tick=on_tick)
    assert seen["links"] > 5000 and seen["outbound"] > 1000
    assert seen["ghosts"] > 0 or scenario.arrival == "true" and scenario.ttl == 0


def _router_with_one_packet(router: int, action: int):
    """Router ``router`` of dgn20 alone, holding one packet at it that claims its link
    ``action`` (1-based) in tick 1; returns (its RouterCore, the link's far end)."""
    from dgn_routing.core.observation import ObsSpec
    from dgn_routing.protocol.distributed import PacketState, RouterCore
    from dgn_routing.protocol.payloads import RelayPayload, RowsPayload

    topo = load_topology("dgn20")
    scenario = Scenario(packets=4)
    core = RouterCore(router, topo, scenario, ObsSpec.for_topology(topo, neighbours=3))
    far = core.neighbours[action - 1]
    core.add_packets([PacketState(0, 0, router, far, 0.3, 0)])
    core.obs_payload(1)
    core.relay_payload(1, {n: RowsPayload() for n in core.neighbours})
    table = core.local_table({n: RelayPayload() for n in core.neighbours})
    core.claims_payload(1, table.slots[: table.n_own], np.array([action]))
    return core, far


def test_a_claim_on_the_link_to_a_neighbour_dead_mid_tick_is_refused_and_the_packet_stays():
    from dgn_routing.protocol.payloads import ClaimsPayload

    core, far = _router_with_one_packet(4, 1)
    core.neighbour_down(far)  # its claims never come
    ended, info = core.settle(1, {n: ClaimsPayload() for n in core.live_neighbours})
    assert ended == [] and info["blocked"] == [0] and info["rewards"][0] == Scenario().reward_blocked
    assert core.packets[0].remaining == 0 and not core.outbound  # still here, not sent to the dead
    # the same claim with the neighbour alive is granted and the packet leaves for it
    core, far = _router_with_one_packet(4, 1)
    ended, info = core.settle(1, {n: ClaimsPayload() for n in core.live_neighbours})
    assert info["blocked"] == [] and 0 not in core.packets and core.outbound[0].link == core.links[0]


def test_a_claim_for_a_slot_the_router_holds_is_left_out_and_named():
    from dgn_routing.protocol.distributed import PacketState
    from dgn_routing.protocol.payloads import ClaimsPayload

    core, far = _router_with_one_packet(4, 1)
    stray = PacketState(0, 9, far, 4, 0.2, 0)  # slot 0 is this router's own packet
    claims = {n: ClaimsPayload([(core.links[0], stray)] if n == far else []) for n in core.live_neighbours}
    ended, info = core.settle(1, claims)
    assert info["problems"] == [f"router {far} claims for slot 0, which is elsewhere"]
    assert info["blocked"] == [] and core.outbound[0].pid == 0  # its own claim went through as if alone
