"""The learning experiment (issue 3): train DGN, DGN-R, DGN-M, DQN and CommNet on dgn20
with the same budget, draw their learning curves on shared axes, and report the wall time
and environment steps until DGN first matches shortest-path-with-bandwidth-limit (delay
at or below it *and* throughput at or above it, greedy, held-out seeds).

    python benchmarks/learning.py --steps 15000 --packets 40 [--algos dgn,dgn-r,...] [--jobs 2]

Runs already finished in --runs are reused (delete a folder to retrain it). Writes
benchmarks/results/learning.json and learning_curves.png.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--algos", default="dgn,dgn-r,dgn-m,dqn,commnet")
    ap.add_argument("--steps", type=int, default=15000)
    ap.add_argument("--packets", type=int, default=40)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--jobs", type=int, default=2, help="runs in parallel (one thread each)")
    ap.add_argument("--runs", default="runs/learning")
    ap.add_argument("--results", default="benchmarks/results")
    args = ap.parse_args()
    algos = args.algos.split(",")
    runs = Path(args.runs)
    pending = [a for a in algos if not (runs / a / "summary.json").is_file()]
    procs: list[tuple[str, subprocess.Popen, float]] = []
    started = {}
    while pending or procs:
        while pending and len(procs) < args.jobs:
            algo = pending.pop(0)
            cmd = [sys.executable, "-m", "dgn_routing.cli", "train", "--algo", algo, "--packets", str(args.packets),
                   "--steps", str(args.steps), "--seed", str(args.seed), "--eval-every", "1000", "--threads", "1",
                   "--out", str(runs / algo), "--quiet"]
            print("+", " ".join(cmd), file=sys.stderr)
            runs.mkdir(parents=True, exist_ok=True)
            log = open(runs / f"{algo}.log", "w")
            procs.append((algo, subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=dict(os.environ)),
                          time.time()))
            started[algo] = time.time()
        time.sleep(5)
        for item in list(procs):
            algo, proc, t0 = item
            if proc.poll() is not None:
                procs.remove(item)
                print(f"{algo}: exit {proc.returncode} after {time.time() - t0:.0f} s", file=sys.stderr)
    from dgn_routing.tools.figures import draw_learning_curves

    results = Path(args.results)
    results.mkdir(parents=True, exist_ok=True)
    summaries = {a: json.loads((runs / a / "summary.json").read_text())
                 for a in algos if (runs / a / "summary.json").is_file()}
    draw_learning_curves({a: runs / a for a in summaries}, results / "learning_curves.png")
    out = {
        "command": "python benchmarks/learning.py " + " ".join(sys.argv[1:]),
        "topology": "dgn20",
        "packets": args.packets,
        "steps_per_run": args.steps,
        "note": "each run trained on one core (two runs at a time on the 2-core machine); wall times include "
                "evaluation; 'matched' = greedy delay <= shortest-bl and throughput >= shortest-bl on held-out seeds",
        "runs": {
            a: {
                "baseline_shortest_bl": {k: s["baseline"][k] for k in ("mean_delay", "throughput")},
                "matched_at": s["matched_at"],
                "final": {k: s["history"][-1][k] for k in ("step", "env_steps", "wall_s", "delay", "throughput")},
                "best": min(s["history"], key=lambda h: h["delay"] if h["throughput"] >= s["baseline"]["throughput"]
                            else float("inf")),
            }
            for a, s in summaries.items()
        },
    }
    (results / "learning.json").write_text(json.dumps(out, indent=2) + "\n")
    print(json.dumps({a: r["matched_at"] for a, r in out["runs"].items()}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
