"""Simulator speed: full steps (observation + neighbourhoods + random actions + step) on
dgn20 at 20/40/60 packets and batch 1..1024, pinned to one core, for both engines, against
the original code's loop (:class:`dgn_routing.tools.bench.OriginalLoop`) measured in the same run;
the same loop without NumPy in its per-packet path (``PythonOnlyLoop``, faster) and the
project's richer reference loop are further rows. Also: Cogentco at 400 packets, the rows with
relation codes beside the plain ones, memory
as steps grow, and the compiled engine's compile time and first-call cost (fresh processes).

    python benchmarks/bench_sim.py [--out benchmarks/results/sim.json] [--min-seconds 1.0]

Writes the JSON and a markdown table next to it (``sim.md``).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(var, "1")

from dgn_routing.core.observation import ObsSpec  # noqa: E402
from dgn_routing.core.sim import Scenario  # noqa: E402
from dgn_routing.core.topology import dgn20, load_topology  # noqa: E402
from dgn_routing.tools.bench import PythonOnlyLoop, bench_original, bench_reference, bench_sim  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
COGENTCO = REPO.parent / "shared" / "topologies" / "topology-zoo" / "Cogentco.graphml"
TARGETS = {"best_vs_original_60": 100.0, "batch1_vs_original_60": 5.0, "original_loop_60_at_least": 2e5,
           "cogentco_400_at_least": 1e7}

FIRST_CALL = """
import time; t0 = time.perf_counter()
from dgn_routing.core.sim import BatchedRoutingSim, Scenario
from dgn_routing.core.observation import observe
from dgn_routing.core.topology import dgn20
import numpy as np
sim = BatchedRoutingSim(dgn20(), Scenario(60), batch=4, seed=0, engine="compiled")
t1 = time.perf_counter(); observe(sim); t2 = time.perf_counter()
sim.step(np.zeros((4, 60), np.int64)); t3 = time.perf_counter()
observe(sim); sim.step(np.zeros((4, 60), np.int64)); t4 = time.perf_counter()
print(t1 - t0, t2 - t1, t3 - t2, t4 - t3)
"""


def first_call_costs() -> dict:
    """Seconds of the first observation and step in a fresh process, with an empty Numba
    cache (compile) and then with the cache it left (a later process's cost)."""
    out = {}
    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache)
        for label in ("empty_cache", "warm_cache"):
            text = subprocess.run([sys.executable, "-c", FIRST_CALL], env=env, capture_output=True, text=True,
                                  check=True).stdout.split()
            imports, obs, step, second = (float(x) for x in text)
            out[label] = {"import_and_setup_s": round(imports, 3), "first_observation_s": round(obs, 3),
                          "first_step_s": round(step, 3), "second_full_step_s": round(second, 6)}
    return out


def memory_growth(engine: str) -> dict:
    """Peak RSS after 200 and after 2000 full steps at 60 packets, batch 256."""
    code = f"""
import resource
from dgn_routing.tools.bench import bench_sim
from dgn_routing.core.sim import Scenario
from dgn_routing.core.topology import dgn20
rss = []
for steps in (200, 1800):
    bench_sim(dgn20(), Scenario(60), batch=256, steps=steps, min_seconds=0.0, engine={engine!r})
    rss.append(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)
print(*rss)
"""
    text = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    after_200, after_2000 = (float(x) for x in text)
    return {"peak_rss_mb_after_200_steps": round(after_200, 1), "peak_rss_mb_after_2000_steps": round(after_2000, 1)}


def keep_best(best: dict, key, result: dict) -> None:
    """Keep ``result`` under ``key`` if it is the fastest repeat so far."""
    if key not in best or result["packet_steps_per_s"] > best[key]["packet_steps_per_s"]:
        best[key] = result


