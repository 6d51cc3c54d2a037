"""Population training: local threads against Ray (issue 16), side by side in one run.

For M = 4 and 8 members of ``--algo`` (default both evo-independent and evo-shared), the
same seeded population is trained (a) locally, two worker threads (what the local backend
reaches today), (b) on Ray, one node of this machine's two CPUs, (c) on Ray, two nodes of
one CPU each (``ray.cluster_utils.Cluster``). Reported: member-steps/s of the training
loop (actor start-up left out, and given), the driver's time in the evolutionary steps per
generation, and the bytes moved between members and driver per generation.

Every Ray cluster here stays on loopback: the script re-runs itself in a new network
namespace with only ``lo`` up (``unshare -n``, as the tests do).

    python benchmarks/bench_population.py [--steps 100] [--algos evo-independent,evo-shared]

Writes benchmarks/results/population.json.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from dgn_routing.learn.evolution import EvoConfig, train_population
from dgn_routing.learn.hparams import config_from


def only_loopback() -> bool:
    links = subprocess.run(["ip", "-o", "link"], capture_output=True, text=True).stdout.splitlines()
    return [line.split(":")[1].strip() for line in links] == ["lo"]


def one_run(evo: EvoConfig, setting: str) -> dict:
    import ray

    cluster = None
    address = None
    if setting == "ray, 1 node x 2 CPUs":
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, logging_level="ERROR")
    elif setting == "ray, 2 nodes x 1 CPU":
        from ray.cluster_utils import Cluster

        cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "include_dashboard": False})
        cluster.add_node(num_cpus=1)
        cluster.wait_for_nodes()
        address = cluster.address
    backend = "local" if setting.startswith("local") else "ray"
    try:
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            result = train_population(evo, Path(tmp) / "run", progress=False, backend=backend, address=address,
                                      log=lambda _: None)
            wall = time.perf_counter() - t0
    finally:
        if ray.is_initialized():
            ray.shutdown()
        if cluster is not None:
            cluster.shutdown()
    b = result.backend
    gens = max(len(result.generations), 1)
    loop = wall - b["startup_s"]
    member_steps = evo.population * evo.dqn.steps
    return {"wall_s": round(wall, 2), "actor_startup_s": b["startup_s"],
            "member_steps_per_s": round(member_steps / loop, 1), "nodes": len(b["nodes"]),
            "evolve_ms_per_generation": round(1000 * b["evolve_s"] / gens, 2),
            "bytes_moved_per_generation": int(b["bytes_moved"] / gens)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--packets", type=int, default=40)
    ap.add_argument("--algos", default="evo-independent,evo-shared")
    ap.add_argument("--populations", default="4,8")
    ap.add_argument("--out", default="benchmarks/results/population.json")
    args = ap.parse_args()
    if not only_loopback():  # again, in a namespace of loopback alone
        inner = 'ip link set lo up && exec "$0" "$@"'
        return subprocess.run(["unshare", "-n", "sh", "-c", inner, sys.executable, *sys.argv],
                              env={**os.environ, "RAY_USAGE_STATS_ENABLED": "0"}).returncode
    # learning from the start, one evaluation at the end: the timing is the training loop's
    dqn = config_from(packets=args.packets, steps=args.steps, learning_starts=10, eval_every=args.steps,
                      eval_steps=50, eval_envs=1, threads=1)
    settings = ["local, 2 worker threads", "ray, 1 node x 2 CPUs", "ray, 2 nodes x 1 CPU"]
    rows = []
    for algo in args.algos.split(","):
        for m in (int(x) for x in args.populations.split(",")):
            evo = EvoConfig(algo=algo, population=m, interval=1, episode_steps=25, workers=2, dqn=dqn)
            for setting in settings:
                row = {"algo": algo, "population": m, "setting": setting, **one_run(evo, setting)}
                print(json.dumps(row), flush=True)
                rows.append(row)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    result = {
        "date": datetime.date.today().isoformat(), "commit": commit,
        "command": f"python benchmarks/bench_population.py --steps {args.steps} --packets {args.packets} "
                   f"--algos {args.algos} --populations {args.populations}",
        "machine": f"{platform.machine()}, {os.cpu_count()} CPUs", "steps_per_member": args.steps,
        "generation_steps": 25, "rows": rows,
        "notes": "member_steps_per_s leaves out the actors' start-up (actor_startup_s); bytes moved: the best "
                 "member's sub-modules to each member that takes them, the evaluated member's weights to the "
                 "driver, and (evo-shared) every member's steps to every other member's copy of the buffer",
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
