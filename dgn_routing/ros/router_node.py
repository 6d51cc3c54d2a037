"""Router node: one router of the network, a thin adapter over :class:`RouterCore`.

It publishes one :class:`RouterExchange` per phase of a tick on its own topic and
subscribes to its graph neighbours' topics (nothing else about the network reaches it:
the topology file is configuration, the state is local); a neighbour in the same process
gets the payload handed over instead (:class:`LocalExchange`). A phase's output is
computed as soon as every neighbour's message for the phase before it is in; the
lockstep clock only starts ticks. Decisions: an :class:`InferenceRequest` with the
two-hop local table to the policy node(s), one for all the process's routers that are
ready; no answer within ``policy_deadline_ms``: shortest path with bandwidth limit,
reported as a fallback, and the process's routers fall back at once from then on, until the
policy answers a probe (a request about no packet, sent every 0.2 s meanwhile). With
``policy_colocated`` the process runs its own policy node and calls it directly instead (no
request message, no deadline).

    python -m dgn_routing.ros.router_node --config NET.yaml --routers 0,1,2
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import deque
from dataclasses import dataclass, replace

import numpy as np
from dgn_routing_msgs.msg import (
    FaultEvent,
    InferenceRequest,
    InferenceResponse,
    RouterExchange,
    Tick,
    TickReports,
    Transition,
)
from rclpy.node import Node

from ..core.observation import Observer, ObsSpec
from ..protocol.distributed import FaultSchedule, LocalTable, PacketState, RouterCore
from ..protocol.payloads import ForwardPayload, Phase, ProtocolViolation
from .common import (
    declare_read_only,
    ALIVE,
    ANSWERS,
    RELIABLE,
    TOPIC_FAULTS,
    TOPIC_REPORTS,
    TOPIC_REQUEST,
    TOPIC_TICK,
    TOPIC_TRANSITIONS,
    BadMessageLog,
    alive_topic,
    exchange_topic,
    init_ros,
    response_topic,
    spin,
    subscribe,
    take_waiting,
)
from .convert import (
    BadMessage,
    ForwardBroadcast,
    exchange_msg,
    exchange_payload,
    packet_state,
    report_msg,
    request_msg,
    table_rows,
)
from .params import NetworkParams, config_from_args, guarded, load_network_params

__all__ = ["LocalExchange", "RouterNode", "TickStart", "main"]


@dataclass(frozen=True)
class TickStart:
    """A tick as a router starts it: the clock's ``Tick`` decoded and checked once for the
    whole process (a message per router, its packets checked by every router, cost more
    than the rules with 20 routers a process), or a free-running router's own."""

    tick: int
    injected: dict[int, list[PacketState]]  # by source router: each router takes its own
    down_links: frozenset[int]
    down_routers: frozenset[int]



def network_spec(params: NetworkParams, topology) -> ObsSpec:
    """What every router builds: the topology's degree and the configured K (a policy
    built for a higher degree reads the same with zero extra slots, see observation.embed)."""
    return ObsSpec.for_topology(topology, neighbours=params.neighbours)


