"""Faults on a running network (issue 13): dgn20, 40 packets, ``dgn:dgn20`` from a policy node,
for lockstep and free-running at 1, 5 and 20 routers a process, each of:

- ``kill``: the process holding router 10 SIGKILLed a third of the way in, no respawn;
- ``kill_respawn``: the same, with respawn;
- ``link``: the busiest link cut a third of the way in and restored at two thirds;
- ``policy``: the policy node SIGKILLed (routers fall back, then the respawned node decides);
- ``trainer``: the trainer SIGKILLed (lockstep only: the trainer learns in lockstep).

For each: deliveries per tick (the target's measure: by the reporting router's tick) and per
wall second, before the fault, in the 5 s after it and in the last third;
losses by reason; the time to detect (kill to the recorded ``router_down``) and to recover
(the fault to the first 2 s window at 90% of the rate before); the longest run of ticks with
no delivery after the fault (per router tick: a free-running router's own clock). Rates per
wall second come from the recording's stamps; per tick, from the reports' ticks, so a slower
tick pace under load does not count against the network. A kill also gets the batched
simulator's ratio on the same fault (same policy and load, 8 networks, 3000 steps): what the
network itself can still carry without those routers, with no runtime in the way.

    python benchmarks/bench_faults.py [--seconds 45] [--modes lockstep,free-running] [--groups 1,5,20]
        [--cases kill,kill_respawn,link,policy,trainer] [--out benchmarks/results/faults.json]

Writes the JSON and a markdown table next to it (``faults.md``).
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
from collections import Counter
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "test"))

TARGETS = {"kill_last_third_vs_before": 0.5, "max_ticks_without_delivery": 100, "respawn_recovered_within_s": 10.0}
VICTIM = 10  # the router whose process is killed


def _events(bag: Path):
    """(stamp_ns, topic, message) of the recording, in order."""
    from dgn_routing.tools.bag import read_messages, typestore

    store = typestore()
    for _, topic, msgtype, stamp, raw in read_messages(bag, []):
        if topic in ("/dgn/reports", "/dgn/faults"):
            yield stamp, topic, store.deserialize_cdr(raw, msgtype)


def _measure(bag: Path, fault_ns: int, end_ns: int) -> dict:
    deliveries, lost, downs, ticks_with, delivered_ticks = [], Counter(), [], {}, []
    tick_at_fault = tick_at_end = tick_at_warm = 0
    first_ns = None
    for stamp, topic, msg in _events(bag):
        if topic == "/dgn/faults":
            if msg.kind == "router_down" and stamp >= fault_ns:
                downs.append(stamp)
            continue
        for r in msg.reports:
            if stamp < end_ns:
                first_ns = stamp if first_ns is None else first_ns
                if stamp < first_ns + int(3e9):
                    tick_at_warm = max(tick_at_warm, int(r.tick))
                if stamp < fault_ns:
                    tick_at_fault = max(tick_at_fault, int(r.tick))
                tick_at_end = max(tick_at_end, int(r.tick))
            for e in r.ended:
                if e.reason == "delivered":
                    deliveries.append(stamp)
                    if stamp < end_ns:
                        delivered_ticks.append(int(r.tick))
                    if stamp >= fault_ns:
                        ticks_with.setdefault(int(r.router), set()).add(int(e.tick))
                elif stamp >= fault_ns:
                    lost[e.reason] += 1
    d = np.array(deliveries, np.int64)
    start_ns = d.min() if d.size else fault_ns

    def rate(a, b):
        return float(((d >= a) & (d < b)).sum() / max((b - a) / 1e9, 1e-9))

    warm = start_ns + int(3e9)  # start-up settles
    before = rate(warm, fault_ns)
    after = rate(fault_ns, fault_ns + int(5e9))
    last = rate(end_ns - (end_ns - fault_ns) // 3, end_ns)
    recover = None
    for k in np.arange(fault_ns, end_ns - int(2e9), int(0.5e9)):
        if rate(k, k + int(2e9)) >= 0.9 * before:
            recover = round(float(k + int(2e9) - fault_ns) / 1e9, 1)
            break
    t = np.array(delivered_ticks, np.int64)

    def per_tick(a, b):
        return float(((t >= a) & (t < b)).sum() / max(b - a, 1))

    last_from = tick_at_end - (tick_at_end - tick_at_fault) // 3
    ticks = {"before": round(per_tick(tick_at_warm, tick_at_fault), 3),
             "last_third": round(per_tick(last_from, tick_at_end), 3)}
    # the longest run of ticks with no delivery after the fault (None: none at all after it)
    after_ticks = sorted(set().union(*ticks_with.values())) if ticks_with else []
    gaps = [b - a for a, b in zip(after_ticks, after_ticks[1:])]
    return {"delivered_per_s": {"before": round(before, 2), "first_5_s_after": round(after, 2),
                                "last_third": round(last, 2)},
            "delivered_per_tick": ticks,
            "last_third_vs_before": round(ticks["last_third"] / ticks["before"], 3) if ticks["before"] else None,
            "last_third_vs_before_per_s": round(last / before, 3) if before else None,
            "lost_after_fault": dict(lost),
            "detect_s": round((min(downs) - fault_ns) / 1e9, 2) if downs else None,
            "recover_s": recover,
            "longest_ticks_without_delivery": int(max(gaps, default=0)) if len(after_ticks) > 1 else None}


def one_run(mode: str, group: int, case: str, seconds: float, work: Path) -> dict:
    from test_faults import busiest_link
    from test_ros import send_fault_requests

    from dgn_routing.core.topology import load_topology
    from dgn_routing.ros.launch import launch
    from dgn_routing.ros.params import NetworkParams

    tag = f"{mode}_{group}_{case}"
    bag = work / f"bag_{tag}"
    params = NetworkParams(policy="dgn:dgn20", packets=40, mode=mode, routers_per_process=group, record=str(bag),
                           tick_period_ms=20.0, lockstep_tick_ms=20.0, status_every=25, policy_deadline_ms=500.0,
                           respawn=case != "kill", trainer=case == "trainer", trainer_episode_ticks=100,
                           trainer_eval_steps=100, markers_hz=0.0)
    topo = load_topology("dgn20")
    times: dict[str, int] = {}

    def act(run) -> None:
        while not any(line.startswith("tick ") for line in run.lines):  # the network runs (bring-up varies)
            if run.procs["clock"].poll() is not None:
                return
            time.sleep(0.1)
        time.sleep(seconds / 3)
        times["fault"] = time.time_ns()
        if case in ("kill", "kill_respawn"):
            name = next(n for n in run.procs if n.startswith("routers_")
                        and int(n.split("_")[1].split("-")[0]) <= VICTIM <= int(n.split("-")[1]))
            os.killpg(run.procs[name].pid, signal.SIGKILL)
        elif case in ("policy", "trainer"):
            os.killpg(run.procs["policy_0" if case == "policy" else "trainer"].pid, signal.SIGKILL)
        elif case == "link":  # cut, and restored a third of the run later
            link = busiest_link(topo)
            send_fault_requests(run, topo, [("link_down", link), ("link_up", link)], gap_s=seconds / 3)

    t0 = time.time()
    def act_then_stop(run) -> None:  # the run lasts ``seconds`` from when the network runs, then stops
        act(run)
        if "fault" in times:
            time.sleep(max(0.0, times["fault"] / 1e9 + 2 * seconds / 3 - time.time()))
            times["stop"] = time.time_ns()
            os.killpg(run.procs["clock"].pid, signal.SIGTERM)

    run = launch(params, duration=seconds + 60, workdir=work / f"logs_{tag}", quiet=False, on_started=act_then_stop)
    end_ns = times.get("stop", time.time_ns())  # rates up to the stop, not through the shutdown
    out = {"mode": mode, "routers_per_process": group, "case": case, "seconds": round(time.time() - t0, 1),
           "respawned": run.respawned}
    out.update(_measure(bag, times.get("fault", end_ns), end_ns))
    if case in ("kill", "kill_respawn") and group < topo.n_routers:
        first = VICTIM // group * group
        out["simulator_kill_vs_before"] = simulator_ratio(list(range(first, min(first + group, topo.n_routers))))
    return out


def simulator_ratio(routers: list[int]) -> float:
    """The batched simulator's throughput with ``routers`` down from the start over its
    throughput with all up: the same policy and load as the ROS runs, no runtime."""
    def throughput(faults: list[str]) -> float:
        cmd = [sys.executable, "-m", "dgn_routing.cli", "simulate", "--packets", "40", "--steps", "3000",
               "--batch", "8", "--seed", "0", "--policy", "dgn:dgn20", "--json"] + faults
        out = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, check=True).stdout
        return float(json.loads(out)["throughput"])

    return round(throughput([f"--fault=1:router_down:{r}" for r in routers]) / throughput([]), 3)


def _verdicts(r: dict) -> dict[str, bool | None]:
    """Each target the run is measured against; None: not applicable (a kill without respawn
    of the one process that holds all 20 routers leaves nothing to deliver)."""
    v: dict[str, bool | None] = {}
    if r["case"] == "kill" and r["routers_per_process"] >= 20:
        return {"last_third_at_least_half": None, "never_100_ticks_without_delivery": None}
    if r["case"] == "kill":
        v["last_third_at_least_half"] = bool((r["last_third_vs_before"] or 0) >= TARGETS["kill_last_third_vs_before"])
    if r["case"] in ("kill", "kill_respawn"):
        longest = r["longest_ticks_without_delivery"]
        v["never_100_ticks_without_delivery"] = bool(longest is not None
                                                     and longest < TARGETS["max_ticks_without_delivery"])
    if r["case"] == "kill_respawn":
        v["back_to_90pct_within_10_s"] = bool(r["recover_s"] is not None
                                              and r["recover_s"] <= TARGETS["respawn_recovered_within_s"])
    return v


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=45.0)
    ap.add_argument("--modes", default="lockstep,free-running")
    ap.add_argument("--groups", default="1,5,20")
    ap.add_argument("--cases", default="kill,kill_respawn,link,policy,trainer")
    ap.add_argument("--out", default="benchmarks/results/faults.json")
    ap.add_argument("--merge", action="store_true", help="keep the cells of --out that this run does not re-run "
                    "(each cell keeps its own date and commit)")
    args = ap.parse_args()
    from bench_ros import isolated_ros_workdir

    work = isolated_ros_workdir("bench_faults_", 160)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True,
                            text=True).stdout.strip()
    runs = []
    for mode in args.modes.split(","):
        for group in (int(g) for g in args.groups.split(",")):
            for case in args.cases.split(","):
                if case == "trainer" and mode != "lockstep":
                    continue
                r = one_run(mode, group, case, args.seconds, work)
                r["meets"] = _verdicts(r)
                r["date"], r["commit"] = datetime.datetime.now().isoformat(timespec="seconds"), commit
                print(json.dumps(r), flush=True)
                runs.append(r)
    command = (f"python benchmarks/bench_faults.py --seconds {args.seconds:g} --modes {args.modes} "
               f"--groups {args.groups} --cases {args.cases}" + (" --merge" if args.merge else ""))
    commands = [command]
    out = Path(args.out)
    if args.merge and out.exists():  # earlier cells this run did not re-run stay, in the order of the matrix
        old = json.loads(out.read_text())
        cell = lambda r: (r["mode"], r["routers_per_process"], r["case"])  # noqa: E731
        fresh = {cell(r): r for r in runs}
        kept = [r for r in old["runs"] if cell(r) not in fresh]
        for r in kept:
            r.setdefault("commit", old.get("commit"))
            r.setdefault("date", old.get("date"))
        order = {c: i for i, c in enumerate(cell(r) for r in old["runs"])}
        runs = sorted(kept + runs, key=lambda r: order.get(cell(r), len(order)))
        commands = old.get("commands", [old["command"]]) + [command]
    result = {"date": datetime.datetime.now().isoformat(timespec="seconds"), "commit": commit,
              "command": command, "commands": commands,
              "setup": "dgn20, 40 packets, dgn:dgn20 on one policy node, 20 ms ticks (lockstep paced, free-running "
                       f"timers), the fault at a third of {args.seconds:g} s; 2-core machine",
              "targets": TARGETS, "runs": runs}
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    lines = [f"# Faults ({result['date']}, commit {commit})", "", *(f"`{c}`" for c in commands), "",
             "Each cell's own date and commit are in the JSON.", "",
             "Rates per wall second; `last/before` per tick (the target's measure), then per second; `sim` is "
             "the batched simulator's ratio on the same kill (no runtime).", "",
             "| mode | per process | case | delivered/s before | 5 s after | last third | last/before (tick, s) | "
             "sim | detect s | recover s | longest ticks w/o delivery | lost after (by reason) | meets |",
             "|" + "---|" * 13]
    for r in runs:
        d = r["delivered_per_s"]
        meets = ", ".join(f"{k}: {'n/a' if ok is None else 'yes' if ok else 'NO'}"
                          for k, ok in r["meets"].items()) or "-"
        lines.append(f"| {r['mode']} | {r['routers_per_process']} | {r['case']} | {d['before']} | "
                     f"{d['first_5_s_after']} | {d['last_third']} | {r['last_third_vs_before']}, "
                     f"{r['last_third_vs_before_per_s']} | {r.get('simulator_kill_vs_before', '-')} | "
                     f"{r['detect_s']} | "
                     f"{r['recover_s']} | {r['longest_ticks_without_delivery']} | {r['lost_after_fault'] or '-'} | "
                     f"{meets} |")
    out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
