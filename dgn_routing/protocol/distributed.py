"""The routing network as independent routers that only talk to their neighbours.

This is the core the ROS router nodes run (no ROS here): one :class:`RouterCore` per
router, exchanging one payload per round with each graph neighbour, plus a
:class:`TrafficSource` that injects packets. Run in lockstep, it makes exactly the
decisions of :class:`~dgn_routing.core.sim.BatchedRoutingSim` (a test checks deliveries and
delays packet by packet), because each round computes, from local state and neighbour
messages only, what the batched step computes from the global arrays.

Ownership. A router holds the packets whose current router is itself: those waiting
there and those *in transit towards it* (the simulator's convention: a packet on a link
belongs to the router it is heading to, whose links its observation describes). Both ends
of a link keep a **replica of its state**: its load and packet count, the packets on it in
either direction, and the ghost loads still to leave it. Both update it from the same
events (arrivals, both ends' claims, TTL, faults) by the same rules, so they agree without
telling each other, and each end settles the link's claims itself.

One tick ``t`` (the state is the one after tick ``t - 1`` plus that tick's injections),
three rounds::

    router   obs ──► relay ──► decide ──► claims ──► settle
               │        │                    │
    neighbour  ▼        ▼                    ▼
           features  neighbourhoods,    claims, each
                     their features     with its packet

1. ``obs``: each router computes its own packets' features from its replicas (spec v1:
   link loads, and the "releasing" load of packets one step from arriving in either
   direction and of the ghosts leaving at ``t``) and sends them to its neighbours.
2. ``relay``: each router sends its packets' neighbourhoods (the first K other packets by
   slot at it or a neighbour) and forwards what its neighbours sent in ``obs``. A router
   now has two hops of context: what DGN's two relation layers need for its own packets.
3. decide: the router's local table (own packets, then one-hop, then two-hop rows) goes
   to the policy (the policy node; shortest-path-with-bandwidth-limit as the fallback).
4. ``claims``: transit countdown on its links; each own packet that claims a link sends
   the claim with the packet itself.
5. settle, with no further message: each end settles each of its links' events (both
   ends' claims, arrivals in either direction) in slot order, exactly the simulator's rule
   (a release frees capacity only for higher slots this tick). A granted packet moves to
   the far router, which already has it from the claim; both ends add the ghost loads of
   packets that left the link early (dispatch delivery, TTL drop). Ended packets are
   reported.
6. The traffic source, having every router's ended slots, draws the replacements in slot
   order from the seeded generator (the simulator's draws, in its order) and sends each
   new packet to its source router with the next tick.
"""

from __future__ import annotations

from collections.abc import Set as AbstractSet
from dataclasses import dataclass, field, replace

import numpy as np

from ..core.features import COMPETES, RELATION_KINDS, Own, Relation, Slot, relation_code, slot_columns
from ..core.observation import Observation, Observer, ObsSpec, write_dynamic_features
from ..core.sim import Scenario, draw_packets
from ..core.topology import Topology
from .payloads import (
    ClaimsPayload,
    GhostLoad,
    ObsRow,
    ProtocolViolation,
    RelayPayload,
    RowsPayload,
)

__all__ = [
    "PacketState",
    "RouterCore",
    "TrafficSource",
    "FaultSchedule",
    "DeathLedger",
    "LocalTable",
    "Ended",
    "run_lockstep",
]



@dataclass
class PacketState:
    slot: int  # the agent index: claims are settled in slot order
    pid: int  # serial number of the packet in the network
    source: int
    target: int
    size: float
    born: int
    remaining: int = 0  # transit steps left, 0 at a router
    link: int = -1  # link in transit on
    hops: int = 0


@dataclass
class Ended:
    """A packet that left the network at ``tick``: delivered, or dropped (TTL)."""

    slot: int
    pid: int
    source: int
    target: int
    born: int
    tick: int
    delay: int
    hops: int
    reason: str  # "delivered" or "ttl"
    router: int


@dataclass
class LocalTable:
    """A router's inference input: own packets' rows first (``n_own``), then one-hop and
    two-hop packets. ``neighbours`` index rows of this table (0 where masked)."""

    features: np.ndarray  # (N, F) float32
    neighbours: np.ndarray  # (N, K) int64
    neighbour_mask: np.ndarray  # (N, K) bool
    action_mask: np.ndarray  # (N, A) bool
    slots: np.ndarray  # (N,) packet slots
    n_own: int
    own_targets: np.ndarray  # (n_own,)

    def observation(self, router: int, topology: Topology) -> Observation:
        """As a one-network :class:`Observation`, for any in-process policy."""
        n = self.features.shape[0]
        node = np.full((1, n), router, np.int64)
        target = np.zeros((1, n), np.int64)
        target[0, : self.n_own] = self.own_targets
        return Observation(
            self.features[None], self.neighbours[None], self.neighbour_mask[None], self.action_mask[None],
            node, target, (self.features[:, Own.IN_TRANSIT] > 0.5)[None],
            self.features[:, Own.SIZE][None].astype(np.float64), np.full((1, n), topology.degree[router], np.int64),
        )


