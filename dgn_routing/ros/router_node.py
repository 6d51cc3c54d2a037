"""Router process: the routers of one process as one rclpy node, a thin adapter over
:mod:`dgn_routing.protocol.router_machine`.

The node owns every subscription, publisher and timer of the process; each router is a
plain :class:`RouterMachine` over ``RouterCore``. A neighbour in the same process gets a
router's payload handed over (:class:`RouterGroup`); for the others the process sends one
:class:`RouterExchange` per pass of its work (usually one round of all its routers) on its
own topic, ``/dgn/process_<lowest router>/exchange``, and reads the topic of each process
that holds a neighbour of its routers. Which process that is, the ROS graph says (the node
that publishes the neighbour's alive topic); nothing else about the network reaches it (the
topology file is configuration, the state is local). A round's output is computed as soon
as every neighbour's payload for the round before it is in; the lockstep clock only starts
ticks.

Decisions: one :class:`InferenceRequest` with the two-hop local tables of all the routers
that are ready, to the policy node(s); no answer within ``policy_deadline_ms``: shortest
path with bandwidth limit, reported as a fallback, and the routers fall back at once from
then on, still asking but not waiting, until an answer comes again. With
``policy_colocated`` the process runs its own policy on this same node
(``policy_node.PolicyServer``) and calls it directly instead (no request message, no deadline).

The node is named after the process's lowest router (``router_0``); its parameters are
the network's, read-only.

    python -m dgn_routing.ros.router_node --config NET.yaml --routers 0,1,2
"""

from __future__ import annotations

import argparse
import sys
import time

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
from ..protocol.distributed import LocalTable, PacketState
from ..protocol.payloads import ProtocolViolation
from ..protocol.router_machine import MachineSettings, RouterGroup, RouterMachine, TickStart
from .common import (
    ALIVE,
    ANSWERS_READER,
    GREETING,
    RELIABLE,
    TOPIC_FAULTS,
    TOPIC_REPORTS,
    TOPIC_REQUEST,
    TOPIC_TICK,
    TOPIC_TRANSITIONS,
    BadMessageLog,
    StartWait,
    alive_topic,
    declare_read_only,
    exchange_topic,
    init_ros,
    response_topic,
    spin,
    subscribe,
)
from .convert import (
    SCHEMA_VERSION,
    BadMessage,
    exchange_msg,
    exchange_parts,
    packet_state,
    report_msg,
    request_msg,
    table_rows,
)
from .params import NetworkParams, config_from_args, guarded, load_network_params

__all__ = ["RouterProcessNode", "main"]


