"""Where a ROS tick's time goes (issue 5), measured piece by piece on this machine:

- the protocol's rules for all routers in one process, no ROS
  (``distributed.run_lockstep``): ms per tick;
- the rows a policy node sees per tick (every router's local table) and one forward pass
  over them: the full torch ``forward``, and the NumPy ``q_rows`` (the own packets only)
  the policy nodes run;
- the NumPy inference's actions against the torch forward's, over many ticks;
- a policy node's round trip for one tick's request (all 20 routers' tables), alone;
- the EventsExecutor quirk: bursts of answers published to another process; a burst is
  late when its messages arrive more than 20 ms apart (one left unread until the next
  burst came).

    python benchmarks/bench_ros_parts.py [--bursts 300]

Writes benchmarks/results/ros_parts.json.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

PUBLISHER = r"""
import random, sys, time
import rclpy
from dgn_routing_msgs.msg import InferenceResponse
from dgn_routing.ros.common import RELIABLE
rclpy.init()
node = rclpy.create_node("burst_pub")
pub = node.create_publisher(InferenceResponse, "/bench/burst", RELIABLE)  # (a history deeper than a burst)
end = time.time() + 20
while pub.get_subscription_count() < 1 and time.time() < end:
    time.sleep(0.05)
time.sleep(1)
size, bursts = int(sys.argv[1]), int(sys.argv[2])
random.seed(0)
for i in range(bursts):
    for j in range(size):
        pub.publish(InferenceResponse(request_id=i * 100 + j))
        time.sleep(random.random() * 0.001)
    time.sleep(0.03)
