"""``dgn-routing demo``: the main job on built-in defaults.

dgn20 as ROS processes (routers grouped ``routers_per_process`` to a process, a policy
node, the lockstep clock, a recorder) routing with the shipped ``dgn:dgn20``, swapped
live to ``dgn:general`` half way; then shortest-path-with-bandwidth-limit on the same
traffic (same seed); both recordings analysed side by side.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

from ..tools.analyze import analyze_recording, write_analysis
from .params import NetworkParams

__all__ = ["run_demo", "isolate_ros"]


def isolate_ros() -> None:
    """Keep a demo off other ROS traffic unless the user chose a domain."""
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    os.environ.setdefault("ROS_DOMAIN_ID", str(50 + os.getpid() % 50))


def _ensure_interfaces() -> None:
    try:
        import dgn_routing_msgs.msg  # noqa: F401
    except ImportError:
        from .interfaces import build_interfaces

        print("building the ROS interfaces (dgn_routing_msgs), once ...", flush=True)
        build_interfaces()


def run_demo(ticks: int, out: Path, routers_per_process: int = 5) -> str:
    isolate_ros()
    _ensure_interfaces()
    from .launch import launch

    out = Path(out)
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    os.environ.setdefault("ROS_LOG_DIR", str(out / "ros_logs"))
    # paced (30 ms a tick at least): the run takes long enough to watch, and the live swap
    # (a CLI call, a second or two) lands near the same tick on a fast or a slow machine
    base = NetworkParams(packets=60, ticks=ticks, routers_per_process=routers_per_process,
                         status_every=max(1, ticks // 20), lockstep_tick_ms=30.0)
    swapped: list[str] = []

    def swap_half_way(run) -> None:
        while any(p.poll() is None for p in run.procs.values()):
            for line in list(run.lines):
                if line.startswith("tick ") and int(line.split(":")[0].split()[1]) >= ticks // 3:
                    proc = subprocess.run([sys.executable, "-m", "dgn_routing.cli", "swap", "--policy", "dgn:general",
                                           "--key", run.params.operator_key],
                                          capture_output=True, text=True, env=dict(os.environ))
                    swapped.append((proc.stdout or proc.stderr).strip())
                    print(f"live swap: {swapped[-1]}", flush=True)
                    return
            time.sleep(0.05)

    print(f"== dgn20, {ticks} ticks, dgn:dgn20 then dgn:general (live swap a third of the way in) ==", flush=True)
    launch(base.with_(policy="dgn:dgn20", record=str(out / "dgn_bag")), workdir=out / "dgn_logs",
           on_started=swap_half_way)
    print("== the same traffic with shortest-bl ==", flush=True)
    launch(base.with_(policy="shortest-bl", record=str(out / "shortest_bl_bag")), workdir=out / "shortest_bl_logs")
    rows = []
    for label, bag in (("DGN (dgn20 -> general)", out / "dgn_bag"), ("shortest-bl", out / "shortest_bl_bag")):
        res = analyze_recording(bag)
        write_analysis(res, out / bag.name.replace("_bag", "_analysis"), title=label)
        rows.append((label, res["totals"]))
    lines = ["", f"{'run':<24} {'delivered':>9} {'mean delay':>10} {'throughput':>10} {'in flight':>9} {'lost':>5} "
             f"{'fallbacks':>9}  policies (decisions)"]
    for label, t in rows:
        lines.append(f"{label:<24} {t['delivered']:>9} {t['mean_delay']:>10.2f} {t['throughput']:>10.3f} "
                     f"{t['in_flight']:>9} {sum(t['lost'].values()):>5} {t['fallback_decisions']:>9}  "
                     f"{', '.join(f'{k}: {v}' for k, v in t['decisions_by_policy'].items())}")
    lines.append(f"\nrecordings and analyses in {out}/ (dgn-routing analyze {out}/dgn_bag)")
    return "\n".join(lines)