class RouterProcessNode(Node):
    """The one node of a router process; it is the :class:`Wire` of its group."""

    def __init__(self, routers: list[int], params: NetworkParams, topology, spec: ObsSpec, observer: Observer) -> None:
        routers = sorted(int(r) for r in routers)
        super().__init__(f"router_{routers[0]}")
        declare_read_only(self, params)
        self.params, self.topology, self.spec = params, topology, spec
        self.use_policy = params.policy.startswith("dgn:")
        self.policy = None  # policy_colocated: the process's own policy, on this node, asked by a direct call
        if params.policy_colocated and self.use_policy:
            from .policy_node import PolicyServer

            self.policy = PolicyServer(self, params.policy, topology, spec, serve_requests=False,
                                       trust=params.trust(), keeper=0 in routers)
        self.bad = BadMessageLog(self.get_logger())
        self.group = RouterGroup(routers, self)
        settings = MachineSettings(use_policy=self.use_policy, free_running=params.mode == "free-running",
                                   tick_period_ms=params.tick_period_ms, transitions=bool(params.trainer))
        scenario = params.scenario().with_(neighbours=spec.neighbours)
        self.machines = [RouterMachine(r, topology, scenario, spec, observer, settings, self.group) for r in routers]
        # the process's exchanges: one message a pass of its work (see flush), on its own topic,
        # read by each process that holds a neighbour of one of its routers (and any listener)
        from rclpy.event_handler import PublisherEventCallbacks

        self.exchange_pub = self.create_publisher(  # (a reader that comes or goes: look again who listens)
            RouterExchange, exchange_topic(self.group.leader), RELIABLE,
            event_callbacks=PublisherEventCallbacks(matched=lambda _: self._exchange_readers()))
        self.outgoing: list = []  # (phase, tick, sender, payload) parts for the next message
        # each remote neighbour -> the routers here next to it
        self.readers_of = {n: [m.router for m in self.machines if n in m.remote_neighbours]
                           for n in sorted({n for m in self.machines for n in m.remote_neighbours})}
        self.process_of: dict[int, int] = {}  # remote neighbour -> its process's lowest router (the ROS graph's)
        self.exchange_subs: dict = {}  # process -> the reader of its exchanges
        self.conflicts: set[int] = set()  # routers that more than one process says it serves (warned once)
        self.listened = False  # a reader beyond the neighbouring processes (a recorder, say)
        self.exchanges = {"published": 0, "taken": 0}  # messages, counted (logged at exit: the benchmark's)
        self.exchanging_since: float | None = None
        self.tick_sub = subscribe(self, Tick, TOPIC_TICK, self._on_tick, RELIABLE, self.bad, sender="clock")
        self.report_pub = self.create_publisher(TickReports, TOPIC_REPORTS, RELIABLE)
        from std_msgs.msg import Empty

        self.alive_pubs = [self.create_publisher(Empty, alive_topic(m.router), ALIVE)  # liveliness only
                           for m in self.machines]
        subscribe(self, FaultEvent, TOPIC_FAULTS, self._on_fault, RELIABLE, self.bad)
        self.asked: dict[int, tuple[list, float]] = {}  # request id -> ([(router, own packets)], sent at)
        self.request_id = 0
        if self.use_policy and self.policy is None:
            self.req_pub = self.create_publisher(InferenceRequest, TOPIC_REQUEST, RELIABLE)
            self.greeted: set[int] = set()  # the policy nodes whose greeting came (see policy_matched)
            # a request past its deadline: the policy is taken for silent, and the routers decide
            # by the fallback at once, their requests still sent, until an answer comes again (a
            # dead policy node would otherwise cost every tick the deadline: DDS lists it until
            # its lease ends)
            self.silent_since: int | None = None
            self.unwaited_at: float | None = None  # when the request sent while silent went
            # one request in flight per process (see RouterGroup.drain): the routers that get
            # ready meanwhile go together in the next one
            self.response_sub = subscribe(self, InferenceResponse, response_topic(self.group.leader),
                                          self._on_response, ANSWERS_READER, self.bad)
            # requests past their deadline, every tenth of it
            self.create_timer(params.policy_deadline_ms / 10000.0, self._on_deadline)
        if params.trainer:
            self.transition_pub = self.create_publisher(Transition, TOPIC_TRANSITIONS, RELIABLE)
        if params.mode == "free-running":
            # a tick that ends starts the next tick_period_ms after it began (RouterGroup.drain, which
            # bounds the spin loop's wait); the timer starts the first, and never wakes the process
            # more often than every 20 ms
            self.create_timer(max(params.tick_period_ms, 20.0) / 1000.0, self._on_tick_timer)
        self.start_wait = StartWait(self.get_logger(), "not ready")
        self.create_timer(0.2, self._announce_ready)

    @property
    def stopped(self) -> bool:
        return all(m.stopped for m in self.machines)

    # ------------------------------------------------------------------ readiness

    def waiting_for(self) -> str | None:
        """What this process still waits for before its routers say ready, in words; None
        once every process with a neighbour of these routers, the clock, the listeners and
        the policy are connected."""
        if not self._place_neighbours():
            unplaced = sorted(set(self.readers_of) - set(self.process_of)) or sorted(self.conflicts)
            return f"the processes of neighbouring routers {unplaced}"
        processes = set(self.process_of.values())
        if self._exchange_readers() < len(processes):
            return f"readers of this process's exchanges in the processes of routers {sorted(processes)}"
        silent = sorted(p for p in processes if self.exchange_subs[p].get_publisher_count() < 1)
        if silent:
            return f"the exchanges of the processes of routers {silent}"
        # the clock, the recorder (it must miss nothing) and the live view: with a count short
        # of the viz node, the recorder's reader could match late and the record miss the start
        listeners = 1 + (1 if self.params.record else 0) + (1 if self.params.markers_hz > 0 else 0)
        if self.tick_sub.get_publisher_count() < 1:
            return "the clock's ticks"
        if self.report_pub.get_subscription_count() < listeners:
            return f"{listeners} readers of the reports (the clock, the recorder, the live view)"
        if self.params.trainer and self.transition_pub.get_subscription_count() < 1:
            return "the trainer"
        if self.use_policy and self.policy is None and not self.policy_matched():
            return (f"{self.params.policy_nodes} policy node(s): {self.req_pub.get_subscription_count()} read the "
                    f"requests, {self.response_sub.get_publisher_count()} answer, {len(self.greeted)} greeted")
        return None

    def _place_neighbours(self) -> bool:
        """Find each remote neighbour's process in the ROS graph, and read its exchanges;
        True once every one is placed and none is claimed twice. A router's process is the
        node that publishes its alive topic, named after the process's lowest router: so
        nothing but the graph needs to know how the network is split (each host's
        ``--routers`` lists are its own). Asked again at each look until the routers start,
        so a second claim seen later than the first still counts."""
        claimed_twice = False
        for n in self.readers_of:
            names = {info.node_name for info in self.get_publishers_info_by_topic(alive_topic(n))}
            leaders = {int(name[len("router_"):]) for name in names
                       if name.startswith("router_") and name[len("router_"):].isdigit()}
            if len(leaders) > 1:
                claimed_twice = True
                self.process_of.pop(n, None)
                if n not in self.conflicts:
                    self.conflicts.add(n)
                    self.get_logger().error(f"router {n} is served by more than one process ({sorted(names)}): "
                                            "each router belongs in one --routers list; waiting until one is left")
                continue
            if leaders:
                process = leaders.pop()
                self.process_of[n] = process
                if process not in self.exchange_subs:
                    self.exchange_subs[process] = subscribe(
                        self, RouterExchange, exchange_topic(process), self._from(process), RELIABLE, self.bad,
                        sender=lambda msg: f"process {msg.process}", versioned=False,  # exchange_parts checks
                        reader=f"process {self.group.leader}'s reader")
        return not claimed_twice and len(self.process_of) == len(self.readers_of)

    def policy_matched(self) -> bool:
        """The policy nodes take this process's requests, and their answers reach it: matched
        both ways as seen from here, and each policy node's greeting come (it greets a reader
        of its answers when its writer matches it). Seen from here is not enough: a policy
        node's writer may not have matched our reader from its side yet, and answers sent
        then came after the deadline (seen with 23 processes starting at once: one process's
        first two requests). Requests need no such word: reliable delivery repeats one until
        the policy's reader has matched its writer and taken it."""
        return (self.req_pub.get_subscription_count() >= self.params.policy_nodes
                and self.response_sub.get_publisher_count() >= self.params.policy_nodes
                and len(self.greeted) >= self.params.policy_nodes)

    def _announce_ready(self) -> None:
        """Tick 0 reports say "ready" (again after a router started afresh); the clock starts
        when every router has sent one. (Every 0.2 s.)"""
        starting = [m for m in self.machines if m.tick == 0]
        if not starting:
            self.start_wait.note(None)
            return
        waiting = self.waiting_for()
        self.start_wait.note(waiting)
        if waiting is None:
            for m in starting:
                self.group.report(0, m.router, [], [], 0, "", 0, False, 0.0)

    def _exchange_readers(self) -> int:
        """Readers of this process's exchanges; notes whether there are any beyond the
        neighbouring processes (a recorder, say), for whom every router's parts go out too."""
        readers = self.exchange_pub.get_subscription_count()
        self.listened = readers > len(set(self.process_of.values()))
        return readers

    # ------------------------------------------------------------------ inputs

    def _on_tick(self, msg: Tick) -> None:
        start = None
        if not msg.stop:  # the injected packets checked once: a bad tick is dropped whole
            injected: dict[int, list[PacketState]] = {}
            for p in msg.injected:
                state = packet_state(p, self.topology.n_routers, self.topology.n_links, self.params.packets)
                injected.setdefault(state.source, []).append(state)
            start = TickStart(int(msg.tick), injected, frozenset(int(x) for x in msg.down_links),
                              frozenset(int(x) for x in msg.down_routers))
        for m in self.machines:
            try:
                m.on_tick(start)
            except ProtocolViolation as exc:  # one router's, not the others'
                self.bad.drop("clock", TOPIC_TICK, str(exc))

    def _on_tick_timer(self) -> None:
        for m in self.machines:
            m.on_timer()

    def _on_fault(self, msg: FaultEvent) -> None:
        for m in self.machines:
            m.on_fault(msg.kind, int(msg.router), int(msg.tick), msg.reason)

    def _wanted(self, sender: int, tick: int) -> bool:
        """A part that a router here next to ``sender`` can still use (``RouterMachine.can_use``)."""
        return any(self.group.machines[r].can_use(tick) for r in self.readers_of.get(sender, ()))

    def _from(self, process: int):
        def on_exchange(msg: RouterExchange) -> None:
            self.exchanges["taken"] += 1
            if msg.process != process:
                raise BadMessage(f"an exchange on process {process}'s topic says it is from process {msg.process}")
            parts = exchange_parts(msg, self.topology.n_routers, self.topology.n_links, self.params.packets,
                                   self.spec.n_features, self.spec.neighbours, wanted=self._wanted)
            strangers = sorted({sender for _, _, sender, _ in parts if self.process_of.get(sender) != process})
            if strangers:
                raise BadMessage(f"process {process} sent parts from router(s) {strangers}, which it does not serve")
            for tick, phase, sender, payload in parts:  # decoded once, for each of its neighbours here
                for router in self.readers_of[sender]:
                    self.group.deliver(router, tick, phase, sender, payload)
        return on_exchange

    # ------------------------------------------------------------------ the wire (RouterGroup's outside)

    def publish(self, machine: RouterMachine, phase: int, payload) -> None:
        if machine.remote_neighbours or self.listened:  # a neighbour elsewhere, or a recorder
            self.outgoing.append((phase, machine.tick, machine.router, payload))

    def flush(self) -> None:
        if self.outgoing:
            parts, self.outgoing = self.outgoing, []
            self.exchange_pub.publish(exchange_msg(self.group.leader, parts))
            self.exchanges["published"] += 1
            if self.exchanging_since is None:
                self.exchanging_since = time.monotonic()

    def exchange_summary(self) -> str:
        """The exchange messages this process sent and took, and over how long."""
        since = self.exchanging_since
        return (f"exchange messages: {self.exchanges['published']} published, {self.exchanges['taken']} taken "
                f"in {0.0 if since is None else time.monotonic() - since:.1f} s")

    def publish_reports(self, reports: list[tuple]) -> None:
        self.report_pub.publish(TickReports(schema_version=SCHEMA_VERSION, node=self.get_fully_qualified_name(),
                                            reports=[report_msg(*args) for args in reports]))

    def warn(self, text: str) -> None:
        self.get_logger().warning(text)

    def drop(self, sender, topic: str, reason: str) -> None:
        self.bad.drop(sender, topic, reason)

    def transition(self, router: int, tick: int, rows: list, actions: list[int], rewards: list[float],
                   done: list[bool]) -> None:
        self.transition_pub.publish(Transition(
            schema_version=SCHEMA_VERSION, router=router, tick=tick, n_rows=len(rows),
            n_features=self.spec.n_features, n_neighbours=self.spec.neighbours,
            features=np.concatenate([f for _, (f, _) in rows]).astype(np.float32) if rows else np.zeros(0, np.float32),
            neighbours=np.array([x for _, (_, nb) in rows for x in nb], np.int32),
            slots=np.array([s for s, _ in rows], np.uint16), actions=bytes(actions),
            rewards=np.array(rewards, np.float32), done=done))

    def awaiting_answer(self) -> bool:
        return bool(self.asked)

    def request(self, batch: list[tuple[int, LocalTable]]) -> bool:
        """One request for the routers that are ready to decide."""
        machines = [self.group.machines[r] for r, _ in batch]
        t0 = time.perf_counter()
        for m in machines:
            m.request_t0 = t0  # (a fallback decided here at once reports its real latency)
        if self.policy is not None:
            self._decide_colocated(batch, machines)
            return True
        if self.req_pub.get_subscription_count() == 0:
            # no policy node at all (killed, not yet back): no use waiting out the deadline
            for m in machines:
                m.decided(None, "no policy node is running")
            return False
        if self.silent_since is not None:
            # asked but not waited for, one at a time (a slow policy must not get a backlog):
            # its answer says the policy is back
            if self.unwaited_at is None or (t0 - self.unwaited_at) * 1000.0 >= self.params.policy_deadline_ms:
                self.unwaited_at = t0
                self._send_request(batch, machines)
            for m in machines:
                m.decided(None, f"the policy has not answered since tick {self.silent_since}")
            return False
        rid = self._send_request(batch, machines)
        for m in machines:
            m.pending_request = rid
        self.asked[rid] = ([(r, table.n_own) for r, table in batch], t0)
        return False

    def _send_request(self, batch: list[tuple[int, LocalTable]], machines: list[RouterMachine]) -> int:
        self.request_id += 1
        rid = (self.group.leader << 40) | self.request_id
        self.req_pub.publish(request_msg(batch, rid, self.group.leader, machines[0].tick))
        return rid

    def _decide_colocated(self, batch: list, machines: list[RouterMachine]) -> None:
        """The process's own policy decides, called directly: the same joined forward
        pass as over DDS, with no request message, no answer message, and no deadline."""
        # (the tables are this process's own: a forward pass that fails is a bug, and ends it)
        # (the process's own tables, from its ticks: a packet's copies agree, so the pass runs once a packet)
        actions = self.policy.actions_for([table_rows(batch)])[0].astype(np.int64)
        i = 0
        for m, (_, table) in zip(machines, batch):
            m.decided(actions[i:i + table.n_own], None, (self.policy.policy_name, self.policy.version))
            i += table.n_own

    def _answered(self, rid: int) -> list | None:
        """The routers a request was for, no longer waited for; None: not ours, or done."""
        entry = self.asked.pop(rid, None)
        return None if entry is None else entry[0]

    def _on_response(self, msg: InferenceResponse) -> None:
        if msg.router != self.group.leader:
            return
        if msg.request_id & GREETING:
            self.greeted.add(int(msg.request_id))
            return
        if self.silent_since is not None:
            self.get_logger().info(f"tick {self.machines[0].tick}: the policy answers again (silent since tick "
                                   f"{self.silent_since}); it decides from the next request")
            self.silent_since = self.unwaited_at = None
        routers = self._answered(msg.request_id)
        if routers is None:
            return  # stale (answered already, or past its deadline)
        n_own = sum(n for _, n in routers)
        miscount = f"{len(msg.actions)} actions for {n_own} packets" if len(msg.actions) != n_own else None
        problem = msg.error or miscount
        actions = np.frombuffer(bytes(msg.actions), np.uint8).astype(np.int64) if problem is None else None
        i = 0
        for r, n in routers:
            m = self.group.machines[r]
            if m.pending_request == msg.request_id:
                m.decided(None if actions is None else actions[i:i + n], problem,
                          (msg.policy_name, int(msg.policy_version)))
            i += n

    def _on_deadline(self) -> None:
        now = time.perf_counter()
        late = [rid for rid, (_, t0) in self.asked.items() if (now - t0) * 1000.0 >= self.params.policy_deadline_ms]
        if late and self.silent_since is None:
            self.silent_since = self.machines[0].tick
            self.get_logger().warning(f"tick {self.silent_since}: no policy answer within "
                                      f"{self.params.policy_deadline_ms:.0f} ms; the routers decide by the "
                                      "fallback until it answers again")
        for rid in late:
            for r, _ in self._answered(rid) or []:
                m = self.group.machines[r]
                if m.pending_request == rid:
                    m.decided(None, f"no policy answer within {self.params.policy_deadline_ms:.0f} ms")


