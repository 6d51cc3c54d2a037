"""Faults in the router protocol (the core the ROS nodes run): a cut link, a dead router."""

from collections import Counter

import numpy as np
import pytest

from dgn_routing.core.sim import Scenario
from dgn_routing.core.topology import load_topology
from dgn_routing.learn.registry import make_policy
from dgn_routing.protocol.distributed import run_lockstep


def busiest_link(topo):
    """The link the most shortest paths (every source, every target) cross."""
    usage = Counter()
    for a in range(topo.n_routers):
        for b in range(topo.n_routers):
            r = a
            while r != b:
                k = topo.next_action[r, b] - 1
                usage[int(topo.link_of[r, k])] += 1
                r = int(topo.nbr_of[r, k])
    return usage.most_common(1)[0][0]


def policy_node_decide(policy):
    """A router's decision as the policy node makes it: the NumPy inference on its local table."""
    net = policy.numpy_net
    return lambda r, t: net.q_rows(t.features, t.neighbours, t.neighbour_mask, t.action_mask,
                                   np.arange(t.n_own)).argmax(-1)


@pytest.mark.parametrize("policy", ["shortest-bl", "dgn:dgn20"])
def test_link_cut_and_router_down_every_packet_accounted_and_routed_around(policy):
    topo = load_topology("dgn20")
    scenario = Scenario(packets=40)
    cut = busiest_link(topo)
    # the router to kill: the busiest at tick 99 of the same run with only the cut (deterministic)
    busiest = {}

    def pick(t, routers):
        if t == 99:
            busiest.update({r.router: len(r.packets) for r in routers.values()})

    run_lockstep(topo, scenario, lambda r, table: None, 99, seed=4, faults={50: ({cut}, set())}, on_tick=pick)
    dead = max((n, r) for r, n in busiest.items() if r not in topo.edges[cut])[1]
    faults = {50: ({cut}, set()), 100: ({cut}, {dead}), 150: (set(), {dead}), 200: (set(), set())}
    lower_end = int(topo.edges[cut].min())  # (both ends keep the link's load: one end is enough here)
    seen = {"load_while_cut": 0.0, "load_after": 0.0, "held": 0}

    def on_tick(t, routers):
        if lower_end in routers:
            load = routers[lower_end].load.get(cut, 0.0)
            if 50 <= t < 150:
                seen["load_while_cut"] = max(seen["load_while_cut"], load)
            elif t >= 150:
                seen["load_after"] = max(seen["load_after"], load)
        if t == 99:  # what the router's death must lose: its packets, and those heading for it
            dead_links = set(int(x) for x in topo.link_of[dead] if x >= 0)
            seen["at_dead"] = len(routers[dead].packets) + sum(  # and those on the wire from it
                1 for r in routers.values() if r.router != dead
                for p in r.packets.values() if p.remaining > 0 and p.link in dead_links)
            seen["for_dead"] = sum(1 for r in routers.values() if r.router != dead
                                   for p in r.packets.values() if p.target == dead)
        if 100 <= t < 200:
            assert dead not in routers
        seen["held"] = sum(len(r.packets) for r in routers.values())

    if policy == "shortest-bl":
        decide = lambda r, table: None  # noqa: E731
        spec = None
    else:
        pol = make_policy(policy, topo)
        spec = pol.spec
        decide = policy_node_decide(pol)
    res = run_lockstep(topo, scenario.with_(neighbours=3), decide, 300, seed=4, spec=spec, faults=faults,
                       on_tick=on_tick)
    reasons = Counter(e.reason for e in res.ended)
    assert res.injected == len(res.ended) + seen["held"]  # every packet: ended (with a reason) or held
    assert seen["held"] == scenario.packets
    assert seen["load_while_cut"] == 0.0  # nothing crossed the cut link
    assert seen["load_after"] > 0.0  # restored: used again
    assert reasons["router_down"] == seen["at_dead"] > 0
    assert reasons["target_down"] == seen["for_dead"]
    assert reasons["delivered"] > 500
    assert set(reasons) <= {"delivered", "router_down", "target_down", "link_down", "unreachable"}
    born_while_down = [e for e in res.ended if 100 <= e.born < 199 and e.reason == "delivered"]
    assert born_while_down and all(dead not in (e.source, e.target) for e in born_while_down)
    late = [e for e in res.ended if e.born >= 200 and e.reason == "delivered"]
    assert any(dead in (e.source, e.target) for e in late)  # back in the traffic


