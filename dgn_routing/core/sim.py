"""Batched packet-routing simulator: B independent networks stepped at once in NumPy.

The agents are packets. One step ``t`` (``t`` = 1, 2, ...) does what the original code's
single loop over packets in index order does (a plain loop with that structure is
:mod:`dgn_routing.core.reference`, and the tests check both agree exactly):

1. **Packets on a link** count down. One that reaches 0 arrives at its router and
   releases its link's capacity *at its turn in the index order*: higher-index packets
   see the freed capacity in this step, lower-index ones only in the next. It does not act
   until step ``t + 1``, so a hop over a link of length L costs L + 1 steps. Under the
   "true" arrival rule a packet arriving at its target is delivered now (delay ``t - born``).
2. **Packets at a router** act at their turn. One sitting at its own target (only possible
   when injected there) is delivered (delay 1). Action 0 stays; action k sends on the
   router's k-th link if ``load + size <= capacity`` (the capacity is shared by both
   directions), else the packet stays and gets the blocked reward. Under the "dispatch"
   rule (the original's) a packet sent onto its last link is credited and replaced at
   once; its load stays on the link (a "ghost") until the transit would have ended.

These two rules reproduce the scenario's reference figures on dgn20 at 20 packets
(shortest path: 8.4 steps and 2.38 packets/step without the bandwidth limit, 9.8 and
2.04 with it).

3. **TTL** (optional): a packet alive ``ttl`` steps is dropped.
4. **Replacement.** Every delivered or dropped packet is replaced by a new one (uniform
   source and target, which may coincide, size uniform in [0, 1)) born at step ``t``.

**Faults** (optional, ``faults={t: (down links, down routers)}``: the fault state from
step ``t`` on, the same in every network). A link is down when cut or when either end is
down: it carries nothing, its load and ghosts are cleared, and observations, action masks
and shortest paths leave it out. When the state changes, before step ``t`` is observed, a
packet is lost (a *vacant* slot for the step, refilled with the step's other ended ones):
at a router that went down or in transit on a link that went down (``router_down`` when
an end of the link is down, else ``link_down``), heading for a router that is down
(``target_down``), or cut off from its target over live routers and links
(``unreachable``). A lost packet still on a live link leaves its load there as a ghost.
New packets drawn for step ``t`` (at the end of step ``t - 1``, or the first ones) already
see step ``t``'s state: they start at a live router, for a target in the same part:
the source uniform over the live routers, the target uniform over the source's part (the
draw order is in :func:`draw_packets`). This is the distributed protocol's fault model
exactly (:func:`dgn_routing.protocol.distributed.run_lockstep`, checked in the tests).

Accounting, per network, holds after every step:
``injected == delivered + dropped + lost + at_router + in_transit`` (checked in the tests).
While a packet is in transit, ``node`` is the router it is heading to, as in the original.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace

import numpy as np

from .kernels import inject_core, owned, resolve_engine, step_core
from .topology import Topology

__all__ = ["ARRIVAL_RULES", "LOSS_REASONS", "BatchedRoutingSim", "Scenario", "StepResult", "check_faults",
           "draw_packets"]

ARRIVAL_RULES = ("true", "dispatch")
_NO_FAULT = np.zeros(0, bool)  # the compiled step's "every link usable"
LOSS_REASONS = ("router_down", "link_down", "target_down", "unreachable")  # StepResult.lost codes 1, 2, ...


@dataclass(frozen=True)
class Scenario:
    """The traffic and link rules. Defaults are the original scenario's, except
    ``arrival`` (the original credits at dispatch: ``arrival="dispatch"``)."""

    packets: int = 20
    capacity: float = 1.0
    arrival: str = "true"
    ttl: int = 0  # 0: no TTL, packets live until delivered
    reward_delivered: float = 10.0
    reward_blocked: float = -0.2
    enforce_capacity: bool = True  # False only for the "shortest, ignoring bandwidth" baseline
    neighbours: int = 3  # K: other packets in each packet's neighbourhood

    def __post_init__(self) -> None:
        if not isinstance(self.packets, (int, np.integer)) or self.packets < 1:
            raise ValueError(f"packets must be a positive integer, got {self.packets!r}")
        if self.arrival not in ARRIVAL_RULES:
            raise ValueError(f"arrival must be one of {ARRIVAL_RULES}, got {self.arrival!r}")
        if self.ttl < 0:
            raise ValueError(f"ttl must be >= 0 (0 disables it), got {self.ttl}")
        if not self.capacity > 0:
            raise ValueError(f"capacity must be > 0, got {self.capacity}")
        if self.neighbours < 0:
            raise ValueError(f"neighbours must be >= 0, got {self.neighbours}")

    @classmethod
    def original(cls, packets: int = 20) -> Scenario:
        """The original code's rules exactly (credit at dispatch)."""
        return cls(packets=packets, arrival="dispatch")

    @classmethod
    def keys(cls) -> tuple[str, ...]:
        return tuple(f.name for f in fields(cls))

    def with_(self, **changes: object) -> Scenario:
        return replace(self, **changes)