time.sleep(3)
"""


def protocol_and_forward(ticks: int = 100) -> dict:
    import numpy as np
    import torch

    from dgn_routing.core.sim import Scenario
    from dgn_routing.core.topology import load_topology
    from dgn_routing.learn.policy import load_policy
    from dgn_routing.protocol.distributed import run_lockstep

    torch.set_num_threads(1)
    topo = load_topology("dgn20")
    run_lockstep(topo, Scenario(packets=40), lambda r, t: None, 20, seed=1)  # (first-call costs: not a tick's)
    runs = []
    for _ in range(3):  # the best of three: the least disturbed by the rest of the machine
        t0 = time.perf_counter()
        run_lockstep(topo, Scenario(packets=40), lambda r, t: None, 2 * ticks, seed=1)
        runs.append((time.perf_counter() - t0) / (2 * ticks) * 1000)
    protocol_ms = min(runs)
    sizes: dict[int, list] = {}
    run_lockstep(topo, Scenario(packets=40), lambda r, t: sizes.setdefault(r, []).append(t) and None, ticks, seed=1)
    # one tick's tables, as a policy node joins them (tick 50: the network is loaded)
    tables = [v[50] for v in sizes.values() if len(v) > 50]
    starts = np.cumsum([t.features.shape[0] for t in tables]) - [t.features.shape[0] for t in tables]
    f = torch.from_numpy(np.concatenate([t.features for t in tables]))
    nb = torch.from_numpy(np.concatenate([t.neighbours + s for t, s in zip(tables, starts)]))
    m = torch.from_numpy(np.concatenate([t.neighbour_mask for t in tables]))
    a = torch.from_numpy(np.concatenate([t.action_mask for t in tables]))
    rows = torch.from_numpy(np.concatenate([np.arange(s, s + t.n_own) for t, s in zip(tables, starts)]))
    policy = load_policy("dgn20", topo)
    model, fast = policy.model, policy.numpy_net
    arrays = [x.numpy() for x in (f, nb, m, a, rows)]

    def timed(fn, n=300):
        with torch.no_grad():
            for _ in range(20):
                fn()
            t = time.perf_counter()
            for _ in range(n):
                fn()
        return (time.perf_counter() - t) / n * 1000

    return {
        "protocol_ms_per_tick_20_routers_40_packets": round(protocol_ms, 2),
        "rows_per_tick": int(f.shape[0]), "own_rows_per_tick": int(rows.shape[0]),
        "forward_ms": round(timed(lambda: model(f[None], nb[None], m[None], a[None])), 2),
        # what the policy nodes run: the same values in NumPy (dgn_routing.learn.inference)
        "numpy_q_rows_ms": round(timed(lambda: fast.q_rows(*arrays)), 2),
    }


def inference_agreement(ticks: int = 400) -> dict:
    """The NumPy inference the policy nodes run against the in-process torch forward: every
    router's decisions over ``ticks`` ticks of the protocol at 40 and at 60 packets, for both
    shipped policies; the actions that differ are counted."""
    import numpy as np
    import torch

    from dgn_routing.core.observation import ObsSpec, embed
    from dgn_routing.core.sim import Scenario
    from dgn_routing.core.topology import load_topology
    from dgn_routing.learn.policy import load_policy
    from dgn_routing.protocol.distributed import run_lockstep

    topo = load_topology("dgn20")
    spec = ObsSpec.for_topology(topo, neighbours=3)
    out = {}
    for name in ("dgn20", "general"):
        policy = load_policy(name, topo)
        count = {"decisions": 0, "different": 0}

        def decide(router, t):
            f, am = embed(t.features, t.action_mask, spec, policy.spec)
            with torch.no_grad():
                q, _ = policy.model(*(torch.from_numpy(x[None]) for x in (f, t.neighbours, t.neighbour_mask, am)))
            torch_actions = q[0, : t.n_own].argmax(-1).numpy()
            q = policy.numpy_net.q_rows(f, t.neighbours, t.neighbour_mask, am, np.arange(t.n_own))
            numpy_actions = q.argmax(-1)
            count["decisions"] += t.n_own
            count["different"] += int((torch_actions != numpy_actions).sum())
            return torch_actions

        for packets in (40, 60):
            run_lockstep(topo, Scenario(packets=packets), decide, ticks, seed=3)
        out[f"dgn:{name}"] = count
    return out


def policy_round_trip(count: int = 400) -> dict:
    """One tick's request (every router's table, as one process sends it) to a real policy
    node process and back, ``count`` times in a row; nothing else runs. The first 50 are
    left out (warm-up)."""
    import numpy as np
    import rclpy
    from dgn_routing_msgs.msg import InferenceRequest, InferenceResponse

    from dgn_routing.core.sim import Scenario
    from dgn_routing.core.topology import load_topology
    from dgn_routing.protocol.distributed import run_lockstep
    from dgn_routing.ros.common import ANSWERS, RELIABLE, TOPIC_REQUEST, response_topic
    from dgn_routing.ros.executor import make_executor
    from dgn_routing.ros.convert import request_msg

    tables: dict[int, list] = {}
    run_lockstep(load_topology("dgn20"), Scenario(packets=40), lambda r, t: tables.setdefault(r, []).append(t) and None,
                 60, seed=1)
    batch = [(r, v[50]) for r, v in sorted(tables.items()) if len(v) > 50]
    cfg = Path(tempfile.mkdtemp(prefix="bench_policy_rt_")) / "network.yaml"
    cfg.write_text('dgn_routing:\n  ros__parameters:\n    topology: dgn20\n    packets: 40\n    policy: "dgn:dgn20"\n')
    policy = subprocess.Popen([sys.executable, "-m", "dgn_routing.ros.policy_node", "--config", str(cfg)],
                              env=dict(os.environ, PYTHONPATH=str(REPO)), stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)
    rclpy.init()
    node = rclpy.create_node("bench_policy_client")
    pub = node.create_publisher(InferenceRequest, TOPIC_REQUEST, RELIABLE)
    got: list[float] = []
    node.create_subscription(InferenceResponse, response_topic(0), lambda m: got.append(time.perf_counter()), ANSWERS)
    ex = make_executor()
    ex.add_node(node)
    end = time.time() + 60
    while (pub.get_subscription_count() < 1 or node.count_publishers(response_topic(0)) < 1) and time.time() < end:
        ex.spin_once(timeout_sec=0.05)
    time.sleep(1.0)
    lat = []
    try:
        for i in range(count):
            msg = request_msg(batch, i + 1, 0, 1)
            n = len(got)
            t0 = time.perf_counter()
            pub.publish(msg)
            while len(got) == n and time.perf_counter() - t0 < 2.0:
                ex.spin_once(timeout_sec=0.1)
            lat.append((got[-1] - t0) * 1000 if len(got) > n else float("nan"))
    finally:
        policy.terminate()
        policy.wait()
        ex.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
    lat = np.array(lat[50:])
    return {"rows": int(sum(t.features.shape[0] for _, t in batch)), "own_rows": int(sum(t.n_own for _, t in batch)),
            "p50_ms": round(float(np.nanpercentile(lat, 50)), 2), "p99_ms": round(float(np.nanpercentile(lat, 99)), 2),
            "unanswered": int(np.isnan(lat).sum()), "count": int(lat.size)}


def executor_bursts(size: int, bursts: int) -> dict:
    import rclpy
    from dgn_routing_msgs.msg import InferenceResponse
    from rclpy.serialization import deserialize_message

    from dgn_routing.ros.common import RELIABLE
    from dgn_routing.ros.executor import make_executor

    pub = subprocess.Popen([sys.executable, "-c", PUBLISHER, str(size), str(bursts)],
                           env=dict(os.environ, PYTHONPATH=str(REPO)))
    rclpy.init()
    node = rclpy.create_node("burst_sub")
    got: dict[int, float] = {}

    def on_raw(raw: bytes) -> None:
        got[deserialize_message(raw, InferenceResponse).request_id] = time.perf_counter()
        t = time.perf_counter()
        while time.perf_counter() - t < 0.0005:  # busy, as a router's callback is
            pass

    # (with the answers' history of 8, a burst of 9 to a busy reader can lose its first message:
    # a loss, not a message left unread, which this counts)
    node.create_subscription(InferenceResponse, "/bench/burst", on_raw, RELIABLE, raw=True)
    ex = make_executor()
    ex.add_node(node)
    while pub.poll() is None:
        ex.spin_once(timeout_sec=0.05)
    ex.shutdown()
    node.destroy_node()
    rclpy.try_shutdown()
    late = []
    for i in range(bursts):
        ts = [got.get(i * 100 + j) for j in range(size)]
        if None in ts or max(ts) - min(ts) > 0.02:
            late.append(i)
    return {"burst_size": size, "bursts": bursts, "received": len(got), "sent": size * bursts,
            "late_bursts": len(late)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bursts", type=int, default=300)
    ap.add_argument("--out", default="benchmarks/results/ros_parts.json")
    args = ap.parse_args()
    import datetime

    from bench_ros import git_commit, isolated_ros_workdir  # noqa: E402 - the benchmarks' ROS isolation

    isolated_ros_workdir("bench_ros_parts_", 170)
    bursts = f" --bursts {args.bursts}" if args.bursts != 300 else ""
    result = {"date": datetime.date.today().isoformat(), "commit": git_commit(REPO),
              "command": "python benchmarks/bench_ros_parts.py" + bursts,
              **protocol_and_forward(), "numpy_vs_torch_actions": inference_agreement(),
              "policy_round_trip": policy_round_trip(),
              "executor": executor_bursts(9, args.bursts)}
    print(json.dumps(result, indent=2))
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
