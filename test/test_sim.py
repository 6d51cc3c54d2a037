from dataclasses import replace

import numpy as np
import pytest

from dgn_routing.core.features import OWN_FEATURES, SLOT_FEATURES, Own, Slot, ids_start, slot_columns
from dgn_routing.core.kernels import ENGINE_VARIABLE, ENGINES
from dgn_routing.core.observation import ObsSpec, observe
from dgn_routing.core.reference import ReferenceLoopSim
from dgn_routing.core.sim import BatchedRoutingSim, Scenario, draw_packets
from dgn_routing.core.topology import Topology, dgn20, load_topology


@pytest.fixture(autouse=True, params=ENGINES)
def engine(request, monkeypatch):
    """Every test here runs on both engines (the simulators below take the default)."""
    monkeypatch.setenv(ENGINE_VARIABLE, request.param)
    return request.param


def line3(lengths=(2, 1)) -> Topology:
    """0 --(len a)-- 1 --(len b)-- 2"""
    return Topology([(0, 1), (1, 2)], list(lengths), [(0, 0), (0.5, 0), (1, 0)], name="line3")


def place(sim, net, slot, node, target, size):
    sim.node[net, slot], sim.target[net, slot], sim.size[net, slot] = node, target, size


def mixed_actions(topo, sim, rng, step):
    """Alternate random and shortest-path actions so both free and congested links occur."""
    deg = topo.degree[sim.node]
    rand = np.floor(rng.random(sim.node.shape) * (deg + 1)).astype(np.int64)
    return topo.next_action[sim.node, sim.target] if step % 3 else rand


@pytest.mark.parametrize(
    "topo_spec,scenario",
    [
        ("dgn20", Scenario(20)),
        ("dgn20", Scenario(60)),
        ("dgn20", Scenario(40, arrival="dispatch")),
        ("waxman:n=30,alpha=0.3,beta=0.5,seed=3", Scenario(50, ttl=25)),
        ("nearest:n=25,degree=5,seed=2", Scenario(30, arrival="dispatch", ttl=40)),
    ],
)
def test_batched_equals_per_packet_reference_loop(topo_spec, scenario):
    """Same traffic draws, same actions: identical rewards, delays, positions and loads."""
    topo = load_topology(topo_spec, largest_component=True)
    batched = BatchedRoutingSim(topo, scenario, batch=1, seed=11)
    ref = ReferenceLoopSim(topo, scenario, seed=11)
    rng = np.random.default_rng(0)
    for step in range(800):
        actions = mixed_actions(topo, batched, rng, step)
        res = batched.step(actions)
        rewards, delays = ref.step(list(actions[0]))
        assert np.allclose(res.rewards[0], rewards), step
        assert np.array_equal(res.delays[0], delays), step
        now, target, size, in_transit = ref.observe_routers()
        assert np.array_equal(batched.node[0], now) and np.array_equal(batched.target[0], target)
        assert np.array_equal(batched.remaining[0] > 0, in_transit)
        assert np.allclose(batched.load[0], [e.load for e in ref.edges])
    assert batched.delivered_total[0] == ref.delivered > 0
    assert batched.dropped_total[0] == ref.dropped


def test_batch_networks_are_independent_of_the_policy_stream():
    """Networks of a batch share one traffic generator, so the same seed and batch give
    the same run, and another seed gives another."""
    topo = dgn20()

    def run(seed):
        sim = BatchedRoutingSim(topo, Scenario(40), batch=4, seed=seed)
        for _ in range(300):
            sim.step(topo.next_action[sim.node, sim.target])
        return sim.delivered_total.copy(), sim.stats.delay_sum.copy()

    a, b, c = run(3), run(3), run(4)
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    assert not np.array_equal(a[1], c[1])


@pytest.mark.parametrize("scenario", [Scenario(60), Scenario(60, ttl=15), Scenario(60, arrival="dispatch", ttl=20)])
def test_accounting_holds_every_step(scenario):
    topo = dgn20()
    sim = BatchedRoutingSim(topo, scenario, batch=6, seed=5)
    rng = np.random.default_rng(1)
    for step in range(400):
        sim.step(mixed_actions(topo, sim, rng, step))
        acc = sim.accounting()
        assert np.array_equal(acc["injected"], acc["delivered"] + acc["dropped"] + acc["in_transit"] + acc["at_router"])
        # link state agrees with the packets on the links (ghosts add to it under TTL/dispatch)
        on_link = np.zeros_like(sim.load)
        bi, pi = np.nonzero(sim.remaining > 0)
        np.add.at(on_link, (bi, sim.link[bi, pi]), sim.size[bi, pi])
        ghosts = scenario.ttl > 0 or scenario.arrival == "dispatch"
        if ghosts:
            assert (sim.load >= on_link - 1e-9).all()
        else:
            assert np.allclose(sim.load, on_link)
        assert (sim.load <= scenario.capacity + 1e-9).all()
    if scenario.ttl:
        assert sim.dropped_total.sum() > 0


