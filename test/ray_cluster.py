"""Run ``dgn-routing ARGS...`` against a Ray cluster of this machine, inside the network
namespace the caller made (only ``lo``), and say where its sockets listened.

    python test/ray_cluster.py NODES OUT.json [KILL_MEMBER] -- train ... --out RUN --backend ray

NODES 1: the CLI starts its own cluster (no ``--address``); NODES 2 or more: a
``ray.cluster_utils.Cluster`` of that many one-CPU nodes, whose address goes to the CLI
(``train``: as ``--address``; any other command, e.g. ``launch`` with a Ray trainer: as
``RAY_ADDRESS``, which its processes inherit).
OUT.json gets the exit status, the listening sockets while the cluster ran, the network
interfaces, and the nodes' addresses. KILL_MEMBER: that member's worker process is
SIGKILLed once RUN/generations.jsonl has a row (its pid is recorded in OUT.json)."""

import json
import os
import signal
import subprocess
import sys
import threading
from pathlib import Path


def listening() -> list[str]:
    out = subprocess.run(["ss", "-ltnuH"], capture_output=True, text=True, check=True).stdout
    return sorted({line.split()[4] for line in out.splitlines() if line.strip()})


def main() -> int:
    nodes, out_path, args = int(sys.argv[1]), sys.argv[2], sys.argv[sys.argv.index("--") + 1:]
    kill = int(sys.argv[3]) if sys.argv[3] != "--" else None
    run = Path(args[args.index("--out") + 1]) if "--out" in args else None
    import ray

    from dgn_routing.cli import main as cli

    cluster = None
    if nodes > 1:
        from ray.cluster_utils import Cluster

        cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "include_dashboard": False})
        for _ in range(nodes - 1):
            cluster.add_node(num_cpus=1)
        cluster.wait_for_nodes()
        if args[0] == "train":
            args = [*args, "--address", cluster.address]
        else:
            os.environ["RAY_ADDRESS"] = cluster.address
            ray.init(address=cluster.address, log_to_driver=False, logging_level="ERROR")  # (to list its nodes)
    sockets: set[str] = set()
    addresses: set[str] = set()
    done = threading.Event()
    killed: list[int] = []

    def watch() -> None:  # while the run goes on: every listening socket, every node's address
        while not done.wait(0.5):
            sockets.update(listening())
            if ray.is_initialized():
                addresses.update(n["NodeManagerAddress"] for n in ray.nodes())
                gens = run / "generations.jsonl" if kill is not None else None
                if gens is not None and not killed and gens.is_file() and gens.read_text().strip():
                    pid = ray.get(ray.get_actor(f"dgn-member-{kill}").pid.remote())
                    os.kill(pid, signal.SIGKILL)
                    killed.append(pid)

    threading.Thread(target=watch, daemon=True).start()
    try:
        code = cli(args)
    finally:
        done.set()
        links = subprocess.run(["ip", "-o", "link"], capture_output=True, text=True).stdout
        if cluster is not None:
            ray.shutdown()
            cluster.shutdown()
    with open(out_path, "w") as f:
        json.dump({"code": code, "listening": sorted(sockets), "addresses": sorted(addresses), "killed": killed,
                   "interfaces": [line.split(":")[1].strip() for line in links.splitlines()]}, f)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
