"""Could communication help at all? The cheap ceiling first, then DGN (issue 15, part 3).

For each scenario, DQN is trained twice over: with the default observation, and with the
privileged competitor columns (``--competitors true``: per link, the load that lower-index
packets at either end would claim on it this step, and whether this packet's claim would
still fit). The columns are what a perfectly informed neighbourhood could tell a packet. If
DQN with them is not ahead of DQN without, there is nothing for communication to win in
that scenario, and no DGN training time is spent on it. Where there is, DGN (default
observation, its messages its only extra) is trained with the same budget and seeds, and
its verdict says whether it beats DQN and how much of the ceiling it reaches.

Scenario (a) of the issue: the original's information (``--observation original``: router
ids, and per link the far router, length and load; no distance or next-hop columns) on dgn20
at 40 and 60 packets, where CommNet is trained beside DGN and DQN. Scenario (b): equal-cost
paths, a 6 x 6 torus of equal lengths at 1.5 and 2 packets per router. Each run is evaluated
as the README's tables are (held-out seeds, ``dgn_routing.tools.evaluate``), beside
shortest-bl and the adaptive baseline.

    python benchmarks/communication.py [--steps 8000] [--train-seeds 3] [--jobs 2] [--scenarios a,b]

Runs already finished in --runs are reused (delete a folder to retrain it). A scenario not
run this time keeps its section from the last results file, with its own date and commit.
Writes
benchmarks/results/communication.json and communication.md.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
TORUS = "torus:rows=6,cols=6,length=2"
ORIGINAL = ["--observation", "original"]
# name -> (part of the issue, topology, packets, training arguments of every run, variants)
SCENARIOS = {
    "original-40": ("a", "dgn20", 40, ORIGINAL, ("dqn", "dqn+competitors", "commnet", "dgn")),
    "original-60": ("a", "dgn20", 60, ORIGINAL, ("dqn", "dqn+competitors", "commnet", "dgn")),
    "torus-54": ("b", TORUS, 54, [], ("dqn", "dqn+competitors", "dgn")),
    "torus-72": ("b", TORUS, 72, [], ("dqn", "dqn+competitors", "dgn")),
}
# name -> (algorithm, extra training arguments)
VARIANTS = {"dqn": ("dqn", []), "dqn+competitors": ("dqn", ["--competitors", "true"]), "commnet": ("commnet", []),
            "dgn": ("dgn", [])}
# the ceiling says "something to win" when the privileged DQN's delay is lower than the plain
# DQN's on every training seed by more than the evaluation's 95% CI half-widths together
RULE = ("ahead on every training seed in mean delay and in throughput, each by more than the two evaluation "
        "CIs' half-widths together (sections dated before 2026-12-24 04:50 were judged on delay alone). Both, "
        "because the packet count is fixed: by Little's law throughput x delay is the number of packets that "
        "get delivered, so a policy that strands packets shows a low delay and a low throughput, and the "
        "table's last column, throughput x delay / packets, says how many of them it keeps moving (1: all)")


def run_folder(runs: Path, scenario: str, variant: str, seed: int) -> Path:
    return runs / f"{scenario}-{variant}-s{seed}"


def run_wall(folder: Path) -> float:
    """A finished run's training wall time, from its log (so reused runs report it too)."""
    rows = (folder / "log.csv").read_text().splitlines()
    return float(dict(zip(rows[0].split(","), rows[-1].split(",")))["wall_s"])


def train_all(runs: Path, scenarios: list[str], steps: int, seeds: int, jobs: int) -> None:
    """Train every missing run of ``scenarios``, ``jobs`` at a time (one thread each)."""
    pending = []
    for sc in scenarios:
        _, topo, packets, common, variants = SCENARIOS[sc]
        for var in variants:
            algo, extra = VARIANTS[var]
            pending += [(run_folder(runs, sc, var, s), ["--algo", algo, "--topology", topo, "--packets", str(packets),
                                                         "--steps", str(steps), "--seed", str(s), *common, *extra])
                        for s in range(seeds)]
    train_runs(pending, jobs)


