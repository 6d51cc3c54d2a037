"""The evolution experiment (``dgn-routing experiment evolution``): the seed's comparison re-run fairly.

Every variant trains on dgn20 at the same packet count, with the same DQN hyperparameters
(the tuned preset), the same held-out evaluation seeds, and **the same budget of
environment steps summed over all members**: a population of M members runs S simulator
steps each, the single DGN runs M x S. All evolutionary variants have the same M. Each run
is its own process (so its peak memory is its own) and gets the whole machine: the
population steps its members in two threads, the single DGN gives PyTorch two threads.

Resumable: a run whose ``summary.json`` exists is reused; delete its folder to redo it.
Writes ``evolution.md``, ``evolution.json`` and PNG plots under ``results``.
"""

from __future__ import annotations

import csv
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from ..core.metrics import mean_ci

__all__ = ["run_evolution_experiment", "EVOLUTION_VARIANTS"]

EVOLUTION_VARIANTS = ("dgn", "evo-independent", "evo-shared", "evo-mutation", "mapper-a2c")
EVALS_PER_RUN = 10


def _command(variant: str, seed: int, population: int, steps: int, packets: int, out: Path) -> list[str]:
    total = steps * population if variant == "dgn" else steps
    every = max(1, total // EVALS_PER_RUN)
    cmd = [sys.executable, "-m", "dgn_routing.cli", "train", "--algo", variant, "--packets", str(packets),
           "--steps", str(total), "--seed", str(seed), "--eval-every", str(every), "--out", str(out), "--quiet"]
    if variant == "dgn":
        return cmd + ["--threads", "2"]
    return cmd + ["--population", str(population), "--workers", "2"]


def _run(cmd: list[str], log_path: Path) -> dict:
    """Run one training process; its wall time and peak resident memory (wait4's rusage)."""
    t0 = time.perf_counter()
    with log_path.open("w") as log:
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=dict(os.environ))
        _, status, usage = os.wait4(proc.pid, 0)
    code = os.waitstatus_to_exitcode(status)
    if code != 0:
        raise RuntimeError(f"{' '.join(cmd)} exited {code}; see {log_path}")
    return {"wall_s": round(time.perf_counter() - t0, 1), "peak_rss_mb": round(usage.ru_maxrss / 1024, 1)}


def _ci(values: list[float]) -> tuple[float, float]:
    return mean_ci(np.asarray(values, float)) if values else (math.nan, math.nan)


def _history(folder: Path) -> list[dict]:
    with (folder / "log.csv").open() as f:
        return [{k: float(v) if v not in ("", "nan") else float("nan") for k, v in row.items()}
                for row in csv.DictReader(f)]


def run_evolution_experiment(variants: list[str], seeds: int, population: int, steps: int, packets: int,
                             runs: Path, results: Path, progress: bool = True) -> str:
    unknown = [v for v in variants if v not in EVOLUTION_VARIANTS]
    if unknown:
        raise ValueError(f"unknown variant(s) {unknown}; choose from {', '.join(EVOLUTION_VARIANTS)}")
    runs.mkdir(parents=True, exist_ok=True)
    results.mkdir(parents=True, exist_ok=True)
    jobs = [(v, s) for s in range(seeds) for v in variants]
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(jobs), desc="evolution experiment", unit="run", file=sys.stderr)
    for variant, seed in jobs:
        folder = runs / f"{variant}-s{seed}"
        if not (folder / "summary.json").is_file() or not (folder / "resources.json").is_file():
            if bar is not None:
                bar.set_postfix(run=folder.name)
            cmd = _command(variant, seed, population, steps, packets, folder)
            folder.mkdir(parents=True, exist_ok=True)
            res = _run(cmd, runs / f"{folder.name}.log")
            (folder / "resources.json").write_text(json.dumps({**res, "command": cmd[2:]}, indent=2) + "\n")
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    return _report(variants, seeds, population, steps, packets, runs, results)