class LocalExchange:
    """Intra-process delivery between routers of one process (what rclcpp calls
    intra-process communication, which rclpy lacks): a router hands its exchange payload to
    a neighbour in the same process directly, and publishes on its DDS topic only while a
    subscriber outside the process is matched (a neighbour in another process or on another
    host, a recorder). The payload is what the neighbour would decode from the message, so
    the rules see the same values either way.

    Deliveries are queued and run by :meth:`drain` from the spin loop, after the callback
    that made them, so a router's tick is never re-entered from inside itself.

    Tick reports go out together too, one :class:`TickReports` when the work runs out.
    Decisions go the same way: the routers ready to decide when the deliveries have run
    out ask the policy node in one request, sent by the process's lowest router (the
    leader), which receives the one answer and hands each router its actions."""

    def __init__(self, routers) -> None:
        self.routers = set(int(r) for r in routers)
        self.leader = min(self.routers)
        self.nodes: dict[int, "RouterNode"] = {}
        self.queue: deque = deque()
        self.asking: list = []  # (router, LocalTable) waiting for the next request
        self.reports: list = []  # report_msg arguments of the routers, sent together when the work runs out
        self.delivered = 0
        self.policy = None  # policy_colocated: the process's own PolicyNode, asked by a direct call
        self.starting: list = []  # free-running routers late for their next tick: started at the next drain

    def post(self, to: int, tick: int, phase: int, sender: int, payload: dict) -> None:
        self.queue.append((to, tick, phase, sender, payload))

    def ask(self, router: int, table) -> None:
        self.asking.append((router, table))

    def report(self, *args) -> None:
        """A router's report (``report_msg``'s arguments, values taken now), built when the
        reports go out: after the process's request, while the policy node computes."""
        self.reports.append(args)

    def drain(self) -> bool:
        """Run the queued deliveries, and the decisions when they run out; True: work is
        left for the next call, which comes after a turn of the executor (no wait).

        Free-running routers that end a tick late start the next one here, at the next
        call: so the executor gets a turn between two ticks (a request's answer, the
        clock's injections, a swap) even when no router waits for anything (a network
        emptied of packets once ran its ticks in one call for good). A co-located policy
        decides once a call, for every router that asked by the time the deliveries ran out."""
        starting, self.starting = self.starting, []
        if starting:  # the clock's injections for these ticks, should the executor not have run them yet
            take_waiting(self.nodes[self.leader].tick_sub)
        for node in starting:
            if node.waiting_for == 0 and not node.stopped:  # (the timer may have started it meanwhile)
                node._start_free_tick()
        decided = False
        leader = self.nodes[self.leader]
        while True:
            while self.queue:
                to, tick, phase, sender, payload = self.queue.popleft()
                node = self.nodes.get(to)
                if node is not None:
                    self.delivered += 1
                    node._on_local_exchange(tick, phase, sender, payload)
            # one request in flight (or one co-located decision a call): the rest wait
            if not self.asking or leader.asked or decided:
                break
            batch, self.asking = self.asking, []
            decided = self.policy is not None
            leader._send_request(batch)
        if self.reports:
            batch, self.reports = [report_msg(*args) for args in self.reports], []
            leader.report_pub.publish(TickReports(schema_version=RouterExchange.SCHEMA_VERSION, reports=batch))
        return bool(self.starting) or (decided and bool(self.asking))


def local_payload(phase: int, payload):
    """The sender's payload as the receiver decodes it from the message (see
    :func:`convert.exchange_payload`); forwarded packets are copies, as off the wire."""
    if phase != Phase.FORWARD:
        return payload
    return ForwardBroadcast([(to, replace(p)) for to, p in payload.packets], payload.ghosts)