def train_runs(pending: list[tuple[Path, list[str]]], jobs: int, threads: int = 1) -> None:
    """Train each (folder, ``train`` arguments) whose folder has no summary yet, ``jobs`` at
    a time, ``threads`` each; a run's output goes to ``<folder>.log``."""
    pending = [(out, argv) for out, argv in pending if not (out / "summary.json").is_file()]
    procs = []
    while pending or procs:
        while pending and len(procs) < jobs:
            out, argv = pending.pop(0)
            out.parent.mkdir(parents=True, exist_ok=True)
            cmd = [sys.executable, "-m", "dgn_routing.cli", "train", *argv, "--eval-every", "1000",
                   "--threads", str(threads), "--out", str(out), "--quiet"]
            print("+", " ".join(cmd), file=sys.stderr)
            log = open(out.parent / f"{out.name}.log", "w")  # noqa: SIM115 - closed when the run ends
            procs.append((out.name, subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=dict(os.environ)),
                          time.time(), log))
        time.sleep(2)
        for item in list(procs):
            name, proc, t0, log = item
            if proc.poll() is not None:
                procs.remove(item)
                log.close()
                if proc.returncode:
                    raise SystemExit(f"{name}: training failed (exit {proc.returncode}), see {name}.log")
                print(f"{name}: done in {time.time() - t0:.0f} s", file=sys.stderr)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=8000)
    ap.add_argument("--train-seeds", type=int, default=3)
    ap.add_argument("--eval-seeds", type=int, default=5)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--scenarios", default="a,b",
                    help="the issue's parts to run (a, b or a,b), or scenarios by name (original-40,torus-54)")
    ap.add_argument("--runs", default="runs/communication")
    ap.add_argument("--results", default="benchmarks/results")
    args = ap.parse_args()
    parts = set(args.scenarios.split(","))
    if not parts or parts - {"a", "b"} - set(SCENARIOS):
        ap.error(f"--scenarios {args.scenarios!r}: name parts a and/or b, or scenarios of {', '.join(SCENARIOS)}")
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from dgn_routing.tools.evaluate import evaluate, parse_scenarios

    runs, out = Path(args.runs), Path(args.results)
    chosen = [sc for sc, spec in SCENARIOS.items() if spec[0] in parts or sc in parts]
    train_all(runs, chosen, args.steps, args.train_seeds, args.jobs)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True,
                            text=True).stdout.strip()
    command = (f"python benchmarks/communication.py --steps {args.steps} --train-seeds {args.train_seeds} "
               f"--eval-seeds {args.eval_seeds} --scenarios {args.scenarios}")
    date = datetime.datetime.now().strftime("%Y-%m-%d %H:%M")
    sections = previous_sections(out / "communication.json")
    for sc in chosen:
        _, topo, packets, _, variants = SCENARIOS[sc]
        names = {var: [f"dgn:{run_folder(runs, sc, var, s)}/best" for s in range(args.train_seeds)]
                 for var in variants}
        got = evaluate(["shortest-bl", "adaptive", *(n for var in variants for n in names[var])],
                       parse_scenarios(f"{topo}@{packets}"), seeds=args.eval_seeds)
        by = {r["policy"]: r for r in got}
        for r in got:
            r["policy"] = r["policy"].replace(f"dgn:{args.runs}/", "")
        side = {var: [by[n] for n in names[var]] for var in variants}
        walls = {var: round(float(np.mean([run_wall(run_folder(runs, sc, var, s)) for s in range(args.train_seeds)])))
                 for var in variants}
        sections[sc] = {"date": date, "commit": commit, "command": command, "steps": args.steps,
                        "train_seeds": args.train_seeds, "eval_seeds": args.eval_seeds, "jobs": args.jobs,
                        "train_wall_s": walls,
                        **verdicts(side), "rows": got}
    result = {"rule": RULE, "scenarios": sections}
    (out / "communication.json").write_text(json.dumps(result, indent=2, default=float) + "\n")
    (out / "communication.md").write_text(render(result))
    print((out / "communication.md").read_text())
    return 0


