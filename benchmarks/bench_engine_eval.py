"""The README's 5-seed evaluation on both simulator engines, side by side in one run: wall
time of each (in fresh processes, alternating, best of ``--repeats``), and whether the
two tables are identical (they must be: the engines give equal results).

    python benchmarks/bench_engine_eval.py [--repeats 2] [--out benchmarks/results/engine_eval.json]
"""

from __future__ import annotations

import argparse
import datetime
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
EVALUATE = ["evaluate", "--policies", "shortest,shortest-bl,q-routing,dgn:dgn20,dgn:general",
            "--scenarios", "dgn20@20,dgn20@40,dgn20@60", "--seeds", "5", "--steps", "2000", "--warmup", "400"]


def one(engine: str, work: Path) -> tuple[float, list]:
    out = work / engine
    cmd = [sys.executable, "-m", "dgn_routing.cli", *EVALUATE, "--out", str(out), "--engine", engine]
    start = time.perf_counter()
    subprocess.run(cmd, cwd=REPO, check=True, capture_output=True)
    seconds = time.perf_counter() - start
    rows = json.loads(out.with_suffix(".json").read_text())
    return seconds, rows.get("rows", rows) if isinstance(rows, dict) else rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--out", default="benchmarks/results/engine_eval.json")
    args = ap.parse_args()
    times: dict[str, list[float]] = {"numpy": [], "compiled": []}
    tables = {}
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(args.repeats):
            for engine in ("numpy", "compiled"):
                seconds, rows = one(engine, Path(tmp))
                times[engine].append(round(seconds, 2))
                tables[engine] = rows
                print(f"{engine}: {seconds:.1f} s", file=sys.stderr)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True,
                            text=True).stdout.strip()
    best = {e: min(t) for e, t in times.items()}
    result = {"date": datetime.datetime.now().isoformat(timespec="seconds"), "commit": commit,
              "command": "python benchmarks/bench_engine_eval.py --repeats " + str(args.repeats),
              "evaluation": "dgn-routing " + " ".join(EVALUATE) + " --engine E",
              "seconds": times, "best_seconds": best, "speedup": round(best["numpy"] / best["compiled"], 2),
              "tables_identical": tables["numpy"] == tables["compiled"]}
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
