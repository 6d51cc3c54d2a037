"""``dgn-routing swap --policy dgn:<name>``: swap the running network's policy live.

Calls the policy node's ``/dgn/swap_policy`` service; the node that answers validates
the checkpoint, swaps, and re-broadcasts the weights on ``/dgn/weights`` so every other
policy node follows.
"""

from __future__ import annotations

import time

import rclpy
from dgn_routing_msgs.srv import SwapPolicy

from .common import SERVICE_SWAP

__all__ = ["swap_policy"]


def swap_policy(policy: str, timeout: float = 10.0) -> tuple[bool, str, int]:
    started = not rclpy.ok()
    if started:
        rclpy.init()
    node = rclpy.create_node("dgn_swap_client", start_parameter_services=False)
    try:
        client = node.create_client(SwapPolicy, SERVICE_SWAP)
        if not client.wait_for_service(timeout_sec=timeout):
            return False, f"no policy node offers {SERVICE_SWAP} (is the network running with a dgn: policy?)", 0
        future = client.call_async(SwapPolicy.Request(policy=policy))
        end = time.time() + timeout
        while not future.done() and time.time() < end:
            rclpy.spin_once(node, timeout_sec=0.05)
        if not future.done():
            return False, f"{SERVICE_SWAP} did not answer within {timeout:.0f} s", 0
        res = future.result()
        return bool(res.ok), res.message, int(res.version)
    finally:
        node.destroy_node()
        if started:
            rclpy.try_shutdown()


def request_link_fault(a: int, b: int, state: str, topology: str = "dgn20", timeout: float = 10.0) -> tuple[bool, str]:
    """Ask the clock to cut (``down``) or restore (``up``) the link between routers a and b."""
    from dgn_routing_msgs.msg import FaultEvent

    from ..topology import load_topology
    from .common import RELIABLE, TOPIC_FAULT_REQUEST
    from .convert import SCHEMA_VERSION

    topo = load_topology(topology, largest_component=True)
    links = [k for k, (x, y) in enumerate(topo.edges) if {int(x), int(y)} == {a, b}]
    if not links:
        return False, f"routers {a} and {b} share no link in {topo.name}"
    if state not in ("down", "up"):
        return False, f"state {state!r}: down or up"
    started = not rclpy.ok()
    if started:
        rclpy.init()
    node = rclpy.create_node("dgn_fault_client", start_parameter_services=False)
    try:
        pub = node.create_publisher(FaultEvent, TOPIC_FAULT_REQUEST, RELIABLE)
        end = time.time() + timeout
        while pub.get_subscription_count() < 1 and time.time() < end:
            time.sleep(0.05)
        if pub.get_subscription_count() < 1:
            return False, "no clock node is listening (is a lockstep network running?)"
        pub.publish(FaultEvent(schema_version=SCHEMA_VERSION, kind=f"link_{state}", router=-1, link=links[0],
                               reason=f"dgn-routing fault link {a} {b} {state}"))
        time.sleep(0.5)  # let reliable delivery finish before the node goes
        return True, f"link {links[0]} ({a}-{b}) {state} from the next tick"
    finally:
        node.destroy_node()
        if started:
            rclpy.try_shutdown()