class RouterCore:
    """One router's state and its side of each round (see the module docstring)."""

    def __init__(self, router: int, topology: Topology, scenario: Scenario, spec: ObsSpec,
                 observer: Observer | None = None) -> None:
        if not 0 <= router < topology.n_routers:
            raise ValueError(f"router {router} is not in {topology.name} (routers 0..{topology.n_routers - 1})")
        self.router, self.topology, self.scenario, self.spec = router, topology, scenario, spec
        self.observer = observer or Observer(topology, spec, scenario.capacity, scenario.neighbours)
        deg = int(topology.degree[router])
        self.links = [int(x) for x in topology.link_of[router, :deg]]
        self.neighbours = topology.neighbours_of(router)
        self.far = dict(zip(self.links, self.neighbours))
        # this router's replica of each of its links (the far end keeps the same, from the same events)
        self.load = {lk: 0.0 for lk in self.links}
        self.count = {lk: 0 for lk in self.links}
        self.ghosts: dict[int, dict[int, list[float]]] = {}  # release tick -> link -> [sizes, in add order]
        self.packets: dict[int, PacketState] = {}
        self.outbound: dict[int, PacketState] = {}  # slot -> packet on one of its links heading away from it
        self.live_neighbours = list(self.neighbours)
        self.down_links: set[int] = set()  # links of this router that carry no packets now
        self._faults: tuple[frozenset, frozenset] = (frozenset(), frozenset())
        self._fault_ghosts: list[GhostLoad] = []  # lost on live links at a fault: see apply_faults
        self._observers: dict = {}
        self.t = 0
        self._own_features: dict[int, np.ndarray] = {}
        self._own_targets: list[int] = []
        self._own_rows: dict = {}
        self._claims: list[tuple[int, int, float]] = []  # (slot, link, size) of this tick's claims
        self._releases: list[tuple[int, int, float]] = []  # arrivals on its links, both directions
        self._blocked_down: list[int] = []
        self._delivered: list[PacketState] = []
        self._exists_columns = slot_columns(spec.max_degree, Slot.EXISTS)  # (a table's action mask, every tick)

    # ------------------------------------------------------------------ packets

    def add_packets(self, packets: list[PacketState]) -> None:
        for p in packets:
            if p.slot in self.packets:
                raise ProtocolViolation(f"router {self.router}: slot {p.slot} arrives twice")
            self.packets[p.slot] = p

    def _ghost_sum(self, tick: int, link: int) -> tuple[float, int]:
        sizes = self.ghosts.get(tick, {}).get(link, [])
        total = 0.0
        for s in sizes:  # the simulator adds ghosts with np.add.at, in slot order, from 0
            total += s
        return total, len(sizes)

    def add_ghosts(self, ghosts: list[GhostLoad]) -> None:
        """Ghost loads for this router's links, all of a tick's at once (in slot order)."""
        for g in sorted(ghosts):
            self.ghosts.setdefault(g.release_tick, {}).setdefault(g.link, []).append(g.size)

    def apply_faults(self, t: int, down_links: AbstractSet[int], down_routers: AbstractSet[int]) -> list[Ended]:
        """At the start of tick ``t``: the network's current faults (every router gets the
        same set with the tick). A link is down when cut or when its far router is down: it
        carries no packets, reads as absent in observations and action masks, and shortest
        paths avoid it. Returns this router's packets the change loses: in transit on a link
        that went down (``link_down``, ``router_down`` when its far end died), heading for
        a router that is down (``target_down``), and heading for a router that live routers
        and links no longer connect to this one (``unreachable``). The packets on its links
        heading away are lost at the far end by the same rule, and the replicas follow."""
        key = (frozenset(down_links), frozenset(down_routers))
        if key == self._faults:
            return []
        self._faults = key
        topo = self.topology
        usable = topo.usable(down_links, down_routers)
        if key not in self._observers:
            self._observers[key] = Observer(topo, self.spec, self.scenario.capacity, self.scenario.neighbours,
                                            usable=None if usable.all() or not (down_links or down_routers) else usable)
        self.observer = self._observers[key]
        self._fault_ghosts = []
        self.live_neighbours = [n for n in self.neighbours if n not in down_routers]
        self.down_links = {lk for lk, n in zip(self.links, self.neighbours) if lk in down_links or n in down_routers}
        part = topo.components(down_links, down_routers)

        def lost_at(p: PacketState, holder: int) -> str | None:
            if p.remaining > 0 and p.link in self.down_links:
                return "router_down" if self.far[p.link] in down_routers else "link_down"
            if p.target in down_routers:
                return "target_down"
            if part[p.target] != part[holder]:  # cut off from its target: it would wait for ever
                return "unreachable"
            return None

        lost = []
        for slot in sorted(self.packets):
            p = self.packets[slot]
            reason = lost_at(p, self.router)
            if reason:
                lost.append(Ended(p.slot, p.pid, p.source, p.target, p.born, t, 0, p.hops, reason, self.router))
                del self.packets[slot]
                if p.remaining > 0 and p.link not in self.down_links:
                    # lost on a live link: its load leaves when its transit would have (a ghost);
                    # it used to stay for good and shut big packets out of the link
                    self._fault_ghosts.append(GhostLoad(p.slot, p.link, t + p.remaining, p.size))
        for slot in sorted(self.outbound):  # the far end's: it loses them by the same rule
            q = self.outbound[slot]
            if lost_at(q, self.far[q.link]):
                del self.outbound[slot]
                if q.link not in self.down_links:
                    self._fault_ghosts.append(GhostLoad(q.slot, q.link, t + q.remaining, q.size))
        for lk in self.down_links:  # nothing is on a down link any more
            self.load[lk], self.count[lk] = 0.0, 0
            for per_tick in self.ghosts.values():
                per_tick.pop(lk, None)
        return lost

    def neighbour_down(self, router: int) -> None:
        """A neighbour died mid-tick: stop waiting for it in this tick (its claims never
        come, and claims on the link to it are refused). The next tick's fault state takes
        its links down."""
        self.live_neighbours = [n for n in self.live_neighbours if n != router]

    # ------------------------------------------------------------------ rounds

    def obs_payload(self, t: int) -> RowsPayload:
        """Round ``obs``: the own packets' features (spec v1), from this router's replicas
        of its links: their loads, and the "releasing" load of the packets one step from
        arriving in either direction and of the ghosts leaving at ``t``."""
        self.t = t
        if not self.packets:  # (a router with no packets sends no rows: its links' values would go to none)
            self._own_features, self._own_targets = {}, []
            return RowsPayload([])
        ending: dict[int, list[tuple[int, float]]] = {lk: [] for lk in self.links}
        for q in (*self.packets.values(), *self.outbound.values()):
            if q.remaining == 1:
                ending[q.link].append((q.slot, q.size))
        loads, releasing = [0.0] * len(self.links), [0.0] * len(self.links)
        for i, lk in enumerate(self.links):
            if lk in self.down_links:
                continue
            total = 0.0
            for _, s in sorted(ending[lk]):  # bincount order: slots ascending, summed from 0, then the ghosts
                total += s
            loads[i], releasing[i] = self.load[lk], total + self._ghost_sum(t, lk)[0]
        slot_load, slot_rel = np.array(loads, np.float64), np.array(releasing, np.float64)
        own = sorted(self.packets.values(), key=lambda q: q.slot)
        r = self.topology.n_routers
        feats = self.observer.static_flat[[self.router * r + p.target for p in own]].copy()
        write_dynamic_features(feats, np.array([p.remaining for p in own], np.int64),
                               np.array([p.size for p in own], np.float64),
                               np.array([p.slot for p in own], np.int64) / self.scenario.packets, slot_load, slot_rel,
                               self.spec, self.scenario.capacity)
        self._own_features = {p.slot: feats[i] for i, p in enumerate(own)}
        self._own_targets = [p.target for p in own]
        return RowsPayload([ObsRow(p.slot, feats[i], []) for i, p in enumerate(own)])

    def relay_payload(self, t: int, obs_from: dict[int, RowsPayload]) -> RelayPayload:
        """Round ``relay``: the own packets' neighbourhoods (the first K other packets by
        slot at this router or a neighbour), and what the neighbours sent in ``obs``. A
        router then has two hops of context: what DGN's two relation layers need (layer 2
        of a packet attends to layer 1 of its neighbours, which attends to *theirs*)."""
        relayed = [row for n in sorted(obs_from) for row in obs_from[n].rows]
        cand = sorted([*self._own_features, *(row.slot for row in relayed)])
        k, spec = self.spec.neighbours, self.spec
        codes: dict[int, int] = {}
        if spec.neighbourhood == "relevance" or spec.relations:  # (one code per candidate: it is the router's)
            codes = {slot: self._relation(slot, self.router, f) for slot, f in self._own_features.items()}
            codes.update((row.slot, self._relation(row.slot, n, row.features))
                         for n in sorted(obs_from) for row in obs_from[n].rows)
        if spec.neighbourhood == "relevance":  # the packets that compete for my links first
            cand.sort(key=lambda s: (codes[s] % RELATION_KINDS < COMPETES, s))
        rows = []
        for slot, f in self._own_features.items():
            nb = [s for s in cand if s != slot][:k]
            if spec.relations:  # (a copy: the obs round's row went out as it was)
                f = f.copy()
                f[spec.relations_start:] = 0.0
                f[spec.relations_start : spec.relations_start + len(nb)] = [codes[s] for s in nb]
            rows.append(ObsRow(slot, f, nb + [-1] * (k - len(nb))))
        self._own_rows = {row.slot: (row.features, row.neighbours) for row in rows}
        return RelayPayload(rows, relayed)

    def _relation(self, slot: int, holder: int, features: np.ndarray) -> int:
        """The relation code (:mod:`dgn_routing.core.observation`) to this router's packets of
        packet ``slot``, held by this router or by its neighbour ``holder``, from its row."""
        in_transit = features[Own.IN_TRANSIT] > 0.5
        on_path = np.flatnonzero(features[slot_columns(self.spec.max_degree, Slot.ON_PATH)] > 0.5)
        hop = int(on_path[0]) if on_path.size else -1  # its next slot at its router
        if holder == self.router:
            if in_transit:
                return relation_code(Relation.ARRIVING, False, self.links.index(self.packets[slot].link))
            competes = 0 <= hop < len(self.links)
            return relation_code(Relation.SAME, competes, hop if competes else -1)
        if in_transit:  # on my link away from me (I sent it), or beyond
            leaving = self.outbound.get(slot)
            return (relation_code(Relation.LEAVING, False, self.links.index(leaving.link)) if leaving is not None
                    else relation_code(Relation.BEYOND, False, -1))
        to_it = self.neighbours.index(holder)
        theirs = self.topology.link_of[holder]
        competes = 0 <= hop < len(theirs) and int(theirs[hop]) == self.links[to_it]
        return relation_code(Relation.FAR, competes, to_it)

    def local_table(self, relay_from: dict[int, RelayPayload]) -> LocalTable:
        """The inference input after round ``relay``: own rows, then the neighbours' rows
        (one hop, with neighbourhoods), then what they relayed (two hops, features only)."""
        f_dim, k = self.spec.n_features, self.spec.neighbours
        table: dict[int, tuple[np.ndarray, list[int] | None]] = dict(self._own_rows)
        order: list[int] = list(self._own_rows)
        for two_hop in (False, True):
            for n in sorted(relay_from):
                for row in relay_from[n].relayed if two_hop else relay_from[n].rows:
                    if row.slot not in table:  # two hops: features only (its own layer 1 is not used)
                        table[row.slot] = (row.features, None if two_hop else row.neighbours)
                        order.append(row.slot)
        index = {s: i for i, s in enumerate(order)}
        n_rows = len(order)
        feats = np.zeros((n_rows, f_dim), np.float32)
        nbrs = np.zeros((n_rows, k), np.int64)
        mask = np.zeros((n_rows, k), bool)
        for i, s in enumerate(order):
            f, nb = table[s]
            feats[i] = f
            if nb is None:
                continue
            for j, other in enumerate(nb):
                at = index.get(other)  # (-1, no packet, is never a slot)
                if at is not None:
                    nbrs[i, j] = at
                    mask[i, j] = True
        amask = np.ones((n_rows, 1 + self.spec.max_degree), bool)
        np.greater(feats[:, self._exists_columns], 0.5, out=amask[:, 1:])
        return LocalTable(feats, nbrs, mask, amask, np.array(order, np.int64), len(self._own_rows),
                          np.array(self._own_targets, np.int64))

    def fallback_actions(self, table: LocalTable) -> np.ndarray:
        """Shortest path with bandwidth limit for the own packets (no policy needed)."""
        return self.observer.next_action[self.router, table.own_targets].astype(np.int64)

    def claims_payload(self, t: int, own_slots: np.ndarray, actions: np.ndarray) -> ClaimsPayload:
        """Round ``claims``: transit countdown on its links in both directions (arrivals
        release their link), deliveries at the target, and the own packets' claims, each
        sent with its packet (a copy, as it is before the move)."""
        sc = self.scenario
        acts = dict(zip(np.asarray(own_slots).tolist(), np.asarray(actions).tolist()))
        self._claims, self._releases, self._delivered, self._blocked_down = [], [], [], []
        for slot in sorted(self.packets):
            p = self.packets[slot]
            moving = p.remaining > 0
            arrived = False
            if moving:
                p.remaining -= 1
                arrived = p.remaining == 0
            if arrived:
                self._releases.append((slot, p.link, p.size))
                p.link = -1
            at_target = p.remaining == 0 and self.router == p.target
            delivered = at_target if sc.arrival == "true" else at_target and not arrived
            if delivered:
                self._delivered.append(p)
                continue
            a = acts.get(slot, 0)
            if not moving and a > 0:
                if a > len(self.links):
                    raise ProtocolViolation(f"router {self.router}: action {a} for slot {slot}, the router has "
                                            f"{len(self.links)} links")
                if self.links[a - 1] in self.down_links:
                    self._blocked_down.append(slot)  # masked for policies; refused if asked anyway
                    continue
                self._claims.append((slot, self.links[a - 1], p.size))
        for slot in sorted(self.outbound):  # the far end counts them down alike
            q = self.outbound[slot]
            q.remaining -= 1
            if q.remaining == 0:
                self._releases.append((slot, q.link, q.size))
                del self.outbound[slot]
        return ClaimsPayload([(lk, replace(self.packets[slot])) for slot, lk, _ in self._claims])

    def _settle(self, t: int, lk: int, events: list[tuple[int, float, bool]]) -> list[bool]:
        """The simulator's rule for one link, on ``events`` (slot, size, is a claim) in slot
        order: ghosts leave at the tick's start; in a contested tick a release frees room
        only for higher slots. Returns each event's outcome; updates the replica."""
        cap = self.scenario.capacity
        ghost, ghost_n = self._ghost_sum(t, lk)
        if not events and not ghost_n:  # a quiet link: only the rule that an empty link holds no load
            if self.count[lk] == 0:
                self.load[lk] = 0.0
            return []
        self.load[lk] -= ghost
        self.count[lk] -= ghost_n
        n_claims = sum(1 for e in events if e[2])
        contested = len(events) > 1 and n_claims > 0
        current = self.load[lk]
        oks = []
        for _slot, size, is_claim in events:
            if not self.scenario.enforce_capacity or not is_claim:
                ok = True
            elif contested:
                ok = current + size <= cap
            else:
                ok = self.load[lk] + size <= cap
            if ok and contested:
                current += size if is_claim else -size
            oks.append(ok)
        delta = 0.0  # the simulator adds the accepted deltas' bincount sum, from 0, in slot order
        for (_slot, size, is_claim), ok in zip(events, oks):
            if ok:
                delta += size if is_claim else -size
                self.count[lk] += 1 if is_claim else 0
            if not is_claim:
                self.count[lk] -= 1
        self.load[lk] += delta
        if self.count[lk] == 0:
            self.load[lk] = 0.0
        return oks

    def _expired(self, p: PacketState, t: int) -> bool:
        """The TTL rule, which both ends of a link apply to the packets on it alike."""
        return self.scenario.ttl > 0 and t - p.born >= self.scenario.ttl

    def settle(self, t: int, claims_from: dict[int, ClaimsPayload]) -> tuple[list[Ended], dict]:
        """After round ``claims``: settle each link's claims from both ends, as the far end
        does; move granted packets (those heading here come in their claims), drop by TTL,
        and add the tick's ghosts. Returns (the packets that ended here, step info: rewards,
        blocked, and ``problems``: claims that broke the protocol, left out)."""
        sc = self.scenario
        # links whose far end's claims came (a neighbour dead mid-tick: its link refuses)
        events: dict[int, list[tuple[int, float, bool]]] = {
            lk: [] for lk in self.links if lk not in self.down_links and self.far[lk] in claims_from}
        for slot, lk, size in self._releases:
            if lk in events:
                events[lk].append((slot, size, False))
        for slot, lk, size in self._claims:
            if lk in events:
                events[lk].append((slot, size, True))
        theirs: dict[int, tuple[int, PacketState]] = {}
        problems = []
        for n, payload in claims_from.items():
            for lk, p in payload.claims:
                if lk not in events or self.far[lk] != n:
                    continue  # a claim on one of the sender's other links
                if p.slot in self.packets or p.slot in self.outbound or p.slot in theirs:
                    problems.append(f"router {n} claims for slot {p.slot}, which is elsewhere")
                    continue
                events[lk].append((p.slot, p.size, True))
                theirs[p.slot] = (lk, p)
        granted: dict[int, bool] = {}
        for lk, evs in events.items():
            evs.sort()
            for (slot, _, is_claim), ok in zip(evs, self._settle(t, lk, evs)):
                if is_claim:
                    granted[slot] = ok
        self.ghosts.pop(t, None)

        rewards: dict[int, float] = {}
        blocked = list(self._blocked_down)
        ended: list[Ended] = []
        ghosts, self._fault_ghosts = self._fault_ghosts, []
        moved = []
        for slot, lk, _size in self._claims:
            p = self.packets[slot]
            if not granted.get(slot, False):
                blocked.append(slot)
                continue
            p.remaining, p.link, p.hops = int(self.topology.lengths[lk]), lk, p.hops + 1
            if sc.arrival == "dispatch" and self.far[lk] == p.target:
                self._delivered.append(p)
            moved.append(p)
        for slot in blocked:
            rewards[slot] = sc.reward_blocked
        delivered = {p.slot for p in self._delivered}
        for p in self._delivered:
            rewards[p.slot] = sc.reward_delivered
            ended.append(Ended(p.slot, p.pid, p.source, p.target, p.born, t, t - p.born, p.hops, "delivered",
                               self.router))
        dropped = []
        if sc.ttl > 0:  # (no TTL: nothing to look at)
            dropped = [p for s, p in sorted(self.packets.items()) if s not in delivered and self._expired(p, t)]
            for p in dropped:
                ended.append(Ended(p.slot, p.pid, p.source, p.target, p.born, t, 0, p.hops, "ttl", self.router))
            for slot in [s for s, q in self.outbound.items() if self._expired(q, t)]:  # dropped at the far end
                q = self.outbound.pop(slot)
                ghosts.append(GhostLoad(q.slot, q.link, t + q.remaining, q.size))
        gone = delivered | {p.slot for p in dropped}
        for p in self._delivered + dropped:
            self.packets.pop(p.slot, None)
            if p.remaining > 0:  # its load stays on the link until its transit would end
                ghosts.append(GhostLoad(p.slot, p.link, t + p.remaining, p.size))
        for p in moved:
            self.packets.pop(p.slot, None)
            if p.slot not in gone:
                self.outbound[p.slot] = p
        arriving = []
        for slot in sorted(theirs):  # the far ends' granted packets, by the rules their senders apply
            lk, p = theirs[slot]
            if not granted[slot]:
                continue
            p = replace(p, remaining=int(self.topology.lengths[lk]), link=lk, hops=p.hops + 1)
            if (sc.arrival == "dispatch" and p.target == self.router) or self._expired(p, t):
                ghosts.append(GhostLoad(p.slot, lk, t + p.remaining, p.size))  # ended by its sender
            else:
                arriving.append(p)
        self.add_packets(arriving)
        self.add_ghosts(ghosts)
        ended.sort(key=lambda e: e.slot)
        return ended, {"rewards": rewards, "blocked": sorted(blocked), "problems": problems}