def test_true_arrival_and_dispatch_rule_on_a_line():
    """0 -(2)- 1 -(1)- 2, one packet from 0 to 2: each hop costs length + 1 steps."""
    for rule, expected_delay in (("true", 5), ("dispatch", 4)):
        sim = BatchedRoutingSim(line3(), Scenario(1, arrival=rule), seed=0)
        place(sim, 0, 0, node=0, target=2, size=0.5)
        delays = []
        for _ in range(6):
            res = sim.step(np.array([[1 if sim.node[0, 0] == 0 else 2]]))
            delays.append(int(res.delays[0, 0]))
            if res.delivered[0, 0]:
                break
        # step 1 dispatch on 0-1 (len 2), arrives step 3, dispatch on 1-2 at step 4,
        # arrives step 5: true arrival delivers at 5, the original credits at 4
        assert delays[-1] == expected_delay, rule
        assert sim.delivered_total[0] == 1
        if rule == "dispatch":
            # the credited packet's load stays on link 1-2 until its transit would end
            assert sim.load[0, 1] == pytest.approx(0.5)
            sim.step(np.zeros((1, 1), np.int64))
            assert sim.load[0, 1] == 0.0


def test_packet_injected_at_its_target_has_delay_one():
    sim = BatchedRoutingSim(line3(), Scenario(1), seed=0)
    place(sim, 0, 0, node=1, target=1, size=0.3)
    res = sim.step(np.zeros((1, 1), np.int64))
    assert res.delivered[0, 0] and res.delays[0, 0] == 1 and res.rewards[0, 0] == 10.0


def test_lower_index_claims_capacity_first_and_blocked_gets_penalty():
    sim = BatchedRoutingSim(line3(), Scenario(2), seed=0)
    place(sim, 0, 0, node=0, target=2, size=0.6)
    place(sim, 0, 1, node=0, target=2, size=0.6)
    res = sim.step(np.array([[1, 1]]))
    assert sim.remaining[0, 0] == 2 and sim.remaining[0, 1] == 0
    assert res.blocked[0].tolist() == [False, True]
    assert res.rewards[0].tolist() == [0.0, -0.2]
    assert sim.load[0, 0] == pytest.approx(0.6)


def test_shared_capacity_both_directions():
    sim = BatchedRoutingSim(line3(), Scenario(2), seed=0)
    place(sim, 0, 0, node=0, target=1, size=0.6)
    place(sim, 0, 1, node=1, target=0, size=0.6)
    res = sim.step(np.array([[1, 1]]))  # router 1's first link is 1-0 as well
    assert res.blocked[0].tolist() == [False, True]


@pytest.mark.parametrize("arriving_slot,claiming_slot,admitted", [(0, 1, True), (1, 0, False)])
def test_arrival_frees_capacity_at_its_turn(arriving_slot, claiming_slot, admitted):
    """The original's single loop: a lower-index arrival frees its link for the claim
    of a higher-index packet in the same step; a higher-index arrival does not."""
    sim = BatchedRoutingSim(line3((1, 1)), Scenario(2), seed=0)
    place(sim, 0, arriving_slot, node=0, target=2, size=0.7)
    place(sim, 0, claiming_slot, node=2, target=0, size=0.1)  # waits at router 2 for now
    a = np.zeros((1, 2), np.int64)
    a[0, arriving_slot] = 1
    sim.step(a)  # the arriving packet enters 0-1 (length 1)
    place(sim, 0, claiming_slot, node=0, target=1, size=0.7)
    a = np.zeros((1, 2), np.int64)
    a[0, claiming_slot] = 1
    res = sim.step(a)  # the first packet arrives at 1 and the other claims 0-1
    assert bool(res.blocked[0, claiming_slot]) is (not admitted)


def test_invalid_action_is_an_error_naming_it():
    sim = BatchedRoutingSim(line3(), Scenario(1), seed=0)
    place(sim, 0, 0, node=0, target=2, size=0.1)
    with pytest.raises(ValueError, match="action 2 for packet 0 of network 0 at router 0, which has 1 links"):
        sim.step(np.array([[2]]))