def _report(variants, seeds, population, steps, packets, runs: Path, results: Path) -> str:
    data: dict[str, dict] = {}
    for v in variants:
        per_seed = []
        for s in range(seeds):
            folder = runs / f"{v}-s{s}"
            summary = json.loads((folder / "summary.json").read_text())
            res = json.loads((folder / "resources.json").read_text())
            per_seed.append({"seed": s, "history": _history(folder), "matched_at": summary["matched_at"],
                             "baseline": summary["baseline"], **res})
        data[v] = {"runs": per_seed}
    baseline = data[variants[0]]["runs"][0]["baseline"]
    rows = []
    for v in variants:
        rs = data[v]["runs"]
        matched = [r["matched_at"] for r in rs if r["matched_at"]]
        # "matched" includes an exact tie: an early greedy policy that makes shortest-bl's
        # decisions has its delay to the last digit; "beats" is strictly better on both
        beat = [b for b in (_first_beat(r["history"], baseline) for r in rs) if b]
        final_d = _ci([r["history"][-1]["delay"] for r in rs])
        final_t = _ci([r["history"][-1]["throughput"] for r in rs])
        entry = {
            "variant": v, "seeds_matched": len(matched), "seeds": len(rs),
            # a seed that never matched counts as not matched, and the mean is over those that did
            "match_env_steps": _ci([m["env_steps"] for m in matched]),
            "match_wall_s": _ci([m["wall_s"] for m in matched]),
            "seeds_beat": len(beat),
            "beat_env_steps": _ci([b["env_steps"] for b in beat]),
            "beat_wall_s": _ci([b["wall_s"] for b in beat]),
            "final_delay": final_d, "final_throughput": final_t,
            "env_steps": rs[0]["history"][-1]["env_steps"],
            "wall_s": _ci([r["history"][-1]["wall_s"] for r in rs]),
            "peak_rss_mb": max(r["peak_rss_mb"] for r in rs),
        }
        data[v]["summary"] = entry
        rows.append(entry)
    _plots(data, variants, baseline, results)
    md = _markdown(rows, data, variants, seeds, population, steps, packets, baseline)
    (results / "evolution.md").write_text(md)
    (results / "evolution.json").write_text(json.dumps(
        {"command": f"dgn-routing experiment evolution --seeds {seeds} --population {population} --steps {steps} "
                    f"--packets {packets}",
         "baseline_shortest_bl": {k: baseline[k] for k in ("mean_delay", "throughput")},
         "variants": {v: {"summary": data[v]["summary"],
                          "runs": [{k: r[k] for k in ("seed", "matched_at", "wall_s", "peak_rss_mb")} | {
                              "history": r["history"]} for r in data[v]["runs"]]} for v in variants}},
        indent=1) + "\n")
    return md


def _first_beat(history: list[dict], baseline: dict) -> dict | None:
    for row in history:
        if row["delay"] < baseline["mean_delay"] - 1e-9 and row["throughput"] > baseline["throughput"] + 1e-9:
            return row
    return None


def _fmt(pair: tuple[float, float], digits: int = 2) -> str:
    mean, half = pair
    if mean != mean:
        return "-"
    return f"{mean:.{digits}f} ± {half:.{digits}f}" if half == half else f"{mean:.{digits}f}"


def _markdown(rows, data, variants, seeds, population, steps, packets, baseline) -> str:
    lines = [
        "# Evolution experiment: single DGN vs MAPPER-style populations",
        "",
        f"Command: `dgn-routing experiment evolution --seeds {seeds} --population {population} --steps {steps} "
        f"--packets {packets}` (dgn20, {packets} packets, tuned DQN preset, {seeds} training seeds; every "
        f"population has M = {population} members of {steps} simulator steps; the single DGN runs "
        f"{population * steps} steps: the same environment steps in total). Evaluation: the current best member, "
        "greedy, on the held-out evaluation seeds every tenth of the run. ± is the 95% CI over training seeds.",
        "",
        f"Shortest path with bandwidth limit on the same evaluation traffic: delay {baseline['mean_delay']:.2f}, "
        f"throughput {baseline['throughput']:.3f}. \"Matched\" = delay at or below it *and* throughput at or above it.",
        "",
        "\"Beats\" = strictly lower delay *and* strictly higher throughput: an early greedy DGN that makes "
        "shortest-bl's own decisions ties it to the last digit, which counts as \"matched\".",
        "",
        "| variant | seeds matched | env steps to match | wall s to match | seeds beat | env steps to beat | "
        "wall s to beat | final delay | final throughput | env steps | wall s | peak RSS MB |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['variant']} | {r['seeds_matched']}/{r['seeds']} | {_fmt(r['match_env_steps'], 0)} | "
            f"{_fmt(r['match_wall_s'], 0)} | {r['seeds_beat']}/{r['seeds']} | {_fmt(r['beat_env_steps'], 0)} | "
            f"{_fmt(r['beat_wall_s'], 0)} | {_fmt(r['final_delay'])} | {_fmt(r['final_throughput'], 3)} | "
            f"{int(r['env_steps'])} | {_fmt(r['wall_s'], 0)} | {r['peak_rss_mb']:.0f} |")
    lines += ["", "Plots: `evolution_curves.png` (delay and throughput against environment steps summed over members, "
              "and against wall time), `evolution_td_loss.png` (secondary).", "", "## Verdict", "",
              _verdict(data, variants)]
    return "\n".join(lines) + "\n"


