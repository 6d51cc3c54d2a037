"""Relation-aware communication: the ablation of issue 15, part 2.

DGN is trained on dgn20 with the default observation, with and without relations
(``--neighbourhood relevance --relations true``: the packets that compete for a router's
links come first in the neighbourhood, and each neighbour's relation to the packet is added
to its key and value), at K = 3 and 8 neighbours; at K = 3 also with the relevance-first
neighbourhood alone, to tell the two changes apart. Same steps and training seeds for
every variant; each run's best checkpoint is evaluated as the README's tables are (held-out
seeds, ``dgn_routing.tools.evaluate``), beside shortest-bl, the adaptive baseline and the
shipped ``dgn:dgn20``.

    python benchmarks/relations.py [--packets 60] [--steps 8000] [--train-seeds 2] [--jobs 2]
                                   [--variants k3,k3+relations,...] [--train-only] [--threads 1]

Runs already finished in --runs are reused, so the variants can be trained apart
(``--train-only``) and evaluated together. Writes benchmarks/results/relations.json and
relations.md.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import subprocess
from pathlib import Path

import numpy as np
from communication import REPO, compare, run_wall, train_runs

RELATIONS = ["--neighbourhood", "relevance", "--relations", "true"]
# name -> extra training arguments (every variant is DGN)
VARIANTS = {"k3": ["--neighbours", "3"], "k3+relevance": ["--neighbours", "3", "--neighbourhood", "relevance"],
            "k3+relations": ["--neighbours", "3", *RELATIONS], "k8": ["--neighbours", "8"],
            "k8+relations": ["--neighbours", "8", *RELATIONS]}
# communication.RULE's test (communication.compare), said of a variant, not of the privileged DQN
RULE = "the variant ahead on every training seed, by more than the two evaluation CIs' half-widths together"
# (variant, against): each verdict says whether the first is ahead of the second by the rule
VERDICTS = [("k3+relations", "k3"), ("k8+relations", "k8"), ("k3+relevance", "k3"), ("k3+relations", "k3+relevance"),
            ("k8", "k3"), ("k8+relations", "k3+relations")]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--packets", type=int, default=60)
    ap.add_argument("--steps", type=int, default=8000)
    ap.add_argument("--train-seeds", type=int, default=2)
    ap.add_argument("--eval-seeds", type=int, default=5)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--runs", default="runs/relations")
    ap.add_argument("--results", default="benchmarks/results")
    ap.add_argument("--variants", default=",".join(VARIANTS), help="a comma list of " + ", ".join(VARIANTS))
    ap.add_argument("--train-only", action="store_true", help="train the missing runs and stop")
    ap.add_argument("--threads", type=int, default=1, help="threads of each training run")
    args = ap.parse_args()
    chosen = {var: VARIANTS[var] for var in args.variants.split(",") if var in VARIANTS}
    if len(chosen) != len(args.variants.split(",")):
        ap.error(f"--variants {args.variants!r}: choose from {', '.join(VARIANTS)}")
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from dgn_routing.tools.evaluate import evaluate, parse_scenarios

    runs = Path(args.runs)

    def folder(var: str, seed: int) -> Path:
        return runs / f"dgn20-{args.packets}-{var}-s{seed}"

    train_runs([(folder(var, s), ["--algo", "dgn", "--topology", "dgn20", "--packets", str(args.packets),
                                  "--steps", str(args.steps), "--seed", str(s), *extra])
                for s in range(args.train_seeds) for var, extra in chosen.items()], args.jobs, args.threads)
    if args.train_only:
        return 0
    names = {var: [f"dgn:{folder(var, s)}/best" for s in range(args.train_seeds)] for var in chosen}
    # a policy's neighbourhood size is its own (the checkpoint's spec), whatever the scenario says
    got = evaluate(["shortest-bl", "adaptive", "dgn:dgn20", *(n for var in chosen for n in names[var])],
                   parse_scenarios(f"dgn20@{args.packets}"), seeds=args.eval_seeds)
    by = {r["policy"]: r for r in got}
    side = {var: [by[n] for n in names[var]] for var in chosen}
    verdicts = []
    for var, base in (pair for pair in VERDICTS if set(pair) <= set(chosen)):
        ahead, gain, more = compare(side[base], side[var])
        verdicts.append({"variant": var, "against": base, "ahead": bool(ahead), "delay_gain": round(gain, 4),
                         "throughput_gain": round(more, 4)})
    bl = by["shortest-bl"]["mean_delay"]
    best = min(chosen, key=lambda v: np.mean([r["mean_delay"] for r in side[v]]))
    for r in got:
        r["policy"] = r["policy"].replace(f"dgn:{args.runs}/", "")
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True,
                            text=True).stdout.strip()
    result = {
        "date": datetime.datetime.now().strftime("%Y-%m-%d %H:%M"), "commit": commit,
        "command": f"python benchmarks/relations.py --packets {args.packets} --steps {args.steps} "
                   f"--train-seeds {args.train_seeds} --eval-seeds {args.eval_seeds} --variants {args.variants}",
        "rule": RULE,
        "train_wall_s": {var: round(float(np.mean([run_wall(folder(var, s)) for s in range(args.train_seeds)])))
                         for var in chosen},
        "verdicts": verdicts,
        "best_variant": best,
        "best_delay_vs_shortest_bl": round(float(np.mean([r["mean_delay"] for r in side[best]]) / bl), 4),
        "best_delay_vs_adaptive": round(float(np.mean([r["mean_delay"] for r in side[best]])
                                              / by["adaptive"]["mean_delay"]), 4),
        "rows": got,
        "not_run": [var for var in VARIANTS if var not in chosen],
    }
    out = Path(args.results)
    (out / "relations.json").write_text(json.dumps(result, indent=2, default=float) + "\n")
    (out / "relations.md").write_text(render(result, args))
    print((out / "relations.md").read_text())
    return 0


def render(result: dict, args) -> str:
    lines = [f"# Relation-aware communication, DGN on dgn20 at {args.packets} packets "
             f"({result['date']}, commit {result['commit']})", "", f"`{result['command']}`", "",
             f"DGN trained {args.steps} steps ({args.train_seeds} training seeds) in each variant: `k3`/`k8` the "
             "first K neighbours by index (today's DGN); `+relevance` the packets that compete for my links first; "
             "`+relations` that neighbourhood and each neighbour's relation code added to its key and value. Each "
             f"run's best checkpoint is evaluated on {args.eval_seeds} held-out seeds (3000 steps, 500 warm-up, 2 "
             "networks each; ± = 95% CI over seeds). Verdict rule: " + result["rule"] + ".", "",
             "Training wall time, mean per run (its own log; runs trained side by side, so each figure depends on "
             "what ran beside it): "
             + ", ".join(f"{v} {w} s" for v, w in result["train_wall_s"].items()) + ".", "",
             f"Best variant by mean delay: `{result['best_variant']}`, at {result['best_delay_vs_shortest_bl']:.3f}x "
             f"shortest-bl's delay and {result['best_delay_vs_adaptive']:.3f}x the adaptive baseline's.", "",
             "| variant | against | ahead by the rule | delay gain | throughput gain |", "|---|---|---|---|---|"]
    lines += [f"| {v['variant']} | {v['against']} | {'yes' if v['ahead'] else 'no'} | {v['delay_gain']:+.1%} | "
              f"{v['throughput_gain']:+.1%} |" for v in result["verdicts"]]
    lines += ["", "| policy | mean delay | throughput |", "|---|---|---|"]
    lines += [f"| {r['policy']} | {r['mean_delay']:.2f} ± {r['mean_delay_ci95']:.2f} | "
              f"{r['throughput']:.3f} ± {r['throughput_ci95']:.3f} |" for r in result["rows"]]
    if result["not_run"]:  # said, so a missing variant is not read as a silent verdict
        lines += ["", "Not run in this file: " + ", ".join(f"`{v}`" for v in result["not_run"])
                  + f": `python benchmarks/relations.py --packets {args.packets} --train-seeds {args.train_seeds} "
                  f"--variants {','.join(VARIANTS)}` runs them beside these (finished runs are reused)."]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    raise SystemExit(main())
