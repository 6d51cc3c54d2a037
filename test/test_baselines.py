import math

import numpy as np
import pytest

from dgn_routing.core.metrics import mean_ci, t_quantile_975
from dgn_routing.core.policies import RandomPolicy
from dgn_routing.core.rollout import run_policy
from dgn_routing.core.sim import Scenario
from dgn_routing.core.topology import dgn20
from dgn_routing.learn.registry import make_policy


@pytest.mark.parametrize(
    "policy,delay,throughput",
    [("shortest", 8.4, 2.38), ("shortest-bl", 9.8, 2.04)],
)
def test_reference_figures_dgn20_20_packets(policy, delay, throughput):
    """The scenario document's figures (true arrival, steps after 1000 counted): within 3%."""
    topo = dgn20()
    r = run_policy(topo, Scenario(20), make_policy(policy, topo), steps=13000, warmup=1000, batch=8, seed=0).as_dict()
    assert r["mean_delay"] == pytest.approx(delay, rel=0.03)
    assert r["throughput"] == pytest.approx(throughput, rel=0.03)
    assert r["injected"] == r["delivered"] + r["in_flight"] + r["dropped"]


def test_bandwidth_limit_costs_delay_and_random_is_worst():
    topo = dgn20()
    res = {
        name: run_policy(topo, Scenario(40), make_policy(name, topo), steps=3000, warmup=300, batch=4, seed=1).as_dict()
        for name in ("random", "shortest", "shortest-bl")
    }
    assert res["shortest"]["mean_delay"] < res["shortest-bl"]["mean_delay"] < res["random"]["mean_delay"]
    assert res["shortest"]["blocked_per_step"] == 0 and res["shortest-bl"]["blocked_per_step"] > 0
    assert 0 < res["shortest-bl"]["link_utilisation"] <= 1


def test_random_policy_respects_the_mask_and_covers_it():
    from dgn_routing.core.observation import observe
    from dgn_routing.core.sim import BatchedRoutingSim
    from dgn_routing.core.topology import load_topology

    topo = load_topology("waxman:n=40,alpha=0.4,beta=0.4,seed=0")
    sim = BatchedRoutingSim(topo, Scenario(200), batch=4, seed=0)
    obs = observe(sim)
    actions = np.stack([RandomPolicy().act(obs, np.random.default_rng(s)) for s in range(50)])
    assert (actions <= topo.degree[sim.node][None]).all() and (actions >= 0).all()
    assert actions.max() == topo.max_degree


def test_unknown_policy_lists_choices():
    with pytest.raises(ValueError, match="unknown policy 'floyd'.*shortest-bl"):
        make_policy("floyd", dgn20())


def test_mean_ci_uses_student_t():
    v = np.array([1.0, 2.0, 3.0, 4.0, 5.0])
    mean, half = mean_ci(v)
    assert mean == 3.0
    assert half == pytest.approx(2.776 * np.std(v, ddof=1) / math.sqrt(5))
    assert math.isnan(mean_ci(np.array([2.0]))[1])
    assert mean_ci(np.array([np.nan, 1.0, 3.0]))[0] == 2.0
    assert t_quantile_975(100) == 1.96


def test_q_routing_learns_online_and_saves_its_table(tmp_path):
    from dgn_routing.core.q_routing import QRoutingPolicy, load_q_policy, save_q_table

    topo = dgn20()
    policy = make_policy("q-routing", topo)
    start = policy.q.copy()
    r = run_policy(topo, Scenario(40), policy, steps=1500, warmup=300, batch=2, seed=3).as_dict()
    assert r["delivered"] > 0 and r["injected"] == r["delivered"] + r["in_flight"]
    changed = np.abs(policy.q - start) > 1e-9
    assert changed.any()  # estimates moved with the congestion it saw
    valid = topo.link_of >= 0
    assert (policy.q[:, :, ~valid.any(axis=0)] >= 1e5).all() if (~valid).any() else True
    path = save_q_table(tmp_path / "qr", policy, {"steps": 1500})
    loaded = make_policy(f"q-routing:{path}", topo)
    assert np.allclose(loaded.q, policy.q.astype(np.float32))
    from dgn_routing.core.files import CheckpointError
    from dgn_routing.core.topology import load_topology

    with pytest.raises(CheckpointError, match="not for"):
        load_q_policy(str(path), load_topology("regular:n=20,degree=3,seed=0"))
    assert isinstance(loaded, QRoutingPolicy)


