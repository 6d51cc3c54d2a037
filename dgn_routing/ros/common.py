"""What every node shares: topic names, QoS profiles, the spin loop, bad-message counting."""

from __future__ import annotations

import faulthandler
import os
import signal
import sys
import time
from collections import defaultdict
from pathlib import Path

import rclpy
from rclpy.duration import Duration
from rclpy.executors import ExternalShutdownException
from rclpy.qos import DurabilityPolicy, HistoryPolicy, LivelinessPolicy, QoSProfile, ReliabilityPolicy

from .executor import make_executor, short_timer_slack

__all__ = ["TOPIC_TICK", "TOPIC_REPORTS", "TOPIC_REQUEST", "response_topic", "TOPIC_WEIGHTS", "TOPIC_FAULTS",
           "TOPIC_TRANSITIONS", "TOPIC_FAULT_REQUEST", "SERVICE_SWAP", "TOPIC_MARKERS", "exchange_topic", "RELIABLE",
           "LATCHED", "WEIGHTS_READER", "spin", "BadMessageLog", "init_ros", "ANSWERS", "ANSWERS_READER", "ALIVE",
           "alive_topic", "LIVELINESS_LEASE_S", "LAPSE_GRACE_S", "SILENCE_S", "note_message", "GREETING", "greeting_id",
           "StartWait", "CLOCK_NODE"]

TOPIC_TICK = "/dgn/tick"
TOPIC_REPORTS = "/dgn/reports"
TOPIC_REQUEST = "/dgn/inference/request"
TOPIC_WEIGHTS = "/dgn/weights"
TOPIC_FAULTS = "/dgn/faults"
TOPIC_FAULT_REQUEST = "/dgn/fault_request"
TOPIC_TRANSITIONS = "/dgn/transitions"
SERVICE_SWAP = "/dgn/swap_policy"
CLOCK_NODE = "dgn_clock"  # the one clock of a network (its parameters, its fault verdicts)
TOPIC_MARKERS = "/dgn/markers"  # visualization_msgs/MarkerArray for RViz and Foxglove (viz_node)


def declare_read_only(node, params) -> None:
    """Declare every network parameter on ``node``, read-only, so the standard parameter
    services show them (``ros2 param dump /dgn_clock``) and a set request is refused: the
    file stays the one place they are set. A list that is empty is declared as ``[""]``
    (a parameter's type is taken from its value, and an empty list has none)."""
    from dataclasses import asdict

    from rcl_interfaces.msg import ParameterDescriptor

    for name, value in asdict(params).items():
        if isinstance(value, (list, tuple)):
            value = [str(v) for v in value] or [""]
        node.declare_parameter(name, value, ParameterDescriptor(read_only=True))


class StartWait:
    """Says, every ``every_s`` while a node's start waits, what it waits for: so a network
    that never starts tells which connection is missing. ``note(None)``: nothing waits."""

    def __init__(self, logger, what: str, every_s: float = 10.0) -> None:
        self.logger, self.what, self.every_s = logger, what, every_s
        self.since: float | None = None
        self.logged = 0.0

    def note(self, waiting: str | None) -> None:
        now = time.monotonic()
        if waiting is None:
            self.since = None
        elif self.since is None:
            self.since = self.logged = now
        elif now - self.logged >= self.every_s:
            self.logged = now
            self.logger.warning(f"{self.what} after {now - self.since:.0f} s: waiting for {waiting}")


def exchange_topic(process: int) -> str:
    """The exchanges of the router process whose lowest router is ``process``."""
    return f"/dgn/process_{process}/exchange"


GREETING = 1 << 63  # request_id bit of a policy node's greeting (policy_node.PolicyServer._greet)


def greeting_id(node_name: str) -> int:
    """The request id a policy node greets with: one per node name, never a request's."""
    import zlib

    return GREETING | zlib.crc32(node_name.encode())


def response_topic(router: int) -> str:
    """A router's policy answers: its own topic, so a router decodes only its own (one
    shared topic made every router decode every router's answers: n^2 a tick)."""
    return f"/dgn/router_{router}/actions"


