"""The routers' state machines (protocol/router_machine.py) without ROS: groups of routers
wired together in memory, ticked as the lockstep clock ticks them, against run_lockstep."""

from collections import deque

import numpy as np
import pytest

from dgn_routing.core.observation import Observer, ObsSpec
from dgn_routing.core.sim import Scenario
from dgn_routing.core.topology import load_topology
from dgn_routing.learn.registry import make_policy
from dgn_routing.protocol.distributed import TrafficSource, run_lockstep
from dgn_routing.protocol.router_machine import (
    IDLE,
    MachineSettings,
    RouterGroup,
    RouterMachine,
    TickStart,
)


class MemoryNetwork:
    """Groups of routers (one a process) whose wires hand payloads to each other in memory.
    Payloads between groups wait in one queue, so they arrive after the sender's work, in
    any order the queue gives: as over DDS, where no order across topics holds."""

    def __init__(self, topo, scenario, groups, decide=None, settings=None, spec=None, wire_class=None):
        self.topo, self.scenario, self.decide = topo, scenario, decide
        spec = self.spec = spec or ObsSpec.for_topology(topo, neighbours=scenario.neighbours)
        observer = Observer(topo, spec, scenario.capacity, scenario.neighbours)
        settings = settings or MachineSettings(use_policy=decide is not None, free_running=False,
                                               tick_period_ms=0.0, transitions=False)
        self.between: deque = deque()
        self.reports: list[tuple] = []
        self.log: list[str] = []
        self.questions = 0
        self.groups = []
        for routers in groups:
            wire = (wire_class or MemoryWire)(self)
            group = RouterGroup(routers, wire)
            wire.group = group
            for r in sorted(routers):
                RouterMachine(r, topo, scenario, spec, observer, settings, group)
            self.groups.append(group)
        self.group_of = {r: g for g in self.groups for r in g.routers}

    def machine(self, router):
        return self.group_of[router].machines[router]

    def run_until_quiet(self):
        while True:
            more = False
            for g in self.groups:
                more |= g.drain() == 0.0
            if self.between:
                to, *rest = self.between.popleft()
                self.group_of[to].deliver(to, *rest)
                more = True
            if not more:
                return

    def lockstep(self, ticks, seed, faults=None):
        """Tick as the clock does: each tick's injections are the packets drawn for the slots
        that ended in the tick before; returns every ended packet, in the clock's order."""
        traffic = TrafficSource(self.topo, self.scenario, seed)
        links, dead = frozenset(), frozenset()

        def parts(t):
            state = faults.get(t, (links, dead)) if faults else (links, dead)
            return self.topo.components(*state) if state[0] or state[1] else None

        injected = traffic.draw(list(range(self.scenario.packets)), 0, parts(1))
        ended_all = []
        for t in range(1, ticks + 1):
            if faults and t in faults:
                links, dead = frozenset(faults[t][0]), frozenset(faults[t][1])
            by_source = {}
            for p in injected:
                by_source.setdefault(p.source, []).append(p)
            start = TickStart(t, by_source, links, dead)
            for g in self.groups:
                for m in g.machines.values():
                    m.on_tick(start)
            self.run_until_quiet()
            done = [rep for rep in self.reports if rep[0] == t]
            assert sorted(rep[1] for rep in done) == list(range(self.topo.n_routers)), f"tick {t} did not complete"
            assert all(self.machine(r).waiting_for == IDLE for r in range(self.topo.n_routers))
            ended = sorted((e for rep in done for e in rep[2]), key=lambda e: e.slot)
            ended_all.extend(ended)
            injected = traffic.draw([e.slot for e in ended], t, parts(t + 1))
        return ended_all


class MemoryWire:
    """What leaves a group goes at its flush only (as the node's one message a pass): a
    group that forgot to flush stalls the run."""

    def __init__(self, net):
        self.net, self.group, self.kept = net, None, []

    def publish(self, machine, phase, payload):
        for n in machine.remote_neighbours:
            self.kept.append((n, machine.tick, phase, machine.router, payload))

    def flush(self):
        self.net.between.extend(self.kept)
        self.kept = []

    def request(self, batch):
        self.net.questions += 1
        for router, table in batch:
            actions = self.net.decide(router, table)
            self.group.machines[router].decided(actions, None if actions is not None else "no answer",
                                                ("test", 1))
        return True

    def awaiting_answer(self):
        return False

    def publish_reports(self, reports):
        self.net.reports.extend(reports)

    def transition(self, *args):
        raise AssertionError("no trainer listens")

    def warn(self, text):
        self.net.log.append(text)

    def drop(self, sender, topic, reason):
        raise AssertionError(f"dropped from {sender} on {topic}: {reason}")