def relations_rows(topo, cogentco, min_seconds: float) -> list[dict]:
    """Full steps observing relevance-first neighbourhoods with relation codes (the
    relations benchmark's rows), on both engines, beside the same step with the plain rows:
    what relating costs, in NumPy and compiled."""
    cases = [(topo, 60, 256, 3), (topo, 60, 256, 8)]
    if cogentco is not None:
        cases.append((cogentco, 300, 64, 3))
    rows = []
    for graph, packets, batch, k in cases:
        scenario = Scenario(packets, neighbours=k)
        related = ObsSpec.for_topology(graph, neighbours=k, neighbourhood="relevance", relations=True)
        plain = ObsSpec.for_topology(graph, neighbours=k)
        for engine in ("numpy", "compiled"):
            for label, spec in (("plain", plain), ("relations", related)):
                r = bench_sim(graph, scenario, batch=batch, steps=5, min_seconds=min_seconds, engine=engine, spec=spec)
                r.update(neighbours=k, rows=label)
                rows.append(r)
                print(f"  {graph.name} K={k} {engine:8s} {label:9s}: {r['packet_steps_per_s']:.3g}", file=sys.stderr)
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="benchmarks/results/sim.json")
    ap.add_argument("--min-seconds", type=float, default=1.0)
    ap.add_argument("--packets", default="20,40,60")
    ap.add_argument("--batches", default="1,4,16,64,256,1024")
    ap.add_argument("--repeats", type=int, default=3, help="interleaved repeats; the best of each is kept")
    args = ap.parse_args()
    costs = first_call_costs()  # before this process warms anything
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})  # one core
    topo = dgn20()
    rows, loops = [], {}
    for packets in map(int, args.packets.split(",")):
        scenario = Scenario(packets)
        best: dict[tuple[str, int], dict] = {}
        loop_best = {"original": 0.0, "python_only": 0.0, "reference": 0.0}
        # interleave the loops and the batched runs and keep each one's best repeat: the
        # machine's speed drifts over a minute, and a ratio of two numbers timed far apart
        # would measure the drift
        for _ in range(args.repeats):
            loop_best["original"] = max(loop_best["original"], bench_original(
                topo, packets, steps=50, min_seconds=args.min_seconds)["packet_steps_per_s"])
            loop_best["python_only"] = max(loop_best["python_only"], bench_original(
                topo, packets, steps=50, min_seconds=args.min_seconds, loop=PythonOnlyLoop)["packet_steps_per_s"])
            loop_best["reference"] = max(loop_best["reference"], bench_reference(
                topo, scenario, steps=50, min_seconds=args.min_seconds)["packet_steps_per_s"])
            for engine in ("numpy", "compiled"):
                for batch in map(int, args.batches.split(",")):
                    keep_best(best, (engine, batch), bench_sim(topo, scenario, batch=batch, steps=20,
                                                               min_seconds=args.min_seconds, engine=engine))
        loops[packets] = loop_best
        print(f"{packets} packets: original loop {loop_best['original']:.3g}, python-only loop "
              f"{loop_best['python_only']:.3g}, reference loop "
              f"{loop_best['reference']:.3g} packet-steps/s", file=sys.stderr)
        for (engine, batch), r in sorted(best.items()):
            r["vs_original_loop"] = r["packet_steps_per_s"] / loop_best["original"]
            r["vs_python_only_loop"] = r["packet_steps_per_s"] / loop_best["python_only"]
            r["vs_reference_loop"] = r["packet_steps_per_s"] / loop_best["reference"]
            r["repeats"] = args.repeats
            rows.append(r)
            print(f"  {engine:8s} batch {batch:5d}: {r['packet_steps_per_s']:.3g} packet-steps/s "
                  f"({r['vs_original_loop']:.1f}x the original loop), peak {r['peak_traced_mb']} MB", file=sys.stderr)
    cogentco = []
    if COGENTCO.exists():  # the Zoo copy, if you have it (not shipped)
        big = load_topology(str(COGENTCO), largest_component=True)
        best_big: dict[tuple[str, int], dict] = {}
        for _ in range(args.repeats):  # interleaved, the best of each kept, as for dgn20
            for engine in ("numpy", "compiled"):
                for batch in (1, 16, 64):
                    keep_best(best_big, (engine, batch), bench_sim(big, Scenario(400), batch=batch, steps=10,
                                                                   min_seconds=args.min_seconds, engine=engine))
        cogentco = list(best_big.values())
        for r in cogentco:
            print(f"  Cogentco {r['engine']:8s} batch {r['batch']}: {r['packet_steps_per_s']:.3g}", file=sys.stderr)
    relations = relations_rows(topo, big if COGENTCO.exists() else None, args.min_seconds)
    memory = {engine: memory_growth(engine) for engine in ("numpy", "compiled")}

    def at60(engine: str) -> list[dict]:
        return [r for r in rows if r["packets"] == 60 and r["engine"] == engine]

    summary = {}
    for engine in ("numpy", "compiled"):
        if at60(engine):
            top = max(at60(engine), key=lambda r: r["packet_steps_per_s"])
            one = next((r for r in at60(engine) if r["batch"] == 1), None)
            summary[engine] = {"best_batch": top["batch"], "best_packet_steps_per_s": top["packet_steps_per_s"],
                               "best_vs_original_loop": top["vs_original_loop"],
                               "best_vs_python_only_loop": top["vs_python_only_loop"],
                               "batch1_vs_original_loop": one and one["vs_original_loop"]}
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True,
                            text=True).stdout.strip()
    cog_best = max((r["packet_steps_per_s"] for r in cogentco if r["engine"] == "compiled"), default=None)
    c60 = summary.get("compiled", {})
    meets = {
        "original_loop_60_at_least_2e5": loops.get(60, {}).get("original", 0) >= TARGETS["original_loop_60_at_least"],
        "best_batch_at_least_100x_original_60":
            (c60.get("best_vs_original_loop") or 0) >= TARGETS["best_vs_original_60"],
        "batch1_at_least_5x_original_60": (c60.get("batch1_vs_original_loop") or 0) >= TARGETS["batch1_vs_original_60"],
        "cogentco_400_at_least_1e7": None if cog_best is None else cog_best >= TARGETS["cogentco_400_at_least"],
        "memory_flat": memory["compiled"]["peak_rss_mb_after_2000_steps"]
        <= 1.05 * memory["compiled"]["peak_rss_mb_after_200_steps"],
    }
    result = {
        "benchmark": "sim full step on dgn20, one core; best of interleaved repeats for loops and engines alike",
        "command": "python benchmarks/bench_sim.py " + " ".join(sys.argv[1:]),
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
        "commit": commit,
        "machine": {"python": platform.python_version(), "processor": platform.processor() or platform.machine(),
                    "cpus_used": 1},
        "loops_packet_steps_per_s": loops,
        "rows": rows,
        "cogentco_400": cogentco,
        "relations": relations,
        "memory": memory,
        "compiled_first_call": costs,
        "summary_60_packets": summary,
        "targets": TARGETS,
        "meets": meets,
        "process_peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    lines = [f"# Simulator speed ({result['date']}, commit {commit})", "", f"`{result['command']}`", "",
             "Full steps (observation, neighbourhoods, random actions, step) on dgn20, one core. Loops at "
             + ", ".join(f"{p} packets: original {v['original']:.3g}, python-only {v['python_only']:.3g}, "
                         f"reference {v['reference']:.3g}" for p, v in loops.items()) + " packet-steps/s.", "",
             "| packets | engine | batch | packet-steps/s | x original loop | x python-only loop | x reference loop "
             "| peak traced MB |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['packets']} | {r['engine']} | {r['batch']} | {r['packet_steps_per_s']:.3g} | "
                     f"{r['vs_original_loop']:.1f} | {r['vs_python_only_loop']:.1f} | {r['vs_reference_loop']:.1f} | "
                     f"{r['peak_traced_mb']} |")
    if cogentco:
        lines += ["", "Cogentco (197 routers), 400 packets:", "", "| engine | batch | packet-steps/s |",
                  "|---|---|---|"]
        lines += [f"| {r['engine']} | {r['batch']} | {r['packet_steps_per_s']:.3g} |" for r in cogentco]
    lines += ["", "Relevance-first neighbourhoods with relation codes, beside the plain rows (full steps):", "",
              "| topology | packets | batch | K | engine | rows | packet-steps/s | peak traced MB |",
              "|---|---|---|---|---|---|---|---|"]
    lines += [f"| {r['topology']} | {r['packets']} | {r['batch']} | {r['neighbours']} | {r['engine']} | {r['rows']} | "
              f"{r['packet_steps_per_s']:.3g} | {r['peak_traced_mb']} |" for r in relations]
    lines += ["", f"Compiled engine, first calls in a fresh process: {json.dumps(costs)}", "",
              f"Memory (peak RSS, batch 256, 60 packets): {json.dumps(memory)}", "",
              "Targets: " + ", ".join(f"{k}: {'n/a' if v is None else 'yes' if v else 'NO'}" for k, v in meets.items())]
    out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
