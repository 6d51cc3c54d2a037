"""The routing network as independent routers that only talk to their neighbours.

This is the core the ROS router nodes run (no ROS here): one :class:`RouterCore` per
router, exchanging one payload per phase with each graph neighbour, plus a
:class:`TrafficSource` that injects packets. Run in lockstep, it makes exactly the
decisions of :class:`~dgn_routing.core.sim.BatchedRoutingSim` (a test checks deliveries and
delays packet by packet), because each phase computes, from local state and neighbour
messages only, what the batched step computes from the global arrays.

Ownership. A router holds the packets whose current router is itself: those waiting
there and those *in transit towards it* (the simulator's convention: a packet on a link
belongs to the router it is heading to, whose links its observation describes). Every
link's state (load, packet count, ghost loads) is held by its **arbiter, the lower-id
end**, which settles both directions' claims.

One tick ``t`` (the state is the one after tick ``t - 1`` plus that tick's injections):

1. ``links``: each router tells its neighbours its packets (slot, target, size, transit
   state) and, for the links it arbitrates, their load and the ghost load leaving at ``t``.
2. ``obs``: each router computes its own packets' features (spec v1: link loads from the
   arbiters, "releasing" load from both ends' packets one step from arriving) and their
   neighbourhoods (first K other packets by slot at this router or a neighbour), and
   sends both to its neighbours.
3. ``relay``: each router forwards what its neighbours sent in ``obs``. A router now has
   two hops of context: what DGN's two relation layers need for its own packets (layer 2
   of a packet attends to layer 1 of its neighbours, which attends to *their* neighbours).
4. decide: the router's local table (own packets, then one-hop, then two-hop rows) goes
   to the policy (the policy node; shortest-path-with-bandwidth-limit as the fallback).
5. ``events``: transit countdown; arrivals release their link, claims ask for one; each
   event goes to its link's arbiter (the router itself, or the neighbour at the other end).
6. ``grants``: each arbiter settles its links' events in slot order, exactly the
   simulator's rule (a release frees capacity only for higher slots this tick), and
   answers the other end's claims.
7. ``forward``: granted packets move to the far router (with any ghost loads for the
   far end's links, under the dispatch rule or a TTL drop); ended packets are reported.
8. The traffic source, having every router's ended slots, draws the replacements in slot
   order from the seeded generator (the simulator's draws, in its order) and sends each
   new packet to its source router with the next tick.
"""

from __future__ import annotations

from collections.abc import Set as AbstractSet
from dataclasses import dataclass, field, replace

import numpy as np

