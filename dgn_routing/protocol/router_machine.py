"""The routers of one process as plain state machines: the tick, round by round, with no ROS.

A :class:`RouterMachine` is one router over :class:`~dgn_routing.protocol.distributed.RouterCore`:
it collects its neighbours' payloads for the round it waits for, computes its own for the
next round as soon as every live neighbour's is in, asks for decisions between the
``relay`` and ``claims`` rounds, and settles and reports each tick once every claim is in. A
:class:`RouterGroup` holds the machines of one process: it hands payloads between its own
routers directly, gathers the routers ready to decide into one question, and sends the
tick reports together.

Everything that leaves the process goes through a :class:`Wire` (the ROS node, or a test's
in-memory stand-in), so the same machines run under ROS and in a unit test. The rules
themselves are ``RouterCore``'s; this module only orders them.
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from ..core.observation import Observer, ObsSpec
from ..core.sim import Scenario
from ..core.topology import Topology
from .distributed import Ended, FaultSchedule, LocalTable, PacketState, RouterCore
from .payloads import Phase, ProtocolViolation

__all__ = ["IDLE", "DECIDING", "MachineSettings", "RouterGroup", "RouterMachine", "TickStart", "Wire"]

IDLE = 0  # waiting for no round: between ticks
DECIDING = "decide"  # asked for the own packets' actions, waiting for the answer


@dataclass(frozen=True)
class TickStart:
    """A tick as a router starts it: the clock's ``Tick`` decoded and checked once for the
    whole process, or a free-running router's own."""

    tick: int
    injected: dict[int, list[PacketState]]  # by source router: each router takes its own
    down_links: frozenset[int]
    down_routers: frozenset[int]


@dataclass(frozen=True)
class MachineSettings:
    """What a router needs of the network's parameters beyond the rules' :class:`Scenario`."""

    use_policy: bool  # ask for decisions (a ``dgn:`` policy); else shortest-bl decides
    free_running: bool  # ticks are the router's own (else the clock's, in lockstep)
    tick_period_ms: float  # free-running: a tick starts at most this often
    transitions: bool  # a trainer listens: send each tick's own rows


class Wire(Protocol):
    """What a group needs from outside its process (``ros/router_node.py``: DDS)."""

    def publish(self, machine: "RouterMachine", phase: int, payload) -> None:
        """The payload for the routers outside the process (and any listener): kept for
        the next :meth:`flush`."""

    def flush(self) -> None:
        """Send what :meth:`publish` kept, together (one message per pass of the group's
        work, not one per router and round)."""

    def request(self, batch: list[tuple[int, LocalTable]]) -> bool:
        """Ask for the batch's actions; True: they were decided within the call (a
        co-located policy), so the group asks at most once a drain."""

    def awaiting_answer(self) -> bool:
        """A question is out and not answered (one in flight, so the routers that get ready
        meanwhile share the next: see ``RouterGroup.drain``)."""

    def publish_reports(self, reports: list[tuple]) -> None:
        """The tick reports (``convert.report_msg``'s arguments), sent together."""

    def transition(self, router: int, tick: int, rows: list, actions: list[int], rewards: list[float],
                   done: list[bool]) -> None:
        """The own packets' rows of a tick, what they did and got, for the trainer."""

    def warn(self, text: str) -> None: ...

    def drop(self, sender, topic: str, reason: str) -> None:
        """A message that broke the protocol: counted and dropped."""


