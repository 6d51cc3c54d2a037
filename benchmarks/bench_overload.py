"""Overload (the failure issue): offered traffic far above capacity for a long run.

dgn20, free-running, Poisson arrivals at ``--rate`` packets per router per tick (20 routers:
``20 * rate`` offered a tick against a network that delivers about 3), at most ``--packets``
in the network (the queue bound: every slot in use means an arrival is refused at entry,
counted). Samples every process's RSS every 5 s and reports the first and last samples and
the peak, with the recording's totals.

    python benchmarks/bench_overload.py [--seconds 120] [--rate 2.0] [--packets 60]

Writes benchmarks/results/overload.json.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_ros import isolated_ros_workdir  # noqa: E402


def rss_mb(pid: int) -> float:
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return 0.0


def rss_summary(samples: list[dict], names: list[str]) -> dict:
    """First sample after start-up (20 s), last sample while running, and peak, per process."""
    out = {}
    for n in names:
        vals = [(x["t"], x[n]) for x in samples if n in x and x[n] > 0]
        steady = [v for t, v in vals if t >= 20]
        out[n] = {"first_steady": steady[0] if steady else None, "last": steady[-1] if steady else None,
                  "peak": max((v for _, v in vals), default=None)}
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=120.0)
    ap.add_argument("--rate", type=float, default=2.0)
    ap.add_argument("--packets", type=int, default=60)
    ap.add_argument("--out", default="benchmarks/results/overload.json")
    args = ap.parse_args()
    work = isolated_ros_workdir("bench_overload_", 100)
    from dgn_routing.ros.launch import launch
    from dgn_routing.ros.params import NetworkParams
    from dgn_routing.tools.analyze import analyze_recording

    params = NetworkParams(policy="shortest-bl", packets=args.packets, mode="free-running", tick_period_ms=20.0,
                           traffic="poisson", arrival_rate=args.rate, routers_per_process=5,
                           record=str(work / "bag"), status_every=500)
    samples: list[dict] = []

    def sample(run):
        t0 = time.time()
        while any(p.poll() is None for p in run.procs.values()):
            samples.append({"t": round(time.time() - t0, 1),
                            **{n: round(rss_mb(p.pid), 1) for n, p in run.procs.items() if p.poll() is None}})
            time.sleep(5.0)

    launch(params, duration=args.seconds, workdir=work / "logs", quiet=True, on_started=sample)
    totals = analyze_recording(work / "bag")["totals"]
    names = [k for k in samples[0] if k != "t"] if samples else []
    result = {
        "command": f"python benchmarks/bench_overload.py --seconds {args.seconds:g} --rate {args.rate:g} "
                   f"--packets {args.packets}",
        "setup": f"dgn20, free-running 20 ms ticks, poisson {args.rate:g}/router/tick offered "
                 f"({20 * args.rate:g}/tick), queue bound {args.packets} packets, shortest-bl, 5 routers per process",
        "totals": {k: totals[k] for k in ("ticks", "injected", "delivered", "in_flight", "lost", "refused_at_entry",
                                          "unaccounted", "mean_delay", "throughput")},
        # the traffic source draws on its own 20 ms clock: offered = admitted + refused
        "offered": totals["injected"] + totals["refused_at_entry"],
        "rss_mb": rss_summary(samples, names),
        "samples": samples,
    }
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps({k: v for k, v in result.items() if k != "samples"}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
