"""Simulator speed sweep: full steps (observation + neighbourhoods + random actions +
step) at 20/40/60 packets and batch 1..1024 on dgn20, pinned to one core, against the
per-packet Python loop with the original's structure measured in the same run.

    python benchmarks/bench_sim.py [--out benchmarks/results/sim.json] [--min-seconds 1.0]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import sys
import time
from pathlib import Path

for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(var, "1")

from dgn_routing.bench import bench_reference, bench_sim  # noqa: E402
from dgn_routing.sim import Scenario  # noqa: E402
from dgn_routing.topology import dgn20  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="benchmarks/results/sim.json")
    ap.add_argument("--min-seconds", type=float, default=1.0)
    ap.add_argument("--packets", default="20,40,60")
    ap.add_argument("--batches", default="1,4,16,64,128,256,512,1024")
    ap.add_argument("--repeats", type=int, default=3, help="interleaved repeats; the best of each is kept")
    args = ap.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})  # one core
    topo = dgn20()
    rows, refs = [], {}
    for packets in map(int, args.packets.split(",")):
        scenario = Scenario(packets)
        best: dict[int, dict] = {}
        ref_best = 0.0
        # interleave the loop and the batched runs and keep each one's best repeat: the
        # machine's speed drifts by tens of percent over a minute, and a ratio of two
        # numbers timed far apart would measure the drift
        for _ in range(args.repeats):
            ref = bench_reference(topo, scenario, steps=50, min_seconds=args.min_seconds)
            ref_best = max(ref_best, ref["packet_steps_per_s"])
            for batch in map(int, args.batches.split(",")):
                r = bench_sim(topo, scenario, batch=batch, steps=20, min_seconds=args.min_seconds)
                if batch not in best or r["packet_steps_per_s"] > best[batch]["packet_steps_per_s"]:
                    best[batch] = r
        refs[packets] = ref_best
        print(f"reference loop, {packets} packets: {ref_best:.3g} packet-steps/s", file=sys.stderr)
        for batch, r in best.items():
            r["speedup_vs_reference"] = r["packet_steps_per_s"] / ref_best
            r["repeats"] = args.repeats
            rows.append(r)
            print(f"  batch {batch:5d}: {r['packet_steps_per_s']:.3g} packet-steps/s "
                  f"({r['speedup_vs_reference']:.1f}x), peak {r['peak_traced_mb']} MB", file=sys.stderr)
    best60 = max((r for r in rows if r["packets"] == 60), key=lambda r: r["packet_steps_per_s"], default=None)
    b1_60 = next((r for r in rows if r["packets"] == 60 and r["batch"] == 1), None)
    result = {
        "benchmark": "sim full step on dgn20, one core; best of interleaved repeats for loop and batched alike",
        "command": "python benchmarks/bench_sim.py",
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
        "machine": {"python": platform.python_version(), "processor": platform.processor() or platform.machine(),
                    "cpus_used": 1},
        "reference_packet_steps_per_s": refs,
        "rows": rows,
        "summary_60_packets": None if best60 is None else {
            "best_batch": best60["batch"],
            "best_packet_steps_per_s": best60["packet_steps_per_s"],
            "best_speedup_vs_reference": best60["speedup_vs_reference"],
            "batch1_speedup_vs_reference": None if b1_60 is None else b1_60["speedup_vs_reference"],
            "peak_traced_mb_at_best": best60["peak_traced_mb"],
        },
        "process_peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result["summary_60_packets"], indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