# Lockstep messages must not be lost or dropped by a shallow history: reliable, deep.
RELIABLE = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)
# Policy answers: a router knows the policy node's writer exists, not that the writer has
# matched the router's reader yet; a transient-local history lets a response published in
# that moment still arrive (stale ones carry other request ids and are ignored). A process's
# answers come on its lowest router's topic, one request in flight: a short history is enough.
ANSWERS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=8, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
# ... and a reader of them keeps a deep history: anyone may publish on the topic, and a burst
# of bad answers must not push a good one out of a short queue before the router takes it
ANSWERS_READER = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000, reliability=ReliabilityPolicy.RELIABLE,
                            durability=DurabilityPolicy.TRANSIENT_LOCAL)
# The latest weights for late joiners.
LATCHED = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
# A weights reader keeps a burst: with one slot, a broadcast that came while the node was
# busy was overwritten by the next, even when the next was older (a replay, a late keeper).
WEIGHTS_READER = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=16, reliability=ReliabilityPolicy.RELIABLE,
                            durability=DurabilityPolicy.TRANSIENT_LOCAL)


# A router's "I am alive" topic: no messages, DDS asserts liveliness for the process (at 2/3
# of the lease); a subscriber learns that the process is gone, SIGKILL included. 2 s: at 1 s a
# starved 2-core machine missed leases of live routers (taken for dead, in both modes). A lapse
# under load is regained at the next assertion, a killed process's never is. The launcher tells
# the clock at once when a process it started exits (clock_node); the lease covers the rest.
LIVELINESS_LEASE_S = 2.0
# in lockstep a lapse counts once it has lasted this long: silence there cannot tell a starved
# router from a dead one (all wait while a tick waits); free-running, a live router reports every tick
LAPSE_GRACE_S = {"lockstep": 0.6, "free-running": 0.0}
SILENCE_S = 1.0  # ... and gone only when nothing came from it for this long either (clock_node._on_liveliness)
ALIVE = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                   liveliness=LivelinessPolicy.AUTOMATIC,
                   liveliness_lease_duration=Duration(seconds=LIVELINESS_LEASE_S))


def alive_topic(router: int) -> str:
    return f"/dgn/router_{router}/alive"


_TERMINATED: list[bool] = []  # set by SIGTERM; the spin loop ends at its next turn


FASTDDS_PROFILES = Path(__file__).with_name("fastdds_profiles.xml")


def init_ros(argv: list[str] | None = None) -> None:
    # Fast DDS reads its XML profiles when the first participant is made (a user's own
    # file, if set, is theirs to keep)
    os.environ.setdefault("FASTRTPS_DEFAULT_PROFILES_FILE", str(FASTDDS_PROFILES))
    rclpy.init(args=argv)
    # SIGTERM from the launcher: the spin loop ends at its next turn and the node closes
    # cleanly (shutting rclpy down inside the handler, mid-callback, once left a recorder
    # hanging until the launcher's SIGKILL, its bag never finished)
    signal.signal(signal.SIGTERM, lambda *_: _TERMINATED.append(True))


_MESSAGES = [0]  # messages handed to a callback in this process (see spin)
TEARDOWN_S = 10.0  # the longest a process's ROS teardown may take once its work has ended
TURN_MESSAGES = 256  # a turn takes at most this many messages before the work runs (a flood must not starve it)


def note_message() -> None:
    """A subscription callback has a message: counted, so :func:`spin` knows a poll ran one."""
    _MESSAGES[0] += 1


