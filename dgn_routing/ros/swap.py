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
