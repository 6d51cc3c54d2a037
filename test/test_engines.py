"""The compiled engine (Numba kernels) against the NumPy engine, every step, and its
fallback. The oracle tests in test_sim.py run on both engines as well."""

import numpy as np
import pytest

from dgn_routing.core import kernels
from dgn_routing.core.observation import ObsSpec, observe
from dgn_routing.core.policies import RandomPolicy
from dgn_routing.core.sim import BatchedRoutingSim, Scenario
from dgn_routing.core.topology import dgn20, load_topology
from dgn_routing.learn.registry import make_policy

OBS_FIELDS = ("features", "neighbours", "neighbour_mask", "action_mask", "node", "target", "in_transit", "size",
              "degree", "next_hop")
STATS = ("delivered", "dropped", "lost", "delay_sum", "blocked", "attempts", "load_sum", "reward_sum")


def assert_same_run(topo, scenario, faults, steps, policy_name="random", batch=3, spec=None):
    sims = [BatchedRoutingSim(topo, scenario, batch=batch, seed=7, faults=faults, engine=e)
            for e in ("numpy", "compiled")]
    assert [s.engine for s in sims] == ["numpy", "compiled"]
    policy = make_policy(policy_name, topo) if policy_name != "random" else RandomPolicy()
    rngs = [np.random.default_rng(3), np.random.default_rng(3)]
    ended = 0
    for step in range(steps):
        obs = [observe(s, spec) for s in sims]
        for f in OBS_FIELDS:
            a, b = getattr(obs[0], f), getattr(obs[1], f)
            assert a.dtype == b.dtype and np.array_equal(a, b), (step, f)
        res = [s.step(policy.act(o, r)) for s, o, r in zip(sims, obs, rngs)]
        for f in ("rewards", "delivered", "dropped", "blocked", "delays", "lost"):
            a, b = getattr(res[0], f), getattr(res[1], f)
            assert (a is None and b is None) or np.array_equal(a, b), (step, f)
        for key in BatchedRoutingSim._STATE + ("vacant", "t"):
            assert np.array_equal(getattr(sims[0], key), getattr(sims[1], key)), (step, key)
        for key in STATS:
            assert np.array_equal(getattr(sims[0].stats, key), getattr(sims[1].stats, key)), (step, key)
        ended += int(res[0].done.sum())
    assert ended > steps // 4  # traffic moved: packets ended all along
    return sims


@pytest.mark.parametrize("topo_spec,scenario,faults", [
    ("dgn20", Scenario(60), None),
    ("dgn20", Scenario(40, arrival="dispatch", ttl=20), None),
    # a packet count above 64 takes the NumPy engine's sorted neighbourhoods
    ("nearest:n=40,degree=6,seed=1", Scenario(90, ttl=60), {30: ({2, 5}, {4}), 90: ((), {4, 9, 11}), 160: ((), ())}),
    ("dgn20", Scenario(50, arrival="dispatch"), {1: ((), {0}), 50: ({7}, ()), 120: ((), {3, 12})}),
])
def test_compiled_engine_equals_numpy_engine_every_step(topo_spec, scenario, faults):
    topo = load_topology(topo_spec)
    assert_same_run(topo, scenario, faults, 250)


def test_compiled_engine_equals_numpy_engine_for_a_learned_policy_and_capacity_lifted():
    topo = load_topology("dgn20")
    policy = make_policy("dgn:dgn20", topo)
    assert_same_run(topo, Scenario(40, neighbours=policy.spec.neighbours), {60: ({1}, {6})}, 120, "dgn:dgn20",
                    batch=2, spec=policy.spec)
    assert_same_run(topo, Scenario(60, enforce_capacity=False), None, 100, "shortest")


def test_a_wider_spec_than_the_graph_observes_the_same_on_both_engines():
    topo = load_topology("dgn20")
    assert_same_run(topo, Scenario(30, neighbours=2), None, 60, spec=ObsSpec(max_degree=5, neighbours=2), batch=2)