def spin(nodes, until=lambda: False, timeout: float = 0.05, after_callback=None, activity=None, on_exit=None) -> None:
    """Drive the nodes until ``until()`` or shutdown (Ctrl-C, SIGTERM), in turns: wait for
    the first event; if it was a message, take every other message that is ready too (the
    executor runs one ready subscription a ``spin_once``: poll without waiting until a poll
    runs none; a turn of a timer or of no event polls no more), then ``after_callback()``
    (the routers' in-process deliveries, the policy's batched forward pass). So the work
    of a turn sees everything that had come by then, and batches of it need no reads of
    their own. ``after_callback`` returns None, or the longest the next turn may wait for
    an event, in seconds (0: it has work left; a free-running router's next tick due).
    ``activity()`` (a count of messages handled, for the recorder): after
    SIGTERM, go on while it still grows (up to 3 s), so what was already sent is not lost
    at the stop. ``on_exit()`` runs last, before the nodes go, while the context is still up."""
    short_timer_slack()
    ex = make_executor()
    for n in nodes:
        ex.add_node(n)
    try:
        wait = timeout
        while rclpy.ok() and not _TERMINATED and not until():
            before = _MESSAGES[0]
            ex.spin_once(timeout_sec=wait)
            if _MESSAGES[0] != before:  # a message came: so may others, on other topics
                for _ in range(TURN_MESSAGES):
                    before = _MESSAGES[0]
                    ex.spin_once(timeout_sec=0.0)
                    if _MESSAGES[0] == before:
                        break
            if after_callback is not None:
                bound = after_callback()
                wait = timeout if bound is None else min(timeout, bound)
        if _TERMINATED and activity is not None:
            last, quiet_since, end = activity(), time.time(), time.time() + 3.0
            while rclpy.ok() and time.time() < end and time.time() - quiet_since < 0.3:
                ex.spin_once(timeout_sec=0.05)
                if activity() != last:
                    last, quiet_since = activity(), time.time()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception:
        # a context shut down under a wait (Ctrl-C) fails it with rcl's own error; anything
        # raised while the context is still up is a bug, and ends the process
        if rclpy.ok():
            raise
    finally:
        if on_exit is not None and rclpy.ok():
            try:
                on_exit()
            except Exception:  # noqa: BLE001 - the context may have gone meanwhile (Ctrl-C)
                pass
        # the EventsExecutor's teardown has been seen to spin for good (a router process that
        # got SIGTERM before it was ready: 45 min at 68% CPU in EventHandler.__exit__, called
        # from shutdown): past TEARDOWN_S the stacks go to stderr and the process ends (exit 1)
        faulthandler.dump_traceback_later(TEARDOWN_S, exit=True)
        for n in nodes:
            try:
                ex.remove_node(n)
                n.destroy_node()
            except Exception:  # noqa: BLE001 - the context may already be gone
                pass
        try:
            ex.shutdown()
        except Exception:  # noqa: BLE001 - shutting down after SIGTERM: the context may be gone
            pass
        rclpy.try_shutdown()
        faulthandler.cancel_dump_traceback_later()


class BadMessageLog:
    """Counts dropped messages by reason and logs the first one per sender."""

    def __init__(self, logger) -> None:
        self.logger = logger
        self.counts: dict[str, int] = defaultdict(int)
        self._seen: set = set()

    def drop(self, sender, topic: str, reason: str) -> None:
        self.counts[topic] += 1
        if (sender, topic) not in self._seen:
            self._seen.add((sender, topic))
            self.logger.warning(f"dropped a bad message on {topic} from {sender}: {reason} "
                                "(further ones from this sender are counted, not logged)")

    @property
    def total(self) -> int:
        return sum(self.counts.values())


def now_ms() -> float:
    return time.perf_counter() * 1000.0


def log_dir_ok() -> None:
    if not os.environ.get("ROS_LOG_DIR") and not os.environ.get("HOME"):
        sys.stderr.write("set ROS_LOG_DIR (or HOME): rclpy needs a writable log folder\n")


def subscribe(node, msg_type, topic: str, callback, qos, bad: BadMessageLog, sender=None, versioned: bool = True,
              reader: str | None = None):
    """A subscription that never lets a bad message take the node down: it takes the raw
    bytes, decodes them itself (a payload that does not decode is counted and dropped),
    drops a message of another schema version (unless ``versioned`` is False: the callback
    checks, to answer it), and runs ``callback``, where a
    :class:`~dgn_routing.protocol.payloads.ProtocolViolation` (``BadMessage`` is one) is
    counted against the message and dropped. Any other exception is a bug: it ends the
    process, and ``respawn`` restarts it. The sender named in the log is ``sender`` (a
    name, or a function of the message), else the message's ``sender`` or ``router``."""
    from rclpy.serialization import deserialize_message

    from ..protocol.payloads import ProtocolViolation
    from .convert import check_version

    what = f"{msg_type.__name__} on {topic}"
    label = topic if reader is None else f"{topic} ({reader})"

    def on_raw(raw: bytes) -> None:
        note_message()
        try:
            msg = deserialize_message(raw, msg_type)
        except Exception as exc:  # noqa: BLE001 - rmw raises several types for garbage
            bad.drop("(undecodable)", label, f"{len(raw)} bytes that do not decode as {msg_type.__name__} "
                                             f"({type(exc).__name__})")
            return
        try:
            if versioned:
                check_version(msg, what)
            callback(msg)
        except ProtocolViolation as exc:
            if callable(sender):
                who = sender(msg)
            else:
                who = sender or getattr(msg, "sender", getattr(msg, "router", "?"))
            bad.drop(who, label, str(exc))

    return node.create_subscription(msg_type, topic, on_raw, qos, raw=True)