class RouterNode(Node):
    def __init__(self, router: int, params: NetworkParams, topology, spec: ObsSpec, observer: Observer,
                 local: LocalExchange | None = None) -> None:
        leads = local is None or router == local.leader
        # the process's network parameters, read-only, on its leader (not on each of its routers:
        # six services a node)
        super().__init__(f"router_{router}", start_parameter_services=leads)
        if leads:
            declare_read_only(self, params)
        self.router, self.params, self.topology, self.spec = router, params, topology, spec
        scenario = params.scenario().with_(neighbours=spec.neighbours)
        self._new_core = lambda: RouterCore(router, topology, scenario, spec, observer)
        self.core = self._new_core()
        self.neighbours = list(self.core.neighbours)
        self.local = local if local is not None else LocalExchange([router])
        self.local.nodes[router] = self
        # neighbours in this process get payloads handed over; only the others are DDS peers
        self.local_neighbours = [n for n in self.neighbours if n in self.local.routers]
        self.remote_neighbours = [n for n in self.neighbours if n not in self.local.routers]
        self.use_policy = params.policy.startswith("dgn:")
        self.bad = BadMessageLog(self.get_logger())
        self.pub = self.create_publisher(RouterExchange, exchange_topic(router), RELIABLE)
        self.subs = [subscribe(self, RouterExchange, exchange_topic(n), self._on_exchange, RELIABLE, self.bad,
                               versioned=False)  # exchange_payload checks
                     for n in self.remote_neighbours]
        self.polled = list(self.subs)  # what _unstick takes from when nothing moves
        self.listeners = False  # a subscriber to our exchanges besides the remote neighbours (see _unstick)
        self.is_leader = leads
        self.placeholder = None
        if self.is_leader:  # the Tick decoded once for every router of the process; its reports sent together
            self.tick_sub = subscribe(self, Tick, TOPIC_TICK, self._on_tick_for_process, RELIABLE, self.bad,
                                      sender="clock")
            self.polled.append(self.tick_sub)
            self.report_pub = self.create_publisher(TickReports, TOPIC_REPORTS, RELIABLE)
        else:  # matched all the same: the clock starts once every router's reader is (dropped once
            # running: each would be one more executor event for every Tick, and the EventsExecutor
            # runs one event a step, so 19 of them had held a process's injections back)
            self.placeholder = self.create_subscription(Tick, TOPIC_TICK, lambda raw: None, RELIABLE, raw=True)
        from std_msgs.msg import Empty

        self.alive_pub = self.create_publisher(Empty, alive_topic(router), ALIVE)  # liveliness only
        subscribe(self, FaultEvent, TOPIC_FAULTS, self._on_fault, RELIABLE, self.bad)
        self.joined = False
        self.asked: dict[int, tuple[list, float]] = {}  # leader: request id -> ([(router, own packets)], sent at)
        if self.use_policy and self.is_leader and local.policy is None:
            self.req_pub = self.create_publisher(InferenceRequest, TOPIC_REQUEST, RELIABLE)
            self.probe_id, self.probe_sent, self.probe_answered = router << 40, -1.0, False  # see policy_matched
            # a request past its deadline: the policy is taken for silent, the routers decide by
            # the fallback at once, and probes go out until one is answered (a dead policy node
            # would otherwise cost every tick the deadline: DDS lists it until its lease ends)
            self.silent_since: int | None = None
            # one request in flight per process (see LocalExchange.drain), so its topic never
            # holds two answers at once: the EventsExecutor here now and then leaves a message
            # that arrived right behind another unread until a third comes (measured, bursts on
            # one topic: about 1 in 300), which held a process's routers to the deadline
            self.polled.append(subscribe(self, InferenceResponse, response_topic(router), self._on_response, ANSWERS,
                                         self.bad))
        if params.trainer:
            self.transition_pub = self.create_publisher(Transition, TOPIC_TRANSITIONS, RELIABLE)
        self.inbox: dict[tuple[int, int], dict[int, dict]] = {}
        self.ticks: dict[int, TickStart] = {}
        self.done_tick = 0
        self.tick = 0
        self.waiting_for = 0  # the phase whose neighbour messages we wait for (0: idle)
        self.stopped = False
        self.request_id = 0
        self.pending_request = None
        self.table = None
        self.request_t0 = 0.0
        self.free_running = params.mode == "free-running"
        self.tick_started = 0.0
        self.started = False
        self.faults = FaultSchedule()  # free-running: the clock's fault states, by the tick each names
        self.first_tick = 1  # free-running: the tick this router (re)started at
        self.injections: list[PacketState] = []  # free-running: packets for this router, added at its next tick
        self.ready_timer = self.create_timer(0.2, self._announce_ready)
        self.last_progress = time.perf_counter()
        self.unstuck = 0
        if self.is_leader:  # one timer of each kind per process, run for every router of it
            if self.free_running:
                # a tick that ends late starts the next at once; the timer starts one that ended
                # early (and the first), and never wakes a process more often than every 20 ms
                self.create_timer(max(params.tick_period_ms, 20.0) / 1000.0, self._for_process(RouterNode._on_timer))
            self.create_timer(0.25, self._for_process(RouterNode._unstick))
            if self.use_policy and self.local.policy is None:  # requests past their deadline, every tenth of it (one
                # timer per process: creating and destroying one per request cost more than the rules)
                self.create_timer(params.policy_deadline_ms / 10000.0, self._on_deadline)
        self.last_policy = ("shortest-bl", 0)
        self.fallbacks = 0
        self.lost: list = []

    # ------------------------------------------------------------------ readiness

    def matched(self) -> bool:
        """Every neighbour in another process, the clock, and the policy are connected."""
        if self._exchange_readers() < len(self.remote_neighbours):
            return False
        if any(s.get_publisher_count() < 1 for s in self.subs):
            return False
        # the clock, the recorder (it must miss nothing) and the live view: with a count short
        # of the viz node, the recorder's reader could match late and the record miss the start
        listeners = 1 + (1 if self.params.record else 0) + (1 if self.params.markers_hz > 0 else 0)
        reports = self.local.nodes[self.local.leader].report_pub
        if self.count_publishers(TOPIC_TICK) < 1 or reports.get_subscription_count() < listeners:
            return False
        if self.params.trainer and self.transition_pub.get_subscription_count() < 1:
            return False
        if self.use_policy and self.local.policy is None and not self.local.nodes[self.local.leader].policy_matched():
            return False
        return True

    def policy_matched(self) -> bool:
        """(The leader) the policy nodes take this process's requests, and their answers reach
        it: matched both ways as seen from here, and a probe (a request that asks about no
        packet) answered. Seen from here is not enough: a policy node's writer may not have
        matched our reader from its side yet, and answers sent then came after the deadline
        (seen with 23 processes starting at once: one process's first two requests)."""
        if not (self.req_pub.get_subscription_count() >= self.params.policy_nodes
                and self.count_publishers(response_topic(self.router)) >= self.params.policy_nodes):
            return False
        if self.probe_answered:
            return True
        self._probe()
        return False

    def _probe(self) -> None:
        """(The leader) ask the policy about no packet, at most every 0.2 s: an answer says
        it takes this process's requests and its answers reach it."""
        now = time.perf_counter()
        if now - self.probe_sent < 0.2:
            return
        self.probe_sent = now
        empty = LocalTable(np.zeros((0, self.spec.n_features), np.float32),
                           np.zeros((0, self.spec.neighbours), np.int64),
                           np.zeros((0, self.spec.neighbours), bool), np.zeros((0, self.spec.n_actions), bool),
                           np.zeros(0, np.int64), 0, np.zeros(0, np.int64))
        self.req_pub.publish(request_msg([(self.router, empty)], self.probe_id, self.router, self.tick))

    def _announce_ready(self) -> None:
        # tick 0 reports say "ready"; the clock starts when every router has sent one
        if self.tick > 0:  # running (a restarted router kept out of step goes on announcing)
            self.ready_timer.cancel()
            return
        if self.matched():
            self.local.report(0, self.router, [], [], 0, "", 0, False, 0.0)

    # ------------------------------------------------------------------ inputs

    def _exchange_readers(self) -> int:
        """Readers of this router's exchanges; sets ``listeners``: any beyond the remote
        neighbours (a recorder, say), for whom _publish goes on DDS too."""
        readers = self.pub.get_subscription_count()
        self.listeners = readers > len(self.remote_neighbours)
        return readers

    def _for_process(self, method):
        def run_all() -> None:
            for node in self.local.nodes.values():
                method(node)
        return run_all

    def _unstick(self) -> None:
        """Nothing has moved for 0.25 s: take any message the executor left unread (see
        common.take_waiting), and say so once, so a log shows whether it ever happens.
        (Every 0.25 s.) Also looks again whether anything outside the process listens to
        this router's exchanges (a recorder, say): asked once a publish, it cost more than
        the message it saved."""
        self._exchange_readers()
        if time.perf_counter() - self.last_progress < 0.25:
            return
        taken = sum(take_waiting(sub) for sub in self.polled)
        if taken:
            self.unstuck += taken
            if self.unstuck == taken:
                self.get_logger().warning(f"tick {self.tick}: took {taken} message(s) the executor had left unread")

    def _on_tick_for_process(self, msg: Tick) -> None:
        start = None
        if not msg.stop:
            try:  # the injected packets checked once: a bad tick is dropped whole
                injected: dict[int, list[PacketState]] = {}
                for p in msg.injected:
                    state = packet_state(p, self.topology.n_routers, self.topology.n_links, self.params.packets)
                    injected.setdefault(state.source, []).append(state)
            except BadMessage as exc:
                self.bad.drop("clock", TOPIC_TICK, str(exc))
                return
            start = TickStart(int(msg.tick), injected, frozenset(int(x) for x in msg.down_links),
                              frozenset(int(x) for x in msg.down_routers))
        for node in self.local.nodes.values():
            if node.placeholder is not None:  # the network runs: see __init__
                node.destroy_subscription(node.placeholder)
                node.placeholder = None
            try:
                node._on_tick(start)
            except ProtocolViolation as exc:  # as a subscription's guard would (common.subscribe)
                node.bad.drop("clock", TOPIC_TICK, str(exc))

    def _on_tick(self, msg: TickStart | None) -> None:
        """The clock's tick (None: the stop)."""
        if msg is None:
            self.stopped = True
            return
        if not self.free_running:
            if self.router in msg.down_routers:  # restarted, not yet taken back: stay out of step
                if self.joined:
                    self._start_afresh(msg.tick)
                self.done_tick = max(self.done_tick, msg.tick)
                return
            if not self.joined and msg.tick > self.done_tick + 1:  # (re)joining a running network
                self.done_tick = msg.tick - 1
            self.joined = True
        if self.free_running:  # ticks are this router's own; a clock message only injects
            if self.router in msg.down_routers:  # counted down: start afresh, back when the clock takes it
                if self.started:
                    self._start_afresh(msg.tick)
                return
            # a router back up joins from the tick the clock names, ahead of every router's (it and
            # its neighbours start exchanging in the same tick); a link's two ends switch in that tick
            self.faults.note(msg.tick, msg.down_links, msg.down_routers, running=self.started)
            if not self.started and msg.tick > self.done_tick + 1:  # (re)joining a running network
                self.done_tick = msg.tick - 1
            if not self.started:
                self.first_tick = self.done_tick + 1
            self.injections.extend(msg.injected.get(self.router, ()))
            dead = [n for n in self.core.live_neighbours if n in msg.down_routers] if self.started else []
            self.started = True
            self._neighbours_down(dead)  # named here before its fault event came
            return
        self.ticks[msg.tick] = msg
        self._advance()

    def _start_afresh(self, tick: int) -> None:
        """Declared down while running (its liveliness lease was missed, on a starved
        machine say): the clock has counted its packets lost, so it drops them and rejoins
        as a restarted router would, announcing itself, rather than stay out for good."""
        self.get_logger().warning(f"tick {tick}: the clock counts this router as down although it runs; "
                                  "dropping its state and rejoining")
        self.core = self._new_core()
        self.inbox, self.ticks, self.lost = {}, {}, []
        self.waiting_for, self.pending_request, self.table, self.tick = 0, None, None, 0
        self.joined = self.started = False
        self.injections, self.faults = [], FaultSchedule()
        # (a table it asked with, not yet sent: the answer would find no table to act on)
        self.local.asking = [(r, t) for r, t in self.local.asking if r != self.router]
        self.local.starting = [n for n in self.local.starting if n is not self]
        self.ready_timer = self.create_timer(0.2, self._announce_ready)

    def _on_fault(self, msg: FaultEvent) -> None:
        """A neighbour that died mid-tick: stop waiting for it (the next tick's fault state
        takes its links down). A death from before this router (re)joined is an earlier
        incarnation's: a restarted process hears those of its own routers' old selves."""
        if not (self.started if self.free_running else self.joined):
            return
        if not self.free_running and msg.tick <= self.done_tick:  # the ticks since carry it already
            return
        if self.free_running and msg.tick < self.first_tick:  # told before this router (re)started ticking
            return
        if msg.kind == "router_down" and msg.router == self.router:  # taken for dead while it runs: its
            self._start_afresh(int(msg.tick))  # neighbours stop waiting for it, so it must not wait for them
            return
        if msg.kind == "router_down" and self.free_running:  # the clock's ticks may name it later
            self.faults.router_down(int(msg.router))
        if msg.kind == "router_down" and msg.router in self.core.live_neighbours:
            self.get_logger().warning(f"neighbour {msg.router} is down ({msg.reason}); routing around it")
            self._neighbours_down([int(msg.router)])

    def _neighbours_down(self, dead: list[int]) -> None:
        """Neighbours that died mid-tick: stop waiting for them, and go on if that was all."""
        for n in dead:
            self.core.neighbour_down(n)
        if dead:
            self._advance()

    def _on_timer(self) -> None:
        if self.started and self.waiting_for == 0 and not self.stopped:
            self._start_free_tick()

    def _start_free_tick(self) -> None:
        """Free-running: this router's next tick, at most one per tick_period_ms."""
        self.tick_started = time.perf_counter()
        t = self.done_tick + 1
        for p in self.injections:
            p.born = t - 1  # born at the end of the tick before its first
        down_links, down_routers = self.faults.at(t)
        self.ticks[t] = TickStart(t, {self.router: self.injections}, frozenset(down_links), frozenset(down_routers))
        self.injections = []
        self._advance()

    def _on_exchange(self, msg: RouterExchange) -> None:
        sender = int(msg.sender)
        if sender not in self.neighbours:
            self.bad.drop(sender, "exchange", f"router {sender} is not a neighbour of {self.router}")
            return
        try:
            payload = exchange_payload(msg, self.topology.n_routers, self.topology.n_links, self.params.packets,
                                       self.spec.n_features, self.spec.neighbours)
        except BadMessage as exc:
            self.bad.drop(sender, "exchange", str(exc))
            return
        self._received(int(msg.tick), int(msg.phase), sender, payload)

    def _on_local_exchange(self, tick: int, phase: int, sender: int, payload: dict) -> None:
        try:
            self._received(tick, phase, sender, payload)
        except ProtocolViolation as exc:  # as a subscription's guard does for DDS messages
            self.bad.drop(sender, "exchange (in-process)", str(exc))

    def _received(self, tick: int, phase: int, sender: int, payload: dict) -> None:
        if tick <= self.done_tick:
            return  # a duplicate of a finished tick
        box = self.inbox.get((tick, phase))
        if box is None:
            box = self.inbox[(tick, phase)] = {}
        box[sender] = payload
        # only the phase waited for can move the tick on (a later one's messages are looked at
        # when it is reached): most messages need no look at all
        if tick == self.tick and phase == self.waiting_for and len(box) >= len(self.core.live_neighbours):
            self._advance()

    # ------------------------------------------------------------------ decisions (the leader)

    def _send_request(self, batch: list) -> None:
        """One request for the process's routers that are ready to decide."""
        nodes = [self.local.nodes[r] for r, _ in batch]
        t0 = time.perf_counter()
        for node in nodes:
            node.request_t0 = t0  # (a fallback decided here at once reports its real latency)
        if self.local.policy is not None:
            self._decide_colocated(batch, nodes)
            return
        if self.req_pub.get_subscription_count() == 0:
            # no policy node at all (killed, not yet back): no use waiting out the deadline
            for node in nodes:
                node._decided(None, "no policy node is running")
            return
        if self.silent_since is not None:
            self._probe()
            for node in nodes:
                node._decided(None, f"the policy has not answered since tick {self.silent_since}")
            return
        self.request_id += 1
        rid = (self.router << 40) | self.request_id
        for node in nodes:
            node.pending_request = rid
        self.asked[rid] = ([(r, table.n_own) for r, table in batch], t0)
        self.req_pub.publish(request_msg(batch, rid, self.router, nodes[0].tick))

    def _decide_colocated(self, batch: list, nodes: list) -> None:
        """The process's own policy node decides, called directly: the same joined forward
        pass as over DDS, with no request message, no answer message, and no deadline."""
        policy = self.local.policy
        # (the tables are this process's own: a forward pass that fails is a bug, and ends it)
        actions = policy.actions_for([table_rows(batch)])[0].astype(np.int64)
        i = 0
        for node, (_, table) in zip(nodes, batch):
            node._decided(actions[i:i + table.n_own], None, (policy.policy_name, policy.version))
            i += table.n_own

    def _answered(self, rid: int) -> list | None:
        """The routers a request was for, no longer waited for; None: not ours, or done."""
        entry = self.asked.pop(rid, None)
        return None if entry is None else entry[0]

    def _on_response(self, msg: InferenceResponse) -> None:
        if msg.router != self.router:
            return
        if msg.request_id == self.probe_id:
            self.probe_answered = True
            if self.silent_since is not None:
                self.get_logger().info(f"tick {self.tick}: the policy answers again (silent since tick "
                                       f"{self.silent_since}); it decides from the next request")
                self.silent_since = None
            return
        routers = self._answered(msg.request_id)
        if routers is None:
            return  # stale (answered already, or past its deadline)
        n_own = sum(n for _, n in routers)
        miscount = f"{len(msg.actions)} actions for {n_own} packets" if len(msg.actions) != n_own else None
        problem = msg.error or miscount
        actions = np.frombuffer(bytes(msg.actions), np.uint8).astype(np.int64) if problem is None else None
        i = 0
        for r, n in routers:
            node = self.local.nodes[r]
            if node.pending_request == msg.request_id:
                node._decided(None if actions is None else actions[i:i + n], problem,
                              (msg.policy_name, int(msg.policy_version)))
            i += n

    def _on_deadline(self) -> None:
        now = time.perf_counter()
        late = [rid for rid, (_, t0) in self.asked.items() if (now - t0) * 1000.0 >= self.params.policy_deadline_ms]
        if late and self.silent_since is None:
            self.silent_since = self.tick
            self.get_logger().warning(f"tick {self.tick}: no policy answer within {self.params.policy_deadline_ms:.0f}"
                                      " ms; the routers decide by the fallback until it answers a probe")
        if self.silent_since is not None:
            self._probe()
        for rid in late:
            for r, _ in self._answered(rid) or []:
                node = self.local.nodes[r]
                if node.pending_request == rid:
                    node._decided(None, f"no policy answer within {self.params.policy_deadline_ms:.0f} ms")

    # ------------------------------------------------------------------ the tick

    def _have(self, phase: int) -> dict[int, dict] | None:
        got = self.inbox.get((self.tick, phase), {})
        live = self.core.live_neighbours
        if all(n in got for n in live):
            return {n: got[n] for n in live}
        return None

    def _publish(self, phase: int, payload) -> None:
        if self.local_neighbours:
            local = local_payload(phase, payload)
            for n in self.local_neighbours:
                self.local.post(n, self.tick, phase, self.router, local)
        if self.remote_neighbours or self.listeners:  # a neighbour elsewhere, or a recorder of exchanges
            self.pub.publish(exchange_msg(phase, self.tick, self.router, payload))
        self.waiting_for = phase
        self.last_progress = time.perf_counter()

    def _advance(self) -> None:
        while True:
            if self.waiting_for == 0:
                t = self.done_tick + 1
                if t not in self.ticks:
                    return
                self.tick = t
                start = self.ticks.pop(t)
                self.core.add_packets(start.injected.get(self.router, []))
                self.latency_ms, self.fallback = 0.0, False
                self.lost = self.core.apply_faults(t, start.down_links, start.down_routers)
                self._publish(Phase.LINKS, self.core.links_payload(t))
                continue
            if self.waiting_for == "decide":
                return
            got = self._have(self.waiting_for)
            if got is None:
                return
            t = self.tick
            if self.waiting_for == Phase.LINKS:
                self._publish(Phase.OBS, self.core.obs_payload(t, got))
            elif self.waiting_for == Phase.OBS:
                self._publish(Phase.RELAY, self.core.relay_payload(t, got))
            elif self.waiting_for == Phase.RELAY:
                self.table = self.core.local_table(got)
                if self.use_policy and self.table.n_own > 0:
                    self.waiting_for = "decide"
                    self.local.ask(self.router, self.table)  # asked with the process's others
                    return
                self._send_events(self.core.fallback_actions(self.table))
            elif self.waiting_for == Phase.EVENTS:
                self._publish(Phase.GRANTS, self.core.grants_payload(t, got))
            elif self.waiting_for == Phase.GRANTS:
                per_nbr, ended, info = self.core.forward_payload(t, got)
                self._publish(Phase.FORWARD, ForwardBroadcast([(n, p) for n in per_nbr for p in per_nbr[n].packets],
                                                          [g for n in per_nbr for g in per_nbr[n].ghosts]))
                self.ended = sorted(self.lost + ended, key=lambda e: e.slot)
                self.lost = []
                if self.params.trainer:
                    self._publish_transition(t, info["rewards"], {e.slot for e in self.ended})
                self.step_info = info
            elif self.waiting_for == Phase.FORWARD:
                mine = {}
                for n, payload in got.items():
                    mine[n] = ForwardPayload([p for to, p in payload.packets if to == self.router],
                                             [g for g in payload.ghosts if g.link in self.core.load
                                              and self.core.far[g.link] == n])
                try:
                    self.core.receive_forward(mine)
                except ValueError as exc:
                    self.bad.drop("neighbour", "exchange", str(exc))
                for key in [k for k in self.inbox if k[0] <= t]:
                    del self.inbox[key]
                # the report comes once the tick is complete: what it holds now is exact
                name, version = self.last_policy if self.use_policy and not self.fallback else ("shortest-bl", 0)
                self.local.report(t, self.router, self.ended, self.step_info["blocked"], self.table.n_own, name,
                                  version, self.fallback, self.latency_ms, dict(self.core.load),
                                  list(self.core.packets.values()))
                self.done_tick = t
                self.waiting_for = 0
                if (self.free_running and self.started and not self.stopped and t not in self.ticks
                        and (time.perf_counter() - self.tick_started) * 1000.0 >= self.params.tick_period_ms):
                    self.local.starting.append(self)  # late already: no need to wait for the timer
                    return

    def _publish_transition(self, t: int, rewards: dict[int, float], done: set[int]) -> None:
        """Own packets' rows (neighbours as slots), what they did and got: the trainer
        joins every router's rows of a tick into one network-step record."""
        rows = sorted(self.core._own_rows.items())
        k = self.spec.neighbours
        self.transition_pub.publish(Transition(
            schema_version=RouterExchange.SCHEMA_VERSION, router=self.router, tick=t, n_rows=len(rows),
            n_features=self.spec.n_features, n_neighbours=k,
            features=np.concatenate([f for _, (f, _) in rows]).astype(np.float32) if rows else np.zeros(0, np.float32),
            neighbours=np.array([x for _, (_, nb) in rows for x in nb], np.int32),
            slots=np.array([s for s, _ in rows], np.uint16),
            actions=bytes(int(self.last_actions.get(s, 0)) for s, _ in rows),
            rewards=np.array([rewards.get(s, 0.0) for s, _ in rows], np.float32),
            done=[s in done for s, _ in rows]))

    def _send_events(self, actions: np.ndarray) -> None:
        self.last_actions = dict(zip((int(x) for x in self.table.slots[: self.table.n_own]), (int(a) for a in actions)))
        self._publish(Phase.EVENTS, self.core.events_payload(self.tick, self.table.slots[: self.table.n_own], actions))

    def _count_fallback(self, problem: str) -> None:
        self.fallbacks += 1
        self.fallback = True
        if self.fallbacks == 1 or self.fallbacks % 100 == 0:
            self.get_logger().warning(f"tick {self.tick}: {problem}; shortest-path-with-bandwidth-limit "
                                      f"decides ({self.fallbacks} fallbacks so far)")

    def _decided(self, actions, problem: str | None, policy: tuple[str, int] | None = None) -> None:
        self.pending_request = None
        self.latency_ms = (time.perf_counter() - self.request_t0) * 1000.0
        if actions is not None and (actions > len(self.core.links)).any():
            actions, problem = None, f"action beyond the router's {len(self.core.links)} links"
        if actions is None:
            self._count_fallback(problem)
            actions = self.core.fallback_actions(self.table)
        else:
            self.last_policy = policy
        self._send_events(actions)
        self._advance()


