"""CPU per exchange message event between two processes (the runtime issue's target: at
most 60 us), measured apart from everything else a router process does.

One process publishes real ``RouterExchange`` messages from a lockstep run of dgn20 with 40
packets (``exchange_msg``, as a router node builds them), at a steady rate; another takes
them as a router node does (the runtime's executor, a subscription, ``exchange_parts``'
decoding and checks, every part built). Two streams: router 5's three rounds a tick, as a
process of one router sends them, and the rounds of routers 5-9 as one process of the five
sends them, a message a round with the parts of those of its routers that have a neighbour
elsewhere. Each side's CPU time
(user + system, all its threads: DDS's included) over the messages, less the same process's
CPU over an idle stretch of the same length, divided by the messages, is its cost per event.
For each, a second stream to a subscription that only takes the bytes gives the floor under it.

    python benchmarks/bench_ros_message.py [--messages 6000] [--rate 1000]

Writes benchmarks/results/ros_message.json.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

SENDER = r"""
import json, os, sys, time
import rclpy
from rclpy.serialization import deserialize_message
from dgn_routing_msgs.msg import RouterExchange
from dgn_routing.ros.common import RELIABLE, exchange_topic
raw = [bytes.fromhex(x) for x in json.loads(sys.stdin.read())]
msgs = [deserialize_message(b, RouterExchange) for b in raw]
messages, rate = int(sys.argv[1]), float(sys.argv[2])
rclpy.init()
node = rclpy.create_node("bench_sender")
pub = node.create_publisher(RouterExchange, exchange_topic(int(sys.argv[3])), RELIABLE)
end = time.time() + 20
while pub.get_subscription_count() < 1 and time.time() < end:
    time.sleep(0.05)
time.sleep(1.0)

def stretch(send):
    c0, t0 = time.process_time(), time.perf_counter()
    for i in range(messages):
        if send:
            pub.publish(msgs[i % len(msgs)])
        while time.perf_counter() < t0 + (i + 1) / rate:
            time.sleep(0.0002)
    return time.process_time() - c0, time.perf_counter() - t0