def expected_ended(topo, scenario, decide, ticks, seed, faults=None, spec=None):
    res = run_lockstep(topo, scenario, decide, ticks, seed, spec=spec, faults=faults)
    return [(e.tick, e.slot, e.pid, e.reason, e.delay) for e in res.ended]


def rows(ended):
    return [(e.tick, e.slot, e.pid, e.reason, e.delay) for e in ended]


@pytest.mark.parametrize("groups", [[range(20)], [range(0, 7), range(7, 14), range(14, 20)],
                                    [[r] for r in range(20)], [range(0, 20, 2), range(1, 20, 2)]])
def test_groups_wired_in_memory_tick_as_run_lockstep_does(groups):
    topo = load_topology("dgn20")
    scenario = Scenario(packets=40)
    net = MemoryNetwork(topo, scenario, groups)
    got = rows(net.lockstep(200, seed=4))
    assert len(got) > 100
    assert got == expected_ended(topo, scenario, lambda r, t: None, 200, seed=4)
    assert net.questions == 0 and not net.log


def test_a_learned_policy_asked_once_a_group_decides_as_in_run_lockstep():
    topo = load_topology("dgn20")
    policy = make_policy("dgn:dgn20", topo)
    scenario = Scenario(packets=40, neighbours=policy.spec.neighbours)

    def decide(router, table):
        return policy.act(table.observation(router, topo), None)[0, : table.n_own].astype(np.int64)

    net = MemoryNetwork(topo, scenario, [range(0, 10), range(10, 20)], decide=decide, spec=policy.spec)
    got = rows(net.lockstep(120, seed=2))
    assert len(got) > 60
    assert got == expected_ended(topo, scenario, decide, 120, seed=2, spec=policy.spec)
    assert net.questions > 0


def test_links_cut_and_restored_both_ends_in_other_groups_lose_and_deliver_as_run_lockstep():
    topo = load_topology("dgn20")
    scenario = Scenario(packets=40)
    cut = [k for k, (a, b) in enumerate(topo.edges.tolist()) if (a < 10) != (b < 10)][:3]
    faults = {50: (set(cut), set()), 110: (set(), set())}
    net = MemoryNetwork(topo, scenario, [range(0, 10), range(10, 20)])
    got = rows(net.lockstep(160, seed=7, faults=faults))
    assert "link_down" in {r[3] for r in got}
    assert got == expected_ended(topo, scenario, lambda r, t: None, 160, seed=7, faults=faults)


def test_a_router_that_starts_afresh_takes_back_its_queued_question_and_late_start():
    """Taken for dead while it runs, a router drops its state and rejoins. A question it had
    queued for its process's next request must go with it: sent, its answer found no table,
    and the process crashed (seen after a false death on a starved machine)."""
    topo = load_topology("dgn20")
    net = MemoryNetwork(topo, Scenario(packets=40), [[0, 1]])
    group = net.groups[0]
    a, b = group.machines[0], group.machines[1]
    a.joined = b.joined = True
    group.asking = [(0, "router 0's table"), (1, "router 1's table")]
    group.starting = [(0.0, a), (0.0, b)]
    a.on_fault("router_down", 0, 7, "its lease lapsed")  # the clock names it dead
    assert group.asking == [(1, "router 1's table")] and group.starting == [(0.0, b)]
    assert a.table is None and not a.joined and a.tick == 0
    assert any("dropping its state and rejoining" in line for line in net.log)


def test_a_payload_from_a_router_that_is_not_a_neighbour_is_dropped_by_the_group():
    topo = load_topology("dgn20")
    dropped = []
    net = MemoryNetwork(topo, Scenario(packets=40), [range(20)])
    net.groups[0].wire.drop = lambda sender, topic, reason: dropped.append((sender, reason))
    far = next(r for r in range(20) if r not in topo.neighbours_of(0) and r != 0)
    net.groups[0].deliver(0, 1, 1, far, object())
    assert dropped and dropped[0][0] == far and "not a neighbour of 0" in dropped[0][1]


def test_a_lockstep_tick_older_than_the_clocks_newest_changes_nothing():
    """The lockstep clock's ticks only go forward: an older one (a forged copy, say, naming
    this router down) is ignored, where acting on it once made a running router drop its state
    and rejoin (found by the fuzz test)."""
    topo = load_topology("dgn20")
    scenario = Scenario(packets=40)
    net = MemoryNetwork(topo, scenario, [range(0, 10), range(10, 20)])
    expected = rows(net.lockstep(30, seed=3))
    m = net.machine(5)
    done, packets = m.done_tick, dict(m.core.packets)
    m.on_tick(TickStart(1, {}, frozenset(), frozenset({5})))
    assert m.joined and m.done_tick == done and m.core.packets == packets and not net.log
    assert expected == expected_ended(topo, scenario, lambda r, t: None, 30, seed=3)