@pytest.mark.parametrize(
    "kwargs,message",
    [({"packets": 0}, "packets must be a positive"), ({"arrival": "late"}, "arrival must be one of"),
     ({"ttl": -1}, "ttl must be"), ({"capacity": 0}, "capacity must be")],
)
def test_scenario_validation(kwargs, message):
    with pytest.raises(ValueError, match=message):
        Scenario(**kwargs)


def test_capacity_lifted_never_blocks():
    topo = dgn20()
    sim = BatchedRoutingSim(topo, Scenario(60, enforce_capacity=False), batch=2, seed=0)
    for _ in range(200):
        res = sim.step(topo.next_action[sim.node, sim.target])
        assert not res.blocked.any()
    assert sim.load.max() > 1.0


WAXMAN = "waxman:n=30,alpha=0.3,beta=0.5,seed=3"
# every option on dgn20; on a second network the plain rows and the options that change most
# with the degrees (relevance and relations, the original's per-slot far routers)
@pytest.mark.parametrize("topo_spec,info", [
    *(("dgn20", info) for info in ("shortest", "ids", "original", "relevance", "relations", "relevance+relations",
                                   "original+relevance+relations")),
    *((WAXMAN, info) for info in ("shortest", "relevance+relations", "original+relevance+relations"))])
@pytest.mark.parametrize("packets", [45, 100])  # <= 64: bit-set neighbourhoods; above: bucket merge
def test_observation_equals_reference_loop(topo_spec, info, packets):
    topo = load_topology(topo_spec)
    scenario = Scenario(packets, neighbours=4)
    spec = ObsSpec.for_topology(topo, neighbours=4, router_ids=info.startswith(("ids", "original")),
                                info="original" if "original" in info else "shortest",
                                neighbourhood="relevance" if "relevance" in info else "index",
                                relations="relations" in info)
    batched = BatchedRoutingSim(topo, scenario, batch=1, seed=2)
    ref = ReferenceLoopSim(topo, scenario, seed=2)
    rng = np.random.default_rng(3)
    for step in range(150):
        obs = observe(batched, spec)
        feats, neighbours = ref.observe(spec)
        assert np.allclose(obs.features[0], np.array(feats, np.float32)), step
        for i, expected in enumerate(neighbours):
            assert obs.neighbours[0, i][obs.neighbour_mask[0, i]].tolist() == expected
        actions = mixed_actions(topo, batched, rng, step)
        batched.step(actions)
        ref.step(list(actions[0]))


def test_neighbourhoods_in_batches_match_single_networks():
    topo = dgn20()
    sim = BatchedRoutingSim(topo, Scenario(60), batch=5, seed=0)
    obs = observe(sim)
    for b in range(5):
        single = BatchedRoutingSim(topo, Scenario(60), batch=1, seed=0)
        single.node[0], single.target[0] = sim.node[b], sim.target[b]
        o1 = observe(single)
        assert np.array_equal(o1.neighbours[0], obs.neighbours[b])
        assert np.array_equal(o1.neighbour_mask[0], obs.neighbour_mask[b])


def test_action_mask_follows_degree():
    topo = load_topology("waxman:n=40,alpha=0.4,beta=0.4,seed=0")
    sim = BatchedRoutingSim(topo, Scenario(30), batch=2, seed=0)
    obs = observe(sim)
    assert obs.action_mask.shape == (2, 30, 1 + topo.max_degree)
    assert np.array_equal(obs.action_mask.sum(axis=2), 1 + topo.degree[sim.node])
    # a model built for a larger degree pads the extra slots as absent
    wide = ObsSpec(max_degree=topo.max_degree + 2, neighbours=3)
    o2 = observe(sim, wide)
    assert o2.features.shape[2] == wide.n_features and not o2.action_mask[:, :, -2:].any()


@pytest.mark.parametrize("extra", [dict(router_ids=True), dict(neighbourhood="relevance", relations=True)])
def test_rows_embedded_for_a_wider_model_are_what_the_wider_spec_observes(extra):
    from dgn_routing.core.observation import embed

    topo = dgn20()
    sim = BatchedRoutingSim(topo, Scenario(40), batch=2, seed=3)
    for _ in range(20):
        sim.step(topo.next_action[sim.node, sim.target])
    narrow = ObsSpec.for_topology(topo, **extra)
    wide = replace(narrow, max_degree=topo.max_degree + 2)
    o, w = observe(sim, narrow), observe(sim, wide)
    features, mask = embed(o.features, o.action_mask, narrow, wide)
    assert np.array_equal(features, w.features) and np.array_equal(mask, w.action_mask)
    assert features[..., ids_start(wide.max_degree):].any()  # the tail (ids, codes) came along


