"""How to use both cores for a population (issue 4): the same evo-shared population of M
DGN members stepped (a) one member at a time with PyTorch on one thread, (b) one at a
time with PyTorch's two intra-op threads, (c) two worker threads (members concurrently,
PyTorch one thread each). Same seed, so all three do identical work (a test checks that
threads give the same run). Repeats are interleaved; the best wall time of each counts.

    python benchmarks/bench_evolution.py [--population 4] [--steps 150] [--repeats 2]

Writes benchmarks/results/evolution_parallel.json.
"""

from __future__ import annotations

import argparse
import json
import platform
import tempfile
import time
from dataclasses import replace
from pathlib import Path

from dgn_routing.learn.evolution import EvoConfig, train_population
from dgn_routing.learn.hparams import config_from

SETTINGS = {"sequential, torch 1 thread": (1, 1), "sequential, torch 2 threads": (1, 2), "2 worker threads": (2, 1)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--population", type=int, default=4)
    ap.add_argument("--steps", type=int, default=150)
    ap.add_argument("--packets", type=int, default=40)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--out", default="benchmarks/results/evolution_parallel.json")
    args = ap.parse_args()
    # learning starts at once and evaluation is left to the end, so the timing is the training loop
    dqn = config_from(packets=args.packets, steps=args.steps, learning_starts=10, eval_every=args.steps,
                      eval_steps=50, eval_envs=1)
    base = EvoConfig(algo="evo-shared", population=args.population, interval=1, episode_steps=50, dqn=dqn)
    best: dict[str, float] = {}
    for _ in range(args.repeats):
        for label, (workers, threads) in SETTINGS.items():
            evo = replace(base, workers=workers, dqn=replace(dqn, threads=threads))
            with tempfile.TemporaryDirectory() as tmp:
                t0 = time.perf_counter()
                train_population(evo, Path(tmp) / "run", progress=False)
                wall = time.perf_counter() - t0
            best[label] = min(best.get(label, float("inf")), wall)
            print(f"{label}: {wall:.1f} s", flush=True)
    ref = best["sequential, torch 1 thread"]
    member_steps = args.population * args.steps
    result = {
        "command": f"python benchmarks/bench_evolution.py --population {args.population} --steps {args.steps} "
                   f"--packets {args.packets} --repeats {args.repeats}",
        "machine": platform.processor() or platform.machine(),
        "population": args.population, "steps_per_member": args.steps, "packets": args.packets,
        "settings": {k: {"wall_s": round(v, 2), "member_steps_per_s": round(member_steps / v, 1),
                         "speedup_vs_one_at_a_time_1_thread": round(ref / v, 2)} for k, v in best.items()},
        "note": "processes were not tried: an evo-shared buffer would have to live in shared memory and the "
                "members' weights cross process boundaries every generation",
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result["settings"], indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