def test_a_free_running_router_takes_injections_whatever_tick_the_message_names():
    """Free-running, the clock's tick messages name the reports they answer, which come from
    each process in its own time: in no order. An injection in a message that names an older
    tick than an earlier one is still the router's (dropping it left a benchmark's network
    with half its packets)."""
    from dgn_routing.protocol.distributed import PacketState

    topo = load_topology("dgn20")
    settings = MachineSettings(use_policy=False, free_running=True, tick_period_ms=0.0, transitions=False)
    net = MemoryNetwork(topo, Scenario(packets=40), [range(20)], settings=settings)
    m = net.machine(3)
    m.on_tick(TickStart(10, {}, frozenset(), frozenset()))
    packet = PacketState(0, 1, 3, 7, 0.5, 0, 0, -1, 0)
    m.on_tick(TickStart(4, {3: [packet]}, frozenset(), frozenset()))
    assert m.injections == [packet]


def test_a_router_can_use_payloads_of_its_unfinished_tick_and_the_next_only_once_ticking():
    """A neighbour that waits for this router is at most one tick ahead; a payload beyond
    that comes from one that stopped waiting (the router is taken for down and starts
    afresh), so the node need not decode it. Before it joins, any later tick may be its
    first."""
    topo = load_topology("dgn20")
    net = MemoryNetwork(topo, Scenario(packets=40), [range(0, 10), range(10, 20)])
    m = net.machine(5)
    assert m.can_use(7) and not m.joined  # not ticking yet: the clock may start it there
    net.lockstep(12, seed=1)
    d = m.done_tick
    assert d == 12 and m.joined
    assert [m.can_use(t) for t in (d - 1, d, d + 1, d + 2, d + 3)] == [False, False, True, True, False]


def test_a_free_running_tick_that_ends_early_starts_the_next_when_its_period_is_up():
    """Free-running, a router's next tick starts ``tick_period_ms`` after its last began: the
    group says how long the spin loop may wait for messages until then, and starts it at
    the first drain from then on. (Left to the 20 ms timer, a network asked for 1 ms ticks
    spent most of its time waiting: 180 ticks/s where the work allowed 430.)"""
    import time

    topo = load_topology("dgn20")
    settings = MachineSettings(use_policy=False, free_running=True, tick_period_ms=30.0, transitions=False)
    net = MemoryNetwork(topo, Scenario(packets=40), [range(20)], settings=settings)
    group = net.groups[0]
    for m in group.machines.values():
        m.on_tick(TickStart(1, {}, frozenset(), frozenset()))  # the clock's first: ticking
    t0 = time.perf_counter()
    for m in group.machines.values():
        m.on_timer()
    wait = group.drain()  # the whole tick: no neighbour is elsewhere
    assert all(m.done_tick == 1 and m.waiting_for == IDLE for m in group.machines.values())
    assert wait is not None and 0.0 < wait <= 0.030 - (time.perf_counter() - t0) + 1e-3
    for m in group.machines.values():
        m.on_timer()  # the timer leaves them to the group, whose start is due later
    assert group.drain() > 0.0 and all(m.done_tick == 1 for m in group.machines.values())
    while wait is not None and not all(m.done_tick == 2 for m in group.machines.values()):
        time.sleep(wait)  # (each router's own start is due: the group says when the next one is)
        wait = group.drain()
    assert all(m.done_tick == 2 for m in group.machines.values()) and wait > 0.0  # and the next is due in turn
    assert all(m.tick_started - t0 >= 0.030 for m in group.machines.values())

    late = MachineSettings(use_policy=False, free_running=True, tick_period_ms=0.0, transitions=False)
    net = MemoryNetwork(topo, Scenario(packets=40), [range(20)], settings=late)
    group = net.groups[0]
    for m in group.machines.values():
        m.on_tick(TickStart(1, {}, frozenset(), frozenset()))
        m.on_timer()
    assert group.drain() == 0.0  # late already: due at once, so the loop does not wait
    group.drain()
    assert all(m.done_tick == 2 for m in group.machines.values())


def _random_served_net(spec, seed=0):
    import torch

    from dgn_routing.learn.dgn import RoutingQNet
    from dgn_routing.learn.inference import NumpyQNet
    from dgn_routing.learn.model_config import ModelConfig

    torch.manual_seed(seed)
    model = RoutingQNet(ModelConfig(kind="dgn", n_features=spec.n_features, n_actions=spec.n_actions, hidden=32,
                                    heads=4, allow_stay=False, relations=spec.neighbours if spec.relations else 0))
    return NumpyQNet(model.config, {k: v.numpy() for k, v in model.state_dict().items()})


