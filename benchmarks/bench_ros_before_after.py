"""This tree's ROS runtime against an older one, side by side on this machine (issue 5).

Runs ``benchmarks/bench_ros.py`` (``--group`` routers per process, default 20) from each tree
in turn, ``--pairs`` times, so both see the same machine drift; each tree runs with its own Python environment
(its message package is built for its schema version). Writes the runs and the medians.

    git worktree add /tmp/old <commit>; cp -a <venv> /tmp/venv_old
    (cd /tmp/old && PYTHONPATH=. /tmp/venv_old/bin/python -m dgn_routing.cli build-interfaces)
    python benchmarks/bench_ros_before_after.py --old-repo /tmp/old --old-python /tmp/venv_old/bin/python \
        [--pairs 3] [--packets 40] [--group 20] [--out FILE]
"""

from __future__ import annotations

import argparse
import datetime
import json
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))

from bench_ros import older_tree_env  # noqa: E402


def one_run(repo: Path, python: str, packets: int, seconds: int, group: str = "20") -> dict:
    with tempfile.TemporaryDirectory(prefix="bench_ab_") as tmp:
        out = Path(tmp) / "ros.json"
        env = older_tree_env(repo, python)
        subprocess.run([python, "benchmarks/bench_ros.py", "--seconds", str(seconds), "--groups", str(group),
                        "--packets", str(packets), "--out", str(out)], cwd=repo, env=env, check=True,
                       stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, timeout=600)
        run = json.loads(out.read_text())["runs"][-1]
    got = {k: run[k] for k in ("ticks_per_s", "packet_hops_per_s", "decision_latency_ms", "swap_latency_ms",
                               "fallback_reports")}
    # the recorder's CPU: cores it used, and CPU ms per network tick (the two trees tick at different rates)
    recorder = run["per_process"].get("recorder", {}).get("cores_used")
    got["recorder_cores"] = recorder
    got["recorder_cpu_ms_per_tick"] = round(1000 * recorder / run["ticks_per_s"], 3) if recorder else None
    return got


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--old-repo", required=True)
    ap.add_argument("--old-python", required=True)
    ap.add_argument("--pairs", type=int, default=3)
    ap.add_argument("--packets", type=int, default=40)
    ap.add_argument("--seconds", type=int, default=10)
    ap.add_argument("--group", default="20", help="routers per process (bench_ros's groups: a trailing c co-locates "
                                                  "a policy node in each router process)")
    ap.add_argument("--out", default="benchmarks/results/ros_before_after.json")
    args = ap.parse_args()
    old_repo = Path(args.old_repo).resolve()
    old_rev = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=old_repo, capture_output=True,
                             text=True).stdout.strip()
    new_rev = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True,
                             text=True).stdout.strip()
    runs: dict[str, list] = {"old": [], "new": []}
    for i in range(args.pairs):
        runs["old"].append(one_run(old_repo, args.old_python, args.packets, args.seconds, args.group))
        runs["new"].append(one_run(REPO, sys.executable, args.packets, args.seconds, args.group))
        print(f"pair {i + 1}: old {runs['old'][-1]['ticks_per_s']} ticks/s, new {runs['new'][-1]['ticks_per_s']}",
              file=sys.stderr)

    def median(side: str, key: str, sub: str | None = None) -> float | None:
        """Over the runs that measured it (a run too short for its swap has none); None if none did."""
        values = [v for v in (r[key][sub] if sub else r[key] for r in runs[side]) if v is not None]
        if not values:
            print(f"no {side} run measured {key}: give it more --seconds", file=sys.stderr)
            return None
        return round(statistics.median(values), 2)

    summary = {side: {"ticks_per_s": median(side, "ticks_per_s"),
                      "packet_hops_per_s": median(side, "packet_hops_per_s"),
                      "decision_p50_ms": median(side, "decision_latency_ms", "p50"),
                      "decision_p99_ms": median(side, "decision_latency_ms", "p99"),
                      "recorder_cores": median(side, "recorder_cores"),
                      "recorder_cpu_ms_per_tick": median(side, "recorder_cpu_ms_per_tick"),
                      "swap_latency_ms": median(side, "swap_latency_ms")} for side in runs}
    result = {
        "command": f"python benchmarks/bench_ros_before_after.py --old-repo OLD --old-python PY --pairs {args.pairs} "
                   f"--packets {args.packets} --group {args.group}",
        "setup": f"bench_ros.py --seconds {args.seconds} --groups {args.group} --packets {args.packets} from each tree "
                 "in turn",
        "date": datetime.datetime.now().strftime("%Y-%m-%d %H:%M"),
        "old": old_rev, "new": new_rev, "runs": runs, "median": summary,
        "ratio_packet_hops": round(summary["new"]["packet_hops_per_s"] / summary["old"]["packet_hops_per_s"], 2),
    }
    print(json.dumps(result["median"], indent=2))
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