class RouterGroup:
    """The routers of one process (what rclcpp calls intra-process communication, which
    rclpy lacks): a router hands its payload to a neighbour in the group directly, and to
    the wire for the others. The payload is what the neighbour would decode from the
    message (no receiver changes a payload), so the rules see the same values either way.

    Deliveries are queued and run by :meth:`drain`, after the callback that made them, so a
    router's tick is never re-entered from inside itself. The routers ready to decide when
    the deliveries have run out are asked about in one question, and the tick reports go out
    together when the work runs out."""

    def __init__(self, routers, wire: Wire) -> None:
        self.routers = set(int(r) for r in routers)
        if not self.routers:
            raise ValueError("a group needs at least one router")
        self.leader = min(self.routers)
        self.wire = wire
        self.machines: dict[int, RouterMachine] = {}
        self.queue: deque = deque()
        self.asking: list = []  # (router, LocalTable) waiting for the next question
        self.reports: list = []  # report_msg arguments, sent together when the work runs out
        # free-running routers between ticks, (when the next may start, machine): each starts at
        # the first drain from then on (a late one at the next), and the spin loop's wait ends by then
        self.starting: list[tuple[float, RouterMachine]] = []

    def add(self, machine: "RouterMachine") -> None:
        self.machines[machine.router] = machine

    def send(self, machine: "RouterMachine", phase: int, payload) -> None:
        for n in machine.local_neighbours:
            self.queue.append((n, machine.tick, phase, machine.router, payload))
        self.wire.publish(machine, phase, payload)

    def ask(self, router: int, table: LocalTable) -> None:
        self.asking.append((router, table))

    def report(self, *args) -> None:
        """A router's report (``report_msg``'s arguments, values taken now), built when the
        reports go out: after the process's question, while the policy computes."""
        self.reports.append(args)

    def forget(self, router: int) -> None:
        """A router that starts afresh: its queued question and late start go with its state
        (a question sent for it would find no table to act on)."""
        self.asking = [(r, t) for r, t in self.asking if r != router]
        self.starting = [(at, m) for at, m in self.starting if m.router != router]

    def deliver(self, to: int, tick: int, phase: int, sender: int, payload) -> None:
        """A neighbour's payload for router ``to``; a protocol violation is dropped."""
        try:
            self.machines[to].received(tick, phase, sender, payload)
        except ProtocolViolation as exc:
            self.wire.drop(sender, "exchange", str(exc))

    def start_at(self, machine: "RouterMachine", at: float) -> None:
        """Free-running: start ``machine``'s next tick at the first drain from ``at``
        (``time.perf_counter()`` seconds) on."""
        self.starting.append((at, machine))

    def drain(self) -> float | None:
        """Run the queued deliveries, and the decisions when they run out. Returns how long
        the next call may wait, in seconds, for messages: 0 where work is left (the next call
        comes after the messages that are ready), until the next free-running tick is due, or
        None where nothing is due.

        Free-running routers whose next tick is due start it here, at the first call from
        then on: so the process takes its messages between two
        ticks (an answer, the clock's injections, a swap) even when no router waits for
        anything. A co-located policy decides once a call, for every router that asked by
        the time the deliveries ran out."""
        if self.starting:
            now = time.perf_counter()
            due = [m for at, m in self.starting if at <= now]
            self.starting = [(at, m) for at, m in self.starting if at > now]
            for machine in due:
                if machine.waiting_for == IDLE and not machine.stopped:  # (the timer may have started it meanwhile)
                    machine.start_free_tick()
        decided = False
        while True:
            while self.queue:
                self.deliver(*self.queue.popleft())
            self.wire.flush()  # before a question (a co-located policy decides within it)
            # one question in flight (or one co-located decision a call): the rest wait
            if not self.asking or decided or self.wire.awaiting_answer():
                break
            batch, self.asking = self.asking, []
            decided = self.wire.request(batch)
        if self.reports:
            batch, self.reports = self.reports, []
            self.wire.publish_reports(batch)
        if decided and self.asking:
            return 0.0
        if not self.starting:
            return None
        return max(0.0, min(at for at, _ in self.starting) - time.perf_counter())


