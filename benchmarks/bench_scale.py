"""The ROS runtime at scale (issue 6): Topology Zoo networks up to Cogentco (197 routers)
on this 2-core machine, routers grouped into a few processes.

For each network (largest connected part; 2 packets per router; DGN decisions from one
policy node; recorder on) and each mode, one run of ``--seconds``: packet-hops/s, ticks/s,
decision latency p50/p99 (a router's request to its actions, from the tick reports),
fallbacks, CPU and peak RSS per process. Modes: free-running with 1 ms timers (every
router ticks as fast as it can: the saturated case) and lockstep (the clock sends the next
tick as soon as every router reported: all requests of a tick arrive together and are
answered in one batch). Then, per mode, the largest network whose decision p99 stays
under 100 ms.

The DGN needs an observation spec for the networks' largest degree (Cogentco: 9), which
the shipped ``dgn:general`` (degree 6) does not have, so the benchmark first trains one
the way ``dgn:general`` was trained, on generated graphs, with ``--max-degree 9`` and
2000 steps (about 2 minutes; the command is in the results). It has to route well enough
that packets end: packet-hops/s counts the hops of packets that ended.

    python benchmarks/bench_scale.py [--seconds 30] [--processes 4]

Writes benchmarks/results/scale.json. Reads ../shared/topologies/topology-zoo/.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_ros import isolated_ros_workdir, one_run  # noqa: E402

ZOO = REPO.parent / "shared" / "topologies" / "topology-zoo"
# 20..197 routers
NETWORKS = ["dgn20", "Arpanet19728", "Geant2010", "BeyondTheNetwork", "Interoute", "GtsCe", "Cogentco"]
TARGET_P99_MS = 100.0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--processes", type=int, default=4, help="router processes per network")
    ap.add_argument("--networks", default=",".join(NETWORKS))
    ap.add_argument("--modes", default="free-running,lockstep")
    ap.add_argument("--out", default="benchmarks/results/scale.json")
    args = ap.parse_args()
    work = isolated_ros_workdir("bench_scale_", 100)
    from dgn_routing.core.topology import load_topology

    train_args = ["--algo", "dgn", "--topology", "mix:12-60", "--max-degree", "9", "--packets", "60", "--slot-head",
                  "true", "--steps", "2000", "--eval-every", "1000", "--threads", "2", "--seed", "0"]
    subprocess.run([sys.executable, "-m", "dgn_routing.cli", "train", *train_args, "--out", str(work / "general9")],
                   check=True, capture_output=True, env=dict(os.environ, PYTHONPATH=str(REPO)))
    policy = f"dgn:{work / 'general9' / 'best'}"
    runs = []
    for mode in args.modes.split(","):
        for name in args.networks.split(","):
            topology = name if name == "dgn20" else str(ZOO / f"{name}.graphml")
            n = load_topology(topology, largest_component=True).n_routers
            r = one_run(math.ceil(n / args.processes), args.seconds, work, topology=topology, packets=2 * n,
                        policy=policy, swap_to=None, mode=mode)
            r["topology"] = name
            print(json.dumps({k: v for k, v in r.items() if k != "per_process"}), flush=True)
            runs.append(r)
    largest = {}
    for mode in args.modes.split(","):
        under = [r for r in runs if r["mode"] == mode and r["decision_latency_ms"]["p99"] < TARGET_P99_MS]
        largest[mode] = max(under, key=lambda r: r["routers"])["topology"] if under else None
    result = {
        "command": f"python benchmarks/bench_scale.py --seconds {args.seconds:g} --processes {args.processes}"
                   + (f" --networks {args.networks}" if args.networks != ",".join(NETWORKS) else "")
                   + (f" --modes {args.modes}" if args.modes != "free-running,lockstep" else ""),
        "setup": f"Topology Zoo networks (largest connected part), 2 packets per router, free-running (1 ms timers) "
                 f"and lockstep, routers in {args.processes} processes, one policy node, recorder on; 2-core machine",
        "policy_trained_with": "dgn-routing train " + " ".join(train_args) + " --out RUN (then RUN/best)",
        "target_decision_p99_ms": TARGET_P99_MS,
        "largest_network_under_target": largest,
        "runs": runs,
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
