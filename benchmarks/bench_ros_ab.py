"""One setting of the ROS runtime, its two values side by side on the same network, runs
interleaved so drift hits both:

- ``transports``: Fast DDS's shared memory and UDP (``DEFAULT``, what Fast DDS picks
  alone) against UDP on loopback only (``UDPv4``, what the launcher sets);
- ``assignment``: routers grouped into processes by id (``consecutive``) against the
  Kernighan-Lin groups (``partition``, the default), with the links each cuts;
- ``executor``: ``EventsExecutor`` against the level-triggered ``SingleThreadedExecutor``
  in every process (``ros/executor.py``).

Each run is :func:`bench_ros.one_run` (dgn20, free-running at 1 ms timers, one policy
node, recorder on, a weights swap half way).

    python benchmarks/bench_ros_ab.py --setting transports|assignment|executor [--seconds 15] [--groups 5,10]
        [--repeats 2]

A group with a trailing c runs a policy node in each router process (``policy_colocated``;
transports and executor only).

Writes benchmarks/results/ros_<setting>.json (dated, with the command and the commit).
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))

from bench_ros import isolated_ros_workdir, one_run  # noqa: E402

from dgn_routing.ros.executor import EXECUTOR_VARIABLE  # noqa: E402

VALUES = {"transports": ("DEFAULT", "UDPv4"), "assignment": ("consecutive", "partition"),
          "executor": ("events", "single-threaded")}


def cut_links(group: int, assignment: str) -> int:
    from dgn_routing.core.topology import load_topology

    t = load_topology("dgn20")
    return t.links_between(t.router_groups(range(t.n_routers), group, assignment))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--setting", required=True, choices=sorted(VALUES))
    ap.add_argument("--seconds", type=float, default=15.0)
    ap.add_argument("--groups", default="5,10", help="routers per process, one setting each")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--out", help="default: benchmarks/results/ros_<setting>.json")
    args = ap.parse_args()
    out = Path(args.out or REPO / "benchmarks" / "results" / f"ros_{args.setting}.json")
    work = isolated_ros_workdir("bench_ros_ab_", 100)
    runs, version = [], 100
    for _ in range(args.repeats):
        for group in args.groups.split(","):
            for value in VALUES[args.setting]:
                version += 1
                if args.setting in ("transports", "executor"):  # what every process it starts inherits
                    variable = "FASTDDS_BUILTIN_TRANSPORTS" if args.setting == "transports" else EXECUTOR_VARIABLE
                    os.environ[variable] = value
                    r = one_run(int(group.rstrip("c")), args.seconds, work, version=version,
                                colocated=group.endswith("c"))
                else:
                    r = one_run(int(group), args.seconds, work, version=version, assignment=value)
                    r["cut_links"] = cut_links(int(group), value)
                r[args.setting] = value
                r.pop("per_process")
                print(json.dumps(r), flush=True)
                runs.append(r)
    summary = {}
    for group in args.groups.split(","):
        for value in VALUES[args.setting]:
            same = [r for r in runs if f"{r['routers_per_process']}{'c' if r['policy_colocated'] else ''}" == group
                    and r[args.setting] == value]
            summary[f"{group} per process, {value}"] = {
                "runs": len(same),
                "ticks_per_s_median": round(float(np.median([r["ticks_per_s"] for r in same])), 2),
                "packet_hops_per_s_median": round(float(np.median([r["packet_hops_per_s"] for r in same])), 1),
                "decision_p99_ms_median": round(float(np.median([r["decision_latency_ms"]["p99"] for r in same])), 2),
                "fallback_reports": int(sum(r["fallback_reports"] for r in same)),
                **({"cut_links": same[0]["cut_links"]} if args.setting == "assignment" else {})}
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True,
                            text=True).stdout.strip()
    result = {"date": datetime.datetime.now().strftime("%Y-%m-%d %H:%M"), "commit": commit,
              "command": f"python benchmarks/bench_ros_ab.py --setting {args.setting} --seconds {args.seconds:g} "
                         f"--groups {args.groups} --repeats {args.repeats}",
              "setup": "dgn20, 20 routers, 40 packets, free-running (1 ms timers), policy dgn:dgn20 on one policy "
                       "node, recorder on; 2-core machine; the two values interleaved",
              "summary": summary, "runs": runs}
    out.write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