def test_q_routing_update_follows_the_rule():
    """One packet, line 0-(2)-1-(1)-2, target 2: after it leaves router 1 after waiting 0
    steps, Q[1, 2, slot to 2] moves eta of the way to (1 + 1) + 0."""
    from dgn_routing.core.observation import observe
    from dgn_routing.core.q_routing import QRoutingPolicy
    from dgn_routing.core.sim import BatchedRoutingSim
    from dgn_routing.core.topology import Topology

    topo = Topology([(0, 1), (1, 2)], [2, 1], [(0, 0), (0.5, 0), (1, 0)])
    policy = QRoutingPolicy(topo, eta=0.5)
    policy.q[1, 2, 1] = 10.0  # router 1's slot 1 leads to 2
    policy.q[1, 2, 0] = 50.0  # and looks better than going back to 0
    sim = BatchedRoutingSim(topo, Scenario(1), seed=0)
    sim.node[0, 0], sim.target[0, 0] = 1, 2
    policy.before_step(sim)
    sim_result = sim.step(policy.act(observe(sim), np.random.default_rng(0)))
    policy.after_step(sim, sim_result)
    assert policy.q[1, 2, 1] == pytest.approx(10.0 + 0.5 * (2.0 - 10.0))


def test_adaptive_without_its_wait_term_routes_exactly_as_shortest_bl():
    """Its cost without the wait is the shortest path's (hop length + the far end's distance),
    read from the observation alone: the same run, packet for packet."""
    topo = dgn20()
    runs = [run_policy(topo, Scenario(packets=40), make_policy(name, topo), 400, 50, 4, 3).as_dict()
            for name in ("shortest-bl", "adaptive:0")]
    for key in ("delivered", "mean_delay", "throughput", "blocked_per_step"):
        assert runs[0][key] == runs[1][key], key


def test_adaptive_leaves_a_full_link_for_an_equally_short_free_one():
    """Packets at routers of two or more links: make another link a quarter step longer than
    the shortest path's and free, and the shortest one full with nothing leaving it.
    ``adaptive`` leaves the full one (it costs its expected wait, at least half a step), for
    that free one or one cheaper still; with no wait weight it keeps to the shortest path."""
    from dgn_routing.core.features import Own, Slot, slot_column
    from dgn_routing.core.observation import observe
    from dgn_routing.core.sim import BatchedRoutingSim

    topo = dgn20()
    policy = make_policy("adaptive", topo)
    spec = policy.spec
    sim = BatchedRoutingSim(topo, Scenario(packets=40), batch=2, seed=1)
    for _ in range(30):
        sim.step(policy.act(observe(sim, spec), None))
    obs = observe(sim, spec)
    f = obs.features
    shortest = make_policy("shortest-bl", topo).act(obs, None)
    column = lambda i, field: slot_column(i, field)  # noqa: E731
    rewired = []
    for b, p in zip(*np.nonzero((f[..., Own.IN_TRANSIT] < 0.5) & (obs.degree >= 2) & (shortest > 0))):
        k = int(shortest[b, p]) - 1
        j = next(i for i in range(int(obs.degree[b, p])) if i != k and obs.action_mask[b, p, i + 1])
        cost = {i: f[b, p, column(i, Slot.LENGTH)] * spec.length_scale
                + f[b, p, column(i, Slot.FAR_DIST)] * spec.dist_scale for i in (j, k)}
        f[b, p, column(j, Slot.FAR_DIST)] += (cost[k] - cost[j] + 0.25) / spec.dist_scale
        f[b, p, column(j, Slot.LOAD)] = f[b, p, column(j, Slot.RELEASING)] = 0.0
        f[b, p, column(k, Slot.LOAD)], f[b, p, column(k, Slot.RELEASING)] = 1.0, 0.0
        rewired.append((b, p, j + 1, k + 1))
    assert len(rewired) > 5
    adaptive, no_wait = policy.act(obs, None), make_policy("adaptive:0", topo).act(obs, None)
    assert all(adaptive[b, p] not in (0, k) for b, p, _, k in rewired)  # not the full link, and no waiting
    assert [no_wait[b, p] for b, p, _, _ in rewired] == [k for _, _, _, k in rewired]


def test_a_row_against_its_baseline_is_better_or_worse_only_in_both_measures():
    from dgn_routing.tools.evaluate import against

    base = {"mean_delay": 10.0, "throughput": 2.0}
    got = against({"mean_delay": 9.0, "throughput": 2.2}, base)
    assert got["both"] == "better" and got["delay_ratio"] == 0.9 and abs(got["throughput_ratio"] - 1.1) < 1e-12
    assert against({"mean_delay": 11.0, "throughput": 1.8}, base)["both"] == "worse"
    # a lower delay with a lower throughput (stranded packets) is not better
    assert against({"mean_delay": 9.0, "throughput": 1.8}, base)["both"] == "mixed"
    assert against(base, base)["both"] == "mixed"
