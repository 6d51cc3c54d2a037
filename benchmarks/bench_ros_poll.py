"""What one turn of the spin loop costs the runtime's executor before any message: a poll
that finds nothing (``spin_once(timeout_sec=0)``, which ``common.spin`` makes after every
message to know the turn's messages are all taken), with the thread's default timer slack
and with the 1 µs that ``executor.short_timer_slack`` sets. Each in a fresh process: a node
with 30 subscriptions and a timer, as a router process has, polled many times; wall time and
the process's CPU time per poll.

    python benchmarks/bench_ros_poll.py [--polls 20000] [--repeats 3]

Writes benchmarks/results/ros_poll.json.
"""

from __future__ import annotations

import argparse
import datetime
import json
import statistics
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

POLLER = r"""
import json, sys, time
import rclpy
from std_msgs.msg import Empty
from dgn_routing.ros.executor import make_executor, short_timer_slack
polls, short = int(sys.argv[1]), sys.argv[2] == "short"
set_ok = short_timer_slack() if short else False
rclpy.init()
node = rclpy.create_node("bench_poller")
for i in range(30):
    node.create_subscription(Empty, f"/bench_poll/t{i}", lambda m: None, 10)
node.create_timer(0.25, lambda: None)
ex = make_executor()
ex.add_node(node)
for _ in range(200):
    ex.spin_once(timeout_sec=0.0)
t0, c0 = time.perf_counter(), time.process_time()
for _ in range(polls):
    ex.spin_once(timeout_sec=0.0)
wall, cpu = time.perf_counter() - t0, time.process_time() - c0
print(json.dumps({"wall_us": wall / polls * 1e6, "cpu_us": cpu / polls * 1e6, "slack_set": set_ok}))
"""


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--polls", type=int, default=20000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default="benchmarks/results/ros_poll.json")
    args = ap.parse_args()
    from bench_ros import git_commit, isolated_ros_workdir  # noqa: E402 - the benchmarks' ROS isolation

    isolated_ros_workdir("bench_ros_poll_", 190)
    runs: dict[str, list[dict]] = {"default_slack": [], "short_slack": []}
    for _ in range(args.repeats):  # interleaved, so drift in the machine's speed hits both alike
        for label, mode in (("default_slack", "default"), ("short_slack", "short")):
            out = subprocess.run([sys.executable, "-c", POLLER, str(args.polls), mode], capture_output=True,
                                 text=True, check=True, cwd=REPO).stdout
            runs[label].append(json.loads(out.strip().splitlines()[-1]))
    summary = {label: {"median_wall_us": round(statistics.median(r["wall_us"] for r in rs), 1),
                       "median_cpu_us": round(statistics.median(r["cpu_us"] for r in rs), 1)}
               for label, rs in runs.items()}
    extra = "".join(f" --{k} {v}" for k, v, d in (("polls", args.polls, 20000), ("repeats", args.repeats, 3))
                    if v != d)
    result = {"date": datetime.date.today().isoformat(), "commit": git_commit(REPO),
              "command": "python benchmarks/bench_ros_poll.py" + extra,
              "what": "one empty spin_once(timeout_sec=0) of the runtime's executor, per poll",
              "summary": summary, "runs": runs}
    print(json.dumps(result, indent=2))
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
