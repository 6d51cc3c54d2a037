"""Choose a general (any-degree) checkpoint on the validation networks, never the held-out ones.

Each candidate checkpoint runs on the 12 validation Topology Zoo networks of
:mod:`dgn_routing.core.zoo_split` (no network, snapshot or layer of an operator in the
held-out set) at packets = 2 x routers (at most 400), beside shortest-bl, on seeds apart from
the held-out evaluation's. The rule that picks, stated before any run: first the candidates
whose throughput is at least 0.97x shortest-bl's on every validation network (issue 15's
floor), if any; among them, the most networks better than shortest-bl in both delay and
throughput; ties by the lowest geometric-mean delay ratio.

    python benchmarks/select_general.py dgn:RUN_A/best dgn:RUN_A/final dgn:general ...

Writes benchmarks/results/select_general.json and .md.
"""

from __future__ import annotations

import argparse
import datetime
import json
import subprocess
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from functools import partial
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from dgn_routing.tools.evaluate import ScenarioSpec, against, evaluate  # noqa: E402
from dgn_routing.core.zoo_split import VALIDATION_RULE, split  # noqa: E402
from dgn_routing.learn.registry import read_sidecar  # noqa: E402

FLOOR = 0.97
FIRST_SEED = 3_000_000  # the held-out evaluation uses 2_000_000 on


def evaluate_network(net: dict, policies: list[str], seeds: int, steps: int, warmup: int) -> list[dict]:
    import torch

    torch.set_num_threads(1)
    spec = ScenarioSpec(net["path"], min(2 * net["routers"], 400))
    got = evaluate(policies, [spec], seeds=seeds, steps=steps, warmup=warmup, first_seed=FIRST_SEED)
    for r in got:
        r.update(network=net["name"], routers=net["routers"], max_degree=net["max_degree"])
    return got


def score(per_network: list[dict]) -> dict:
    ratios_d = np.array([v["delay_ratio"] for v in per_network])
    ratios_t = np.array([v["throughput_ratio"] for v in per_network])
    return {"worst_throughput_ratio": float(ratios_t.min()),
            "better_in_both": int(sum(v["better_in_both"] for v in per_network)),
            "geomean_delay_ratio": float(np.exp(np.log(ratios_d).mean()))}


def pick(scores: dict[str, dict]) -> str:
    """The rule of the module docstring."""
    floor_met = [c for c, s in scores.items() if s["worst_throughput_ratio"] >= FLOOR]
    pool = floor_met or list(scores)
    return min(pool, key=lambda c: (-scores[c]["better_in_both"], scores[c]["geomean_delay_ratio"]))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("candidates", nargs="+", help="checkpoints, dgn:PATH or a shipped dgn:NAME")
    ap.add_argument("--zoo", default=str(REPO.parent / "shared" / "topologies" / "topology-zoo"))
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--steps", type=int, default=800)
    ap.add_argument("--warmup", type=int, default=200)
    ap.add_argument("--jobs", type=int, default=2, help="networks evaluated at once, one thread each")
    ap.add_argument("--out", default="benchmarks/results/select_general")
    args = ap.parse_args()
    _, held, validation = split(Path(args.zoo))
    start = time.time()
    rows = []
    run = partial(evaluate_network, policies=["shortest-bl", *args.candidates], seeds=args.seeds,
                  steps=args.steps, warmup=args.warmup)
    with ProcessPoolExecutor(args.jobs) as pool:  # networks are independent; each keeps its seeds
        for net, got in zip(validation, pool.map(run, validation)):
            rows.extend(got)
            print(f"{net['name']} done ({time.time() - start:.0f} s)", file=sys.stderr, flush=True)

    per_candidate = {}
    for cand in args.candidates:
        per_network = []
        for net in validation:
            bl, m = (next(r for r in rows if r["network"] == net["name"] and r["policy"] == p)
                     for p in ("shortest-bl", cand))
            to_bl = against(m, bl)
            per_network.append({"network": net["name"], "delay_ratio": to_bl["delay_ratio"],
                                "throughput_ratio": to_bl["throughput_ratio"],
                                "better_in_both": to_bl["both"] == "better"})
        per_candidate[cand] = {"per_network": per_network, **score(per_network)}
    for cand in args.candidates:  # what each is: its training command, and which evaluation step
        sidecar = read_sidecar(cand.removeprefix("dgn:"))
        per_candidate[cand]["trained_by"] = sidecar.get("command", "")
        per_candidate[cand]["step"] = sidecar.get("metrics", {}).get("eval", {}).get("step")
    chosen = pick(per_candidate)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True,
                            text=True).stdout.strip()
    result = {"date": datetime.datetime.now().strftime("%Y-%m-%d %H:%M"), "commit": commit,
              "command": "python benchmarks/select_general.py " + " ".join(args.candidates),
              "validation_rule": VALIDATION_RULE, "validation": [n["name"] for n in validation],
              "held_out_never_run": [n["name"] for n in held], "seeds": args.seeds, "first_seed": FIRST_SEED,
              "steps": args.steps, "warmup": args.warmup, "floor": FLOOR, "chosen": chosen,
              "candidates": per_candidate, "rows": rows, "wall_s": round(time.time() - start, 1)}
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(result, indent=1) + "\n")
    names = [n["name"] for n in validation]
    lines = [f"# Choosing a general checkpoint on validation networks ({result['date']}, commit {commit})", "",
             f"`{result['command']}`", "",
             f"Validation: {VALIDATION_RULE} ({', '.join(names)}). Packets = 2 x routers (at most 400), "
             f"{args.seeds} seeds from {FIRST_SEED}, {args.steps} steps ({args.warmup} warm-up not counted). "
             "The held-out networks were not run. Rule: the throughput floor "
             f"({FLOOR}x shortest-bl's on every network) first, then most networks better in both, then the "
             "lowest geometric-mean delay ratio.", "",
             f"**Chosen: `{chosen}`.**", "",
             "| candidate | worst throughput ratio | better in both (of "
             f"{len(names)}) | geometric-mean delay ratio |", "|---|---|---|---|"]
    for cand, v in per_candidate.items():
        lines.append(f"| {cand} | {v['worst_throughput_ratio']:.3f} | {v['better_in_both']} | "
                     f"{v['geomean_delay_ratio']:.3f} |")
    lines += ["", "What each candidate is (its training command; the step of the evaluation it was saved at):", ""]
    lines += [f"- `{cand}`: `{v['trained_by']}` (step {v['step']})" for cand, v in per_candidate.items()]
    lines += ["", "Throughput ratio to shortest-bl, per network:", "",
              "| candidate | " + " | ".join(names) + " |", "|---" * (len(names) + 1) + "|"]
    for cand, v in per_candidate.items():
        lines.append(f"| {cand} | " + " | ".join(f"{x['throughput_ratio']:.3f}" for x in v["per_network"]) + " |")
    out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print(f"chosen: {chosen}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