def test_spec_mismatch_is_refused():
    topo = load_topology("waxman:n=40,alpha=0.4,beta=0.4,seed=0")
    sim = BatchedRoutingSim(topo, Scenario(10), seed=0)
    with pytest.raises(ValueError, match="degree"):
        observe(sim, ObsSpec(max_degree=3))
    with pytest.raises(ValueError, match="one-hot encodes 20 routers"):
        observe(sim, ObsSpec(max_degree=topo.max_degree, router_ids=20))
    with pytest.raises(ValueError, match="info 'original' names routers by id: it needs router_ids"):
        ObsSpec(max_degree=topo.max_degree, info="original")
    with pytest.raises(ValueError, match="observation info 'nearest': choose one of shortest, original"):
        ObsSpec(max_degree=topo.max_degree, info="nearest")


def test_the_original_information_has_far_routers_and_no_distances():
    topo = dgn20()
    sim = BatchedRoutingSim(topo, Scenario(40), batch=2, seed=4)
    spec = ObsSpec.for_topology(topo, router_ids=True, info="original")
    obs = observe(sim, spec)
    f, r, d = obs.features, topo.n_routers, topo.max_degree
    assert f.shape[2] == 6 + 6 * d + 2 * r + d * r
    for field in (Slot.FAR_DIST, Slot.ON_PATH):
        assert not f[..., slot_columns(d, field)].any()
    assert not f[..., Own.TARGET_DIST].any()
    far = f[..., spec.far_ids_start:].reshape(2, 40, d, r)
    exists = f[..., slot_columns(d, Slot.EXISTS)] > 0.5
    assert np.array_equal(far.sum(-1), exists)  # one far router per link, none beyond the degree
    nbr = np.take(topo.nbr_of, sim.node, axis=0)
    assert np.array_equal(np.where(exists, far.argmax(-1), -1), np.where(exists, nbr, -1))


@pytest.mark.parametrize("n_routers", [2, 20, 197, 70000])
def test_sources_and_targets_drawn_at_once_are_the_stream_of_two_draws(n_routers):
    # draw_packets takes both in one call; the reference loop (and earlier runs) took two
    for n in (1, 2, 3, 17, 64):
        ours, theirs = np.random.default_rng(n), np.random.default_rng(n)
        for _ in range(3):
            node, target, size = draw_packets(ours, n, n_routers)
            assert np.array_equal(node, theirs.integers(0, n_routers, n))
            assert np.array_equal(target, theirs.integers(0, n_routers, n))
            assert np.array_equal(size, theirs.random(n))
        assert ours.bit_generator.state == theirs.bit_generator.state


def test_feature_columns_read_by_name_are_what_they_say():
    topo = dgn20()
    sim = BatchedRoutingSim(topo, Scenario(30), batch=2, seed=4)
    for _ in range(15):
        sim.step(topo.next_action[sim.node, sim.target])
    obs = observe(sim)
    f, d = obs.features, topo.max_degree
    assert np.array_equal(f[..., Own.IN_TRANSIT] > 0.5, sim.remaining > 0)
    assert np.allclose(f[..., Own.SIZE], sim.size)
    assert np.array_equal(f[..., Own.AT_TARGET] > 0.5, sim.node == sim.target)
    assert np.array_equal(f[..., slot_columns(d, Slot.EXISTS)] > 0.5, obs.action_mask[..., 1:])
    slot_load = np.where(topo.link_of[sim.node] >= 0,
                         np.take_along_axis(sim.load[:, None, :], np.maximum(topo.link_of[sim.node], 0), -1), 0.0)
    assert np.allclose(f[..., slot_columns(d, Slot.LOAD)], slot_load / sim.scenario.capacity)
    on_path = f[..., slot_columns(d, Slot.ON_PATH)] > 0.5
    at_router = ~obs.in_transit & (sim.node != sim.target)
    assert np.array_equal((1 + on_path.argmax(-1))[at_router], obs.next_hop[at_router])
    assert f.shape[-1] == ids_start(d) == OWN_FEATURES + SLOT_FEATURES * d
