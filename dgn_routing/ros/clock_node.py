"""Clock and traffic node (lockstep): starts each tick, injects the scenario's traffic.

It waits until every router says it is connected (a tick-0 report), sends tick 1 with the
initial packets, and sends tick t + 1 once every router has reported tick t, with the
replacements of the packets that ended in t drawn by :class:`TrafficSource` (the
simulator's seeded draws in its order), and no sooner than ``lockstep_tick_ms`` after
tick t started (a paced run, for watching it or acting on it live). It prints a status
line every ``status_every`` ticks and ends the run after ``ticks`` ticks (a stop tick),
or on Ctrl-C.

    python -m dgn_routing.ros.clock_node --config NET.yaml
"""

from __future__ import annotations

import argparse
import queue
import sys
import threading
import time

import numpy as np
from dgn_routing_msgs.msg import FaultEvent, FaultRequest, Tick, TickReport, TickReports
from rclpy.node import Node

from ..protocol.authority import ReplayGuard, request_payload
from ..protocol.distributed import DeathLedger, Ended, TrafficSource
from .common import (
    ALIVE,
    CLOCK_NODE,
    LAPSE_GRACE_S,
    LIVELINESS_LEASE_S,
    RELIABLE,
    SILENCE_S,
    TOPIC_FAULT_REQUEST,
    TOPIC_FAULTS,
    TOPIC_REPORTS,
    TOPIC_TICK,
    BadMessageLog,
    StartWait,
    alive_topic,
    declare_read_only,
    init_ros,
    spin,
    subscribe,
)
from .convert import SCHEMA_VERSION, BadMessage, check_version, packet_msg, report_msg
from .params import NetworkParams, config_from_args, guarded, load_network_params

__all__ = ["ClockNode", "main"]

# free-running: a death waits at most this long for every live router to report the tick it
# was named at (a live router that stopped reporting must not hold replacements back for ever)
DEATH_SETTLE_S = 3.0
SUSPECT_CHECK_S = 0.1  # how often lease suspects are looked at