@guarded
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="dgn_routing router node(s)")
    ap.add_argument("--config", help="the network parameters file (or --ros-args --params-file FILE)")
    ap.add_argument("--routers", required=True, help="comma-separated router ids served by this process")
    args, ros_args = ap.parse_known_args(argv)
    params = load_network_params(config_from_args(args.config, ros_args))
    topo = params.validate()
    ids = sorted({int(x) for x in args.routers.split(",") if x != ""})
    bad = [r for r in ids if not 0 <= r < topo.n_routers]
    if bad or not ids:
        print(f"router id(s) {bad or args.routers!r} not in {topo.name} (0..{topo.n_routers - 1})", file=sys.stderr)
        return 2
    spec = params.obs_spec(topo)
    observer = Observer(topo, spec, params.scenario().capacity, spec.neighbours)
    init_ros(ros_args)
    node = RouterProcessNode(ids, params, topo, spec, observer)
    from rclpy.duration import Duration

    # the last reports reached the clock (it sent the stop), maybe not yet a slower recorder:
    # a reliable writer that goes away first takes them with it (seen: a test's bag short of
    # two routers' last reports)
    def on_exit() -> None:
        node.get_logger().info(node.exchange_summary())
        node.report_pub.wait_for_all_acked(Duration(seconds=2.0))

    spin([node], until=lambda: node.stopped, after_callback=node.group.drain, on_exit=on_exit)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