class FaultSchedule:
    """A free-running router's view of the network's faults, tick by tick.

    Free-running routers tick on their own clocks, so the clock names a tick ahead of
    every router for each change that both ends of a link must make together (a link cut
    or restored, a router back up); a router taken down is down at once. Every clock
    message carries the newest fault state and the tick it names. Switches wait in order:
    a link cut and restored again before a slow router got to the cut is cut *and*
    restored at the two named ticks (keeping one pending switch a link, the restore
    overwrote the cut and this end switched at once, alone: the network stalled).
    A death heard apart from the clock's ticks (its ``FaultEvent``) holds from then on, until
    a clock message names it too: forgotten, the next tick's state, still without it, took
    back a neighbour already given up in the tick before, and it waited for the dead for good."""

    def __init__(self) -> None:
        self.latest: tuple[frozenset, frozenset] = (frozenset(), frozenset())  # the newest message's state
        self.heard_down: set[int] = set()  # deaths told (FaultEvent) that no clock message names yet
        self.links_now: set[int] = set()  # the down links as of the last tick asked for
        self.link_switches: list[tuple[int, int, int, bool]] = []  # (tick, order, link, down), in order
        self.rejoin_at: dict[int, int] = {}  # router back up -> the tick it rejoins at
        self._order = 0

    def note(self, tick: int, down_links, down_routers, running: bool) -> None:
        """A clock message naming ``tick`` with the network's fault state. Before the router
        runs (``running`` False), the state holds at once: its first tick is the named one."""
        links, routers = frozenset(int(x) for x in down_links), frozenset(int(x) for x in down_routers)
        for r in self.latest[1] - routers:
            self.rejoin_at[r] = tick
        if running:
            for lk in sorted(self.latest[0] ^ links):
                self._order += 1
                self.link_switches.append((tick, self._order, lk, lk in links))
            self.link_switches.sort()
        else:
            self.links_now, self.link_switches = set(links), []
        self.latest = (links, routers)
        self.heard_down -= routers  # the clock's state has them now (and says when they are back)

    def router_down(self, router: int) -> None:
        """A router's death, told before a clock message names it: down from the next tick on."""
        if router not in self.latest[1]:
            self.heard_down.add(router)

    def at(self, t: int) -> tuple[list[int], list[int]]:
        """The down links and routers of tick ``t`` (ticks asked for in increasing order)."""
        while self.link_switches and self.link_switches[0][0] <= t:
            _, _, lk, down = self.link_switches.pop(0)
            (self.links_now.add if down else self.links_now.discard)(lk)
        self.rejoin_at = {r: at for r, at in self.rejoin_at.items() if t < at}
        return sorted(self.links_now), sorted(self.latest[1] | self.heard_down | set(self.rejoin_at))


