"""A plain per-packet Python loop with the original code's structure: one network, one
loop over packets in index order per step, Python objects per packet and per link.

It exists for two reasons: the tests check that the batched simulator makes exactly the
same decisions, deliveries and delays, and the benchmark measures the batched
simulator's speed-up against it. It draws traffic from the same generator in the same
order as :class:`~dgn_routing.core.sim.BatchedRoutingSim` with ``batch=1``.
"""

from __future__ import annotations

import numpy as np

from .features import SLOT_FEATURES, Own, Relation, Slot, ids_start, relation_code, slot_column
from .observation import ObsSpec
from .sim import Scenario
from .topology import Topology

# a slot block as the loop writes it; checked against the layout once, here
_SLOT_ORDER = (Slot.EXISTS, Slot.LOAD, Slot.LENGTH, Slot.FAR_DIST, Slot.ON_PATH, Slot.RELEASING)
if _SLOT_ORDER != tuple(Slot):
    raise ImportError("dgn_routing.core.reference: its slot block's order differs from dgn_routing.core.features.Slot")

__all__ = ["ReferenceLoopSim"]


class _Packet:
    # p.time: transit steps left (0 at a router), p.now: the router it is at or heading to
    __slots__ = ("born", "edge", "now", "size", "target", "time")


class _Edge:
    __slots__ = ("a", "b", "count", "length", "load")