@pytest.mark.parametrize("relations,groups,faults", [
    (False, [range(20)], None),
    (True, [range(20)], None),  # rows with relation codes, neighbourhoods by relevance
    (True, [range(20)], {30: ({0, 5, 11}, set()), 60: (set(), set())}),  # links cut and restored
])
def test_a_co_located_batch_runs_once_per_packet_and_decides_as_table_by_table(relations, groups, faults):
    """A process's own tables hold each packet's row many times over (its holder's, and the
    copies its neighbours got): the co-located policy's pass runs once per packet and tick,
    with the values of the tables joined as they are, and the run ends as run_lockstep's."""
    from dgn_routing.ros.convert import table_rows
    from dgn_routing.ros.policy_node import join_tables, one_row_per_packet

    topo = load_topology("dgn20")
    spec = ObsSpec.for_topology(topo, neighbours=3, neighbourhood="relevance" if relations else "index",
                                relations=relations)
    scenario = Scenario(packets=40, neighbours=3)
    qnet = _random_served_net(spec)
    shared = spec.relations_start if relations else spec.n_features
    merged_rows, joined_rows = [], []

    def decide(router, table):  # table by table, as run_lockstep asks
        return qnet.q_rows(table.features, table.neighbours, table.neighbour_mask, table.action_mask,
                           np.arange(table.n_own)).argmax(-1).astype(np.int64)

    class MergingWire(MemoryWire):
        def request(self, batch):
            self.net.questions += 1
            request = table_rows(batch, [self.group.machines[r].tick for r, _ in batch])
            joined = join_tables([request])
            merged = one_row_per_packet(*joined, request.packets, shared)
            assert merged is not None
            assert len(merged[0]) == len(np.unique(request.packets)) < len(joined[0]) or len(batch) == 1
            q_joined, q_merged = qnet.q_rows(*joined), qnet.q_rows(*merged)
            assert np.allclose(q_merged, q_joined, atol=1e-5)
            merged_rows.append(len(merged[0]))
            joined_rows.append(len(joined[0]))
            actions = q_merged.argmax(-1).astype(np.int64)
            i = 0
            for router, table in batch:
                self.group.machines[router].decided(actions[i:i + table.n_own], None, ("test", 1))
                i += table.n_own
            return True

    net = MemoryNetwork(topo, scenario, groups, decide=decide, spec=spec, wire_class=MergingWire)
    got = rows(net.lockstep(90, seed=5, faults=faults))
    assert len(got) > 5  # (a random model: few deliveries, but every decision counts)
    assert got == expected_ended(topo, scenario, decide, 90, seed=5, spec=spec, faults=faults)
    assert sum(merged_rows) * 3 < sum(joined_rows)  # (dgn20 at 40 packets: about 7 copies of each)


def test_a_batch_whose_copies_of_a_packet_disagree_is_joined_as_it_is():
    """Copies of a packet that differ (a bug, or two ticks given as one) are not merged: the
    tables are then joined as they are, so no router gets another table's values."""
    from dgn_routing.ros.convert import table_rows
    from dgn_routing.ros.policy_node import join_tables, one_row_per_packet

    topo = load_topology("dgn20")
    spec = ObsSpec.for_topology(topo, neighbours=3)
    batches = []

    class KeepingWire(MemoryWire):
        def request(self, batch):
            batches.append(list(batch))
            return super().request(batch)

    net = MemoryNetwork(topo, Scenario(packets=40), [range(20)], decide=lambda r, t: np.zeros(t.n_own, np.int64),
                        spec=spec, wire_class=KeepingWire)
    net.lockstep(5, seed=1)
    batch = batches[-1]
    request = table_rows(batch, [5] * len(batch))
    joined = join_tables([request])
    assert one_row_per_packet(*joined, request.packets, spec.n_features) is not None
    # each table a tick of its own: no two rows are one packet, so nothing merges
    apart = table_rows(batch, list(range(len(batch))))
    kept = one_row_per_packet(*join_tables([apart]), apart.packets, spec.n_features)
    assert len(kept[0]) == len(joined[0])
    keys, counts = np.unique(request.packets, return_counts=True)
    copies = np.flatnonzero(request.packets == keys[counts > 1][0])
    for change in ("features", "neighbours"):
        f, nb, m, am, own_rows = (x.copy() for x in joined)
        if change == "features":
            f[copies[-1], 0] += 0.5
        else:
            with_nb = [c for c in copies if m[c].any()]
            nb[with_nb[0], np.flatnonzero(m[with_nb[0]])[0]] = copies[0]  # a neighbour that is the packet itself
        assert one_row_per_packet(f, nb, m, am, own_rows, request.packets, spec.n_features) is None, change
