"""Fast DDS's transports between the launcher's processes: shared memory and UDP
(``DEFAULT``, what Fast DDS picks alone) against UDP on loopback only (``UDPv4``, what the
launcher sets), on the same network side by side, runs interleaved so drift hits both.

Each run is :func:`bench_ros.one_run` (dgn20, free-running at 1 ms timers, one policy
node, recorder on, a weights swap half way) with ``FASTDDS_BUILTIN_TRANSPORTS`` set.

    python benchmarks/bench_transports.py [--seconds 15] [--groups 5,10] [--repeats 2]

Writes benchmarks/results/ros_transports.json (dated, with the command and the commit).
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

TRANSPORTS = ("DEFAULT", "UDPv4")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=15.0)
    ap.add_argument("--groups", default="5,10", help="routers per process, one setting each")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--out", default=str(REPO / "benchmarks" / "results" / "ros_transports.json"))
    args = ap.parse_args()
    work = isolated_ros_workdir("bench_transports_", 100)
    runs, version = [], 100
    for _ in range(args.repeats):
        for group in (int(g) for g in args.groups.split(",")):
            for transport in TRANSPORTS:
                os.environ["FASTDDS_BUILTIN_TRANSPORTS"] = transport
                version += 1
                r = one_run(group, args.seconds, work, version=version)
                r["transports"] = transport
                r.pop("per_process")
                print(json.dumps(r), flush=True)
                runs.append(r)
    summary = {}
    for group in (int(g) for g in args.groups.split(",")):
        for transport in TRANSPORTS:
            same = [r for r in runs if r["routers_per_process"] == group and r["transports"] == transport]
            summary[f"{group} per process, {transport}"] = {
                "runs": len(same),
                "ticks_per_s_median": round(float(np.median([r["ticks_per_s"] for r in same])), 2),
                "decision_p99_ms_median": round(float(np.median([r["decision_latency_ms"]["p99"] for r in same])), 2),
                "fallback_reports": int(sum(r["fallback_reports"] for r in same))}
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True,
                            text=True).stdout.strip()
    result = {"date": datetime.datetime.now().strftime("%Y-%m-%d %H:%M"), "commit": commit,
              "command": f"python benchmarks/bench_transports.py --seconds {args.seconds:g} --groups {args.groups} "
                         f"--repeats {args.repeats}",
              "setup": "dgn20, 20 routers, 40 packets, free-running (1 ms timers), policy dgn:dgn20 on one policy "
                       "node, recorder on; 2-core machine; the two transports interleaved",
              "summary": summary, "runs": runs}
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