class ReferenceLoopSim:
    """Single-network simulator written as the original: ``step`` loops over packets."""

    def __init__(self, topology: Topology, scenario: Scenario, seed: int = 0) -> None:
        self.topo = topology
        self.sc = scenario
        self.rng = np.random.default_rng(seed)
        self.t = 0
        self.edges = []
        for (a, b), length in zip(topology.edges, topology.lengths):
            e = _Edge()
            e.a, e.b, e.length, e.load, e.count = int(a), int(b), int(length), 0.0, 0
            self.edges.append(e)
        self.router_edges = [[int(x) for x in row if x >= 0] for row in topology.link_of]
        self.ghosts: list[tuple[int, int, float]] = []  # (release step, edge, size)
        self.packets = [_Packet() for _ in range(scenario.packets)]
        self.delivered = 0
        self.dropped = 0
        self.injected = 0
        self.delay_sum = 0
        self._refill(list(range(scenario.packets)))

    def _refill(self, slots: list[int]) -> None:
        n = len(slots)
        if not n:
            return
        r = self.topo.n_routers
        now = self.rng.integers(0, r, n)
        target = self.rng.integers(0, r, n)
        size = self.rng.random(n)
        for k, i in enumerate(slots):
            p = self.packets[i]
            p.now, p.target, p.size = int(now[k]), int(target[k]), float(size[k])
            p.born, p.edge, p.time = self.t, -1, 0
        self.injected += n

    def observe_routers(self) -> tuple[list[int], list[int], list[float], list[bool]]:
        """(current router, target, size, in_transit) of every packet, for a policy."""
        ps = self.packets
        return [p.now for p in ps], [p.target for p in ps], [p.size for p in ps], [p.edge != -1 for p in ps]

    def observe(self, spec: ObsSpec) -> tuple[list[list[float]], list[list[int]]]:
        """Features and neighbour lists of every packet, built packet by packet as the
        original does (the neighbour search scans all packets in index order)."""
        topo, d = self.topo, spec.max_degree
        feats: list[list[float]] = []
        neighbours: list[list[int]] = []
        releasing: dict[int, float] = {}  # load leaving each link in the coming step
        for p in self.packets:
            if p.edge != -1 and p.time == 1:
                releasing[p.edge] = releasing.get(p.edge, 0.0) + p.size
        for release, e, s in self.ghosts:
            if release == self.t + 1:
                releasing[e] = releasing.get(e, 0.0) + s
        for i, p in enumerate(self.packets):
            f = [0.0] * spec.n_features
            f[Own.IN_TRANSIT] = float(p.edge != -1)
            f[Own.TRANSIT_LEFT] = p.time / spec.length_scale
            f[Own.SIZE] = p.size
            shortest = spec.info == "shortest"  # "original": no distance or next-hop columns
            f[Own.TARGET_DIST] = topo.dist[p.now, p.target] / spec.dist_scale if shortest else 0.0
            f[Own.AT_TARGET] = float(p.now == p.target)
            f[Own.PRIORITY] = i / len(self.packets)
            best = topo.next_action[p.now, p.target]
            for k, e in enumerate(self.router_edges[p.now]):
                edge = self.edges[e]
                far = edge.b if edge.a == p.now else edge.a
                base = slot_column(k, _SLOT_ORDER[0])
                f[base : base + SLOT_FEATURES] = [  # in _SLOT_ORDER: one slice, this loop's hot spot
                    1.0,
                    edge.load / self.sc.capacity,
                    edge.length / spec.length_scale,
                    topo.dist[far, p.target] / spec.dist_scale if shortest else 0.0,
                    float(best == k + 1) if shortest else 0.0,
                    releasing.get(e, 0.0) / self.sc.capacity,
                ]
                if not shortest:
                    f[spec.far_ids_start + k * spec.router_ids + far] = 1.0
            if spec.router_ids:
                base = ids_start(d)
                f[base + p.now] = 1.0
                f[base + spec.router_ids + p.target] = 1.0
            feats.append(f)
            near = {p.now, *(int(x) for x in topo.nbr_of[p.now] if x >= 0)}
            found = []
            if spec.neighbourhood == "relevance":  # the packets that compete for my links first
                for j, q in enumerate(self.packets):
                    if len(found) < spec.neighbours and j != i and q.now in near and self._relation(p, q, spec)[1]:
                        found.append(j)
            for j, q in enumerate(self.packets):
                if len(found) == spec.neighbours:
                    break
                if j != i and q.now in near and j not in found:
                    found.append(j)
            if spec.relations:
                for m, j in enumerate(found):
                    f[spec.relations_start + m] = float(relation_code(*self._relation(p, self.packets[j], spec)))
            neighbours.append(found)
        return feats, neighbours

    def _relation(self, p: _Packet, q: _Packet, spec: ObsSpec) -> tuple[Relation, bool, int]:
        """(kind, competes, my slot) of packet ``q`` to packet ``p``, at the same or an adjacent router."""
        mine = self.router_edges[p.now]
        if q.edge != -1:  # in transit: towards my router, or on one of my links away from it, or beyond
            if q.now == p.now:
                return Relation.ARRIVING, False, mine.index(q.edge)
            return (Relation.LEAVING, False, mine.index(q.edge)) if q.edge in mine else (Relation.BEYOND, False, -1)
        best = int(self.topo.next_action[q.now, q.target]) if spec.info == "shortest" else 0
        nxt = self.router_edges[q.now][best - 1] if best > 0 else -1  # the link it will claim
        competes = nxt in mine
        if q.now == p.now:
            return Relation.SAME, competes, mine.index(nxt) if competes else -1
        to_q = next(e for e in mine if q.now in (self.edges[e].a, self.edges[e].b))
        return Relation.FAR, competes, mine.index(to_q)

    def step(self, actions: list[int]) -> tuple[list[float], list[int]]:
        """One step; returns (rewards, delays) with delay 0 where nothing was delivered."""
        sc = self.sc
        self.t += 1
        t = self.t
        for _, e, s in [g for g in self.ghosts if g[0] == t]:
            edge = self.edges[e]
            edge.load -= s
            edge.count -= 1
            if edge.count == 0:
                edge.load = 0.0
        self.ghosts = [g for g in self.ghosts if g[0] != t]
        n = len(self.packets)
        rewards = [0.0] * n
        delays = [0] * n
        done = [False] * n
        for i, p in enumerate(self.packets):
            if p.edge != -1:  # in transit: count down; an arriving packet acts next step
                p.time -= 1
                if p.time == 0:
                    edge = self.edges[p.edge]
                    edge.load -= p.size
                    edge.count -= 1
                    if edge.count == 0:
                        edge.load = 0.0
                    p.edge = -1
                    if sc.arrival == "true" and p.now == p.target:
                        done[i], rewards[i], delays[i] = True, sc.reward_delivered, t - p.born
                continue
            if p.now == p.target:  # injected at its own target
                done[i], rewards[i], delays[i] = True, sc.reward_delivered, t - p.born
                continue
            a = int(actions[i])
            if a == 0:
                continue
            links = self.router_edges[p.now]
            if a > len(links):
                raise ValueError(f"action {a} at router {p.now} with {len(links)} links")
            e = links[a - 1]
            edge = self.edges[e]
            if sc.enforce_capacity and edge.load + p.size > sc.capacity:
                rewards[i] = sc.reward_blocked
                continue
            edge.load += p.size
            edge.count += 1
            p.edge, p.time = e, edge.length
            p.now = edge.b if edge.a == p.now else edge.a
            if sc.arrival == "dispatch" and p.now == p.target:
                done[i], rewards[i], delays[i] = True, sc.reward_delivered, t - p.born
                self.ghosts.append((t + edge.length, e, p.size))
        for i, p in enumerate(self.packets):
            if sc.ttl and not done[i] and t - p.born >= sc.ttl:
                done[i] = True
                self.dropped += 1
                if p.edge != -1:
                    self.ghosts.append((t + p.time, p.edge, p.size))
        finished = [i for i in range(n) if done[i]]
        self.delivered += sum(1 for i in finished if delays[i] > 0)
        self.delay_sum += sum(delays)
        self._refill(finished)
        return rewards, delays