def _verdict(data, variants) -> str:
    if "dgn" not in variants or "evo-shared" not in variants:
        return "The verdict needs both the single DGN and evo-shared runs."
    single, shared = data["dgn"]["summary"], data["evo-shared"]["summary"]

    def speed(e):  # strictly better than the baseline: a tie is what an untrained shortest-path imitator gets
        return e["beat_env_steps"][0] if e["seeds_beat"] == e["seeds"] else float("inf")

    s_single, s_shared = speed(single), speed(shared)
    d_single, d_shared = single["final_delay"], shared["final_delay"]
    half = lambda pair: pair[1] if pair[1] == pair[1] else 0.0  # noqa: E731
    if d_shared[0] + half(d_shared) < d_single[0] - half(d_single):
        final = "evo-shared lower beyond the CIs"
    elif d_single[0] + half(d_single) < d_shared[0] - half(d_shared):
        final = "the single DGN lower beyond the CIs"
    else:
        final = "no difference beyond the CIs"
    fmt = lambda x: ("did not beat it on every seed" if x == float("inf")  # noqa: E731
                     else f"first beat it after {x:.0f} environment steps on average")
    if s_single == s_shared == float("inf"):
        claim = "cannot be judged on speed to the baseline (neither beat it on every seed)"
    else:
        claim = "**holds**" if s_shared < s_single else "**does not hold**"
    def steps_per_update(run: dict) -> float:
        return run["history"][-1]["env_steps"] / max(1.0, run["history"][-1]["step"])

    population = round(steps_per_update(data["evo-shared"]["runs"][0]) / steps_per_update(data["dgn"]["runs"][0]))
    return (
        f"The seed's claim, that a population sharing one replay buffer learns faster than the single-model baseline, "
        f"{claim} here, counting environment steps summed over all members and taking \"learned\" to mean "
        f"strictly beating shortest-path-with-bandwidth-limit: evo-shared {fmt(s_shared)}, the single DGN "
        f"{fmt(s_single)}. "
        f"Final delay: evo-shared {_fmt(d_shared)}, single DGN {_fmt(d_single)} ({final}). "
        f"Counted per member, as the seed's plots did, a population's x axis would shrink {population}x."
    )


def _plots(data, variants, baseline, results: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(12, 8))
    panels = [(axes[0, 0], "env_steps", "delay", "mean delay (steps)"),
              (axes[0, 1], "env_steps", "throughput", "throughput (packets/step)"),
              (axes[1, 0], "wall_s", "delay", "mean delay (steps)"),
              (axes[1, 1], "wall_s", "throughput", "throughput (packets/step)")]
    for ax, x_key, y_key, label in panels:
        for v in variants:
            hs = [r["history"] for r in data[v]["runs"]]
            n = min(len(h) for h in hs)
            x = np.mean([[row[x_key] for row in h[:n]] for h in hs], axis=0)
            y = np.array([[row[y_key] for row in h[:n]] for h in hs])
            mean = np.nanmean(y, axis=0)
            ax.plot(x, mean, marker="o", ms=3, label=v)
            if y.shape[0] > 1:
                ax.fill_between(x, np.nanmin(y, axis=0), np.nanmax(y, axis=0), alpha=0.15)
        ax.axhline(baseline["mean_delay" if y_key == "delay" else "throughput"], color="k", ls="--", lw=1,
                   label="shortest-bl")
        ax.set_xlabel("environment steps, summed over members" if x_key == "env_steps" else "wall time (s)")
        ax.set_ylabel(label)
        if y_key == "delay":
            ax.set_ylim(top=min(ax.get_ylim()[1], 3 * baseline["mean_delay"]))
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=8)
    fig.suptitle("Best member, greedy on held-out seeds (line: mean over training seeds; band: min..max)")
    fig.tight_layout()
    fig.savefig(results / "evolution_curves.png", dpi=110)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(6, 4))
    for v in variants:
        if v == "mapper-a2c":
            continue  # an actor-critic loss is not a TD loss
        h = data[v]["runs"][0]["history"]
        ax.plot([r["env_steps"] for r in h], [r["td_loss"] for r in h], label=v)
    ax.set_xlabel("environment steps, summed over members")
    ax.set_ylabel("TD loss (seed 0; mean over members)")
    ax.set_yscale("log")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(results / "evolution_td_loss.png", dpi=110)
    plt.close(fig)