def previous_sections(path: Path) -> dict:
    """The scenarios of the last results file (its older layout: one date for all)."""
    if not path.is_file():
        return {}
    old = json.loads(path.read_text())
    if "scenarios" in old:
        return old["scenarios"]
    m = re.search(r"--steps (\d+) --train-seeds (\d+) --eval-seeds (\d+)", old["command"])
    steps, train_seeds, eval_seeds = (int(x) for x in m.groups())
    sections = {}
    for sc, v in old["verdicts"].items():
        walls = {var: round(float(np.mean([w for name, w in old["train_wall_s"].items()
                                           if name.startswith(f"{sc}-{var}-s")])))
                 for var in SCENARIOS[sc][4]}
        rows = [{**r, "policy": r["policy"].replace("dgn:runs/communication/", "")} for r in old["rows"]
                if r["scenario"] == sc]
        sections[sc] = {"date": old["date"], "commit": old["commit"], "command": old["command"], "steps": steps,
                        "train_seeds": train_seeds, "eval_seeds": eval_seeds, "train_wall_s": walls,
                        "ceiling": {"ahead": v["something_to_win"], "delay_gain": v["delay_gain_of_privileged"],
                                    "throughput_gain": v["throughput_gain_of_privileged"], "verdict": v["verdict"]},
                        "dgn": {"ahead": v["dgn_ahead_of_dqn"], "delay_gain": v["delay_gain_of_dgn"],
                                "throughput_gain": v["throughput_gain_of_dgn"],
                                "share_of_ceiling": v["share_of_ceiling_reached"], "verdict": v["dgn_verdict"]},
                        "rows": rows}
    return sections


def verdicts(side: dict[str, list[dict]]) -> dict:
    """The ceiling's verdict (privileged DQN against DQN), then each communicating model's
    (against DQN, and its share of the ceiling's gain)."""
    ahead, gain, more, split = compare(side["dqn"], side["dqn+competitors"])
    out = {"ceiling": {
        "ahead": bool(ahead), "delay_gain": round(gain, 4), "throughput_gain": round(more, 4),
        # the size is said with the verdict: a clear gain can still be a small one
        "verdict": (f"the privileged DQN is ahead on every training seed, by {gain:.1%} in delay and {more:.1%} "
                    "in throughput: there is something to win, and that is its size. Perfect knowledge of the "
                    "other packets' claims is worth this much over DQN here: what messages that carry them "
                    "could bring (coordination beyond them, packets changing their plans together, is not "
                    "bounded by this)"
                    if ahead else
                    f"the privileged DQN is not ahead on every training seed by the rule ({gain:+.1%} delay, "
                    f"{more:+.1%} throughput on average): by this rule, perfect knowledge of the other packets' "
                    "claims gives no measurable gain here for messages to win" + split)}}
    for var in ("commnet", "dgn"):
        if var not in side:
            continue
        m_ahead, m_gain, m_more, m_split = compare(side["dqn"], side[var])
        # a share of the ceiling's gain only where the ceiling gained (in both measures)
        reached = m_gain / gain if ahead else None
        share = f", {reached:.0%} of the privileged DQN's delay gain" if reached is not None else ""
        name = {"dgn": "DGN", "commnet": "CommNet"}[var]
        out[var] = {
            "ahead": bool(m_ahead), "delay_gain": round(m_gain, 4), "throughput_gain": round(m_more, 4),
            "share_of_ceiling": None if reached is None else round(float(reached), 3),
            "verdict": (f"{name} is ahead of DQN on every training seed, by {m_gain:.1%} in delay and "
                        f"{m_more:+.1%} in throughput{share}"
                        if m_ahead else
                        f"{name} is not clearly ahead of DQN ({m_gain:+.1%} delay, {m_more:+.1%} throughput{share})"
                        + (": its messages did not win what the ceiling says there is" if ahead else "")
                        + m_split)}
    return out