class DeathLedger:
    """Free-running, at the clock: the packets that die with a router, each ended once.

    Routers tick on their own, so no moment has every router's report: the ledger keeps
    each packet's newest sighting instead, the newest tick a router's report held it (a
    router's reports come in tick order; a packet handed on shows in the receiver's report
    of that tick and no longer in the sender's). A packet went with the dead when it was

    - last seen at a dead router, once each of that router's live neighbours has reported
      the tick after its newest report at the death (a dead router ran at most one tick
      ahead of a live neighbour, so whatever it handed on shows by then);
    - last seen at a live router that no longer holds it, before a neighbour's death, and
      whose live neighbours have all reported the next tick without it: handed to the dead;
    - new, sent to a dead router and never reported.

    Settled from one moment's reports instead, packets that live routers were handing on
    were counted lost and then delivered (seen: a router running alone far ahead set
    the moment, and the settlement was forced from newer reports). A new packet is first
    seen in the report of its first tick, its source's or the neighbour's it left for (the
    source sets its injection tick, ``born``, to the tick before); from then on a sighting
    must carry that ``born``, so a late report of the slot's last packet does not count for
    the new one."""

    def __init__(self, neighbours: list[list[int]]) -> None:
        self.neighbours = neighbours  # router -> its neighbour routers
        self.newest: dict[int, int] = {}  # router -> its newest reported tick
        self.packets: dict[int, tuple[int | None, int]] = {}  # slot -> (born, source) of the packet in it
        self.seen: dict[int, tuple[int, int]] = {}  # slot -> (tick, router): its newest sighting
        self.pending: dict[int, int] = {}  # dead router -> the tick its live neighbours must report

    def injected(self, slot: int, source: int) -> None:
        self.packets[slot] = (None, int(source))  # (its born: when its source first reports it)
        self.seen.pop(slot, None)

    def ended(self, slot: int) -> None:
        self.packets.pop(slot, None)
        self.seen.pop(slot, None)

    def report(self, router: int, tick: int, holding, born) -> None:
        """A router's packets after ``tick`` (``born``: each one's injection tick)."""
        self.newest[router] = tick
        for slot, b in zip(holding, born):
            slot, b = int(slot), int(b)
            if slot not in self.packets:
                continue
            first, source = self.packets[slot]
            if first is None and b == tick - 1:  # its first tick: at its source or heading on from it
                self.packets[slot] = (b, source)
            elif first != b:
                continue  # not the packet in that slot now: a late word of an ended one
            last = self.seen.get(slot)
            if last is None or tick >= last[0]:
                self.seen[slot] = (tick, router)

    def died(self, router: int, down: AbstractSet[int]) -> None:
        live = [n for n in self.neighbours[router] if n not in down]
        self.pending[router] = max((self.newest.get(n, 0) for n in live), default=0) + 1

    def settle(self, down: AbstractSet[int], force: bool = False) -> list[tuple[int, list[int]]]:
        """The packets lost with the dead, once they can be told: (dead router, its slots in
        order). ``force``: at once, from the reports there are (a live router that stopped
        reporting must not hold the others' replacements back for ever)."""
        if not self.pending:
            return []
        due = all(self.newest.get(n, -1) >= at for dead, at in self.pending.items()
                  for n in self.neighbours[dead] if n not in down)
        if not (due or force):
            return []
        lost: dict[int, list[int]] = {}
        for slot in sorted(self.packets):
            where = self._lost_at(slot, down, force)
            if where == -2:
                return []  # a neighbour of the dead has not reported the tick that tells yet
            if where >= 0:
                lost.setdefault(where, []).append(slot)
        self.pending = {}
        for slots in lost.values():
            for slot in slots:
                self.ended(slot)
        return sorted(lost.items())

    def _lost_at(self, slot: int, down: AbstractSet[int], force: bool) -> int:
        """The dead router ``slot`` went with; -1: it did not; -2: not known yet."""
        _, source = self.packets[slot]
        if slot not in self.seen:
            return source if source in down else -1  # sent, not reported yet
        tick, router = self.seen[slot]
        if router in down:
            return router
        if self.newest.get(router, tick) <= tick:
            return -1  # where it was last seen
        # a live router hands nothing to a dead one after the tick its death is settled at
        dead = [n for n in self.neighbours[router] if tick < self.pending.get(n, -1)]
        if not dead:
            return -1  # handed to a live neighbour, whose report is on its way
        told = all(self.newest.get(n, -1) > tick for n in self.neighbours[router] if n not in down)
        return min(dead) if told or force else -2