@guarded
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="dgn_routing router node(s)")
    ap.add_argument("--config", help="the network parameters file (or --ros-args --params-file FILE)")
    ap.add_argument("--routers", required=True, help="comma-separated router ids served by this process")
    args, ros_args = ap.parse_known_args(argv)
    params = load_network_params(config_from_args(args.config, ros_args))
    topo = params.validate()
    ids = [int(x) for x in args.routers.split(",") if x != ""]
    bad = [r for r in ids if not 0 <= r < topo.n_routers]
    if bad:
        print(f"router id(s) {bad} not in {topo.name} (0..{topo.n_routers - 1})", file=sys.stderr)
        return 2
    spec = network_spec(params, topo)
    observer = Observer(topo, spec, params.scenario().capacity, spec.neighbours)
    init_ros(ros_args)
    local = LocalExchange(ids)
    extra = []
    if params.policy_colocated and params.policy.startswith("dgn:"):
        from .policy_node import PolicyNode

        local.policy = PolicyNode(f"dgn_policy_r{local.leader}", params.policy, topo, params.neighbours,
                                  serve_requests=False, trust=params.trust(), keeper=0 in ids)
        extra = [local.policy]
    nodes = [RouterNode(r, params, topo, spec, observer, local) for r in ids]
    from rclpy.duration import Duration

    # the last reports reached the clock (it sent the stop), maybe not yet a slower recorder:
    # a reliable writer that goes away first takes them with it (seen: a test's bag short of
    # two routers' last reports)
    reports = local.nodes[local.leader].report_pub
    spin(nodes + extra, until=lambda: all(n.stopped for n in nodes), after_callback=local.drain,
         on_exit=lambda: reports.wait_for_all_acked(Duration(seconds=2.0)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
