"""The any-degree model on held-out Topology Zoo networks (issue 15, part 1).

Picks the held-out set by a fixed rule before anything is evaluated: every Zoo network
whose largest component has 10 to 200 routers and a maximum degree of 3 to 20, sorted by
(max degree, routers, name), then 24 evenly spaced along that order
(:mod:`dgn_routing.core.zoo_split`). None of them is used in training (generated graphs) or
model selection (dgn20, or the split's validation networks). Each runs at packets = 2 x
routers (at most 400), 5 held-out seeds, against shortest-bl and the adaptive baseline;
``--previous`` adds an older checkpoint where it fits (a fixed-degree model refuses
networks above its degree: that is counted, not hidden).

    python benchmarks/eval_any_degree.py [--zoo DIR] [--previous dgn:PATH] [--steps 800]

Writes benchmarks/results/eval_any_degree.json and .md.
"""

from __future__ import annotations

import argparse
import datetime
import json
import subprocess
import sys
import time
from pathlib import Path


REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from dgn_routing.core.files import CheckpointError  # noqa: E402
from dgn_routing.tools.evaluate import ScenarioSpec, against, evaluate  # noqa: E402
from dgn_routing.core.zoo_split import RULE, split  # noqa: E402

def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--zoo", default=str(REPO.parent / "shared" / "topologies" / "topology-zoo"))
    ap.add_argument("--policy", default="dgn:general")
    ap.add_argument("--previous", default="", help="an older checkpoint (dgn:PATH) beside it, where it fits")
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--steps", type=int, default=800)
    ap.add_argument("--warmup", type=int, default=200)
    ap.add_argument("--out", default="benchmarks/results/eval_any_degree")
    args = ap.parse_args()
    candidates, chosen, _ = split(Path(args.zoo))
    policies = ["shortest-bl", "adaptive", args.policy] + ([args.previous] if args.previous else [])
    rows, refused = [], []
    start = time.time()
    for net in chosen:
        spec = ScenarioSpec(net["path"], min(2 * net["routers"], 400))
        for name in policies:
            try:
                got = evaluate([name], [spec], seeds=args.seeds, steps=args.steps, warmup=args.warmup)
            except CheckpointError as exc:
                refused.append({"network": net["name"], "policy": name, "why": str(exc)})
                continue
            for r in got:
                r.update(network=net["name"], max_degree=net["max_degree"], routers=net["routers"])
            rows.extend(got)
        print(f"{net['name']} done ({time.time() - start:.0f} s)", file=sys.stderr, flush=True)

    def cell(net: str, policy: str) -> dict | None:
        return next((r for r in rows if r["network"] == net and r["policy"] == policy), None)

    verdict = []
    for net in chosen:
        bl, ad, model = (cell(net["name"], p) for p in ("shortest-bl", "adaptive", args.policy))
        to_bl = against(model, bl)
        verdict.append({"network": net["name"], "delay_ratio": to_bl["delay_ratio"],
                        "throughput_ratio": to_bl["throughput_ratio"], "better_in_both": to_bl["both"] == "better",
                        "against_adaptive": against(model, ad)["both"]})
    better = sum(v["better_in_both"] for v in verdict)
    worst = min(v["throughput_ratio"] for v in verdict)
    vs_adaptive = {k: sum(v["against_adaptive"] == k for v in verdict) for k in ("better", "mixed", "worse")}
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True,
                            text=True).stdout.strip()
    result = {
        "date": datetime.datetime.now().strftime("%Y-%m-%d %H:%M"), "commit": commit,
        "command": "python benchmarks/eval_any_degree.py" + (f" --previous {args.previous}" if args.previous else "")
                   + (f" --steps {args.steps}" if args.steps != 800 else ""),
        "rule": RULE,
        "candidates": candidates, "chosen": [c["name"] for c in chosen],
        "seeds": args.seeds, "steps": args.steps, "warmup": args.warmup, "rows": rows, "refused": refused,
        "verdict": {"better_in_both_than_shortest_bl": better, "networks": len(chosen),
                    "worst_throughput_ratio": worst, "against_adaptive_in_both": vs_adaptive,
                    "per_network": verdict},
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(result, indent=1) + "\n")
    lines = [f"# {args.policy} on {len(chosen)} held-out Topology Zoo networks ({result['date']}, commit {commit})", "",
             f"`{result['command']}`", "",
             f"Held-out rule: {result['rule']} ({len(candidates)} candidates). Packets = 2 x routers (at most 400), "
             f"{args.seeds} seeds, {args.steps} steps ({args.warmup} warm-up not counted), 2 networks per seed; "
             "± is the 95% CI over seeds.", "",
             f"Better than shortest-bl in both delay and throughput on **{better} of {len(chosen)}**; the lowest "
             f"throughput ratio to shortest-bl is **{worst:.3f}**. Against the adaptive baseline: better in both on "
             f"{vs_adaptive['better']}, worse in both on {vs_adaptive['worse']}, mixed on {vs_adaptive['mixed']}.", "",
             "| network | routers | max degree | policy | mean delay | throughput |", "|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['network']} | {r['routers']} | {r['max_degree']} | {r['policy']} | "
                     f"{r['mean_delay']:.2f} ± {r['mean_delay_ci95']:.2f} | "
                     f"{r['throughput']:.3f} ± {r['throughput_ci95']:.3f} |")
    if refused:
        lines += ["", f"Refused ({len(refused)}): " + ", ".join(f"{x['policy']} on {x['network']}" for x in refused)]
    out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print(json.dumps(result["verdict"], indent=1)[:2000])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