def compare(base: list[dict], other: list[dict]) -> tuple[bool, float, float, str]:
    """Whether ``other`` is ahead of ``base`` on every training seed (paired by seed) by the
    rule, in delay and in throughput; its mean gains in both; and, where the two measures
    disagree on every seed, a sentence that says so (else ""). ``base`` is DQN's runs."""
    def by_rule(b: dict, o: dict, key: str, sign: float) -> int:
        """1: ``o`` ahead of ``b`` in ``key`` by the rule, -1: behind by it, 0: neither."""
        diff, ci = sign * (o[key] - b[key]), b[f"{key}_ci95"] + o[f"{key}_ci95"]
        return 1 if diff > ci else (-1 if diff < -ci else 0)

    delay = [by_rule(b, o, "mean_delay", -1.0) for b, o in zip(base, other)]
    thru = [by_rule(b, o, "throughput", 1.0) for b, o in zip(base, other)]
    ahead = all(d == 1 and t == 1 for d, t in zip(delay, thru))
    gain = 1 - np.mean([o["mean_delay"] for o in other]) / np.mean([b["mean_delay"] for b in base])
    more = np.mean([o["throughput"] for o in other]) / np.mean([b["throughput"] for b in base]) - 1
    split = ""
    if all(t == 1 for t in thru) and all(d == -1 for d in delay):
        split = ("; the measures disagree: it delivers more on every seed, at a higher delay, because DQN "
                 "strands packets (the last column)")
    elif all(d == 1 for d in delay) and all(t == -1 for t in thru):
        split = ("; the measures disagree: its delay is lower on every seed and so is its throughput, "
                 "because it strands packets (the last column)")
    return ahead, float(gain), float(more), split


def render(result: dict) -> str:
    lines = ["# Could communication help?", "",
             "Each scenario: DQN trained with its observation and with the privileged competitor columns "
             "(`--competitors true`), and the communicating models with the same observation, steps and training "
             "seeds; each run's best checkpoint is evaluated on held-out seeds (3000 steps, 500 warm-up, 2 networks "
             "each; ± = 95% CI over seeds). Verdict rule: " + result["rule"] + ".", ""]
    for sc, v in result["scenarios"].items():
        part, topo, packets, common, _ = SCENARIOS[sc]
        lines += [f"## ({part}) {sc}: {topo}, {packets} packets" + (f", `{' '.join(common)}`" if common else ""), "",
                  f"{v['date']}, commit {v['commit']}: `{v['command']}` ({v['steps']} steps, {v['train_seeds']} "
                  f"training seeds, {v['eval_seeds']} evaluation seeds).", "",
                  f"Training wall time, mean per run (its own log; {v.get('jobs', 2)} run(s) at a time, one "
                  "thread each): "
                  + ", ".join(f"{var} {w} s" for var, w in v["train_wall_s"].items()) + ".", "",
                  f"**Ceiling:** {v['ceiling']['verdict']}.", ""]
        lines += [f"**{name}:** {v[var]['verdict']}." for var, name in (("commnet", "CommNet"), ("dgn", "DGN"))
                  if var in v]
        lines += ["", "| policy | mean delay | throughput | throughput x delay / packets |", "|---|---|---|---|"]
        lines += [f"| {r['policy']} | {r['mean_delay']:.2f} ± {r['mean_delay_ci95']:.2f} | "
                  f"{r['throughput']:.3f} ± {r['throughput_ci95']:.3f} | "
                  f"{r['throughput'] * r['mean_delay'] / packets:.2f} |" for r in v["rows"]]
        lines.append("")
    missing = [sc for sc in SCENARIOS if sc not in result["scenarios"]]
    if missing:  # said, so a reader does not take a missing scenario for a silent one
        lines += ["## Not run yet", ""]
        lines += [f"- ({SCENARIOS[sc][0]}) {sc}: `python benchmarks/communication.py --scenarios {sc}`"
                  for sc in missing]
        lines.append("")
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())
