"""The ROS runtime under load: dgn20 (or ``--topology``), free-running, on this machine.

For each grouping of routers into processes (1, 5, 10 and 20 a process; a trailing ``c``:
each process with its own policy node, called directly), ``--repeats`` runs of at least
``--seconds`` each, interleaved so drift hits every grouping alike (same traffic seed,
policy ``dgn:dgn20``, recorder on):

- packet-hops/s (hops of the packets that ended, over the recorded span) and packet-steps/s
  (the simulator's unit: the packets the routers held, summed over their ticks), ticks/s;
- decision latency (a router's request to its actions) p50/p99, from the tick reports;
- swap latency: a weights broadcast published by this script half way (once every weights
  reader has matched it), to the first
  decision made with it (both stamped with the system clock: the publish here, the
  report's arrival at the recorder);
- CPU (cores used) and peak RSS of every process, and the router processes' CPU per
  exchange message event between processes (a publish, or one process taking it), counted
  from the ticks each router reported and the processes its neighbours are in: an upper
  bound, since that CPU also runs the rules, the requests and the reports;
- the floor: raw rclpy round trips between two processes in the same run.

With ``--previous TREE:PYTHON`` each run is paired with one of the same grouping on an older
tree (its own environment: its message package is built for its schema version), measured
by this script's own code, in the same run. Medians and ranges go in the JSON and in a
generated markdown table beside it.

    python benchmarks/bench_ros.py [--seconds 20] [--groups 1,5,10,20,1c,20c] [--repeats 3]
        [--packets 40] [--previous /tmp/old:/tmp/venv_old/bin/python] [--out FILE]

Writes benchmarks/results/ros.json and ros.md.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
# the tree measured: this one, or an older one that --previous runs this script against
sys.path.insert(0, os.environ.get("BENCH_ROS_TREE", str(REPO)))

ECHO = r"""
import rclpy, sys
from rclpy.node import Node
from dgn_routing_msgs.msg import Tick
from dgn_routing.ros.common import RELIABLE, spin
rclpy.init()
n = Node("echo")
pub = n.create_publisher(Tick, "/bench/pong", RELIABLE)
n.create_subscription(Tick, "/bench/ping", lambda m: pub.publish(m), RELIABLE)
spin([n])
"""


def round_trip_floor(count: int = 300) -> dict:
    import rclpy
    from dgn_routing_msgs.msg import Tick
    from rclpy.node import Node

    from dgn_routing.ros.common import RELIABLE
    from dgn_routing.ros.executor import make_executor

    echo = subprocess.Popen([sys.executable, "-c", ECHO], env=dict(os.environ, PYTHONPATH=str(REPO)))
    rclpy.init()
    node = Node("bench_ping")
    got = []
    pub = node.create_publisher(Tick, "/bench/ping", RELIABLE)
    node.create_subscription(Tick, "/bench/pong", lambda m: got.append(time.perf_counter()), RELIABLE)
    ex = make_executor()
    ex.add_node(node)
    end = time.time() + 30
    while (pub.get_subscription_count() < 1 or node.count_publishers("/bench/pong") < 1) and time.time() < end:
        ex.spin_once(timeout_sec=0.05)
    times = []
    for i in range(count):
        t0 = time.perf_counter()
        n0 = len(got)
        pub.publish(Tick(schema_version=1, tick=i))
        while len(got) == n0 and time.perf_counter() - t0 < 1.0:
            ex.spin_once(timeout_sec=0.001)
        if len(got) > n0:
            times.append((got[-1] - t0) * 1000)
    ex.shutdown()
    node.destroy_node()
    rclpy.try_shutdown()
    echo.terminate()
    echo.wait()
    t = np.array(times[20:])  # after warm-up
    return {"p50_ms": round(float(np.percentile(t, 50)), 3), "p99_ms": round(float(np.percentile(t, 99)), 3),
            "count": int(t.size)}


def isolated_ros_workdir(prefix: str, domain_base: int) -> Path:
    """A temporary work folder, and ROS settings (unless given) so that parallel runs never
    hear each other: a domain id from ``domain_base`` and the pid, discovery on this host
    only, logs in the work folder."""
    os.environ.setdefault("ROS_DOMAIN_ID", str(domain_base + os.getpid() % 50))
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    work = Path(tempfile.mkdtemp(prefix=prefix))
    os.environ.setdefault("ROS_LOG_DIR", str(work / "ros_logs"))
    return work


def proc_stats(pid: int) -> dict:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    ticks = os.sysconf("SC_CLK_TCK")
    cpu = (int(fields[11]) + int(fields[12]) + int(fields[13]) + int(fields[14])) / ticks
    rss = 0
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                rss = int(line.split()[1]) / 1024
    return {"cpu_s": cpu, "peak_rss_mb": rss}


def publish_weights(version: int, result: dict, checkpoint: str, go: threading.Event, done: threading.Event,
                    keys: Path, network: str) -> None:
    """Broadcast ``checkpoint`` as ``version`` at ``go``, once every weights reader the graph
    lists (the policy nodes, the recorder) is matched, and keep the publisher until ``done``.
    (At the first match alone, a reader that matched later made discovery part of the
    swap's latency: 1 to 2.6 s in some runs of the fast groupings, where the swap fell 0.3 s
    after the start.) Started with the network, so discovery is over when
    the swap is due (started then, with 23 busy processes it never matched in the run), and
    ended with it (a late one was taken up by the next run's policy node). Signed with the
    launch's trainer key (in ``keys``, there by the time the swap is due), as the trainer does."""
    import rclpy
    from rclpy.node import Node

    from dgn_routing.ros.common import LATCHED, TOPIC_WEIGHTS
    from dgn_routing.ros.policy_node import weights_message

    rclpy.init()
    node = Node("bench_swap")
    from dgn_routing_msgs.msg import WeightsBroadcast

    pub = node.create_publisher(WeightsBroadcast, TOPIC_WEIGHTS, LATCHED)
    while not (go.is_set() and pub.get_subscription_count() >= max(2, node.count_subscribers(TOPIC_WEIGHTS))
               ) and not done.is_set():
        time.sleep(0.01)
    if not done.is_set():
        from dgn_routing.protocol.authority import Signer

        msg = weights_message(checkpoint, version, network, Signer.from_file(keys / "trainer.key"))
        result["published_ns"] = time.time_ns()
        pub.publish(msg)
        done.wait()
    node.destroy_node()
    rclpy.try_shutdown()


def exchange_counts(logs: Path) -> float | None:
    """Exchange message events a second (publishes and takes), summed over the router
    processes, from the counts each logs at exit; None where none does (an older tree)."""
    import re

    rates = []
    for log in logs.glob("routers_*.log"):
        found = re.findall(r"exchange messages: (\d+) published, (\d+) taken in ([\d.]+) s", log.read_text())
        if found:
            published, taken, seconds = found[-1]
            rates.append((int(published) + int(taken)) / max(float(seconds), 1e-9))
    return sum(rates) if rates else None


def one_run(group: int, seconds: float, work: Path, topology: str = "dgn20", packets: int = 40,
            policy: str = "dgn:dgn20", swap_to: str | None = "dgn20", mode: str = "free-running",
            colocated: bool = False, version: int = 70, markers: bool = False,
            assignment: str = "partition") -> dict:
    """One network for ``seconds``, free-running (1 ms timers: as fast as the protocol
    allows) or lockstep (the clock's next tick as soon as every router reported);
    ``swap_to``: a checkpoint broadcast half way (None: no swap); ``colocated``: each router
    process runs its own policy node, called directly (``policy_colocated``); ``version``: the
    swap's, each run its own, so nothing of another run's swap can be counted; ``markers``:
    the live view's node on (/dgn/markers at 10 Hz); ``assignment``: how routers are grouped
    into processes (``router_assignment``)."""
    from rosbags.rosbag2 import Reader

    from dgn_routing.ros.launch import launch
    from dgn_routing.ros.params import NetworkParams
    from dgn_routing.tools.bag import typestore

    tag = (f"{Path(topology).stem}_{group}{'c' if colocated else ''}{'m' if markers else ''}_{mode}_{assignment}"
           f"_v{version}")
    bag = work / f"bag_{tag}"
    params = NetworkParams(topology=topology, policy=policy, packets=packets, mode=mode, tick_period_ms=1.0,
                           routers_per_process=group, record=str(bag), status_every=50,
                           policy_deadline_ms=500.0, policy_colocated=colocated, markers_hz=10.0 if markers else 0.0,
                           router_assignment=assignment)
    topo = params.load_topology()
    stats: dict[str, dict] = {}
    at_start: dict[str, dict] = {}  # each process's stats when the network started running
    swap: dict = {}
    swap_go, swap_done = threading.Event(), threading.Event()
    swapper = [threading.Thread(target=publish_weights, args=(version, swap, swap_to, swap_go, swap_done,
                                                                       work / f"logs_{tag}" / "keys",
                                                                       topo.name), daemon=True)
               for _ in range(1 if swap_to else 0)]
    for t in swapper:
        t.start()

    def watch(run):
        t0 = time.time()
        swapped, first_tick = False, None
        while time.time() - t0 < seconds + 20:
            for name, p in run.procs.items():
                if p.poll() is None:
                    try:
                        now = proc_stats(p.pid)  # a process that just ended reads as RSS 0: keep the peak
                        now["peak_rss_mb"] = max(now["peak_rss_mb"], stats.get(name, {}).get("peak_rss_mb", 0))
                        stats[name] = {**now, "wall_s": time.time() - t0}
                    except OSError:
                        pass
            if first_tick is None and any(line.startswith("tick ") for line in list(run.lines)):
                first_tick = time.time()  # the network runs
                at_start.update({name: dict(s) for name, s in stats.items()})
            if swap_to and not swapped and first_tick is not None and time.time() - first_tick >= seconds / 2:
                swapped = True  # half way
                swap_go.set()
            time.sleep(0.5)

    # the recording starts when every router is connected; rates are over the recorded span
    launch(params, duration=seconds + 15, workdir=work / f"logs_{tag}", quiet=False, on_started=watch)
    swap_done.set()
    for t in swapper:
        t.join()
    store = typestore()
    reports, first_new = [], None
    with Reader(bag) as reader:
        for conn, stamp, raw in reader.messages():
            if conn.topic != "/dgn/reports":
                continue
            for m in store.deserialize_cdr(raw, conn.msgtype).reports:  # a process's reports, together
                if m.tick == 0:
                    continue
                reports.append((stamp, m))
                if first_new is None and m.policy_version == version and m.decisions:
                    first_new = stamp
    stamps = np.array([s for s, _ in reports], np.int64)
    span = (stamps.max() - stamps.min()) / 1e9
    hops = sum(e.hops for _, m in reports for e in m.ended)
    steps = sum(len(m.holding) for _, m in reports)  # each packet is held by one router a tick
    delivered = sum(1 for _, m in reports for e in m.ended if e.reason == "delivered")
    lat = np.array([m.latency_ms for _, m in reports if m.decisions and not m.fallback and m.latency_ms > 0])
    ticks = max(m.tick for _, m in reports)
    # exchange message events between processes: counted by each router process, which logs
    # them at exit; a tree that does not (one message per router and round) by its protocol:
    # each round, a router with a neighbour in another process publishes once, and each of
    # those neighbours' processes takes it once
    counted = exchange_counts(work / f"logs_{tag}")
    if counted is not None:
        events = counted * span
    else:
        groups = topo.router_groups(list(range(topo.n_routers)), group, assignment)
        home = {r: i for i, g in enumerate(groups) for r in g}
        remote = [sum(home[n] != home[r] for n in topo.neighbours_of(r)) for r in range(topo.n_routers)]
        router_ticks = np.bincount([m.router for _, m in reports], minlength=topo.n_routers)
        from dgn_routing.protocol.payloads import Phase

        rounds = len(Phase)  # the measured tree's exchange rounds a tick
        events = int(sum(router_ticks[r] * rounds * ((remote[r] > 0) + remote[r]) for r in range(topo.n_routers)))
    router_cores = sum((s["cpu_s"] - at_start[name]["cpu_s"]) / max(s["wall_s"] - at_start[name]["wall_s"], 1e-9)
                       for name, s in stats.items() if name.startswith("routers_") and name in at_start)
    procs = {name: {"cores_used": round(s["cpu_s"] / max(s["wall_s"], 1e-9), 3),
                    "peak_rss_mb": round(s["peak_rss_mb"], 1)} for name, s in stats.items()}
    return {
        "topology": topology, "routers": int(topo.n_routers), "packets": packets, "policy": policy,
        "mode": mode,
        "routers_per_process": group,
        "policy_colocated": colocated,
        "markers": markers,
        "processes": len(procs),
        "recorded_span_s": round(span, 1),
        "ticks": int(ticks), "ticks_per_s": round(ticks / span, 1),
        "packet_hops_per_s": round(hops / span, 1),
        "packet_steps_per_s": round(steps / span, 1),
        "delivered_per_s": round(delivered / span, 1),
        "decision_latency_ms": {"p50": round(float(np.percentile(lat, 50)), 2),
                                "p99": round(float(np.percentile(lat, 99)), 2), "decisions": int(lat.size)},
        "fallback_reports": int(sum(m.fallback for _, m in reports)),
        "swap_latency_ms": round((first_new - swap["published_ns"]) / 1e6, 1) if first_new and swap else None,
        "exchange_events_per_s": round(events / span, 1),
        "exchange_events_from": "counted" if counted is not None else "per-router model",
        # every CPU second of the router processes over those events: an upper bound (it
        # includes the rules, the requests and the reports), None with no event between processes
        "router_cpu_us_per_exchange_event": round(router_cores / (events / span) * 1e6, 1) if events else None,
        "per_process": procs,
        "total_peak_rss_mb": round(sum(p["peak_rss_mb"] for p in procs.values()), 1),
    }


SUMMARY = {"packet_hops_per_s": lambda r: r["packet_hops_per_s"],
           "packet_steps_per_s": lambda r: r["packet_steps_per_s"],
           "ticks_per_s": lambda r: r["ticks_per_s"],
           "decision_p99_ms": lambda r: r["decision_latency_ms"]["p99"],
           "swap_latency_ms": lambda r: r["swap_latency_ms"],
           "router_cpu_us_per_exchange_event": lambda r: r.get("router_cpu_us_per_exchange_event")}


def grouping(run: dict) -> str:
    return f"{run['routers_per_process']}{'c' if run['policy_colocated'] else ''}{'m' if run['markers'] else ''}"


def summarise(runs: list[dict]) -> dict:
    """Median, lowest and highest of each figure over the runs (swaps that never showed left out)."""
    out = {"runs": len(runs)}
    for name, get in SUMMARY.items():
        values = [float(get(r)) for r in runs if get(r) is not None]
        out[name] = ({"median": round(float(np.median(values)), 2), "min": round(min(values), 2),
                      "max": round(max(values), 2)} if values else None)
    return out


def older_tree_env(tree: str | Path, python: str, drop: tuple[str, ...] = ()) -> dict:
    """The environment for a process of an older tree and its own Python: the ROS wheels'
    start-up sets LD_LIBRARY_PATH to its own environment once per process tree, and
    inherited, it lent the old tree the new schema's message libraries."""
    env = {k: v for k, v in os.environ.items()
           if k not in ("LD_LIBRARY_PATH", "_ROS_WHEELS_BOOTSTRAP_COMPLETE") + drop}
    env.update(PYTHONPATH=str(tree), PATH=f"{Path(python).parent}:/usr/local/bin:/usr/bin:/bin")
    return env


def previous_run(tree: str, python: str, group: str, seconds: float, packets: int, version: int,
                 topology: str = "dgn20", policy: str = "dgn20") -> dict:
    """One run on an older tree: this script, its code measuring that tree's nodes (in its
    own ROS domain and log folder, as any run of this script)."""
    out = Path(tempfile.mkdtemp(prefix="bench_ros_previous_")) / "ros.json"
    env = dict(older_tree_env(tree, python, drop=("ROS_DOMAIN_ID", "ROS_LOG_DIR")), BENCH_ROS_TREE=tree)
    subprocess.run([python, str(Path(__file__).resolve()), "--seconds", str(seconds), "--groups", group,
                    "--repeats", "1", "--packets", str(packets), "--first-version", str(version), "--no-floor",
                    "--topology", str(Path(topology).resolve()) if Path(topology).exists() else topology,
                    "--policy", policy,
                    "--out", str(out)], cwd=tree, env=env, check=True, stdout=subprocess.DEVNULL, timeout=900)
    return json.loads(out.read_text())["runs"][0]


def cell(s: dict | None, key: str) -> str:
    v = s.get(key) if s else None
    if not v:
        return "-"
    fmt = (lambda x: f"{x:.0f}") if v["median"] >= 100 else (lambda x: f"{x:g}")  # noqa: E731
    return f"{fmt(v['median'])} ({fmt(v['min'])}-{fmt(v['max'])})"


def table(result: dict) -> str:
    has_prev = "previous" in result
    cols = ["packet_hops_per_s", "packet_steps_per_s", "ticks_per_s", "decision_p99_ms", "swap_latency_ms",
            "router_cpu_us_per_exchange_event"]
    head = ["routers a process", "tree"] + [c.replace("_", " ") for c in cols]
    lines = [f"# ROS runtime, {result['date']} (commit {result['commit']})", "",
             f"`{result['command']}`", "", result["setup"] + ".", "",
             "Each cell: median (lowest-highest) of the runs; c: a policy node in each router process.", "",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for g, s in result["summary"].items():
        lines.append("| " + " | ".join([g, "this"] + [cell(s, c) for c in cols]) + " |")
        if has_prev:
            p = result["previous"]["summary"].get(g)
            lines.append("| " + " | ".join(["", f"previous ({result['previous']['commit']})"]
                                           + [cell(p, c) for c in cols]) + " |")
    return "\n".join(lines) + "\n"


def git_commit(tree: str | Path) -> str:
    """The tree's commit; a copy that is no checkout (``git archive``) says so, so a table
    never names a blank commit."""
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=tree, capture_output=True,
                            text=True).stdout.strip()
    return commit or f"{tree}: not a git checkout"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--groups", default="1,5,10,20,1c,20c",
                    help="routers per process; a trailing c: each process with its own policy node (policy_colocated); "
                         "a trailing m: the markers node on (compare 20c,20cm side by side)")
    ap.add_argument("--repeats", type=int, default=3, help="runs of each grouping, in turn")
    ap.add_argument("--packets", type=int, default=40)
    ap.add_argument("--topology", default="dgn20", help="a name or a GraphML file (Topology Zoo)")
    ap.add_argument("--policy", default="dgn20", help="the shipped checkpoint served (dgn:NAME), and swapped to")
    ap.add_argument("--previous", help="TREE:PYTHON of an older tree to run beside this one")
    ap.add_argument("--first-version", type=int, default=70, help=argparse.SUPPRESS)
    ap.add_argument("--no-floor", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--out", default="benchmarks/results/ros.json")
    args = ap.parse_args()
    work = isolated_ros_workdir("bench_ros_", 150)
    floor = None if args.no_floor else round_trip_floor()
    print("raw rclpy round trip:", floor, flush=True)
    groups = args.groups.split(",")
    runs, previous = [], []
    version = args.first_version
    for repeat in range(args.repeats):
        for g in groups:
            version += 2  # each run's swap its own version

            def this_tree(g=g, version=version):
                r = one_run(int(g.rstrip("cm")), args.seconds, work, topology=args.topology, packets=args.packets,
                            policy=f"dgn:{args.policy}", swap_to=args.policy, colocated="c" in g,
                            version=version, markers="m" in g)
                print(json.dumps({k: v for k, v in r.items() if k != "per_process"}), flush=True)
                runs.append(r)

            def previous_tree(g=g, version=version):
                tree, python = args.previous.split(":", 1)
                p = previous_run(tree, python, g, args.seconds, args.packets, version + 1, args.topology, args.policy)
                print("previous:", json.dumps({k: v for k, v in p.items() if k != "per_process"}), flush=True)
                previous.append(p)

            # in turn which goes first, so neither always follows the other's kind of run
            order = [this_tree] + ([previous_tree] if args.previous else [])
            for run in order if repeat % 2 == 0 else order[::-1]:
                run()
    import datetime

    result = {
        "date": datetime.date.today().isoformat(),
        "command": f"python benchmarks/bench_ros.py --seconds {args.seconds:g} --groups {args.groups} "
                   f"--repeats {args.repeats}" + (f" --packets {args.packets}" if args.packets != 40 else "")
                   + (f" --topology {args.topology}" if args.topology != "dgn20" else "")
                   + (f" --policy {args.policy}" if args.policy != "dgn20" else "")
                   + (f" --previous {args.previous}" if args.previous else "")
                   + (f" --out {args.out}" if args.out != "benchmarks/results/ros.json" else ""),
        "commit": git_commit(REPO),
        "setup": f"{Path(args.topology).stem}, {runs[0]['routers']} routers, {args.packets} packets, free-running "
                 "(1 ms timers: as fast as the protocol allows), "
                 f"policy dgn:{args.policy} on one policy node (groups with c: one in each router process, called "
                 "directly), recorder on, a weights swap half way; 2-core machine",
        "targets": {"20c_packet_hops_per_s": 5000, "5_packet_hops_per_s": 1000, "1_packet_hops_per_s": 500,
                    "1_decision_p99_ms": 20, "1_swap_ms": 500},
        "raw_rclpy_round_trip_two_processes": floor,
        "summary": {g: summarise([r for r in runs if grouping(r) == g]) for g in dict.fromkeys(groups)},
        "runs": runs,
    }
    for g, summary in result["summary"].items():  # the live view's cost: against the same group without markers
        if g.endswith("m") and g[:-1] in result["summary"]:
            summary["ticks_per_s_vs_without_markers"] = round(
                summary["ticks_per_s"]["median"] / result["summary"][g[:-1]]["ticks_per_s"]["median"], 3)
    if args.previous:
        result["previous"] = {"tree": args.previous, "commit": git_commit(args.previous.split(":", 1)[0]),
                              "summary": {g: summarise([r for r in previous if grouping(r) == g])
                                          for g in dict.fromkeys(groups)},
                              "runs": previous}
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    if not args.no_floor:
        out.with_suffix(".md").write_text(table(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
