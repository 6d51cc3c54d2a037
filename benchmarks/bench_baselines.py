"""The adaptive baseline against shortest-bl, and how its wait weight was chosen: every
policy on every scenario over held-out seeds, written as ``benchmarks/results/baselines.md``
(dated, with the command and the commit), ``.json`` and ``.png``.

    python benchmarks/bench_baselines.py [--seeds 5] [--steps 3000]
"""

from __future__ import annotations

import argparse
import datetime
import subprocess
import sys
from pathlib import Path

from dgn_routing.tools.evaluate import evaluate, parse_scenarios, write_report

REPO = Path(__file__).resolve().parents[1]
POLICIES = "shortest-bl,adaptive:0.5,adaptive,adaptive:2"
# dgn20 (few equally short detours) and two generated graphs with many
SCENARIOS = "dgn20@40,dgn20@60,regular:n=36,degree=4,seed=0@60,nearest:n=50,degree=4,seed=1@60"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--out", default=str(REPO / "benchmarks" / "results" / "baselines"))
    args = ap.parse_args()
    rows = evaluate(POLICIES.split(","), parse_scenarios(SCENARIOS), seeds=args.seeds, steps=args.steps,
                    warmup=args.steps // 6, batch=2)
    paths = write_report(rows, args.out, title="The adaptive baseline against shortest-bl")
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True,
                            text=True).stdout.strip()
    stamp = datetime.datetime.now().strftime("%Y-%m-%d %H:%M")
    md = paths["md"].read_text().split("\n", 1)
    command = " ".join(["python", "benchmarks/bench_baselines.py", *sys.argv[1:]])
    paths["md"].write_text(f"{md[0]}\n\nRun of {stamp} at commit {commit}: `{command}`. `adaptive` is W = 1; "
                           f"`adaptive:0` is shortest-bl exactly (test_baselines.py).\n{md[1]}")
    print(paths["md"].read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