class TrafficSource:
    """The scenario's replacement traffic: the initial P packets, then one new packet per
    ended one, drawn exactly as the simulator draws them (batch of one network)."""

    def __init__(self, topology: Topology, scenario: Scenario, seed: int) -> None:
        self.topology, self.scenario = topology, scenario
        self.rng = np.random.default_rng(seed)
        self.injected = 0

    def draw(self, slots: list[int], t: int, parts: np.ndarray | None = None) -> list[PacketState]:
        """New packets for ``slots``, in slot order, drawn as the simulator draws them
        (:func:`dgn_routing.core.sim.draw_packets`: with ``parts``, the network's parts under its
        faults, no packet starts at a dead router or for one it cannot reach)."""
        slots = sorted(slots)
        n = len(slots)
        if n == 0:
            return []
        node, target, size = draw_packets(self.rng, n, self.topology.n_routers, parts)
        out = [PacketState(s, self.injected + i, int(node[i]), int(target[i]), float(size[i]), t)
               for i, s in enumerate(slots)]
        self.injected += n
        return out

    def initial(self) -> list[PacketState]:
        return self.draw(list(range(self.scenario.packets)), 0)

    def poisson(self, free_slots: list[int], t: int, rate: float,
                parts: np.ndarray | None = None) -> tuple[list[PacketState], int]:
        """Poisson arrivals: ``rate`` new packets per router per tick on average (a count per
        router, in router order, then a target and size per packet). Each takes the lowest free
        slot; with none free an arrival is refused (returned as the count refused). With
        ``parts``: a dead router has no arrivals (its count is drawn and ignored), and a
        target is drawn among the live routers of the source's part."""
        r = self.topology.n_routers
        counts = self.rng.poisson(rate, r)
        faulty = parts is not None and not (parts == 0).all()
        free = sorted(free_slots)
        out, refused = [], 0
        for router in range(r):
            if faulty and parts[router] < 0:
                continue
            members = np.flatnonzero(parts == parts[router]) if faulty else None
            for _ in range(int(counts[router])):
                if faulty:
                    target, size = int(members[self.rng.integers(0, members.size)]), float(self.rng.random())
                else:
                    target, size = int(self.rng.integers(0, r)), float(self.rng.random())
                if not free:
                    refused += 1
                    continue
                out.append(PacketState(free.pop(0), self.injected, router, target, size, t))
                self.injected += 1
        return out, refused