def test_the_original_information_observes_the_same_on_both_engines_under_faults():
    topo = load_topology("dgn20")
    spec = ObsSpec.for_topology(topo, router_ids=True, info="original")
    sims = assert_same_run(topo, Scenario(40), {20: ({3}, {6})}, 60, spec=spec, batch=2)
    f = observe(sims[0], spec).features[..., spec.far_ids_start:].reshape(2, 40, topo.max_degree, -1)
    assert not f[..., 6].any()  # router 6 is down: no link names it as its far end


@pytest.mark.parametrize("neighbourhood", ["relevance", "index"])
@pytest.mark.parametrize("topo_spec,packets,k,policy", [
    ("dgn20", 40, 3, "random"),
    ("nearest:n=40,degree=6,seed=1", 90, 8, "random"),  # above 64 packets; more than k + 1 compete at busy routers
    ("dgn20", 4, 5, "shortest-bl"),  # fewer packets than k + 1 (routed: a random walk rarely arrives)
])
def test_relation_codes_and_relevance_neighbourhoods_are_the_same_on_both_engines(topo_spec, packets, k, policy,
                                                                                  neighbourhood):
    """The compiled relate kernel against the NumPy statement, every step, under faults
    (vacant slots, routers down and back, a cut link)."""
    topo = load_topology(topo_spec)
    spec = ObsSpec.for_topology(topo, neighbours=k, neighbourhood=neighbourhood, relations=True)
    sims = assert_same_run(topo, Scenario(packets, neighbours=k), {15: ({2}, {4}), 40: ((), {1, 9}), 70: ((), ())},
                           100, policy, spec=spec)
    codes = observe(sims[1], spec).features[..., spec.relations_start:]
    assert (codes >= 16).any()  # relations about a link slot came up (a competitor on one, or a far end)


def test_a_bad_action_is_refused_alike_and_the_compiled_sim_is_unchanged():
    topo = load_topology("dgn20")
    for engine in ("numpy", "compiled"):
        sim = BatchedRoutingSim(topo, Scenario(5), batch=2, seed=0, engine=engine)
        at_router = np.flatnonzero(sim.node[1] != sim.target[1])[0]
        actions = np.zeros((2, 5), np.int64)
        actions[1, at_router] = 4  # every dgn20 router has 3 links
        with pytest.raises(ValueError, match=f"action 4 for packet {at_router} of network 1 .* which has 3 links"):
            sim.step(actions)
    assert sim.t == 0
    faulty = BatchedRoutingSim(topo, Scenario(5), seed=0, faults={1: ({int(topo.link_of[sim.node[0, 0], 0])}, ())},
                               engine="compiled")
    actions = np.zeros((1, 5), np.int64)
    p = int(np.flatnonzero((faulty.node[0] != faulty.target[0]) & ~faulty.usable[faulty.node[0], 0])[0])
    actions[0, p] = 1
    with pytest.raises(ValueError, match="that link is down"):
        faulty.step(actions)


def test_without_numba_the_compiled_engine_says_so_once_and_numpy_runs(monkeypatch, capsys):
    monkeypatch.setattr(kernels, "numba", None)
    monkeypatch.setattr(kernels, "_tried", True)
    monkeypatch.setattr(kernels, "_IMPORT_ERROR", "ModuleNotFoundError: No module named 'numba'")
    monkeypatch.setattr(kernels, "_warned", set())
    topo = load_topology("dgn20")
    sims = [BatchedRoutingSim(topo, Scenario(10), engine="compiled"), BatchedRoutingSim(topo, Scenario(10))]
    assert [s.engine for s in sims] == ["numpy", "numpy"]
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["dgn_routing: the compiled engine cannot run: numba could not be imported "
                   "(ModuleNotFoundError: No module named 'numba'); using the numpy engine"]
    sims[0].step(np.zeros((1, 10), np.int64))  # it runs


