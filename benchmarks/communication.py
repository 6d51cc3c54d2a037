"""Could communication help at all? The cheap ceiling first, then DGN (issue 15, part 3).

For each scenario, DQN is trained twice over: with the default observation, and with the
privileged competitor columns (``--competitors true``: per link, the load that lower-index
packets at either end would claim on it this step, and whether this packet's claim would
still fit). The columns are what a perfectly informed neighbourhood could tell a packet. If
DQN with them is not ahead of DQN without, there is nothing for communication to win in
that scenario, and no DGN training time is spent on it. Where there is, DGN (default
observation, its messages its only extra) is trained with the same budget and seeds, and
its verdict says whether it beats DQN and how much of the ceiling it reaches.

Scenario (b) of the issue: equal-cost paths, a 6 x 6 torus of equal lengths at 1.5 and 2
packets per router. Each run is evaluated as the README's tables are (held-out seeds,
``dgn_routing.tools.evaluate``), beside shortest-bl and the adaptive baseline.

    python benchmarks/communication.py [--steps 8000] [--train-seeds 3] [--jobs 2]

Runs already finished in --runs are reused (delete a folder to retrain it). Writes
benchmarks/results/communication.json and communication.md.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
TORUS = "torus:rows=6,cols=6,length=2"
SCENARIOS = {"torus-54": (TORUS, 54), "torus-72": (TORUS, 72)}
# name -> (algorithm, extra training arguments)
VARIANTS = {"dqn": ("dqn", []), "dqn+competitors": ("dqn", ["--competitors", "true"]), "dgn": ("dgn", [])}
# the ceiling says "something to win" when the privileged DQN's delay is lower than the plain
# DQN's on every training seed by more than the evaluation's 95% CI half-widths together
RULE = ("privileged ahead on every training seed, by more than the two evaluation CIs' half-widths together")


def run_folder(runs: Path, scenario: str, variant: str, seed: int) -> Path:
    return runs / f"{scenario}-{variant}-s{seed}"


def run_wall(folder: Path) -> float:
    """A finished run's training wall time, from its log (so reused runs report it too)."""
    rows = (folder / "log.csv").read_text().splitlines()
    return float(dict(zip(rows[0].split(","), rows[-1].split(",")))["wall_s"])


def train_all(runs: Path, steps: int, seeds: int, jobs: int) -> None:
    """Train every missing run, ``jobs`` at a time (one thread each)."""
    pending = [(sc, var, s) for sc in SCENARIOS for var in VARIANTS for s in range(seeds)
               if not (run_folder(runs, sc, var, s) / "summary.json").is_file()]
    procs = []
    runs.mkdir(parents=True, exist_ok=True)
    while pending or procs:
        while pending and len(procs) < jobs:
            sc, var, s = pending.pop(0)
            topo, packets = SCENARIOS[sc]
            out = run_folder(runs, sc, var, s)
            algo, extra = VARIANTS[var]
            cmd = [sys.executable, "-m", "dgn_routing.cli", "train", "--algo", algo, "--topology", topo,
                   "--packets", str(packets), "--steps", str(steps), "--seed", str(s), "--eval-every", "1000",
                   "--threads", "1", "--out", str(out), "--quiet", *extra]
            print("+", " ".join(cmd), file=sys.stderr)
            log = open(runs / f"{out.name}.log", "w")  # noqa: SIM115 - closed when the run ends
            procs.append((out.name, subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=dict(os.environ)),
                          time.time(), log))
        time.sleep(2)
        for item in list(procs):
            name, proc, t0, log = item
            if proc.poll() is not None:
                procs.remove(item)
                log.close()
                if proc.returncode:
                    raise SystemExit(f"{name}: training failed (exit {proc.returncode}), see {runs / name}.log")
                print(f"{name}: done in {time.time() - t0:.0f} s", file=sys.stderr)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=8000)
    ap.add_argument("--train-seeds", type=int, default=3)
    ap.add_argument("--eval-seeds", type=int, default=5)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--runs", default="runs/communication")
    ap.add_argument("--results", default="benchmarks/results")
    args = ap.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from dgn_routing.tools.evaluate import evaluate, parse_scenarios

    runs = Path(args.runs)
    train_all(runs, args.steps, args.train_seeds, args.jobs)
    walls = {run_folder(runs, sc, var, s).name: run_wall(run_folder(runs, sc, var, s))
             for sc in SCENARIOS for var in VARIANTS for s in range(args.train_seeds)}
    rows, verdicts = [], {}
    for sc, (topo, packets) in SCENARIOS.items():
        policies = ["shortest-bl", "adaptive"] + [f"dgn:{run_folder(runs, sc, var, s)}/best"
                                                  for var in VARIANTS for s in range(args.train_seeds)]
        got = evaluate(policies, parse_scenarios(f"{topo}@{packets}"), seeds=args.eval_seeds)
        by = {r["policy"]: r for r in got}
        for r in got:
            r["scenario"] = sc
        rows += got

        def side(var):
            return [by[f"dgn:{run_folder(runs, sc, var, s)}/best"] for s in range(args.train_seeds)]

        plain, oracle, dgn = side("dqn"), side("dqn+competitors"), side("dgn")
        ahead, gain, more = compare(plain, oracle)
        dgn_ahead, dgn_gain, dgn_more = compare(plain, dgn)
        reached = dgn_gain / gain if gain > 0 else float("nan")
        verdicts[sc] = {
            "something_to_win": bool(ahead),
            "delay_gain_of_privileged": round(float(gain), 4),
            "throughput_gain_of_privileged": round(float(more), 4),
            # the size is said with the verdict: a clear gain can still be a small one
            "verdict": (f"the privileged DQN is ahead on every training seed, by {gain:.1%} in delay and {more:.1%} "
                        "in throughput: there is something to win, and that is its size. Perfect knowledge of the "
                        "other packets' claims is worth this much over DQN here: what messages that carry them "
                        "could bring (coordination beyond them, packets changing their plans together, is not "
                        "bounded by this)"
                        if ahead else
                        f"the privileged DQN is not ahead on every training seed by the rule ({gain:+.1%} delay, "
                        f"{more:+.1%} throughput on average): by this rule, perfect knowledge of the other packets' "
                        "claims gives no measurable gain here for messages to win"),
            "dgn_ahead_of_dqn": bool(dgn_ahead),
            "delay_gain_of_dgn": round(float(dgn_gain), 4),
            "throughput_gain_of_dgn": round(float(dgn_more), 4),
            "share_of_ceiling_reached": round(float(reached), 3),
            "dgn_verdict": (f"DGN is ahead of DQN on every training seed, by {dgn_gain:.1%} in delay and "
                            f"{dgn_more:+.1%} in throughput ({reached:.0%} of the privileged DQN's gain)"
                            if dgn_ahead else
                            f"DGN is not clearly ahead of DQN ({dgn_gain:+.1%} delay, {dgn_more:+.1%} throughput, "
                            f"{reached:.0%} of the privileged DQN's gain)"
                            + (": its messages did not win what the ceiling says there is" if ahead else "")),
        }
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True,
                            text=True).stdout.strip()
    result = {"date": datetime.datetime.now().strftime("%Y-%m-%d %H:%M"), "commit": commit,
              "command": f"python benchmarks/communication.py --steps {args.steps} --train-seeds {args.train_seeds} "
                         f"--eval-seeds {args.eval_seeds}",
              "rule": RULE, "train_wall_s": walls, "verdicts": verdicts, "rows": rows}
    out = Path(args.results)
    (out / "communication.json").write_text(json.dumps(result, indent=2, default=float) + "\n")
    (out / "communication.md").write_text(render(result, args))
    print((out / "communication.md").read_text())
    return 0