class RouterMachine:
    """One router's tick as a state machine: ``waiting_for`` is the round whose neighbour
    payloads it waits for (:data:`IDLE` between ticks, :data:`DECIDING` while asked)."""

    def __init__(self, router: int, topology: Topology, scenario: Scenario, spec: ObsSpec, observer: Observer,
                 settings: MachineSettings, group: RouterGroup) -> None:
        self.router, self.settings, self.group = router, settings, group
        self._new_core = lambda: RouterCore(router, topology, scenario, spec, observer)
        self.core = self._new_core()
        self.neighbours = list(self.core.neighbours)
        self.local_neighbours = [n for n in self.neighbours if n in group.routers]
        self.remote_neighbours = [n for n in self.neighbours if n not in group.routers]
        self.stopped = False
        self.clock_tick = 0  # lockstep: the newest tick the clock has started (kept when it starts afresh)
        self.last_policy = ("shortest-bl", 0)
        self.fallbacks = 0
        self.pending_request = None  # the question id the wire waits on for it
        self.request_t0 = 0.0
        self._reset()
        group.add(self)

    def _reset(self) -> None:
        self.inbox: dict[tuple[int, int], dict[int, object]] = {}
        self.ticks: dict[int, TickStart] = {}
        self.done_tick = 0
        self.tick = 0
        self.waiting_for = IDLE
        self.pending_request = None
        self.table: LocalTable | None = None
        self.joined = False  # lockstep: taking part in the clock's ticks
        self.started = False  # free-running: ticking
        self.tick_started = 0.0
        self.faults = FaultSchedule()  # free-running: the clock's fault states, by the tick each names
        self.first_tick = 1  # free-running: the tick this router (re)started at
        self.injections: list[PacketState] = []  # free-running: packets for it, added at its next tick
        self.lost: list[Ended] = []
        self.latency_ms, self.fallback = 0.0, False

    def can_use(self, tick: int) -> bool:
        """Whether a neighbour's payload for ``tick`` can still matter here: a tick not yet
        finished and, once ticking, at most one past the tick worked on. A neighbour further
        ahead has stopped waiting for this router, so the clock takes it for down and it
        starts afresh (after a freeze, say): such a payload need not even be decoded."""
        ticking = self.started if self.settings.free_running else self.joined
        return tick > self.done_tick and (not ticking or tick <= self.done_tick + 2)

    # ------------------------------------------------------------------ inputs

    def on_tick(self, start: TickStart | None) -> None:
        """The clock's tick (None: the stop). In lockstep it starts the tick; free-running it
        only injects and names the fault state."""
        if start is None:
            self.stopped = True
            return
        if self.settings.free_running:  # (its ticks name the reports they answer: in no order)
            self._on_free_running_tick(start)
            return
        if start.tick < self.clock_tick:  # older than one the lockstep clock has sent: a stale or
            return  # forged copy, which must not take this router down nor start a tick again
        self.clock_tick = start.tick
        if self.router in start.down_routers:  # restarted, not yet taken back: stay out of step
            if self.joined:
                self.start_afresh(start.tick)
            self.done_tick = max(self.done_tick, start.tick)
            return
        if not self.joined and start.tick > self.done_tick + 1:  # (re)joining a running network
            self.done_tick = start.tick - 1
        self.joined = True
        self.ticks[start.tick] = start
        self.advance()

    def _on_free_running_tick(self, start: TickStart) -> None:
        if self.router in start.down_routers:  # counted down: start afresh, back when the clock takes it
            if self.started:
                self.start_afresh(start.tick)
            return
        # a router back up joins from the tick the clock names, ahead of every router's (it and
        # its neighbours start exchanging in the same tick); a link's two ends switch in that tick
        self.faults.note(start.tick, start.down_links, start.down_routers, running=self.started)
        if not self.started and start.tick > self.done_tick + 1:  # (re)joining a running network
            self.done_tick = start.tick - 1
        if not self.started:
            self.first_tick = self.done_tick + 1
        self.injections.extend(start.injected.get(self.router, ()))
        dead = [n for n in self.core.live_neighbours if n in start.down_routers] if self.started else []
        self.started = True
        self.neighbours_down(dead)  # named here before its fault event came

    def start_afresh(self, tick: int) -> None:
        """Declared down while running (its liveliness lease was missed, on a starved
        machine say): the clock has counted its packets lost, so it drops them and rejoins
        as a restarted router would, announcing itself (tick 0 again), rather than stay out
        for good."""
        self.group.wire.warn(f"router {self.router}, tick {tick}: the clock counts this router as down although "
                             "it runs; dropping its state and rejoining")
        self.core = self._new_core()
        self._reset()
        self.group.forget(self.router)

    def on_fault(self, kind: str, router: int, tick: int, reason: str) -> None:
        """A neighbour that died mid-tick: stop waiting for it (the next tick's fault state
        takes its links down). A death from before this router (re)joined is an earlier
        incarnation's: a restarted process hears those of its own routers' old selves."""
        free = self.settings.free_running
        if not (self.started if free else self.joined):
            return
        if not free and tick <= self.done_tick:  # the ticks since carry it already
            return
        if free and tick < self.first_tick:  # told before this router (re)started ticking
            return
        if kind != "router_down":
            return
        if router == self.router:  # taken for dead while it runs: its neighbours stop waiting
            self.start_afresh(tick)  # for it, so it must not wait for them
            return
        if free:  # the clock's ticks may name it later
            self.faults.router_down(router)
        if router in self.core.live_neighbours:
            self.group.wire.warn(f"router {self.router}: neighbour {router} is down ({reason}); routing around it")
            self.neighbours_down([router])

    def neighbours_down(self, dead: list[int]) -> None:
        """Neighbours that died mid-tick: stop waiting for them, and go on if that was all."""
        for n in dead:
            self.core.neighbour_down(n)
        if dead:
            self.advance()

    def on_timer(self) -> None:
        """Free-running: the tick timer, which starts the first tick (of a router that
        starts, or starts afresh). Every later one the group starts, ``tick_period_ms`` after
        the one before (a router between two ticks is in its ``starting``)."""
        if (self.started and self.waiting_for == IDLE and not self.stopped
                and not any(m is self for _, m in self.group.starting)):
            self.start_free_tick()

    def start_free_tick(self) -> None:
        """Free-running: this router's next tick, at most one per tick_period_ms."""
        self.tick_started = time.perf_counter()
        t = self.done_tick + 1
        for p in self.injections:
            p.born = t - 1  # born at the end of the tick before its first
        down_links, down_routers = self.faults.at(t)
        self.ticks[t] = TickStart(t, {self.router: self.injections}, frozenset(down_links), frozenset(down_routers))
        self.injections = []
        self.advance()

    def received(self, tick: int, phase: int, sender: int, payload) -> None:
        """A neighbour's payload for round ``phase`` of ``tick``."""
        if sender not in self.neighbours:
            raise ProtocolViolation(f"router {sender} is not a neighbour of {self.router}")
        if tick <= self.done_tick:
            return  # a duplicate of a finished tick
        box = self.inbox.get((tick, phase))
        if box is None:
            box = self.inbox[(tick, phase)] = {}
        box[sender] = payload
        # only the round waited for can move the tick on (a later one's payloads are looked at
        # when it is reached): most payloads need no look at all
        if tick == self.tick and phase == self.waiting_for and len(box) >= len(self.core.live_neighbours):
            self.advance()

    def decided(self, actions, problem: str | None, policy: tuple[str, int] | None = None) -> None:
        """The own packets' actions (None: ``problem`` says why there are none, and the
        fallback decides)."""
        self.pending_request = None
        self.latency_ms = (time.perf_counter() - self.request_t0) * 1000.0
        if actions is not None and (actions > len(self.core.links)).any():
            actions, problem = None, f"action beyond the router's {len(self.core.links)} links"
        if actions is None:
            self._count_fallback(problem)
            actions = self.core.fallback_actions(self.table)
        else:
            self.last_policy = policy
        self._send_claims(actions)
        self.advance()

    # ------------------------------------------------------------------ the tick

    def _have(self, phase: int) -> dict[int, object] | None:
        got = self.inbox.get((self.tick, phase), {})
        live = self.core.live_neighbours
        if all(n in got for n in live):
            return {n: got[n] for n in live}
        return None

    def _publish(self, phase: int, payload) -> None:
        self.group.send(self, phase, payload)
        self.waiting_for = phase

    def advance(self) -> None:
        """Go through every round whose neighbour payloads are in."""
        while True:
            if self.waiting_for == IDLE:
                t = self.done_tick + 1
                if t not in self.ticks:
                    return
                self.tick = t
                start = self.ticks.pop(t)
                self.core.add_packets(start.injected.get(self.router, []))
                self.latency_ms, self.fallback = 0.0, False
                self.lost = self.core.apply_faults(t, start.down_links, start.down_routers)
                self._publish(Phase.OBS, self.core.obs_payload(t))
                continue
            if self.waiting_for == DECIDING:
                return
            got = self._have(self.waiting_for)
            if got is None:
                return
            t = self.tick
            if self.waiting_for == Phase.OBS:
                self._publish(Phase.RELAY, self.core.relay_payload(t, got))
            elif self.waiting_for == Phase.RELAY:
                self.table = self.core.local_table(got)
                if self.settings.use_policy and self.table.n_own > 0:
                    self.waiting_for = DECIDING
                    self.group.ask(self.router, self.table)  # asked with the process's others
                    return
                self._send_claims(self.core.fallback_actions(self.table))
            elif self.waiting_for == Phase.CLAIMS:
                self._end_tick(t, got)
                if self.settings.free_running and self.started and not self.stopped and t + 1 not in self.ticks:
                    # the next tick starts tick_period_ms after this one did (at once if late already)
                    self.group.start_at(self, self.tick_started + self.settings.tick_period_ms / 1000.0)
                    return

    def _end_tick(self, t: int, got: dict) -> None:
        ended, info = self.core.settle(t, got)
        for problem in info["problems"]:
            self.group.wire.drop("neighbour", "exchange", problem)
        ended = sorted(self.lost + ended, key=lambda e: e.slot)
        self.lost = []
        if self.settings.transitions:
            self._send_transition(t, info["rewards"], {e.slot for e in ended})
        for key in [k for k in self.inbox if k[0] <= t]:
            del self.inbox[key]
        # the report comes once the tick is complete: what it holds now is exact
        use_policy = self.settings.use_policy and not self.fallback
        name, version = self.last_policy if use_policy else ("shortest-bl", 0)
        lower_end = {lk: load for lk, load in self.core.load.items() if self.router < self.core.far[lk]}
        self.group.report(t, self.router, ended, info["blocked"], self.table.n_own, name, version,
                          self.fallback, self.latency_ms, lower_end, list(self.core.packets.values()))
        self.done_tick = t
        self.waiting_for = IDLE

    def _send_transition(self, t: int, rewards: dict[int, float], done: set[int]) -> None:
        """Own packets' rows (neighbours as slots), what they did and got: the trainer
        joins every router's rows of a tick into one network-step record."""
        rows = sorted(self.core._own_rows.items())
        self.group.wire.transition(self.router, t, rows, [int(self.last_actions.get(s, 0)) for s, _ in rows],
                                   [rewards.get(s, 0.0) for s, _ in rows], [s in done for s, _ in rows])

    def _send_claims(self, actions: np.ndarray) -> None:
        own = self.table.slots[: self.table.n_own]
        self.last_actions = dict(zip(own.tolist(), np.asarray(actions).tolist()))
        self._publish(Phase.CLAIMS, self.core.claims_payload(self.tick, own, actions))

    def _count_fallback(self, problem: str) -> None:
        self.fallbacks += 1
        self.fallback = True
        if self.fallbacks == 1 or self.fallbacks % 100 == 0:
            self.group.wire.warn(f"router {self.router}, tick {self.tick}: {problem}; "
                                 f"shortest-path-with-bandwidth-limit decides ({self.fallbacks} fallbacks so far)")
