"""The operator's tools: ``dgn-routing swap`` and ``dgn-routing fault``, signed with the
operator's key (:mod:`dgn_routing.protocol.authority`).

- ``swap --policy dgn:<name>``: asks a policy node (``/dgn/swap_policy``) for the running
  version and the network's name, signs the checkpoint's weights as the next version for
  that network, and sends them; the keeper policy node, the one that serves the service,
  checks the signature, validates, swaps and broadcasts them once on ``/dgn/weights``,
  where every other policy node checks the same signature and follows.
- ``fault link A B down|up``: a signed, once-only request to the clock, valid near its
  issue time.
"""

from __future__ import annotations

import os
import time

import rclpy
from dgn_routing_msgs.srv import SwapPolicy

from ..protocol.authority import Signer, request_payload
from .common import SERVICE_SWAP

__all__ = ["swap_policy", "request_link_fault", "fault_request"]


def fault_request(kind: str, link: int, network: str, signer: Signer, reason: str = ""):
    """A signed fault request for the clock, valid once, from now."""
    from dgn_routing_msgs.msg import FaultRequest

    from .convert import SCHEMA_VERSION

    nonce, issued = os.urandom(16), time.time_ns()
    return FaultRequest(schema_version=SCHEMA_VERSION, kind=kind, router=-1, link=link, reason=reason, network=network,
                        nonce=nonce, issued_ns=issued, signer=signer.key_id,
                        signature=signer.sign(request_payload(network, kind, link, -1, nonce, issued)))


def swap_policy(policy: str, key: str, timeout: float = 10.0) -> tuple[bool, str, int]:
    from ..core.files import CheckpointError
    from .policy_node import weights_message

    signer = Signer.from_file(key)  # a bad key file fails here, before ROS starts
    if not policy.startswith("dgn:"):
        raise CheckpointError(f"{policy!r}: the policy nodes serve dgn:<name or checkpoint>")
    started = not rclpy.ok()
    if started:
        rclpy.init()
    node = rclpy.create_node("dgn_swap_client", start_parameter_services=False)
    try:
        client = node.create_client(SwapPolicy, SERVICE_SWAP)
        if not client.wait_for_service(timeout_sec=timeout):
            return False, (f"no policy node offers {SERVICE_SWAP}: the network's keeper serves it (the launcher's "
                           "policy_0, or the co-located policy of router 0's process; by hand: policy_node --keeper). "
                           "Is it running, with a dgn: policy?"), 0

        def call(request):
            future = client.call_async(request)
            end = time.time() + timeout
            while not future.done() and time.time() < end:
                rclpy.spin_once(node, timeout_sec=0.05)
            return future.result() if future.done() else None

        for _ in range(3):  # a trainer's generation can take the next version first: ask again
            running = call(SwapPolicy.Request())  # what to sign: the next version, for this network
            if running is None:
                return False, f"{SERVICE_SWAP} did not answer within {timeout:.0f} s", 0
            msg = weights_message(policy[4:], int(running.version) + 1, running.network, signer)
            res = call(SwapPolicy.Request(weights=msg))
            if res is None:
                return False, f"{SERVICE_SWAP} did not answer within {timeout:.0f} s", 0
            if res.ok or "is not newer than" not in res.message:
                break
        return bool(res.ok), res.message, int(res.version)
    finally:
        node.destroy_node()
        if started:
            rclpy.try_shutdown()


def _down_links(node, until: float) -> set[int] | None:
    """The cut links the clock's next tick announces (None: no tick came in time)."""
    from dgn_routing_msgs.msg import Tick

    from .common import RELIABLE, TOPIC_TICK

    got: list = []
    node.create_subscription(Tick, TOPIC_TICK, lambda m: got.append(m), RELIABLE)
    while not any(not m.stop for m in got) and time.time() < until:
        rclpy.spin_once(node, timeout_sec=0.05)
    ticks = [m for m in got if not m.stop and m.down_links is not None]
    return {int(x) for x in ticks[-1].down_links} if ticks else None


def request_link_fault(a: int, b: int, state: str, key: str, topology: str = "dgn20",
                       timeout: float = 10.0) -> tuple[bool, str]:
    """Ask the clock to cut (``down``) or restore (``up``) the link between routers a and b,
    and wait for its verdict on ``/dgn/faults``: the tick the change applies from, or the
    reason it refused (a key it does not trust, a request outside the time window)."""
    from dgn_routing_msgs.msg import FaultEvent, FaultRequest

    from ..core.topology import load_topology
    from .common import CLOCK_NODE, RELIABLE, TOPIC_FAULT_REQUEST, TOPIC_FAULTS

    signer = Signer.from_file(key)
    topo = load_topology(topology, largest_component=True)
    try:
        links = [topo.link_between(a, b)]
    except ValueError as exc:
        return False, str(exc)
    if state not in ("down", "up"):
        return False, f"state {state!r}: down or up"
    started = not rclpy.ok()
    if started:
        rclpy.init()
    node = rclpy.create_node("dgn_fault_client", start_parameter_services=False)
    try:
        pub = node.create_publisher(FaultRequest, TOPIC_FAULT_REQUEST, RELIABLE)
        kind, link = f"link_{state}", links[0]
        verdicts: list = []  # the clock's events about this link and kind, accepted or refused

        def on_fault(event) -> None:
            if int(event.link) == link and (event.kind == kind or (
                    event.kind == "unauthorized" and f": {kind}: " in event.reason)):
                verdicts.append(event)

        node.create_subscription(FaultEvent, TOPIC_FAULTS, on_fault, RELIABLE)
        end = time.time() + timeout

        def clock_heard() -> bool:  # the clock reads our requests and we read its events
            return pub.get_subscription_count() >= 1 and any(
                info.node_name == CLOCK_NODE for info in node.get_publishers_info_by_topic(TOPIC_FAULTS))

        while not clock_heard() and time.time() < end:
            rclpy.spin_once(node, timeout_sec=0.05)
        if not clock_heard():
            return False, "no clock node is listening (is a network running?)"
        down = _down_links(node, end)  # the network's faults now, from its next tick
        if down is not None and (link in down) == (state == "down"):
            return False, f"link {link} ({a}-{b}) is already {state}: nothing changed"
        verdicts.clear()  # (an earlier request's, seen while waiting for the tick)
        pub.publish(fault_request(kind, link, topo.name, signer, f"dgn-routing fault link {a} {b} {state}"))
        end = max(end, time.time() + 2.0)
        while not verdicts and time.time() < end:
            rclpy.spin_once(node, timeout_sec=0.05)
        if not verdicts:
            return False, (f"link {link} ({a}-{b}) {state}: the clock did not confirm it within {timeout:.0f} s "
                           "(it may still apply; see /dgn/faults)")
        if verdicts[0].kind == "unauthorized":
            return False, f"link {link} ({a}-{b}) {state} refused: {verdicts[0].reason}"
        return True, f"link {link} ({a}-{b}) {state} from tick {verdicts[0].tick}"
    finally:
        node.destroy_node()
        if started:
            rclpy.try_shutdown()