from ..core.features import Own, Slot, slot_columns
from ..core.observation import Observation, Observer, ObsSpec, write_dynamic_features
from ..core.sim import Scenario, draw_packets
from ..core.topology import Topology
from .payloads import (
    EventsPayload,
    ForwardPayload,
    GhostLoad,
    GrantAnswer,
    GrantsPayload,
    LinkEvent,
    LinkLoad,
    LinksPayload,
    ObsRow,
    PacketSummary,
    ProtocolViolation,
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
        spec_d = self.action_mask.shape[1] - 1
        loads = self.features[:, slot_columns(spec_d, Slot.LOAD)]
        return Observation(
            self.features[None], self.neighbours[None], self.neighbour_mask[None], self.action_mask[None],
            node, target, (self.features[:, Own.IN_TRANSIT] > 0.5)[None],
            self.features[:, Own.SIZE][None].astype(np.float64),
            loads[None].astype(np.float64), np.full((1, n), topology.degree[router], np.int64),
        )


class RouterCore:
    """One router's state and its side of every phase (see the module docstring)."""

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
        # links this router arbitrates (it is the lower-id end)
        self.arbitrated = [lk for lk, n in zip(self.links, self.neighbours) if router < n]
        self.load = {lk: 0.0 for lk in self.arbitrated}
        self.count = {lk: 0 for lk in self.arbitrated}
        self.ghosts: dict[int, dict[int, list[float]]] = {}  # release tick -> link -> [sizes, in add order]
        self.packets: dict[int, PacketState] = {}
        self.live_neighbours = list(self.neighbours)
        self.down_links: set[int] = set()  # links of this router that carry no packets now
        self._faults: tuple[frozenset, frozenset] = (frozenset(), frozenset())
        self._fault_ghosts: list[GhostLoad] = []  # lost on live links at a fault: see apply_faults
        self._observers: dict = {}
        self.t = 0
        self._own_rows: dict = {}
        self._obs_from: dict[int, RowsPayload] = {}
        self._claims: list[tuple[int, int, float]] = []  # (slot, link, size) of this tick's claims
        self._releases: list[tuple[int, int, float]] = []
        self._blocked: list[int] = []
        self._delivered: list[PacketState] = []
        self._granted: dict[int, bool] = {}  # this tick's answers to own claims (grants_payload)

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
        """Ghost loads for links this router arbitrates."""
        for g in sorted(ghosts):
            self.ghosts.setdefault(g.release_tick, {}).setdefault(g.link, []).append(g.size)

    def apply_faults(self, t: int, down_links: AbstractSet[int], down_routers: AbstractSet[int]) -> list[Ended]:
        """At the start of tick ``t``: the network's current faults (every router gets the
        same set with the tick). A link is down when cut or when its far router is down: it
        carries no packets, reads as absent in observations and action masks, and shortest
        paths avoid it. Returns this router's packets the change loses: in transit on a link
        that went down (``link_down``, ``router_down`` when its far end died), heading for
        a router that is down (``target_down``), and heading for a router that live routers
        and links no longer connect to this one (``unreachable``)."""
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
        self._fault_ghosts: list[tuple[int, int, int, float]] = []
        self.live_neighbours = [n for n in self.neighbours if n not in down_routers]
        self.down_links = {lk for lk, n in zip(self.links, self.neighbours) if lk in down_links or n in down_routers}
        part = topo.components(down_links, down_routers)
        lost = []
        for slot in sorted(self.packets):
            p = self.packets[slot]
            reason = None
            if p.remaining > 0 and p.link in self.down_links:
                reason = "router_down" if self.far[p.link] in down_routers else "link_down"
            elif p.target in down_routers:
                reason = "target_down"
            elif part[p.target] != part[self.router]:  # cut off from its target: it would wait for ever
                reason = "unreachable"
            if reason:
                lost.append(Ended(p.slot, p.pid, p.source, p.target, p.born, t, 0, p.hops, reason, self.router))
                del self.packets[slot]
                if p.remaining > 0 and p.link not in self.down_links:
                    # lost on a live link: its load leaves when its transit would have (a ghost,
                    # sent to the arbiter with this tick's forward); it used to stay for good and
                    # shut big packets out of the link
                    self._fault_ghosts.append(GhostLoad(p.slot, p.link, t + p.remaining, p.size))
        for lk in self.arbitrated:  # nothing is on a down link any more
            if lk in self.down_links:
                self.load[lk], self.count[lk] = 0.0, 0
                for per_tick in self.ghosts.values():
                    per_tick.pop(lk, None)
        return lost

    def neighbour_down(self, router: int) -> None:
        """A neighbour died mid-tick: stop waiting for it in this tick (its claims never
        come, claims on links it arbitrates stay unanswered, i.e. refused). The next tick's
        fault state takes its links down."""
        self.live_neighbours = [n for n in self.live_neighbours if n != router]

    # ------------------------------------------------------------------ phases

    def links_payload(self, t: int) -> LinksPayload:
        """Phase 1: own packets, and arbitrated links' load and ghost load leaving at ``t``."""
        self.t = t
        own = sorted(self.packets.values(), key=lambda q: q.slot)
        return LinksPayload([PacketSummary(p.slot, p.target, p.size, p.remaining, p.link) for p in own],
                            [LinkLoad(lk, self.load[lk], self._ghost_sum(t, lk)[0]) for lk in self.arbitrated])

    def obs_payload(self, t: int, links_from: dict[int, LinksPayload]) -> RowsPayload:
        """Phase 2: own packets' features and neighbourhoods (slots, -1 where masked)."""
        load = {lk: self.load[lk] for lk in self.arbitrated}
        ghost_next = {lk: self._ghost_sum(t, lk)[0] for lk in self.arbitrated}
        ending: dict[int, list[tuple[int, float]]] = {lk: [] for lk in self.links}
        for p in self.packets.values():
            if p.remaining == 1:
                ending[p.link].append((p.slot, p.size))
        candidates = list(self.packets)
        for n, payload in links_from.items():
            for ls in payload.links:
                if ls.link in self.far:
                    load[ls.link], ghost_next[ls.link] = ls.load, ls.ghost_release
            for q in payload.packets:
                candidates.append(q.slot)
                if q.remaining == 1 and q.link in ending:
                    ending[q.link].append((q.slot, q.size))
        releasing = {}
        for lk in self.links:  # bincount order: slots ascending, summed from 0, then the ghosts
            total = 0.0
            for _, s in sorted(ending[lk]):
                total += s
            releasing[lk] = total + ghost_next.get(lk, 0.0)
        own = sorted(self.packets.values(), key=lambda q: q.slot)
        obs = self.observer
        r, p_total = self.topology.n_routers, self.scenario.packets
        feats = obs.static_flat[[self.router * r + p.target for p in own]].copy() if own else \
            np.zeros((0, self.spec.n_features), np.float32)
        slot_load = np.array([0.0 if lk in self.down_links else load.get(lk, 0.0) for lk in self.links], np.float64)
        slot_rel = np.array([0.0 if lk in self.down_links else releasing[lk] for lk in self.links], np.float64)
        write_dynamic_features(feats, np.array([p.remaining for p in own], np.int64),
                               np.array([p.size for p in own], np.float64),
                               np.array([p.slot for p in own], np.int64) / p_total, slot_load, slot_rel, self.spec,
                               self.scenario.capacity)
        cand = sorted(candidates)
        k = self.spec.neighbours
        rows = []
        for i, p in enumerate(own):
            nb = [s for s in cand if s != p.slot][:k]
            rows.append(ObsRow(p.slot, feats[i], nb + [-1] * (k - len(nb))))
        self._own_rows = {row.slot: (row.features, row.neighbours) for row in rows}
        self._own_targets = [p.target for p in own]
        return RowsPayload(rows)

    def relay_payload(self, t: int, obs_from: dict[int, RowsPayload]) -> RowsPayload:
        """Phase 3: what the neighbours sent in phase 2."""
        self._obs_from = obs_from
        rows = []
        for n in sorted(obs_from):
            rows.extend(obs_from[n].rows)
        return RowsPayload(rows)

    def local_table(self, relay_from: dict[int, RowsPayload]) -> LocalTable:
        """The inference input (own, one-hop, two-hop rows) after phase 3."""
        f_dim, k = self.spec.n_features, self.spec.neighbours
        table: dict[int, tuple[np.ndarray, list[int] | None]] = {}
        order: list[int] = []
        for slot in sorted(self._own_rows):
            table[slot] = self._own_rows[slot]
            order.append(slot)
        for n in sorted(self._obs_from):
            for row in self._obs_from[n].rows:
                if row.slot not in table:
                    table[row.slot] = (row.features, row.neighbours)
                    order.append(row.slot)
        for n in sorted(relay_from):
            for row in relay_from[n].rows:
                if row.slot not in table:
                    table[row.slot] = (row.features, None)  # two hops: features only (its own layer 1 is not used)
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
                if other >= 0 and other in index:
                    nbrs[i, j], mask[i, j] = index[other], True
        exists = feats[:, slot_columns(self.spec.max_degree, Slot.EXISTS)] > 0.5
        amask = np.concatenate([np.ones((n_rows, 1), bool), exists], axis=1)
        n_own = len(self._own_rows)
        return LocalTable(feats, nbrs, mask, amask, np.array(order, np.int64), n_own,
                          np.array(self._own_targets, np.int64))

    def fallback_actions(self, table: LocalTable) -> np.ndarray:
        """Shortest path with bandwidth limit for the own packets (no policy needed)."""
        return self.observer.next_action[self.router, table.own_targets].astype(np.int64)

    def events_payload(self, t: int, own_slots: np.ndarray, actions: np.ndarray) -> EventsPayload:
        """Phase 5: countdown, arrivals, deliveries at the target, claims. Events for links
        the other end arbitrates go out; this router's own arbitrated events stay here."""
        sc = self.scenario
        acts = dict(zip((int(s) for s in own_slots), (int(a) for a in actions)))
        self._claims, self._releases, self._blocked, self._delivered = [], [], [], []
        self._blocked_down: list[int] = []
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
        out = []
        for slot, lk, size in self._releases:
            if lk not in self.load:
                out.append(LinkEvent(lk, slot, size, False))
        for slot, lk, size in self._claims:
            if lk not in self.load:
                out.append(LinkEvent(lk, slot, size, True))
        return EventsPayload(out)

    def grants_payload(self, t: int, events_from: dict[int, EventsPayload]) -> GrantsPayload:
        """Phase 6: settle every arbitrated link; answer the other ends' claims."""
        cap = self.scenario.capacity
        per_link: dict[int, list[tuple[int, float, bool, int]]] = {lk: [] for lk in self.arbitrated}
        for slot, lk, size in self._releases:
            if lk in per_link:
                per_link[lk].append((slot, size, False, self.router))
        for slot, lk, size in self._claims:
            if lk in per_link:
                per_link[lk].append((slot, size, True, self.router))
        for n, payload in events_from.items():
            for e in payload.events:
                if e.link in per_link and self.far[e.link] == n:
                    per_link[e.link].append((e.slot, e.size, bool(e.is_claim), n))
        self._granted: dict[int, bool] = {}
        answers = []
        for lk in self.arbitrated:
            ghost, ghost_n = self._ghost_sum(t, lk)  # ghosts leave at the tick's start
            self.load[lk] -= ghost
            self.count[lk] -= ghost_n
            self.ghosts.get(t, {}).pop(lk, None)
            events = sorted(per_link[lk])
            n_claims = sum(1 for e in events if e[2])
            contested = len(events) > 1 and n_claims > 0
            current = self.load[lk]
            oks = []
            for slot, size, is_claim, owner in events:
                if not self.scenario.enforce_capacity or not is_claim:
                    ok = True
                elif contested:
                    ok = current + size <= cap
                else:
                    ok = self.load[lk] + size <= cap
                if ok and contested:
                    current += size if is_claim else -size
                oks.append(ok)
                if is_claim:
                    if owner == self.router:
                        self._granted[slot] = ok
                    else:
                        answers.append(GrantAnswer(lk, slot, ok))
            delta = 0.0  # the simulator adds the accepted deltas' bincount sum, from 0, in slot order
            for (slot, size, is_claim, owner), ok in zip(events, oks):
                if ok:
                    delta += size if is_claim else -size
                    self.count[lk] += 1 if is_claim else 0
                if not is_claim:
                    self.count[lk] -= 1
            self.load[lk] += delta
            if self.count[lk] == 0:
                self.load[lk] = 0.0
        self.ghosts.pop(t, None)
        return GrantsPayload(answers)

    def forward_payload(self, t: int, grants_from: dict[int, GrantsPayload]
                        ) -> tuple[dict[int, ForwardPayload], list[Ended], dict]:
        """Phase 7: move granted packets, drop by TTL, report ended ones.
        Returns (payload per neighbour, ended packets, step info: rewards and blocked)."""
        sc = self.scenario
        for n, payload in grants_from.items():
            for g in payload.grants:
                if self.far.get(g.link) == n:
                    self._granted[g.slot] = bool(g.ok)
        rewards: dict[int, float] = {}
        moved: dict[int, list[PacketState]] = {n: [] for n in self.neighbours}
        ghosts: dict[int, list[GhostLoad]] = {n: [] for n in self.neighbours}
        ended: list[Ended] = []
        own_ghosts = []
        delivered_slots = {p.slot for p in self._delivered}
        for slot in self._blocked_down:
            self._blocked.append(slot)
            rewards[slot] = sc.reward_blocked
        for slot, lk, _size in self._claims:
            p = self.packets[slot]
            if not self._granted.get(slot, False):
                self._blocked.append(slot)
                rewards[slot] = sc.reward_blocked
                continue
            far = self.far[lk]
            p.remaining, p.link, p.hops = int(self.topology.lengths[lk]), lk, p.hops + 1
            if sc.arrival == "dispatch" and far == p.target:
                self._delivered.append(p)
                delivered_slots.add(slot)
            moved[far].append(p)
        for p in self._delivered:
            rewards[p.slot] = sc.reward_delivered
            ended.append(Ended(p.slot, p.pid, p.source, p.target, p.born, t, t - p.born, p.hops, "delivered",
                               self.router))
        dropped = []
        if sc.ttl > 0:
            for slot in sorted(self.packets):
                p = self.packets[slot]
                if slot not in delivered_slots and t - p.born >= sc.ttl:
                    dropped.append(p)
                    ended.append(Ended(p.slot, p.pid, p.source, p.target, p.born, t, 0, p.hops, "ttl", self.router))
        lost_on_links = [GhostLoad(p.slot, p.link, t + p.remaining, p.size)
                         for p in self._delivered + dropped if p.remaining > 0]
        for ghost in lost_on_links + self._fault_ghosts:  # its load stays on the link until the transit would end
            link = ghost.link
            if min(self.router, self.far[link]) == self.router:  # arbiter: the lower-id end
                own_ghosts.append(ghost)
            else:
                ghosts[self.far[link]].append(ghost)
        self._fault_ghosts = []
        gone = {p.slot for p in self._delivered} | {p.slot for p in dropped}
        for n in moved:
            moved[n] = [p for p in moved[n] if p.slot not in gone]
        for p in self._delivered + dropped:
            self.packets.pop(p.slot, None)
        for n in moved:
            for p in moved[n]:
                self.packets.pop(p.slot, None)
        self._pending_own_ghosts = own_ghosts
        ended.sort(key=lambda e: e.slot)
        payloads = {n: ForwardPayload(moved[n], ghosts[n]) for n in self.live_neighbours}
        return payloads, ended, {"rewards": rewards, "blocked": sorted(self._blocked)}

    def receive_forward(self, forward_from: dict[int, ForwardPayload]) -> None:
        """After phase 7: packets now heading here, and ghosts for links arbitrated here."""
        ghosts = list(self._pending_own_ghosts)
        for n in sorted(forward_from):
            payload = forward_from[n]
            self.add_packets(payload.packets)
            ghosts.extend(payload.ghosts)
        self.add_ghosts(ghosts)
        self._pending_own_ghosts = []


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
        links = {r.router: r.links_payload(t) for r in live}
        obs = {r.router: r.obs_payload(t, {n: links[n] for n in nbrs[r.router]}) for r in live}
        relay = {r.router: r.relay_payload(t, {n: obs[n] for n in nbrs[r.router]}) for r in live}
        events = {}
        for r in live:
            table = r.local_table({n: relay[n] for n in nbrs[r.router]})
            # nothing to decide with no own packet (as a ROS router asks nothing then)
            actions = decide(r.router, table) if table.n_own else np.zeros(0, np.int64)
            if actions is None:
                actions = r.fallback_actions(table)
            events[r.router] = r.events_payload(t, table.slots[: table.n_own], actions)
        grants = {r.router: r.grants_payload(t, {n: events[n] for n in nbrs[r.router]}) for r in live}
        forwards = {}
        for r in live:
            forwards[r.router], e, _ = r.forward_payload(t, {n: grants[n] for n in nbrs[r.router]})
            ended.extend(e)
        for r in live:
            r.receive_forward({n: forwards[n][r.router] for n in nbrs[r.router]})
        ended.sort(key=lambda e: e.slot)
        result.ended.extend(ended)
        waiting = deliver(traffic.draw([e.slot for e in ended], t, parts_at(t + 1)))
        if on_tick is not None:
            on_tick(t, routers)
    result.injected = traffic.injected
    return result