idle = stretch(False)
busy = stretch(True)
time.sleep(2.0)
print(json.dumps({"idle_cpu_s": idle[0], "idle_wall_s": idle[1], "busy_cpu_s": busy[0], "busy_wall_s": busy[1]}))
"""


def real_messages(routers: tuple[int, ...], ticks: int = 60) -> list[bytes]:
    """The rounds of a process of ``routers`` in each tick of a lockstep run, one message a
    round with the parts of those that have a neighbour elsewhere, serialized as a node
    sends them."""
    from rclpy.serialization import serialize_message

    from dgn_routing.core.sim import Scenario
    from dgn_routing.core.topology import load_topology
    from dgn_routing.learn.registry import make_policy
    from dgn_routing.protocol.distributed import RouterCore, run_lockstep
    from dgn_routing.protocol.payloads import Phase
    from dgn_routing.ros.convert import exchange_msg

    topo = load_topology("dgn20")
    policy = make_policy("dgn:dgn20", topo)
    border = [r for r in routers if any(int(n) not in routers for n in topo.nbr_of[r] if n >= 0)]
    parts: dict = {}  # (tick, phase) -> the parts of that round
    rounds = {"obs_payload": Phase.OBS, "relay_payload": Phase.RELAY, "claims_payload": Phase.CLAIMS}
    originals = {method: getattr(RouterCore, method) for method in rounds}
    for method, phase in rounds.items():
        def wrapped(self, *args, original=originals[method], phase=phase):
            payload = original(self, *args)
            if self.router in border:
                parts.setdefault((self.t, phase), []).append((phase, self.t, self.router, payload))
            return payload
        setattr(RouterCore, method, wrapped)
    try:
        run_lockstep(topo, Scenario(packets=40, neighbours=policy.spec.neighbours),
                     lambda r, table: policy.act(table.observation(r, topo), None)[0, : table.n_own], ticks, seed=1,
                     spec=policy.spec)
    finally:  # the rules as they were, for anything after
        for method, original in originals.items():
            setattr(RouterCore, method, original)
    return [serialize_message(exchange_msg(routers[0], round_parts)) for _, round_parts in sorted(parts.items())]


def measure(messages: int, rate: float, routers: tuple[int, ...], decode: bool = True) -> dict:
    """One stream; ``decode`` False: the receiver's subscription only takes the bytes (the
    floor under any decoding)."""
    import rclpy
    from dgn_routing_msgs.msg import RouterExchange

    from dgn_routing.core.observation import ObsSpec
    from dgn_routing.core.topology import load_topology
    from dgn_routing.learn.registry import make_policy
    from dgn_routing.ros.common import RELIABLE, BadMessageLog, exchange_topic, subscribe
    from dgn_routing.ros.convert import exchange_parts
    from dgn_routing.ros.executor import make_executor

    raw = real_messages(routers)
    topo = load_topology("dgn20")
    spec = ObsSpec.for_topology(topo, neighbours=make_policy("dgn:dgn20", topo).spec.neighbours)
    if not rclpy.ok():
        rclpy.init()
    node = rclpy.create_node("bench_receiver")
    state = {"got": 0, "first": None, "cpu_first": 0.0, "last": 0.0, "cpu_last": 0.0}

    def on_exchange(msg: RouterExchange) -> None:
        exchange_parts(msg, topo.n_routers, topo.n_links, 40, spec.n_features, spec.neighbours)  # as a router does
        note()

    def note() -> None:
        state["got"] += 1
        now, cpu = time.perf_counter(), time.process_time()
        if state["first"] is None:
            state["first"], state["cpu_first"] = now, cpu
        state["last"], state["cpu_last"] = now, cpu

    if decode:
        subscribe(node, RouterExchange, exchange_topic(routers[0]), on_exchange, RELIABLE,
                  BadMessageLog(node.get_logger()), versioned=False)
    else:
        node.create_subscription(RouterExchange, exchange_topic(routers[0]), lambda raw: note(), RELIABLE, raw=True)
    ex = make_executor()
    ex.add_node(node)
    c0, t0 = time.process_time(), time.perf_counter()
    while time.perf_counter() - t0 < 3.0:  # the receiver's idle rate, before the sender starts
        ex.spin_once(timeout_sec=0.05)
    idle_rate = (time.process_time() - c0) / (time.perf_counter() - t0)
    sender = subprocess.Popen([sys.executable, "-c", SENDER, str(messages), str(rate), str(routers[0])],
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                              env=dict(os.environ, PYTHONPATH=str(REPO)))
    sender.stdin.write(json.dumps([b.hex() for b in raw]))
    sender.stdin.close()
    while sender.poll() is None:
        ex.spin_once(timeout_sec=0.05)
    sent = json.loads(sender.stdout.read())
    ex.shutdown()
    node.destroy_node()
    busy_wall = state["last"] - state["first"]
    busy_cpu = state["cpu_last"] - state["cpu_first"]
    per_pub = (sent["busy_cpu_s"] - sent["idle_cpu_s"] * sent["busy_wall_s"] / sent["idle_wall_s"]) / messages
    per_take = (busy_cpu - idle_rate * busy_wall) / max(state["got"] - 1, 1)
    return {"routers": list(routers), "messages": messages, "rate_per_s": rate, "received": state["got"],
            "distinct_messages": len(raw), "mean_bytes": round(sum(map(len, raw)) / len(raw)),
            "sender_cpu_us_per_publish": round(per_pub * 1e6, 1),
            "receiver_cpu_us_per_take" + ("_and_decode" if decode else "_only"): round(per_take * 1e6, 1),
            "sender_idle_cores": round(sent["idle_cpu_s"] / sent["idle_wall_s"], 4),
            "receiver_idle_cores": round(idle_rate, 4)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--messages", type=int, default=6000)
    ap.add_argument("--rate", type=float, default=1000.0)
    ap.add_argument("--out", default="benchmarks/results/ros_message.json")
    args = ap.parse_args()
    from bench_ros import git_commit, isolated_ros_workdir  # noqa: E402 - the benchmarks' ROS isolation

    isolated_ros_workdir("bench_ros_message_", 180)
    extra = "".join(f" --{k} {v:g}" for k, v, d in (("messages", args.messages, 6000), ("rate", args.rate, 1000.0))
                    if v != d)
    result = {"date": datetime.date.today().isoformat(), "commit": git_commit(REPO),
              "command": "python benchmarks/bench_ros_message.py" + extra,
              "one_router_as_a_router_takes": measure(args.messages, args.rate, (5,)),
              "one_router_bytes_only": measure(args.messages, args.rate, (5,), decode=False),
              "five_routers_as_a_router_takes": measure(args.messages, args.rate, (5, 6, 7, 8, 9)),
              "five_routers_bytes_only": measure(args.messages, args.rate, (5, 6, 7, 8, 9), decode=False)}
    print(json.dumps(result, indent=2))
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
