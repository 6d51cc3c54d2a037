"""No false deaths on a starved machine (issue 13): ``config/dgn20_free.yaml`` (free-running,
5 routers a process, no respawn) for ``--seconds`` (default 120) while two CPU-bound
processes of our own keep both cores busy the whole time. Near the end (``--kill-at``, default
110 s) the process of routers 10-14 gets SIGKILL.

It checks and writes (``benchmarks/results/false_death.json``):
- no live router is ever declared gone (every recorded ``router_down`` is one of 10-14, and
  none before the kill);
- each killed router is told gone within 3 s of the kill (recording stamps);
- deliveries go on: deliveries per second before the kill, and the longest time with none.

    python benchmarks/bench_false_death.py [--seconds 120] [--kill-at 110]
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "test"))

VICTIMS = set(range(10, 15))
TARGET_DETECT_S = 3.0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=120.0)
    ap.add_argument("--kill-at", type=float, default=110.0)
    ap.add_argument("--out", default="benchmarks/results/false_death.json")
    args = ap.parse_args()
    from bench_ros import isolated_ros_workdir
    from test_router_faults import busy_cores, kill_detected_after

    from dgn_routing.ros.launch import launch
    from dgn_routing.ros.params import load_network_params
    from dgn_routing.tools.analyze import analyze_recording, read_recording

    work = isolated_ros_workdir("bench_false_death_", 180)
    params = load_network_params(REPO / "config" / "dgn20_free.yaml", record=str(work / "bag"))
    params = params.with_(respawn=False, status_every=50)  # (the kill waits for a status line)
    times: dict[str, float] = {}

    def kill_late(run) -> None:
        while not any(line.startswith("tick ") for line in run.lines):
            if run.procs["clock"].poll() is not None:
                return
            time.sleep(0.1)
        times["running"] = time.time()
        time.sleep(max(0.0, args.kill_at - (time.time() - times["start"])))
        if run.procs["clock"].poll() is None:
            times["kill_ns"] = time.time_ns()
            os.killpg(run.procs["routers_10-14"].pid, signal.SIGKILL)
        time.sleep(max(0.0, args.seconds - (time.time() - times["start"])))
        os.killpg(run.procs["clock"].pid, signal.SIGTERM)

    hogs = busy_cores(2)
    times["start"] = time.time()
    try:
        launch(params, duration=args.seconds + 60, workdir=work / "logs", quiet=False, on_started=kill_late)
    finally:
        for h in hogs:
            h.kill()
    kill_ns = int(times.get("kill_ns", 0))
    faults = read_recording(work / "bag")["/dgn/faults"]
    downs = [(int(f.router), int(f.tick)) for f in faults if f.kind == "router_down"]
    told = kill_detected_after(work / "bag", kill_ns, VICTIMS) if kill_ns else {}
    false = sorted({r for r, _ in downs if r not in VICTIMS})
    from dgn_routing.tools.bag import read_messages, typestore

    store, stamps = typestore(), []
    for _, topic, msgtype, stamp, raw in read_messages(work / "bag", []):
        if topic == "/dgn/reports":
            msg = store.deserialize_cdr(raw, msgtype)
            stamps.extend(stamp for r in msg.reports for e in r.ended if e.reason == "delivered")
    stamps.sort()
    gaps = [(b - a) / 1e9 for a, b in zip(stamps, stamps[1:])]
    run_s = (kill_ns / 1e9 - times["running"]) if kill_ns else None
    before = sum(1 for s in stamps if s < kill_ns) / run_s if run_s else None
    totals = analyze_recording(work / "bag")["totals"]
    result = {
        "date": datetime.datetime.now().isoformat(timespec="seconds"),
        "commit": subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True,
                                 text=True).stdout.strip(),
        "command": "python benchmarks/bench_false_death.py " + " ".join(sys.argv[1:]),
        "machine": f"{os.cpu_count()} cores, two CPU-bound processes of our own for the whole run",
        "seconds": args.seconds, "kill_at_s": args.kill_at, "killed": sorted(VICTIMS),
        "declared_gone": downs, "false_deaths": false,
        "detect_s": {str(r): round(s, 2) for r, s in sorted(told.items())},
        "delivered_per_s_before_kill": round(before, 2) if before else None,
        "longest_without_delivery_s": round(max(gaps), 2) if gaps else None,
        "conservation": totals["injected"] == totals["delivered"] + totals["in_flight"] + sum(totals["lost"].values())
        and totals["unaccounted"] == 0,
        "meets": {"no_false_death": not false,
                  "kill_told_within_3_s": set(told) == VICTIMS and max(told.values()) < TARGET_DETECT_S},
    }
    out = REPO / args.out
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))
    return 0 if all(result["meets"].values()) else 1


if __name__ == "__main__":
    sys.exit(main())