@dataclass
class StepResult:
    """What one step did, per network and packet slot (arrays of shape (B, P))."""

    rewards: np.ndarray
    delivered: np.ndarray  # bool: the packet in this slot was delivered this step
    dropped: np.ndarray  # bool: dropped by TTL this step
    blocked: np.ndarray  # bool: tried a full link
    delays: np.ndarray  # delay of the delivered packet (0 where not delivered)
    lost: np.ndarray | None = None  # int8: 1 + index in LOSS_REASONS of a packet lost to a fault, else 0

    @property
    def done(self) -> np.ndarray:
        """The slot's packet ended (its slot now holds a new packet)."""
        done = self.delivered | self.dropped
        return done if self.lost is None else done | (self.lost > 0)


def check_faults(topology: Topology, faults) -> dict[int, tuple[frozenset, frozenset]]:
    """``{step: (down links, down routers)}`` checked and normalised; ValueError naming the
    first bad entry."""
    out = {}
    for t in sorted(faults or {}):
        if not isinstance(t, (int, np.integer)) or t < 1:
            raise ValueError(f"fault schedule: step {t!r} is not a positive integer")
        try:
            links, routers = faults[t]
        except (TypeError, ValueError):
            raise ValueError(f"fault schedule: step {t}: expected (down links, down routers), "
                             f"got {faults[t]!r}") from None
        links, routers = frozenset(int(x) for x in links), frozenset(int(x) for x in routers)
        for lk in links:
            if not 0 <= lk < topology.n_links:
                raise ValueError(f"fault schedule: step {t}: link {lk} is not in {topology.name} "
                                 f"(links 0..{topology.n_links - 1})")
        for r in routers:
            if not 0 <= r < topology.n_routers:
                raise ValueError(f"fault schedule: step {t}: router {r} is not in {topology.name} "
                                 f"(routers 0..{topology.n_routers - 1})")
        if len(routers) == topology.n_routers:
            raise ValueError(f"fault schedule: step {t} takes every router down (new packets need a live one)")
        out[int(t)] = (links, routers)
    return out