def test_an_unknown_engine_is_refused_naming_the_choices(monkeypatch):
    topo = load_topology("dgn20")
    with pytest.raises(ValueError, match="engine must be one of compiled, numpy, got 'fast'"):
        BatchedRoutingSim(topo, Scenario(10), engine="fast")
    monkeypatch.setenv(kernels.ENGINE_VARIABLE, "numpy")
    assert BatchedRoutingSim(topo, Scenario(10)).engine == "numpy"


@pytest.mark.parametrize("width", [1, 2, 4, 7, 8])  # 7: the bytes' kernel; the others: one word a row
def test_the_random_policy_picks_the_same_allowed_action_compiled_and_in_numpy(monkeypatch, width):
    rng = np.random.default_rng(width)
    mask = rng.random((50, 30, width)) < 0.5
    mask[::2] = np.arange(width) < rng.integers(1, width + 1, (25, 30, 1))  # rows that allow a prefix
    mask[..., 0] = True  # stay is always allowed
    obs = type("Obs", (), {"action_mask": mask})()
    compiled = RandomPolicy().act(obs, np.random.default_rng(1))
    monkeypatch.setattr("dgn_routing.core.policies.compiled_unavailable", lambda: "off for this test")
    plain = RandomPolicy().act(obs, np.random.default_rng(1))
    assert np.array_equal(compiled, plain) and np.take_along_axis(mask, plain[..., None], axis=2).all()
    assert len(np.unique(plain)) == width


def test_the_pettingzoo_env_and_rollouts_run_on_the_compiled_engine_by_default(monkeypatch):
    from dgn_routing.core import rollout
    from dgn_routing.envs.pettingzoo_env import RoutingParallelEnv

    monkeypatch.delenv(kernels.ENGINE_VARIABLE, raising=False)
    env = RoutingParallelEnv()
    env.reset(seed=0)
    assert env._sim.engine == "compiled"
    made = []

    class Recorded(BatchedRoutingSim):
        def __init__(self, *a, **kw):
            super().__init__(*a, **kw)
            made.append(self.engine)

    monkeypatch.setattr(rollout, "BatchedRoutingSim", Recorded)
    rollout.run_policy(load_topology("dgn20"), Scenario(10), RandomPolicy(), 20, 5, 2, 0)
    assert made == ["compiled"]


def test_a_compiled_row_sum_equals_numpys_bit_for_bit():
    # the kernel's load and reward statistics must equal the NumPy engine's .sum(axis=1)
    assert kernels.compiled_unavailable() is None  # numba is a dependency
    kernels.step_core.get()  # compiles the helpers too
    rng = np.random.default_rng(0)
    for n in [*range(0, 300), 1000, 1023, 4097, 33333]:
        row = rng.random(n) * 10 - 3
        assert kernels._pairwise_sum(row, 0, n) == row.sum(), n


def test_the_competitor_columns_are_the_lower_index_claims_on_each_link_on_both_engines():
    """The privileged columns of ObsSpec.competitors, on a torus of equal lengths under faults:
    equal on both engines, and equal to a plain loop's sum of the sizes that lower-index
    packets at either end of each link would claim on it (their shortest path), with the
    flag that this packet's claim would still fit."""
    from dgn_routing.core.features import Slot, ids_start, slot_column

    topo = load_topology("torus:rows=4,cols=5,length=2")
    spec = ObsSpec.for_topology(topo, competitors=True)
    sims = assert_same_run(topo, Scenario(45), {40: ({3}, {6})}, 80, spec=spec, batch=2)
    obs = observe(sims[0], spec)
    start, d = ids_start(spec.max_degree), spec.max_degree
    link_of = np.where(topo.link_of >= 0, topo.link_of, -1)
    seen = 0
    for b in range(2):
        here = (obs.in_transit[b] == 0) & ~sims[0].vacant[b]
        wants = [link_of[obs.node[b, j], obs.next_hop[b, j] - 1] if here[j] and obs.next_hop[b, j] > 0 else -2
                 for j in range(45)]
        for i in np.flatnonzero(here):
            for k in range(topo.degree[obs.node[b, i]]):
                if obs.features[b, i, slot_column(k, Slot.EXISTS)] < 0.5:
                    continue  # a cut link or a dead neighbour: nothing to claim
                lk = link_of[obs.node[b, i], k]
                claims = sum(obs.size[b, j] for j in range(i) if wants[j] == lk)
                assert obs.features[b, i, start + k] == pytest.approx(claims, abs=1e-6)
                f = obs.features[b, i]
                fits = f[slot_column(k, Slot.LOAD)] - f[slot_column(k, Slot.RELEASING)] + claims + obs.size[b, i]
                assert obs.features[b, i, start + d + k] == (fits <= 1.0 + 1e-6)
                seen += claims > 0
    assert seen > 10  # packets did compete for links
    assert spec.n_features == ids_start(d) + 2 * d


