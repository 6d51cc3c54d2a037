"""A soak run under a chaos schedule (issue 13): ``config/dgn20_free.yaml`` (free-running, 5
routers a process, respawn on) for ``--minutes`` (default 10), while a seeded schedule kills a
random router process every 60 s, cuts a random link every 20 s and restores it 10 s later,
and kills the policy node once, half way.

It checks and writes (``benchmarks/results/soak.json``, ``soak.png``):
- conservation at the end (``injected = delivered + in_flight + lost``, nothing unaccounted);
- the network processes' total RSS at minute 2 and at the end (target: at most +10%);
- the longest time with no delivery (target: at most 5 s);
- deliveries per second over the run, the faults marked (the PNG).

    python benchmarks/bench_soak.py [--minutes 10] [--seed 0]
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

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def rss_mb(pid: int) -> float:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return 0.0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="benchmarks/results/soak.json")
    args = ap.parse_args()
    from bench_ros import isolated_ros_workdir

    from dgn_routing.protocol.authority import Signer
    from dgn_routing.ros.launch import launch
    from dgn_routing.ros.params import load_network_params
    from dgn_routing.tools.analyze import analyze_recording
    from dgn_routing.tools.bag import read_messages, typestore

    work = isolated_ros_workdir("bench_soak_", 170)
    seconds = args.minutes * 60
    params = load_network_params(REPO / "config" / "dgn20_free.yaml", record=str(work / "bag"))
    params = params.with_(respawn=True, status_every=1000)
    rng = np.random.default_rng(args.seed)
    faults, rss = [], []  # (seconds since start, what), (seconds, MB)

    def chaos(run) -> None:
        import rclpy
        from dgn_routing_msgs.msg import FaultRequest
        from rclpy.node import Node

        from dgn_routing.ros.common import RELIABLE, TOPIC_FAULT_REQUEST
        from dgn_routing.ros.swap import fault_request

        topo = params.load_topology()
        rclpy.init()
        node = Node("soak_operator")
        pub = node.create_publisher(FaultRequest, TOPIC_FAULT_REQUEST, RELIABLE)
        operator = Signer.from_file(run.params.operator_key)
        t0, cut, policy_killed = time.time(), None, False
        step = 0
        while time.time() - t0 < seconds - 5 and run.procs["clock"].poll() is None:
            time.sleep(max(0.0, t0 + 10 * (step + 1) - time.time()))
            step += 1
            now = time.time() - t0
            if step % 6 == 0:  # every 60 s: a random router process
                names = sorted(n for n in run.procs if n.startswith("routers_") and run.procs[n].poll() is None)
                victim = names[int(rng.integers(len(names)))]
                os.killpg(run.procs[victim].pid, signal.SIGKILL)
                faults.append((now, f"kill {victim}"))
            if step % 2 == 0:  # every 20 s: a random link cut, restored 10 s later
                cut = int(rng.integers(topo.n_links))
                pub.publish(fault_request("link_down", cut, topo.name, operator))
                faults.append((now, f"cut link {cut}"))
            elif cut is not None:
                pub.publish(fault_request("link_up", cut, topo.name, operator))
                faults.append((now, f"restore link {cut}"))
                cut = None
            if not policy_killed and now >= seconds / 2 and "policy_0" in run.procs:
                os.killpg(run.procs["policy_0"].pid, signal.SIGKILL)
                faults.append((now, "kill policy_0"))
                policy_killed = True
            rss.append((now, sum(rss_mb(p.pid) for n, p in run.procs.items() if p.poll() is None)))
        node.destroy_node()
        rclpy.try_shutdown()

    run = launch(params, duration=seconds, workdir=work / "logs", quiet=True, on_started=chaos)
    store, stamps = typestore(), []
    for _, topic, msgtype, stamp, raw in read_messages(work / "bag", []):
        if topic == "/dgn/reports":
            msg = store.deserialize_cdr(raw, msgtype)
            stamps += [stamp] * sum(e.reason == "delivered" for r in msg.reports for e in r.ended)
    d = (np.array(stamps, np.int64) - min(stamps)) / 1e9
    longest_gap = float(np.diff(np.sort(d)).max()) if d.size > 1 else float("inf")
    totals = analyze_recording(work / "bag")["totals"]
    balance = totals["injected"] == totals["delivered"] + totals["in_flight"] + sum(totals["lost"].values())
    at2 = next((mb for s, mb in rss if s >= 120), None)
    end_rss = rss[-1][1] if rss else None
    growth = (end_rss / at2 - 1) if at2 and end_rss else None
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True,
                            text=True).stdout.strip()
    result = {
        "date": datetime.datetime.now().isoformat(timespec="seconds"), "commit": commit,
        "command": f"python benchmarks/bench_soak.py --minutes {args.minutes:g} --seed {args.seed}",
        "setup": "config/dgn20_free.yaml (free-running, 5 routers a process, respawn), recorder on; 2-core machine",
        "targets": {"rss_growth_minute_2_to_end": 0.10, "longest_s_without_delivery": 5.0},
        "faults": [{"s": round(s, 1), "what": w} for s, w in faults],
        "respawned": run.respawned,
        "conservation_holds": bool(balance and totals["unaccounted"] == 0),
        "totals": {k: totals[k] for k in ("injected", "delivered", "in_flight", "lost", "unaccounted")},
        "rss_mb": {"minute_2": round(at2, 1) if at2 else None, "end": round(end_rss, 1) if end_rss else None,
                   "growth": round(growth, 4) if growth is not None else None},
        "longest_s_without_delivery": round(longest_gap, 2),
        "delivered_per_s": round(d.size / max(d.max(), 1e-9), 2) if d.size else 0.0,
    }
    result["meets"] = {"conservation": result["conservation_holds"],
                       "rss_growth_at_most_10pct": growth is not None and growth <= 0.10,
                       "never_5_s_without_delivery": longest_gap <= 5.0}
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(12, 3.5))
    if d.size:
        bins = np.arange(0, d.max() + 1, 1.0)
        ax.plot(bins[:-1], np.histogram(d, bins)[0], lw=0.8)
    for s, what in faults:
        ax.axvline(s, color="r" if what.startswith("kill") else "0.6", ls=":", lw=0.8)
    ax.set_xlabel("seconds (red: a process killed, grey: a link cut or restored)")
    ax.set_ylabel("delivered per second")
    ax.set_title(f"Soak: {args.minutes:g} min under chaos ({result['date']}, {commit})")
    fig.tight_layout()
    fig.savefig(out.with_suffix(".png"), dpi=100)
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