def test_shortest_paths_under_a_dead_router_never_pass_through_it():
    topo = load_topology("dgn20")
    from dgn_routing.core.topology import shortest_path_tables

    for dead in range(topo.n_routers):
        usable = (topo.link_of >= 0) & (topo.nbr_of != dead)  # what a router sees: its dead neighbour's slots
        _, nxt = shortest_path_tables(topo, usable)
        parts = topo.components((), {dead})
        for a in range(topo.n_routers):
            for b in range(topo.n_routers):
                if dead in (a, b):
                    continue
                r, hops = a, 0
                while r != b and nxt[r, b] > 0 and hops <= topo.n_routers:
                    r, hops = int(topo.nbr_of[r, nxt[r, b] - 1]), hops + 1
                    assert r != dead
                assert (r == b) == (parts[a] == parts[b])  # arrives exactly when it can (no loop)


@pytest.mark.parametrize("policy", ["shortest-bl", "dgn:dgn20"])
def test_routers_die_the_network_keeps_delivering_unreachable_dropped_traffic_stays_reachable(policy):
    topo = load_topology("dgn20")
    dead, at, ticks = {0, 1, 2, 3, 4}, 150, 650  # router 5 is cut off without them
    parts = topo.components((), dead)
    assert parts[5] == 5 and (parts[6:] == 6).all()
    if policy == "shortest-bl":
        decide, spec = (lambda r, table: None), None
    else:
        pol = make_policy(policy, topo)
        spec = pol.spec
        decide = policy_node_decide(pol)
    seen = {"hops": 0, "load_gap": 0.0, "replicas_differ": 0}

    def on_tick(t, routers):
        packets = [p for r in routers.values() for p in r.packets.values()]
        seen["hops"] = max(seen["hops"], max((p.hops for p in packets), default=0))
        for r in routers.values():  # each end's replica: what is on the link, or leaving it as a ghost
            for lk in r.links:
                if lk in r.down_links:
                    continue
                on = sum(p.size for p in packets if p.remaining > 0 and p.link == lk)
                ghosts = sum(sum(v.get(lk, [])) for tick, v in r.ghosts.items() if tick > t)
                seen["load_gap"] = max(seen["load_gap"], abs(r.load[lk] - on - ghosts))
                far = routers[r.far[lk]]  # and the other end's replica is the same, to the bit
                seen["replicas_differ"] += (far.load[lk], far.count[lk]) != (r.load[lk], r.count[lk])

    res = run_lockstep(topo, Scenario(packets=40), decide, ticks, seed=4, spec=spec, faults={at: (set(), dead)},
                       on_tick=on_tick)
    reasons = Counter(e.reason for e in res.ended)
    assert reasons["unreachable"] > 0 and reasons["router_down"] > 0
    delivered = np.bincount([e.tick for e in res.ended if e.reason == "delivered"], minlength=ticks + 1)
    before = delivered[1:at].mean()
    after = delivered[at:]
    assert min(after[i:i + 100].sum() for i in range(0, after.size - 100)) > 0  # never 100 ticks without one
    assert delivered[2 * ticks // 3:].mean() >= 0.35 * before  # 5 of 20 routers gone, one cut off
    if policy == "shortest-bl":  # its routes never circle (a learned policy's detours are its own: 60+ hops
        assert seen["hops"] <= topo.n_routers  # without any fault)
    assert seen["load_gap"] < 1e-6  # no load left on a link by a packet that is gone
    assert seen["replicas_differ"] == 0
    for e in res.ended:  # traffic after the fault: live sources, targets they can reach
        if e.born > at:
            assert parts[e.source] >= 0 and parts[e.source] == parts[e.target], e


def _ledger(neighbours, sources):
    """A ledger over ``neighbours`` (router -> its neighbours) counting new packets:
    slot -> source."""
    from dgn_routing.protocol.distributed import DeathLedger

    nbrs = {}
    for r, ns in neighbours.items():
        for n in ns:
            nbrs.setdefault(r, set()).add(n)
            nbrs.setdefault(n, set()).add(r)
        nbrs.setdefault(r, set())
    ledger = DeathLedger([sorted(nbrs.get(r, ())) for r in range(max(nbrs) + 1)])
    for slot, source in sources.items():
        ledger.injected(slot, source)
    return ledger


def report(ledger, router, tick, held):
    """``held``: slot -> born (a new packet's born is the tick before its source's first)."""
    ledger.report(router, tick, list(held), list(held.values()))


def test_a_dead_routers_packets_are_where_they_were_last_seen():
    """The recorded case: router 2 reports packet 448 held after tick 150, hands it to 12 at
    151 and dies. Counted from the last reports (2's at 150, 12's still at 150), 448 was lost
    with 2, and 12 then ended it again. It is where it was last seen: with 12, and then with
    13, which 12 hands it on to, though 12's newest report no longer shows it and 13's does
    not show it yet at the moment 12 reports. What 2 alone held (500), what 12 handed it
    after its last report (501) and what was sent to it and never reported (601) go with
    it; what was just sent to a live router (600) does not, nor what 2 sent on to 12 in
    its new packet's first tick (800: first seen at 12, not at its source)."""
    ledger = _ledger({2: [12], 12: [13]}, {448: 2, 500: 2, 501: 12, 600: 13, 601: 2, 700: 12, 800: 2})
    for r, held in ((2, {448: 148, 500: 148}), (12, {501: 148, 700: 148}), (13, {})):
        report(ledger, r, 149, held)  # (each new packet's first tick, at its source)
        report(ledger, r, 150, held)
    report(ledger, 12, 151, {448: 148, 700: 148, 800: 150})  # 501 handed to 2 at 151, 448 and 800 taken
    ledger.died(2, {2})  # 12's newest is 151: 2 ran at most to 152
    assert ledger.settle({2}) == []  # 12 has not reported 152 yet
    report(ledger, 12, 152, {700: 148, 800: 150})  # 448 handed on to 13 at 152
    assert ledger.settle({2}) == []  # (13 has not reported 152: 448 may be with 2 still)
    report(ledger, 13, 151, {})
    report(ledger, 13, 152, {448: 148})
    assert ledger.settle({2}) == [(2, [500, 501, 601])]
    assert not ledger.pending and sorted(ledger.packets) == [448, 600, 700, 800]


def test_a_router_alone_far_ahead_dies_without_taking_the_others_packets():
    """Seen: router 5, cut off from the rest, ran 340 ticks ahead of it; its death was named
    at its own tick, the rest could not report that tick for seconds, the settlement was
    forced from their newest reports, and a packet being handed on among them (injected
    after the oldest of those reports) was counted lost with 5 and then delivered. The
    rest's packets are where they were last seen; 5's own go with it at once."""
    ledger = _ledger({5: [], 10: [11], 11: [12]}, {1: 10, 2: 5, 3: 12})
    report(ledger, 5, 631, {2: 630})
    report(ledger, 5, 640, {2: 630})
    report(ledger, 10, 300, {1: 299})  # injected at 10 after 12's newest report (298) ...
    report(ledger, 12, 298, {3: 297})
    report(ledger, 10, 301, {})  # ... and handed to 11, whose report of 301 is on its way
    report(ledger, 11, 300, {})
    ledger.died(5, {5})
    assert ledger.settle({5}) == [(5, [2])]
    report(ledger, 11, 301, {1: 299})
    assert sorted(ledger.packets) == [1, 3] and ledger.seen[1] == (301, 11)


def test_a_late_report_of_a_slots_last_packet_does_not_count_for_the_new_one():
    """Slot 7's packet ends and a new one is sent to router 3; router 1's report of 204,
    late, still shows the old one. The new one is not where the old one was: when 1's
    neighbour 0 dies, it is not lost with it."""
    ledger = _ledger({0: [1], 1: [3]}, {7: 1})
    report(ledger, 1, 181, {7: 180})
    report(ledger, 1, 203, {7: 180})
    report(ledger, 3, 204, {7: 180})  # handed to 3 and delivered there: the clock counts it ended
    ledger.ended(7)
    ledger.injected(7, 3)
    report(ledger, 1, 204, {7: 180})  # (late: not the packet in slot 7 now)
    report(ledger, 1, 205, {})
    report(ledger, 3, 205, {})
    ledger.died(0, {0})
    report(ledger, 1, 206, {})
    assert ledger.settle({0}) == [] and not ledger.pending and 7 in ledger.packets


def test_a_dead_routers_packets_are_settled_from_what_there_is_when_forced():
    """A live neighbour that stopped reporting must not hold the settlement back for ever:
    forced, it is settled from the reports there are."""
    ledger = _ledger({2: [12, 13]}, {1: 2, 2: 12})
    for r, held in ((2, {1: 19}), (12, {2: 19}), (13, {})):
        report(ledger, r, 20, held)
    ledger.died(2, {2})
    report(ledger, 12, 21, {2: 19})
    assert ledger.settle({2}) == []  # 13 has not reported 21
    assert ledger.settle({2}, force=True) == [(2, [1])]


def test_free_running_fault_schedule_keeps_every_named_switch_in_order():
    """A slow router hears a link cut named for tick 225 and, before it gets there, the
    restore named for 325 (seen: the restore replaced the cut, this end cut the link at once
    and alone, and the network stalled). It must cut at 225 and restore at 325, as the far
    end does; a router back up rejoins at its named tick; one taken down is down at once."""
    from dgn_routing.protocol.distributed import FaultSchedule

    near, far = FaultSchedule(), FaultSchedule()
    near.note(10, [], [], running=False)
    far.note(10, [], [], running=False)
    for sched in (near, far):
        sched.note(225, [17], [], running=True)
    assert near.at(200) == ([], [])
    near.note(325, [], [], running=True)  # the near end hears the restore at tick 220, before the cut
    views = {t: near.at(t) for t in (220, 224, 225, 300, 324)}
    far.note(325, [], [], running=True)  # the far end hears it at tick 240, after the cut
    far_views = {t: far.at(t) for t in (220, 224, 225, 300, 324)}
    assert views == far_views == {220: ([], []), 224: ([], []), 225: ([17], []), 300: ([17], []), 324: ([17], [])}
    assert near.at(325) == far.at(325) == ([], [])
    near.note(330, [], [4], running=True)  # router 4 taken down: at once
    assert near.at(326) == ([], [4])
    near.note(400, [], [], running=True)  # back up: from the named tick
    assert near.at(399) == ([], [4]) and near.at(400) == ([], [])
    late = FaultSchedule()  # a router that starts on a message takes its state at once
    late.note(500, [3, 17], [], running=False)
    assert late.at(500) == ([3, 17], [])


def test_free_running_death_told_before_the_clock_names_it_stays_down():
    """Routers 0 and 1 die together; the clock names 0 first and 1 a second later. A router
    stuck on 1 hears 0's state from a clock tick, then 1's death as a fault event, and goes
    on. Seen in a test: the next tick's state (0 down, 1 not yet) took 1 back as a live
    neighbour and the router waited for it for good."""
    from dgn_routing.protocol.distributed import FaultSchedule

    sched = FaultSchedule()
    sched.note(10, [], [], running=False)
    sched.note(150, [], [0], running=True)  # the clock: 0 down
    sched.router_down(1)  # the fault event: 1 down, before any clock message says so
    assert sched.at(151) == ([], [0, 1])
    sched.note(152, [], [0], running=True)  # a tick the clock sent before it named 1
    assert sched.at(152) == ([], [0, 1])
    sched.note(153, [], [0, 1], running=True)  # the clock's state catches up
    sched.note(200, [], [0], running=True)  # 1 back up: it rejoins at the named tick, as before
    assert sched.at(199) == ([], [0, 1]) and sched.at(200) == ([], [0])