def test_a_topology_with_read_only_tables_runs_on_the_kernels_already_compiled():
    """Ray hands a topology over with read-only arrays, a signature of its own to Numba: the
    simulator takes writable copies, so nothing compiles again (a trainer's first
    generation was 8-10 s late, compiling), and the run is the same."""
    import copy

    topo = load_topology("dgn20")
    topo.degree, topo.closed_nbhd, topo.next_action  # (computed now, so the copy holds them too)
    frozen = copy.copy(topo)
    for name, value in vars(topo).items():  # every table read-only, as unpickled from Ray's store
        if isinstance(value, np.ndarray):
            value = value.copy()
            value.flags.writeable = False
            setattr(frozen, name, value)
    assert not frozen.degree.flags.writeable
    runs = []
    for t in (topo, frozen):
        sim = BatchedRoutingSim(t, Scenario(30, ttl=12), batch=2, seed=5, engine="compiled")
        rng = np.random.default_rng(5)
        for _ in range(25):
            sim.step(RandomPolicy().act(observe(sim), rng))
        runs.append((sim.node.copy(), sim.stats.delivered.copy()))
        if t is topo:  # every kernel's signatures after a run on writable tables ...
            seen = {k: len(getattr(kernels, k).get().signatures) for k in ("step_core", "observe_core", "inject_core")}
    assert {k: len(getattr(kernels, k).get().signatures) for k in seen} == seen  # ... and none new after
    assert all((a == b).all() for a, b in zip(runs[0], runs[1]))


@pytest.mark.parametrize("loop", ["OriginalLoop", "PythonOnlyLoop"])
def test_the_speed_baseline_loops_keep_the_rules_and_observe_35_numbers(loop):
    """The loops the speed ratios are quoted against (``tools/bench.py``) route by the same
    rules: a link's load is the sizes of the packets on it and never above 1, a packet on a
    link sits at one of its ends, and packets arrive (and are replaced) as they go."""
    import dgn_routing.tools.bench as bench

    topo = dgn20()
    sim = getattr(bench, loop)(topo, 40, seed=3)
    data = sim.data
    links = getattr(sim, "edges", None) or sim.links
    moved = set()
    for _ in range(300):
        before = [(d.now, d.target) for d in data]
        sim.full_step()
        moved |= {i for i, d in enumerate(data) if (d.now, d.target) != before[i]}
        loads = [0.0] * len(links)
        for d in data:
            if d.edge != -1:
                loads[d.edge] += d.size
                link = links[d.edge]
                ends = (link.start, link.end) if loop == "OriginalLoop" else (link.a, link.b)
                assert d.now in ends
        for link, load in zip(links, loads):
            assert abs(link.load - load) < 1e-9 and link.load <= 1 + 1e-9
    assert len(moved) == 40  # every packet moved or was replaced
    obs = sim.observation()
    assert all(len(o) == 35 for o in obs)
    if loop == "OriginalLoop":  # the neighbourhood: self, then the first 3 others at or next to its router
        for i, d in enumerate(data):
            near = {d.now, *sim.router[d.now].neighbor}
            first = [j for j, q in enumerate(data) if j != i and q.now in near][:3]
            assert d.neigh == [i] + first + [-1] * (3 - len(first))