class ClockNode(Node):
    def __init__(self, params: NetworkParams, topology, exits: queue.SimpleQueue | None = None) -> None:
        super().__init__(CLOCK_NODE)  # its parameter services show the network's (read-only) parameters
        declare_read_only(self, params)
        self.exits = exits  # router ids whose process its launcher saw exit (main: --supervised)
        self.params, self.topology = params, topology
        self.n = topology.n_routers
        self.traffic = TrafficSource(topology, params.scenario(), params.seed)
        self.pub = self.create_publisher(Tick, TOPIC_TICK, RELIABLE)
        self.pub_reports = self.create_publisher(TickReports, TOPIC_REPORTS, RELIABLE)
        self.bad = BadMessageLog(self.get_logger())
        self.reports_sub = subscribe(self, TickReports, TOPIC_REPORTS, self._on_reports, RELIABLE, self.bad)
        self.in_reports = False
        self.going: list[tuple[int, str]] = []  # free-running deaths named between reports (see _gone)
        self.ready: dict[int, str] = {}  # router -> the node that reads Ticks for it (its ready report's sender)
        self.reports: dict[int, dict[int, TickReport]] = {}
        self.tick = 0
        self.finished = False
        self.delivered = 0
        self.delay_sum = 0
        self.lost = 0
        self.fallbacks = 0
        self.t_start = None
        self.last_policy = ""
        self.router_tick: dict[int, int] = {}
        self.next_status = params.status_every
        self.poisson = params.traffic == "poisson"
        self.free_slots = set(range(params.packets)) if self.poisson else set()
        self.refill: list[tuple[int, int]] = []  # free-running: (slot, tick) ended in a batch of reports
        # free-running: where each packet was last seen, and who died
        self.deaths = DeathLedger([topology.neighbours_of(r) for r in range(self.n)])
        self.death_named_at: float | None = None  # when the oldest death not yet settled was named
        self.refused = 0
        self.fault_pub = self.create_publisher(FaultEvent, TOPIC_FAULTS, RELIABLE)
        self.down_links: set[int] = set()
        self.down_routers: set[int] = set()
        self.trust, self.replays, self.rejected = params.trust(), ReplayGuard(), 0
        subscribe(self, FaultRequest, TOPIC_FAULT_REQUEST, self._on_fault_request, RELIABLE, self.bad)
        # liveliness of every router process: a router that vanishes is down (its neighbours
        # are told at once, mid-tick; every router applies it from the next tick)
        from rclpy.event_handler import SubscriptionEventCallbacks
        from std_msgs.msg import Empty

        self.alive_seen: set[int] = set()
        self.heard: dict[int, float] = {}  # router -> when its last report came (monotonic)
        self.suspects: dict[int, float] = {}  # router -> when its lease lapsed (not regained since)
        self.checked_at = self.listening_since = time.monotonic()
        self.create_timer(SUSPECT_CHECK_S, self._check_suspects)
        for r in range(self.n):
            events = SubscriptionEventCallbacks(liveliness=lambda e, r=r: self._on_liveliness(r, e))
            self.create_subscription(Empty, alive_topic(r), lambda m: None, ALIVE, event_callbacks=events)
        self.live: dict[int, object] = {}  # slot -> Packet msg of every packet in the network
        self.died_in_tick: set[int] = set()
        self.pending_up: set[int] = set()
        self.sent_down: set[int] = set()  # the down routers of the last tick sent
        self.ran: set[int] = set()  # routers that reported a tick since they last announced themselves
        self.announced: dict[int, float] = {}  # router -> when it last announced itself (tick-0 report)
        self.unfilled: set[int] = set()  # slots left empty while routers' deaths settle or none is up
        # timers made once and re-armed (reset) rather than made and destroyed per use: a
        # clock that destroyed one-shot timers crashed now and then in the EventsExecutor
        self.refill_timer = self.create_timer(0.1, self._refill_after_deaths)
        self.refill_timer.cancel()
        # free-running: routers back up rejoin together, in one tick message, once announcements
        # have settled (a restarted process announces its routers one by one; taken back one at
        # a time, the first would start its rejoin tick still seeing the others down)
        self.rejoin_timer = self.create_timer(0.2, self._rejoin_announced)
        self.rejoin_timer.cancel()
        self.named_tick = 0  # free-running: the newest tick a tick message named
        self.paced = None  # (tick, ended slots): lockstep_tick_ms holds the next tick back
        self.pace_timer = None
        if params.lockstep_tick_ms > 0:  # fires lockstep_tick_ms after each tick is sent (reset in _send)
            self.pace_timer = self.create_timer(params.lockstep_tick_ms / 1000.0, self._send_paced)
            self.pace_timer.cancel()
        self.tick_sent_at = 0.0
        if self.poisson and params.mode == "free-running":
            self.create_timer(params.tick_period_ms / 1000.0, self._free_poisson)
        self.start_wait = StartWait(self.get_logger(), "not started")
        self.create_timer(0.1, self._maybe_start)

    def _maybe_start(self) -> None:
        if self.tick > 0:
            return
        waiting = self._waiting_for()
        self.start_wait.note(waiting)
        if waiting is not None:
            return
        self.get_logger().info(f"all {self.n} routers connected; starting")
        self.t_start = time.perf_counter()
        self._send(1, self._arrivals([], 0) if self.poisson else self.traffic.initial())

    def _waiting_for(self) -> str | None:
        """What the first tick still waits for, in words; None once every router said it is
        ready and every reader that must see the first tick has matched."""
        if len(self.ready) < self.n:
            return f"ready reports of routers {sorted(set(range(self.n)) - set(self.ready))}"
        # a recording must not miss the first tick: wait for the recorder's own readers by
        # name (counts were fooled by other readers of the same topics, the viz node's)
        recorded = not self.params.record or all(
            any(i.node_name == "dgn_recorder" for i in self.get_subscriptions_info_by_topic(topic))
            for topic in (TOPIC_TICK, TOPIC_REPORTS))
        others = (1 if self.params.record else 0) + (1 if self.params.markers_hz > 0 else 0)
        # every router's process reads Ticks as this writer sees it: one reader a process,
        # named in its ready reports (a process seeing the clock is not the clock seeing it)
        processes = set(self.ready.values())
        readers = {f"{i.node_namespace.rstrip('/')}/{i.node_name}"
                   for i in self.get_subscriptions_info_by_topic(TOPIC_TICK)}
        if not processes <= readers:
            return f"the tick readers of {sorted(processes - readers)}"
        if self.pub.get_subscription_count() < len(processes) + others:
            return f"{len(processes) + others} readers of the ticks, {self.pub.get_subscription_count()} matched"
        if not recorded:
            return "the recorder's readers"
        if self.count_subscribers(TOPIC_REPORTS) < 1 + others:
            return f"{1 + others} readers of the reports"
        return None

    def _lost_with(self, done: dict) -> TickReport:
        """The packets that went with routers that died in this tick: every packet in the
        network that no live router holds and none reported ended. Published as the dead
        router's report (reason router_down), so the recording accounts for each."""
        held = set()
        ended = set()
        for r, rep in done.items():
            ended.update(int(e.slot) for e in rep.ended)
            if r not in self.down_routers:
                held.update(int(x) for x in rep.holding)
        dead = min(self.died_in_tick)
        lost = [Ended(p.slot, p.pid, p.source, p.target, p.born, self.tick, 0, p.hops, "router_down", dead)
                for slot, p in sorted(self.live.items()) if slot not in held and slot not in ended]
        self.died_in_tick = set()
        rep = report_msg(self.tick, dead, lost, [], 0, "", 0, False, 0.0)
        self.pub_reports.publish(TickReports(schema_version=SCHEMA_VERSION, reports=[rep]))  # so the recording has it
        self.get_logger().warning(f"tick {self.tick}: {len(lost)} packets lost with router(s) that died")
        return rep

    def _on_fault_request(self, msg: FaultRequest) -> None:
        """``link_down``/``link_up`` (link id): from the next tick on (free-running: from the
        tick :meth:`_rejoin_tick` names), for every router alike; only signed by a key trusted
        for faults, for this network, once, near its issue time."""
        why = self.trust.check(("faults",), msg.signer, bytes(msg.signature), request_payload(
            msg.network, msg.kind, int(msg.link), int(msg.router), bytes(msg.nonce), int(msg.issued_ns)))
        if not why and msg.network != self.topology.name:
            why = f"signed for network {msg.network!r}, this is {self.topology.name!r}"
        why = why or self.replays.check(bytes(msg.nonce), int(msg.issued_ns))
        if why:  # counted, logged once per signer, reported; nothing changes
            self.rejected += 1
            self.bad.drop(msg.signer or "(unsigned)", TOPIC_FAULT_REQUEST, f"{msg.kind} link {msg.link} refused: {why}")
            self.fault_pub.publish(FaultEvent(schema_version=SCHEMA_VERSION, tick=self.tick + 1, kind="unauthorized",
                                              router=msg.router, link=msg.link, count=self.rejected,
                                              reason=f"clock: {TOPIC_FAULT_REQUEST}: {msg.kind}: {why}"))
            return
        if msg.kind in ("link_down", "link_up"):
            if not 0 <= msg.link < self.topology.n_links:
                raise BadMessage(f"fault request: link {msg.link} is not in the topology")
            (self.down_links.add if msg.kind == "link_down" else self.down_links.discard)(int(msg.link))
        else:
            raise BadMessage(f"fault request: unknown kind {msg.kind!r}")
        # free-running: from a tick ahead of every router, as a rejoin, so both ends of the link
        # switch in the same tick (one end switching first waits for the other for good)
        free = self.params.mode == "free-running"
        at = self._rejoin_tick() if free else self.tick + 1
        self.get_logger().info(f"fault {msg.kind} link {msg.link} router {msg.router}: from tick {at}")
        self.fault_pub.publish(FaultEvent(schema_version=SCHEMA_VERSION, tick=at, kind=msg.kind,
                                          router=msg.router, link=msg.link, reason=msg.reason or "requested"))
        if free:  # the new state goes out at once, named for that tick
            self._free_tick(at, [])

    def _on_liveliness(self, router: int, event) -> None:
        """A router is gone when its liveliness lease (``LIVELINESS_LEASE_S``) has lapsed, has
        stayed lapsed for its mode's ``LAPSE_GRACE_S``, *and* nothing came from it for
        ``SILENCE_S`` (:meth:`_check_suspects`): a process on a starved machine can miss its
        lease while it runs (seen: live routers taken for dead under load) and has it back at
        its next assertion, while a killed one stops for good, so a SIGKILL is still told
        within the lease and the grace."""
        # a restarted process's writer can join before the dead one's lease lapses: a writer
        # lost (alive_count_change < 0) is a loss even while another one is alive
        if event.alive_count > 0 and event.alive_count_change >= 0:
            self.alive_seen.add(router)
            if self.suspects.pop(router, None) is not None:  # a live process missed its lease: say so
                quiet = time.monotonic() - self.heard.get(router, 0.0)
                self.get_logger().info(f"router {router} missed its liveliness lease and has it back (reported "
                                       f"{quiet:.2f} s ago): not gone")
            return
        since_announced = time.monotonic() - self.announced.get(router, -1e9)
        if event.alive_count > 0 and since_announced < LIVELINESS_LEASE_S + SILENCE_S:
            return  # the old process's lease lapsing after the new one announced itself (counted gone then)
        if router in self.alive_seen and router not in self.down_routers and self.tick > 0 and not self.finished:
            self.suspects.setdefault(router, time.monotonic())
            self._check_suspects()

    def _check_suspects(self) -> None:
        """Every 0.1 s: routers whose process the launcher saw exit are gone at once; a lease
        suspect is gone when the lease lapsed, is still lapsed after the mode's grace, and nothing came
        from it for ``SILENCE_S``. In lockstep every router falls silent while a tick waits for
        a dead one, so silence alone does not tell a starved process from a dead one, and the
        grace is longer there; free-running, a live router reports every tick."""
        while self.exits is not None and not self.exits.empty():
            router = self.exits.get()
            if router in range(self.n) and router not in self.down_routers and self.tick > 0 and not self.finished:
                self._gone(router, "its process exited, its launcher says")
        now = time.monotonic()
        if now - self.checked_at > 3 * SUSPECT_CHECK_S:  # the clock itself did not run (a starved
            self.listening_since = now  # machine): what came meanwhile is not read yet, so silence
        self.checked_at = now  # counts from now (seen: a 2 s stall, then every router taken for dead)
        if self.deaths.pending and now - self.death_named_at > DEATH_SETTLE_S:
            self.get_logger().warning(f"routers {sorted(self.deaths.pending)}: their live neighbours did not all "
                                      f"report the tick that settles their deaths within {DEATH_SETTLE_S} s; "
                                      "settled from the reports there are")
            self._settle_deaths(force=True)
        grace = LAPSE_GRACE_S[self.params.mode]
        for router, since in sorted(self.suspects.items()):
            quiet = now - max(self.heard.get(router, 0.0), self.listening_since)
            if now - since < grace or quiet < SILENCE_S:
                continue
            del self.suspects[router]
            if router not in self.down_routers and not self.finished:
                self._gone(router)

    def _gone(self, router: int, why: str = "liveliness lost: process gone") -> None:
        """Declare a router down: told to every router, its packets counted lost.
        Free-running, outside a batch of reports, it waits for the end of the spin loop's
        turn (:meth:`after_turn`): the reports that came meanwhile first, since the ledger's
        newest ticks bound what the dead handed on (DeathLedger.died)."""
        if self.params.mode == "free-running" and not self.in_reports:
            self.going.append((router, why))
            return
        self._declare_gone(router, why)

    def after_turn(self) -> None:
        """(After each turn of the spin loop, every ready message taken) the deaths named meanwhile."""
        going, self.going = self.going, []
        for router, why in going:
            if router not in self.down_routers and not self.finished:  # (what came meanwhile may have told it)
                self._declare_gone(router, why)

    def _declare_gone(self, router: int, why: str) -> None:
        self.alive_seen.discard(router)
        self.suspects.pop(router, None)  # its lapse is spent: a rejoined process's silence must not find it
        self.down_routers.add(router)
        self.died_in_tick.add(router)
        # free-running: the clock's own tick is its first; the routers' newest is when it happened
        tick = max(self.router_tick.values(), default=self.tick) if self.params.mode == "free-running" else self.tick
        self.get_logger().warning(f"router {router} is gone ({why}) at tick {tick}")
        self.fault_pub.publish(FaultEvent(schema_version=SCHEMA_VERSION, tick=tick, kind="router_down",
                                          router=router, link=-1, reason=why))
        if self.params.mode == "free-running":  # (the lockstep rules below would send a tick of their own)
            self.died_in_tick.discard(router)
            self.deaths.died(router, self.down_routers)
            self.death_named_at = self.death_named_at or time.monotonic()
            self._settle_deaths()
            return
        self._complete_ticks()

    def _parts(self):
        """The network's parts over live routers and links (None: no fault): traffic stays in them."""
        if not (self.down_links or self.down_routers):
            return None
        return self.topology.components(self.down_links, self.down_routers)

    def _send(self, t: int, packets) -> None:
        self._take_back()
        self.tick = t
        self.tick_sent_at = time.perf_counter()
        if self.pace_timer is not None:
            self.pace_timer.reset()
        self._count_in(packets)
        self.pub.publish(Tick(schema_version=SCHEMA_VERSION, tick=t, injected=[packet_msg(p) for p in packets],
                              down_links=sorted(self.down_links), down_routers=sorted(self.down_routers)))
        self.sent_down = set(self.down_routers)

    def _count_in(self, packets) -> None:
        """New packets in the network: counted live, and their sources noted for the ledger."""
        for p in packets:
            self.live[p.slot] = p
            self.deaths.injected(p.slot, p.source)

    def _on_reports(self, msg: TickReports) -> None:
        """A process's reports: each counts as its router's own."""
        self.refill = []
        self.in_reports = True
        try:
            for rep in msg.reports:
                self._on_report(rep, msg.node)
        finally:
            self.in_reports = False
        if self.deaths.pending:
            self._settle_deaths()
        if self.refill:  # one Tick for the whole batch: the routers' process decodes one message, not one per router
            slots, tick = [s for s, _ in self.refill], max(t for _, t in self.refill)
            self._free_tick(tick, slots)

    def _free_tick(self, tick: int, slots: list[int]) -> None:
        """Free-running: new packets for ``slots``, with the network's faults (each router
        applies them at its next tick). With every router down the slots wait, and are
        filled when one is back."""
        packets = self._draw(slots, tick)
        self._count_in(packets)
        self.pub.publish(Tick(schema_version=SCHEMA_VERSION, tick=tick, injected=[packet_msg(p) for p in packets],
                              down_links=sorted(self.down_links), down_routers=sorted(self.down_routers)))
        self.sent_down = set(self.down_routers)
        self.named_tick = max(self.named_tick, tick)

    def _take_back(self) -> set[int]:
        """Routers back up rejoin, but only once a tick has gone out with them down: a
        process that died and came back within one tick would otherwise never be down in
        any tick, and its neighbours would keep the packets and loads of its old self."""
        back = {r for r in self.pending_up if r in self.sent_down}
        if back & set(self.deaths.pending):  # its old self's packets are settled before it is back
            self._settle_deaths(force=True)
        self.down_routers -= back
        self.pending_up -= back
        return back

    def _rejoin_tick(self) -> int:
        """Free-running: the tick a router back up rejoins at (or a link switches at), about
        half a second ahead of the newest router, so that every router has the news before
        it gets there. A restarted router starts at its rejoin tick at once, so the newest
        tick named before counts as a router's too."""
        lead = max(5, int(np.ceil(500.0 / max(self.params.tick_period_ms, 1.0))))
        return max(max(self.router_tick.values(), default=0), self.named_tick) + lead

    def _settle_deaths(self, force: bool = False) -> None:
        """Free-running: the packets that went with routers taken for dead, once every live
        router has reported the tick their deaths were named at (:class:`DeathLedger`), lost
        (router_down, published as the dead router's report) and replaced a moment later
        (deaths come in bursts when a process of several routers dies: replacements drawn at
        once would go to its routers not yet told dead)."""
        for dead, slots in self.deaths.settle(self.down_routers, force):
            tick = self.router_tick.get(dead, 0) + 1
            lost = [Ended(p.slot, p.pid, p.source, p.target, p.born, tick, 0, p.hops, "router_down", dead)
                    for p in (self.live.pop(s) for s in slots)]
            self.lost += len(lost)
            if self.poisson:
                self.free_slots.update(slots)
            self.pub_reports.publish(TickReports(schema_version=SCHEMA_VERSION,
                                                 reports=[report_msg(tick, dead, lost, [], 0, "", 0, False, 0.0)]))
            self.unfilled.update([] if self.poisson else slots)
        self.death_named_at = None if not self.deaths.pending else self.death_named_at
        if self.unfilled and self.refill_timer.is_canceled():
            self.refill_timer.reset()

    def _announce_up(self, routers: list[int], at: int) -> None:
        for r in routers:
            self.get_logger().info(f"router {r} is back; it rejoins at tick {at}")
            self.fault_pub.publish(FaultEvent(schema_version=SCHEMA_VERSION, tick=at, kind="router_up",
                                              router=r, link=-1, reason="restarted"))

    def _rejoin_announced(self) -> None:
        """Free-running: every router announced back since the last call rejoins at one tick
        ahead of every router; the tick message naming it is their first (they start on it)."""
        self.rejoin_timer.cancel()
        if not self.pending_up:
            return
        if not self.pending_up <= self.sent_down:  # a tick must go out with them down first (see _take_back)
            self._free_tick(max(self.router_tick.values(), default=1), [])
        at = self._rejoin_tick()  # (only here are they taken back: so they rejoin together)
        self._announce_up(sorted(self.pending_up), at)
        self._take_back()
        self._free_tick(at, [])

    def _refill_after_deaths(self) -> None:
        self.refill_timer.cancel()
        self._free_tick(max(self.router_tick.values(), default=1), [])  # the new fault state goes out with it

    def _on_report(self, msg: TickReport, node: str) -> None:
        """One router's report, sent by ``node`` (its process's)."""
        try:
            check_version(msg, "tick report")
            if msg.router >= self.n:
                raise BadMessage(f"router {msg.router} is not in the topology")
        except BadMessage as exc:
            self.bad.drop(getattr(msg, "router", "?"), TOPIC_REPORTS, str(exc))
            return
        if msg.tick > 0:  # (a tick-0 report is a process announcing itself: maybe a restarted one)
            self.heard[int(msg.router)] = time.monotonic()
            if int(msg.router) not in self.down_routers:
                self.ran.add(int(msg.router))
        if msg.tick == 0:
            self.announced[int(msg.router)] = time.monotonic()
            if int(msg.router) in self.heard:  # a new process: its silence counts from now
                self.heard[int(msg.router)] = time.monotonic()
            if (int(msg.router) in self.ran and int(msg.router) not in self.down_routers and self.tick > 0
                    and not self.finished):  # it ran, and announces itself again: a new process, the old one gone
                self._gone(int(msg.router), "announced itself again: a new process, the old one gone")
            self.ran.discard(int(msg.router))
            self.ready[int(msg.router)] = node
            if (int(msg.router) in self.down_routers and int(msg.router) not in self.pending_up
                    and self.tick > 0):  # restarted: back from the next tick
                self.pending_up.add(int(msg.router))  # (this tick still runs without it)
                if self.params.mode == "free-running":
                    self.rejoin_timer.reset()  # (again: a burst of announcements settles first)
                    return
                self._announce_up([int(msg.router)], self.tick + 1)
                if len(self.down_routers) >= self.n:
                    self._complete_ticks()  # the network was empty: its stalled tick ends, the next has this one
            return
        if int(msg.router) in self.down_routers:  # counted down (its packets lost): late words from it do not count
            return
        if self.params.mode == "free-running":
            self._free_report(msg)
            return
        self.reports.setdefault(int(msg.tick), {})[int(msg.router)] = msg
        self._complete_ticks()

    def _complete_ticks(self) -> None:
        while not self.finished and self.paced is None:
            if len(self.down_routers) >= self.n and not self.pending_up:  # nobody left to tick: wait for one back
                return
            got = self.reports.get(self.tick, {})
            if not all(r in got for r in range(self.n) if r not in self.down_routers):
                return
            done = self.reports.pop(self.tick, {})  # (empty: every router died in this tick)
            if self.died_in_tick:
                done[-1] = self._lost_with(done)
            ended = [slot for rep in done.values() for slot in self._tally(rep)]
            t = self.tick
            if t % self.params.status_every == 0:
                self._status(t)
            if self.params.ticks and t >= self.params.ticks:
                self.finished = True
                self._status(t)
                self.pub.publish(Tick(schema_version=SCHEMA_VERSION, tick=t + 1, stop=True))
                return
            wait_s = self.params.lockstep_tick_ms / 1000.0 - (time.perf_counter() - self.tick_sent_at)
            if wait_s > 0 and not self.pace_timer.is_canceled():  # paced: the next tick when its time comes
                self.paced = (t, ended)  # sent when the pace timer fires
                return
            self._send(t + 1, self._refill(ended, t))

    def _refill(self, ended: list[int], t: int) -> list:
        """Tick ``t + 1``'s new packets, drawn with the faults it will carry (drawn just
        before it goes out, so a fault requested meanwhile is seen by both)."""
        self._take_back()  # a router back from tick t + 1 is in its traffic
        return self._arrivals(ended, t) if self.poisson else self._draw(ended, t)

    def _draw(self, slots: list[int], t: int) -> list:
        """New packets for ``slots`` and those left waiting; with every router down none:
        the slots wait for one back."""
        slots, parts = sorted(set(slots) | self.unfilled), self._parts()
        if parts is not None and (parts < 0).all():
            self.unfilled = set(slots)
            return []
        self.unfilled = set()
        return self.traffic.draw(slots, t, parts)

    def _send_paced(self) -> None:
        self.pace_timer.cancel()  # (re-armed when the next tick goes out)
        if self.paced is None:  # the tick is not complete yet: it goes out at once when it is
            return
        t, ended = self.paced
        self.paced = None
        self._send(t + 1, self._refill(ended, t))
        self._complete_ticks()

    def _arrivals(self, ended: list[int], t: int):
        """Poisson traffic: ended slots become free; arrivals beyond the free slots are
        refused at entry, counted and announced (a FaultEvent of kind overload)."""
        self.free_slots.update(ended)
        packets, refused = self.traffic.poisson(sorted(self.free_slots), t, self.params.arrival_rate, self._parts())
        self.free_slots.difference_update(p.slot for p in packets)
        if refused:
            self.refused += refused
            self.fault_pub.publish(FaultEvent(schema_version=SCHEMA_VERSION, tick=t, kind="overload", router=-1,
                                              link=-1, count=refused,
                                              reason=f"{refused} arrivals refused: "
                                                     f"all {self.params.packets} slots in use"))
        return packets

    def _free_poisson(self) -> None:
        if self.tick >= 1 and not self.finished:
            self.traffic_tick = getattr(self, "traffic_tick", 0) + 1
            packets = self._arrivals([], self.traffic_tick)
            self._count_in(packets)
            if packets:
                self.pub.publish(Tick(schema_version=SCHEMA_VERSION, tick=self.traffic_tick,
                                      injected=[packet_msg(p) for p in packets]))

    def _tally(self, rep: TickReport) -> list[int]:
        """Count a report into the status totals; returns the slots that ended (to refill)."""
        ended = []
        for e in rep.ended:
            ended.append(int(e.slot))
            self.live.pop(int(e.slot), None)
            self.deaths.ended(int(e.slot))
            if e.reason == "delivered":
                self.delivered += 1
                self.delay_sum += e.delay
            else:
                self.lost += 1
        self.fallbacks += rep.fallback
        if rep.decisions and not rep.fallback:
            self.last_policy = f"{rep.policy_name} v{rep.policy_version}"
        return ended

    def _free_report(self, rep: TickReport) -> None:
        """Free-running: replace ended packets at once; each router ticks on its own timer."""
        ended = self._tally(rep)
        self.router_tick[int(rep.router)] = int(rep.tick)
        self.deaths.report(int(rep.router), int(rep.tick), rep.holding, rep.holding_born)
        if self.poisson:
            self.free_slots.update(ended)
        else:
            self.refill.extend((s, int(rep.tick)) for s in ended)  # sent by _on_reports
        # the live routers' slowest tick: a dead router's last tick would stop the status lines
        # and the run's end (``ticks``) until it came back, and without respawn for good
        live = [t for r, t in self.router_tick.items() if r not in self.down_routers]
        low = min(live) if len(self.router_tick) == self.n and live else 0
        if low >= self.next_status:
            self.next_status += self.params.status_every
            self._status(low)
        if self.params.ticks and low >= self.params.ticks and not self.finished:
            self.finished = True
            self._status(low)
            self.pub.publish(Tick(schema_version=SCHEMA_VERSION, tick=low + 1, stop=True))

    def _status(self, t: int) -> None:
        wall = time.perf_counter() - self.t_start
        mean = self.delay_sum / self.delivered if self.delivered else float("nan")
        print(f"tick {t}: delivered {self.delivered} (mean delay {mean:.2f}), lost {self.lost}, "
              f"throughput {self.delivered / t:.3f}/tick, {t / wall:.1f} ticks/s, policy {self.last_policy or '-'}, "
              f"fallback decisions {self.fallbacks}", flush=True)