def draw_packets(rng: np.random.Generator, n: int, n_routers: int,
                 parts: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sources, targets and sizes of ``n`` new packets: all sources, then all targets, then
    all sizes, each drawn at once. Without a fault (``parts`` None or one part) source and
    target are uniform over the routers. With ``parts`` (``Topology.components``) the source
    is uniform over the live routers and the target uniform over the source's part, by
    router id."""
    if parts is None or (parts == 0).all():
        # one call for both: the same stream as two (each bounded draw takes the bit
        # generator's next 32 bits, which it buffers itself), at half the call overhead
        both = rng.integers(0, n_routers, 2 * n)
        node, target = both[:n], both[n:]
    else:
        live = np.flatnonzero(parts >= 0)
        if live.size == 0:
            raise ValueError("no router is up: there is nowhere to start a packet")
        node = live[rng.integers(0, live.size, n)]
        by_part = live[np.lexsort((live, parts[live]))]  # members of each part in id order, parts in label order
        labels, first, size = np.unique(parts[by_part], return_index=True, return_counts=True)
        where = np.searchsorted(labels, parts[node])
        target = by_part[first[where] + rng.integers(0, size[where])]
    return node, target, rng.random(n)


@dataclass
class SimStats:
    """Running totals per network (arrays of shape (B,)), reset by :meth:`reset`."""

    batch: int
    steps: int = 0
    delivered: np.ndarray = field(init=False)
    dropped: np.ndarray = field(init=False)
    lost: np.ndarray = field(init=False)  # to faults
    delay_sum: np.ndarray = field(init=False)
    blocked: np.ndarray = field(init=False)
    attempts: np.ndarray = field(init=False)
    load_sum: np.ndarray = field(init=False)  # sum over steps of mean link load / capacity
    reward_sum: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        b = self.batch
        self.steps = 0
        self.delivered = np.zeros(b, np.int64)
        self.dropped = np.zeros(b, np.int64)
        self.lost = np.zeros(b, np.int64)
        self.delay_sum = np.zeros(b, np.int64)
        self.blocked = np.zeros(b, np.int64)
        self.attempts = np.zeros(b, np.int64)
        self.load_sum = np.zeros(b, np.float64)
        self.reward_sum = np.zeros(b, np.float64)


class BatchedRoutingSim:
    """B independent copies of one topology and scenario, deterministic by ``seed``.

    State arrays have shape (B, P) for packets and (B, L) for links. ``step(actions)``
    takes int actions of shape (B, P): 0 stays, k in 1..degree sends on link slot k-1;
    actions of packets in transit are ignored. A sending action beyond the router's
    degree is an error (policies must respect the action mask).

    ``engine``: ``"numpy"`` runs the array code below, the readable statement of the rules;
    ``"compiled"`` runs the same rules as Numba kernels (:mod:`dgn_routing.core.kernels`), with
    equal results. None (the default) takes ``$DGN_ROUTING_ENGINE``, else the compiled one,
    falling back to NumPy with a line on stderr where Numba cannot run.
    """

    def __init__(self, topology: Topology, scenario: Scenario, batch: int = 1, seed: int = 0,
                 faults: dict | None = None, engine: str | None = None) -> None:
        if not isinstance(batch, (int, np.integer)) or batch < 1:
            raise ValueError(f"batch must be a positive integer, got {batch!r}")
        self.engine = resolve_engine(engine)
        self.faults = check_faults(topology, faults)
        self.topology = topology
        self.scenario = scenario
        self.batch = int(batch)
        self.seed = seed
        self._lengths = owned(topology.lengths)
        # flat (router * max_degree + slot) tables: np.take on flat indices is several times
        # faster than NumPy's fancy indexing with two index arrays
        self._max_degree = topology.link_of.shape[1]
        self._link_of = owned(topology.link_of).reshape(-1)
        self._nbr_of = owned(topology.nbr_of).reshape(-1)
        self._degree = owned(topology.degree)
        # Ring of ghost releases, indexed by (release step) % ring: a packet credited at
        # dispatch or dropped on a link leaves its load there until its transit would end.
        self._ring = topology.max_length + 1
        self.stats = SimStats(self.batch)
        self._error = np.zeros(4, np.int64)  # the compiled step's refused action, if any
        self._rules: tuple | None = None
        self.reset(seed)

    # ------------------------------------------------------------------ state

    def reset(self, seed: int | None = None) -> None:
        """Start over: P fresh packets per network, empty links, step 0."""
        if seed is not None:
            self.seed = seed
        self.rng = np.random.default_rng(self.seed)
        b, p, n_links = self.batch, self.scenario.packets, self.topology.n_links
        self.t = 0
        self.node = np.empty((b, p), np.int64)
        self.target = np.empty((b, p), np.int64)
        self.size = np.empty((b, p), np.float64)
        self.born = np.zeros((b, p), np.int64)
        self.remaining = np.zeros((b, p), np.int64)  # transit steps left, 0 at a router
        self.link = np.full((b, p), -1, np.int64)  # link in transit on, -1 at a router
        self.hops = np.zeros((b, p), np.int64)
        self.packet_id = np.zeros((b, p), np.int64)  # per-network serial number of the packet
        self.load = np.zeros((b, n_links), np.float64)
        self.count = np.zeros((b, n_links), np.int64)  # packets (and ghosts) on each link
        self._ghost_load = np.zeros((self._ring, b, n_links), np.float64)
        self._ghost_count = np.zeros((self._ring, b, n_links), np.int64)
        self.injected = np.zeros(b, np.int64)
        self.delivered_total = np.zeros(b, np.int64)
        self.dropped_total = np.zeros(b, np.int64)
        self.lost_total = np.zeros(b, np.int64)
        self.down_links: frozenset = frozenset()
        self.down_routers: frozenset = frozenset()
        self.usable: np.ndarray | None = None  # (R, Dt) usable link slots, None: no fault
        self.parts: np.ndarray | None = None
        self.vacant = np.zeros((b, p), bool)  # lost to a fault before this step: refilled at its end
        self._lost_code = np.zeros((b, p), np.int8)
        self._lost_release = np.zeros((b, p), np.int64)  # ghost release step of a lost packet on a live link
        self._lost_link = np.full((b, p), -1, np.int64)
        newly_down = self._enter_faults(1)
        self._inject(np.ones((b, p), bool))
        self._lose_to_faults(1, newly_down)
        self.stats.reset()

    @property
    def fault_key(self) -> tuple[frozenset, frozenset]:
        return self.down_links, self.down_routers

    def _enter_faults(self, t: int) -> np.ndarray | None:
        """Take the fault state of step ``t`` (the packets drawn for step ``t`` already use
        it); returns the routers it takes down, None if the state does not change."""
        if t not in self.faults or self.faults[t] == self.fault_key:
            return None
        links, routers = self.faults[t]
        newly_down = np.array(sorted(routers - self.down_routers), np.int64)
        self.down_links, self.down_routers = links, routers
        faulty = bool(links or routers)
        self.usable = self.topology.usable(links, routers) if faulty else None
        self.parts = self.topology.components(links, routers) if faulty else None
        return newly_down

    def _lose_to_faults(self, t: int, newly_down: np.ndarray | None) -> None:
        """The packets the state change of step ``t`` loses (see the module docstring)."""
        if newly_down is None:
            return
        topo, links, routers = self.topology, self.down_links, self.down_routers
        faulty = bool(links or routers)
        dead = np.zeros(topo.n_routers, bool)
        dead[list(routers)] = True
        link_down = np.zeros(topo.n_links + 1, bool)  # last entry: "no link"
        link_down[list(links)] = True
        link_down[:-1] |= dead[topo.edges].any(axis=1)
        transit = self.remaining > 0
        lk = np.where(transit, self.link, topo.n_links)
        on_down = transit & link_down[lk]
        parts = self.parts if faulty else np.zeros(topo.n_routers, np.int64)
        code = np.zeros(self.node.shape, np.int8)
        code[parts[self.target] != parts[self.node]] = 4  # unreachable (last: the first reason found wins)
        code[dead[self.target]] = 3
        other_end_dead = dead[topo.edges[np.minimum(lk, topo.n_links - 1)]].any(axis=-1)
        code[on_down] = np.where(other_end_dead[on_down], 1, 2)
        code[np.isin(self.node, newly_down)] = 1
        lost = code > 0
        ghost = lost & transit & ~on_down  # its load leaves when its transit would have
        self._lost_code = code
        self._lost_release = np.where(ghost, t + self.remaining, 0)
        self._lost_link = np.where(ghost, self.link, -1)
        self.vacant = lost
        self.lost_total += lost.sum(axis=1)  # in the books from now; reported by the step
        self.remaining[lost] = 0
        self.link[lost] = -1
        down = np.flatnonzero(link_down[:-1])
        self.load[:, down] = 0.0
        self.count[:, down] = 0
        self._ghost_load[:, :, down] = 0.0
        self._ghost_count[:, :, down] = 0

    def _inject(self, slots: np.ndarray) -> None:
        """Fill the slots with new packets born now (one draw per slot, in (b, p) order)."""
        flat = np.flatnonzero(slots)  # row-major, so draws go in (b, p) order
        n = flat.size
        if n == 0:
            return
        bi = flat // slots.shape[1]
        node, target, size = draw_packets(self.rng, n, self.topology.n_routers, self.parts)
        np.put(self.node, flat, node)
        np.put(self.target, flat, target)
        np.put(self.size, flat, size)
        np.put(self.born, flat, self.t)
        np.put(self.remaining, flat, 0)
        np.put(self.link, flat, -1)
        np.put(self.hops, flat, 0)
        # serial numbers: the k-th packet ever injected into network b has id k
        per_net = np.bincount(bi, minlength=self.batch)
        np.put(self.packet_id, flat, self.injected[bi] + np.arange(n) - (np.cumsum(per_net) - per_net)[bi])
        self.injected += per_net

    def ghost_release(self, step: int) -> np.ndarray:
        """(B, L) load that ghosts release at the start of ``step``."""
        return self._ghost_load[step % self._ring]

    @property
    def in_transit(self) -> np.ndarray:
        return self.remaining > 0

    _STATE = ("node", "target", "size", "born", "remaining", "link", "hops", "packet_id", "load", "count",
              "_ghost_load", "_ghost_count", "injected", "delivered_total", "dropped_total")

    def state(self) -> tuple[dict[str, np.ndarray], dict]:
        """Arrays and the generator state that together restore this sim exactly
        (for resuming training; saved without pickle). Not for a sim with faults."""
        if self.faults:
            raise ValueError("the state of a simulator with a fault schedule is not saved")
        arrays = {k: getattr(self, k).copy() for k in self._STATE}
        arrays["t"] = np.array([self.t], np.int64)
        return arrays, self.rng.bit_generator.state

    def set_state(self, arrays: dict[str, np.ndarray], rng_state: dict) -> None:
        for key in self._STATE:
            current = getattr(self, key)
            if arrays[key].shape != current.shape:
                raise ValueError(f"sim state {key}: shape {arrays[key].shape}, expected {current.shape}")
            current[...] = arrays[key]
        self.t = int(arrays["t"][0])
        self.rng.bit_generator.state = rng_state

    def accounting(self) -> dict[str, np.ndarray]:
        """Per-network counts that must satisfy injected = delivered + dropped + in flight."""
        transit = self.in_transit.sum(axis=1)
        return {
            "injected": self.injected.copy(),
            "delivered": self.delivered_total.copy(),
            "dropped": self.dropped_total.copy(),
            "lost": self.lost_total.copy(),
            "in_transit": transit,
            "at_router": self.scenario.packets - transit - self.vacant.sum(axis=1),
        }

    # ------------------------------------------------------------------ step

    def step(self, actions: np.ndarray) -> StepResult:
        b, p = self.node.shape
        actions = np.asarray(actions)
        if actions.shape != (b, p):
            raise ValueError(f"actions must have shape {(b, p)}, got {actions.shape}")
        self.t += 1
        if self.engine == "compiled":
            return self._step_compiled(actions, self.t)
        return self._finish(self.t, *self._advance(actions, self.t))

    def _action_error(self, kind: int, net: int, packet: int, action: int) -> ValueError:
        here = int(self.node[net, packet])
        if kind == 1:
            return ValueError(f"action {action} for packet {packet} of network {net} at router {here}, which has "
                              f"{int(self._degree[here])} links")
        return ValueError(f"action {action} for packet {packet} of network {net} at router {here}: that link is down "
                          "(policies must respect the action mask)")

    def _advance(self, actions: np.ndarray, t: int) -> tuple[np.ndarray, ...]:
        """Steps 1-3 and the ghosts of the packets that end (the NumPy engine)."""
        sc = self.scenario
        b, p = self.node.shape
        rewards = np.zeros((b, p), np.float64)
        delays = np.zeros((b, p), np.int64)

        # ghosts (credited or dropped packets still on a link) leave at the step's start
        slot = t % self._ring
        self.load -= self._ghost_load[slot]
        self.count -= self._ghost_count[slot]
        self._ghost_load[slot] = 0.0
        self._ghost_count[slot] = 0

        # 1. transit: count down; arrivals release their link in index order (below)
        moving = self.remaining > 0
        self.remaining -= moving
        arrived = moving & (self.remaining == 0)
        vacant = self.vacant
        at_target = (self.remaining == 0) & (self.node == self.target) & ~vacant
        if sc.arrival == "true":
            delivered = at_target.copy()
        else:  # dispatch rule: only packets injected at their target are found here
            delivered = at_target & ~arrived

        # 2. decisions of packets that were at a router when the step began
        acting = ~moving & ~delivered & ~vacant & (actions > 0)
        claimer = np.flatnonzero(acting)  # (network * P + packet), row-major: index order
        ci = claimer // p
        a = np.take(actions, claimer) - 1
        here = np.take(self.node, claimer)
        bad = a >= np.take(self._degree, here)
        if bad.any():
            k = int(np.flatnonzero(bad)[0])
            raise self._action_error(1, int(ci[k]), int(claimer[k] % p), int(a[k]) + 1)
        slot = here * self._max_degree + a
        if self.usable is not None:
            down = ~np.take(self.usable.reshape(-1), slot)
            if down.any():
                k = int(np.flatnonzero(down)[0])
                raise self._action_error(2, int(ci[k]), int(claimer[k] % p), int(a[k]) + 1)
        claim_links = np.take(self._link_of, slot)
        ok = self._settle(arrived, acting, ci, claimer, claim_links)
        self.link[arrived] = -1

        # admitted packets enter their links; refused ones stay and are penalised
        admitted, al = claimer[ok], claim_links[ok]
        np.put(self.node, admitted, np.take(self._nbr_of, slot[ok]))
        np.put(self.remaining, admitted, np.take(self._lengths, al))
        np.put(self.link, admitted, al)
        self.hops.reshape(-1)[admitted] += 1  # (a packet claims at most once)
        blocked = np.zeros((b, p), bool)
        np.put(blocked, claimer[~ok], True)
        self.stats.attempts += np.bincount(ci, minlength=b)
        if sc.arrival == "dispatch":
            last = np.take(self.node, admitted) == np.take(self.target, admitted)
            np.put(delivered, admitted[last], True)

        rewards[blocked] = sc.reward_blocked
        rewards[delivered] = sc.reward_delivered
        delays[delivered] = t - self.born[delivered]

        # 3. TTL
        if sc.ttl > 0:
            dropped = ~delivered & ~vacant & (t - self.born >= sc.ttl)
        else:
            dropped = np.zeros((b, p), bool)

        # a finished packet still on a link leaves its load there as a ghost until its
        # transit would have ended; a lost one, as the fault recorded it
        done = delivered | dropped
        ended_on_link = done & (self.remaining > 0)
        if self.faults:
            release_at = np.where(ended_on_link, t + self.remaining, self._lost_release)
            ghost_link = np.where(ended_on_link, self.link, self._lost_link)
            ended_on_link |= vacant & (self._lost_release > 0)
            done |= vacant
        else:
            release_at, ghost_link = t + self.remaining, self.link
        ghosts = np.flatnonzero(ended_on_link)  # in (b, p) order, as the protocol's link ends add them
        if ghosts.size:
            gb = ghosts // p
            release = np.take(release_at, ghosts) % self._ring
            gl = np.take(ghost_link, ghosts)
            np.add.at(self._ghost_load, (release, gb, gl), np.take(self.size, ghosts))
            np.add.at(self._ghost_count, (release, gb, gl), 1)
        self.remaining[done] = 0
        return rewards, delivered, dropped, blocked, delays

    def _step_compiled(self, actions: np.ndarray, t: int) -> StepResult:
        """The same as :meth:`_advance` then :meth:`_finish`, by the compiled kernels
        (:mod:`dgn_routing.core.kernels`); only the generator's draws stay in NumPy."""
        b, p = self.node.shape
        rewards = np.empty((b, p), np.float64)
        delays = np.empty((b, p), np.int64)
        delivered = np.empty((b, p), bool)
        dropped = np.empty((b, p), bool)
        blocked = np.empty((b, p), bool)
        error = self._error
        usable = self.usable.reshape(-1) if self.usable is not None else _NO_FAULT
        st = self.stats
        vacant = self.vacant
        sc = self.scenario
        if self._rules is None or self._rules[0] is not sc:  # its constants as the kernel takes them, built once
            self._rules = (sc, self._lengths, self._max_degree, sc.arrival == "true", sc.ttl, float(sc.capacity),
                           sc.enforce_capacity, float(sc.reward_delivered), float(sc.reward_blocked))
        n_done = step_core.get()(
            t, self._ring, np.ascontiguousarray(actions, np.int64), self.node, self.target, self.size, self.born,
            self.remaining, self.link, self.hops, self.load, self.count, self._ghost_load, self._ghost_count, vacant,
            self._lost_release, self._lost_link, self._link_of, self._nbr_of, self._degree, usable, *self._rules[1:],
            rewards, delivered, dropped, blocked, delays, error, st.attempts, self.delivered_total,
            self.dropped_total, st.delivered, st.dropped, st.lost, st.delay_sum, st.blocked, st.load_sum,
            st.reward_sum)
        if n_done < 0:
            self.t -= 1  # the kernel checks the actions before it changes anything
            kind, net, packet, action = (int(x) for x in error)
            raise self._action_error(kind, net, packet, action)
        st.steps += 1
        lost, newly_down = self._end_vacancies(t)
        if n_done:
            node, target, size = draw_packets(self.rng, n_done, self.topology.n_routers, self.parts)
            inject_core.get()(t, delivered, dropped, vacant, node, target, size, self.node, self.target, self.size,
                              self.born, self.remaining, self.link, self.hops, self.packet_id, self.injected)
        self._lose_to_faults(t + 1, newly_down)
        return StepResult(rewards, delivered, dropped, blocked, delays, lost)

    def _finish(self, t: int, rewards: np.ndarray, delivered: np.ndarray, dropped: np.ndarray,
                blocked: np.ndarray, delays: np.ndarray) -> StepResult:
        """Bookkeeping, then 4. replacement (and the fault state of the next step)."""
        vacant = self.vacant
        n_del, n_drop, n_lost, delay_sum, n_blocked = (delivered.sum(axis=1), dropped.sum(axis=1),
                                                       vacant.sum(axis=1), delays.sum(axis=1), blocked.sum(axis=1))
        self.delivered_total += n_del
        self.dropped_total += n_drop
        st = self.stats
        st.steps += 1
        st.delivered += n_del
        st.dropped += n_drop
        st.lost += n_lost
        st.delay_sum += delay_sum
        st.blocked += n_blocked
        st.load_sum += self.load.mean(axis=1) / self.scenario.capacity
        st.reward_sum += rewards.sum(axis=1)
        done = delivered | dropped
        if self.faults:
            done |= vacant
        lost, newly_down = self._end_vacancies(t)
        self._inject(done)
        self._lose_to_faults(t + 1, newly_down)
        return StepResult(rewards, delivered, dropped, blocked, delays, lost)

    def _end_vacancies(self, t: int) -> tuple[np.ndarray | None, np.ndarray | None]:
        """At the end of step ``t`` with a fault schedule: the codes of the packets lost to
        faults (the step reports them), their slots cleared for refilling, and the fault
        state of step ``t + 1`` entered. Returns (lost codes, routers newly down); (None,
        None) without a schedule."""
        if not self.faults:
            return None, None
        lost = np.where(self.vacant, self._lost_code, 0).astype(np.int8)
        self.vacant = np.zeros_like(self.vacant)
        self._lost_release[:] = 0
        self._lost_link[:] = -1
        return lost, self._enter_faults(t + 1)

    def _settle(
        self, arrived: np.ndarray, acting: np.ndarray, ci: np.ndarray, claimer: np.ndarray, claim_links: np.ndarray
    ) -> np.ndarray:
        """Apply this step's link events exactly as the original's single loop over packets
        in index order would: an arriving packet releases its link when its turn comes, so
        only higher-index packets see the freed capacity; a claim succeeds if the link's
        load at its turn plus its size fits the capacity. Returns which claims succeeded.

        A packet has at most one event (arrivals do not act), so events are laid out per
        packet slot. A claim alone on its link is checked at once; events on links with a
        claim and another event are sorted by (network, link) with a stable sort that keeps
        index order, and settled by rank within each group: the loop runs as many times as
        the most events on one link in one step."""
        n_links = self.topology.n_links
        b, p = arrived.shape
        event_link = np.where(arrived, self.link, -1)
        np.put(event_link, claimer, claim_links)
        events = np.flatnonzero(event_link >= 0)  # row-major: per network in index order
        sizes = np.take(self.size, events)
        is_claim = np.take(acting, events)
        delta = np.where(is_claim, sizes, -sizes)
        group = (events // p) * n_links + np.take(event_link, events)
        flat_load = self.load.reshape(-1)
        flat_count = self.count.reshape(-1)
        size_total = b * n_links
        ok = np.ones(group.size, bool)
        if group.size and self.scenario.enforce_capacity:
            cap = self.scenario.capacity
            counts = np.bincount(group, minlength=size_total)
            claims = np.bincount(group[is_claim], minlength=size_total)
            # order matters only on a link with a claim and another event; a lone claim is
            # checked against the load as it stands
            contested = (counts[group] > 1) & (claims[group] > 0)
            lone = is_claim & ~contested
            ok[lone] = flat_load[group[lone]] + delta[lone] <= cap
            picked = np.flatnonzero(contested)
            if picked.size:
                key = group[picked].astype(np.uint16) if size_total < 2**16 else group[picked]
                order = picked[np.argsort(key, kind="stable")]  # stable: index order within a group
                sg = group[order]
                in_group = np.bincount(sg, minlength=size_total)
                rank = np.arange(sg.size) - (np.cumsum(in_group) - in_group)[sg]
                sdelta = delta[order]
                sclaim = is_claim[order]
                current = flat_load.copy()
                ok_sorted = np.ones(sg.size, bool)
                for r in range(int(rank.max()) + 1):
                    sel = np.flatnonzero(rank == r)  # at most one event per group
                    g = sg[sel]
                    fits = ~sclaim[sel] | (current[g] + sdelta[sel] <= cap)
                    ok_sorted[sel] = fits
                    current[g[fits]] += sdelta[sel[fits]]
                ok[order] = ok_sorted
        flat_load += np.bincount(group[ok], weights=delta[ok], minlength=size_total)
        flat_count += np.bincount(group[ok & is_claim], minlength=size_total)
        flat_count -= np.bincount(group[~is_claim], minlength=size_total)
        flat_load[flat_count == 0] = 0.0  # no float residue on an empty link
        # claims in claimer order are the same row-major order as the events' claims
        return ok[is_claim]