@dataclass
class LockstepResult:
    ended: list[Ended] = field(default_factory=list)
    injected: int = 0


def run_lockstep(topology: Topology, scenario: Scenario, decide, ticks: int, seed: int = 0,
                 spec: ObsSpec | None = None, faults: dict[int, tuple[set[int], set[int]]] | None = None,
                 on_tick=None) -> LockstepResult:
    """All routers in one process with an in-memory exchange: the reference the ROS
    network is checked against, and a test of the protocol itself. ``decide(router,
    table)`` returns the own packets' actions (``None``: the router's fallback).
    ``faults[t] = (down links, down routers)``: the fault state from tick ``t`` on (a router
    that goes down loses its packets, ``router_down``; one that comes back starts empty).
    The packets drawn for tick ``t`` (at the end of tick ``t - 1``) already see its state.
    ``on_tick(t, routers)`` is called after each tick (for tests)."""
    spec = spec or ObsSpec.for_topology(topology, neighbours=scenario.neighbours)
    observer = Observer(topology, spec, scenario.capacity, scenario.neighbours)

    def make(r: int) -> RouterCore:
        return RouterCore(r, topology, scenario, spec, observer)

    routers = {r: make(r) for r in range(topology.n_routers)}
    traffic = TrafficSource(topology, scenario, seed)
    result = LockstepResult()
    down_links: set[int] = set()
    down_routers: set[int] = set()

    def deliver(packets):
        """Hand new packets to their routers; those for a router that is back only from the
        next tick wait for it (returned)."""
        for p in packets:
            if p.source in routers:
                routers[p.source].add_packets([replace(p)])
        return [p for p in packets if p.source not in routers]

    def parts_at(t: int) -> np.ndarray | None:
        """The network's parts in tick ``t``'s fault state (None: no fault)."""
        links, dead = (set(faults[t][0]), set(faults[t][1])) if faults and t in faults else (down_links, down_routers)
        return topology.components(links, dead) if links or dead else None

    waiting = deliver(traffic.draw(list(range(scenario.packets)), 0, parts_at(1)))
    for t in range(1, ticks + 1):
        ended: list[Ended] = []
        if faults and t in faults:
            new_links, new_routers = set(faults[t][0]), set(faults[t][1])
            for r in sorted(new_routers - down_routers):  # its packets go with it
                for p in routers.pop(r).packets.values():
                    ended.append(Ended(p.slot, p.pid, p.source, p.target, p.born, t, 0, p.hops, "router_down", r))
            for r in sorted(down_routers - new_routers):
                routers[r] = make(r)
            down_links, down_routers = new_links, new_routers
        deliver(waiting)
        live = [routers[r] for r in sorted(routers)]
        for r in live:
            ended.extend(r.apply_faults(t, down_links, down_routers))
        nbrs = {r.router: r.live_neighbours for r in live}
        obs = {r.router: r.obs_payload(t) for r in live}
        relay = {r.router: r.relay_payload(t, {n: obs[n] for n in nbrs[r.router]}) for r in live}
        claims = {}
        for r in live:
            table = r.local_table({n: relay[n] for n in nbrs[r.router]})
            # nothing to decide with no own packet (as a ROS router asks nothing then)
            actions = decide(r.router, table) if table.n_own else np.zeros(0, np.int64)
            if actions is None:
                actions = r.fallback_actions(table)
            claims[r.router] = r.claims_payload(t, table.slots[: table.n_own], actions)
        for r in live:
            ended.extend(r.settle(t, {n: claims[n] for n in nbrs[r.router]})[0])
        ended.sort(key=lambda e: e.slot)
        result.ended.extend(ended)
        waiting = deliver(traffic.draw([e.slot for e in ended], t, parts_at(t + 1)))
        if on_tick is not None:
            on_tick(t, routers)
    result.injected = traffic.injected
    return result