def read_exits(lines, exits: queue.SimpleQueue) -> None:
    """The launcher's notices, ``exited 10,11,12``: each id goes to ``exits`` (the node drains
    it on its executor, in :meth:`ClockNode._check_suspects`); anything else is ignored."""
    for line in lines:
        word, _, ids = line.strip().partition(" ")
        if word == "exited":
            for x in ids.split(","):
                if x.strip().isdigit():
                    exits.put(int(x))


@guarded
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="dgn_routing lockstep clock and traffic source")
    ap.add_argument("--config", help="the network parameters file (or --ros-args --params-file FILE)")
    ap.add_argument("--supervised", action="store_true",
                    help="read 'exited R,R,...' lines on stdin: its launcher saw those routers' process exit")
    args, ros_args = ap.parse_known_args(argv)
    params = load_network_params(config_from_args(args.config, ros_args))
    topo = params.validate()
    init_ros(ros_args)
    exits = queue.SimpleQueue() if args.supervised else None
    if exits is not None:
        threading.Thread(target=read_exits, args=(sys.stdin, exits), daemon=True).start()
    node = ClockNode(params, topo, exits)
    # after the stop tick, linger a moment so reliable delivery of it completes
    stop_at = []

    def until() -> bool:
        if node.finished and not stop_at:
            stop_at.append(time.perf_counter() + 0.5)
        return bool(stop_at) and time.perf_counter() > stop_at[0]

    spin([node], until=until, after_callback=node.after_turn)
    return 0


if __name__ == "__main__":
    sys.exit(main())