def compare(base: list[dict], other: list[dict]) -> tuple[bool, float, float]:
    """Whether ``other`` is ahead of ``base`` on every training seed (paired by seed) by the
    rule, and its mean gains in delay and throughput."""
    ahead = all(b["mean_delay"] - o["mean_delay"] > b["mean_delay_ci95"] + o["mean_delay_ci95"]
                for b, o in zip(base, other))
    gain = 1 - np.mean([o["mean_delay"] for o in other]) / np.mean([b["mean_delay"] for b in base])
    more = np.mean([o["throughput"] for o in other]) / np.mean([b["throughput"] for b in base]) - 1
    return ahead, float(gain), float(more)


def render(result: dict, args) -> str:
    lines = [f"# Could communication help? ({result['date']}, commit {result['commit']})", "",
             f"`{result['command']}`", "",
             f"DQN trained {args.steps} steps ({args.train_seeds} training seeds) with the default observation and "
             "with the privileged competitor columns (`--competitors true`), and DGN with the default observation, "
             "the same steps and seeds; each run's best checkpoint is evaluated "
             f"on {args.eval_seeds} held-out seeds (3000 steps, 500 warm-up, 2 networks each; ± = 95% CI over "
             "seeds). Verdict rule: " + result["rule"] + ".", ""]
    if result["train_wall_s"]:
        walls = {var: [w for name, w in result["train_wall_s"].items()
                       if name.split("-", 2)[2].rsplit("-s", 1)[0] == var] for var in VARIANTS}
        lines += ["Training wall time, mean per run (its own log; two runs at a time, one thread each): " + ", ".join(
            f"{var} {np.mean(w):.0f} s" for var, w in walls.items() if w) + ".", ""]
    for sc, v in result["verdicts"].items():
        lines += [f"## {sc}: {SCENARIOS[sc][0]}, {SCENARIOS[sc][1]} packets", "", f"**Ceiling:** {v['verdict']}.", "",
                  f"**DGN:** {v['dgn_verdict']}.", "",
                  "| policy | mean delay | throughput |", "|---|---|---|"]
        for r in result["rows"]:
            if r["scenario"] == sc:
                name = r["policy"].replace(f"dgn:{args.runs}/", "")
                lines.append(f"| {name} | {r['mean_delay']:.2f} ± {r['mean_delay_ci95']:.2f} | "
                             f"{r['throughput']:.3f} ± {r['throughput_ci95']:.3f} |")
        lines.append("")
    lines += ["## Not run here", "",
              "- (a) the original's information (router ids, far router, length and load; no distance or next-hop "
              "columns) with DGN, DQN and CommNet: not run in this stop.", ""]
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())
