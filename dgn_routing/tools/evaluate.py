"""Evaluation: a set of policies on a set of scenarios over several seeds, written as a
markdown table (mean delay, throughput, 95% CI over seeds), a JSON file and a bar plot."""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..core.metrics import mean_ci
from ..core.rollout import run_policy
from ..core.sim import Scenario
from ..core.topology import load_topology
from ..learn.registry import make_policy

__all__ = ["ScenarioSpec", "evaluate", "parse_scenarios", "write_report"]


@dataclass(frozen=True)
class ScenarioSpec:
    topology: str
    packets: int

    @property
    def label(self) -> str:
        name = Path(self.topology).stem if self.topology.endswith(".graphml") else self.topology
        return f"{name}@{self.packets}"


def parse_scenarios(text: str) -> list[ScenarioSpec]:
    """Comma-separated ``TOPOLOGY@PACKETS`` items, e.g. ``dgn20@20,dgn20@40``; a generator
    spec keeps its own commas (``nearest:n=30,degree=3,seed=1@40``): parts are joined until
    one carries the ``@PACKETS``."""
    out, pending = [], []
    for part in text.split(","):
        pending.append(part.strip())
        if "@" not in part:
            continue
        item = ",".join(pending)
        pending = []
        topo, _, packets = item.rpartition("@")
        try:
            n = int(packets)
        except ValueError:
            raise ValueError(f"scenario {item!r}: packets {packets!r} is not an integer") from None
        if n < 1 or not topo:
            raise ValueError(f"scenario {item!r}: expected TOPOLOGY@PACKETS with PACKETS >= 1")
        out.append(ScenarioSpec(topo, n))
    if pending and any(pending):
        raise ValueError(f"scenario {','.join(pending)!r}: expected TOPOLOGY@PACKETS, e.g. dgn20@40")
    if not out:
        raise ValueError("no scenarios given")
    return out


def evaluate(
    policies: list[str],
    scenarios: list[ScenarioSpec],
    seeds: int = 5,
    steps: int = 3000,
    warmup: int = 500,
    batch: int = 2,
    first_seed: int = 2_000_000,
    largest_component: bool = True,
    on_run: Callable[[str], None] | None = None,
) -> list[dict]:
    """One row per (scenario, policy): per-seed means, their mean and 95% CI over seeds.
    Seeds are held out from training (training evaluates on 1_000_003)."""
    if seeds < 2:
        raise ValueError("evaluation needs at least 2 seeds for a confidence interval")
    rows = []
    for sc in scenarios:
        topo = load_topology(sc.topology, largest_component=largest_component)
        for name in policies:
            policy = make_policy(name, topo)
            per_seed = []
            for s in range(seeds):
                r = run_policy(topo, Scenario(sc.packets), policy, steps, warmup, batch, first_seed + s).as_dict()
                per_seed.append(r)
                if on_run:
                    on_run(f"{sc.label} {name} seed {s}")
            row = {"scenario": sc.label, "topology": topo.name, "packets": sc.packets, "policy": name,
                   "seeds": seeds, "steps": steps, "warmup": warmup, "batch": batch}
            for key in ("mean_delay", "throughput", "blocked_per_step", "link_utilisation"):
                mean, half = mean_ci(np.array([r[key] for r in per_seed], dtype=float))
                row[key], row[f"{key}_ci95"] = mean, half
            row["per_seed_delay"] = [r["mean_delay"] for r in per_seed]
            row["accounted"] = all(r["injected"] == r["delivered"] + r["in_flight"] + r["dropped"] for r in per_seed)
            rows.append(row)
    return rows


def against(row: dict, base: dict) -> dict:
    """``row``'s mean delay and throughput as ratios to ``base``'s, and in which way it
    differs in both: "better" (lower delay and higher throughput), "worse", or "mixed"."""
    if row["mean_delay"] < base["mean_delay"] and row["throughput"] > base["throughput"]:
        both = "better"
    elif row["mean_delay"] > base["mean_delay"] and row["throughput"] < base["throughput"]:
        both = "worse"
    else:
        both = "mixed"
    return {"delay_ratio": row["mean_delay"] / base["mean_delay"],
            "throughput_ratio": row["throughput"] / base["throughput"], "both": both}


def _cell(mean: float, half: float, digits: int) -> str:
    if mean is None or (isinstance(mean, float) and math.isnan(mean)):
        return "-"
    return f"{mean:.{digits}f} ± {half:.{digits}f}" if half == half else f"{mean:.{digits}f}"


def write_report(rows: list[dict], out: str | Path, title: str = "Evaluation") -> dict[str, Path]:
    """``out.md`` (table), ``out.json`` (rows) and ``out.png`` (bar plots)."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    r0 = rows[0]
    lines = [
        f"# {title}",
        "",
        f"{r0['seeds']} held-out seeds per cell, {r0['steps']} steps each ({r0['warmup']} warm-up not counted), "
        f"{r0['batch']} networks per seed; ± is the 95% CI over seeds (Student t).",
        "",
        "| scenario | policy | mean delay | throughput | blocked/step |",
        "|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(f"| {r['scenario']} | {r['policy']} | {_cell(r['mean_delay'], r['mean_delay_ci95'], 2)} | "
                     f"{_cell(r['throughput'], r['throughput_ci95'], 3)} | "
                     f"{_cell(r['blocked_per_step'], r['blocked_per_step_ci95'], 2)} |")
    md = out.with_suffix(".md")
    md.write_text("\n".join(lines) + "\n")
    js = out.with_suffix(".json")
    js.write_text(json.dumps(rows, indent=2) + "\n")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scen = list(dict.fromkeys(r["scenario"] for r in rows))
    pols = list(dict.fromkeys(r["policy"] for r in rows))
    fig, axes = plt.subplots(1, 2, figsize=(max(8, 2.2 * len(scen) + 4), 4.5))
    width = 0.8 / len(pols)
    for ax, key, label in ((axes[0], "mean_delay", "mean delay (steps)"),
                           (axes[1], "throughput", "throughput (packets/step)")):
        for j, p in enumerate(pols):
            vals = [next((r[key] for r in rows if r["scenario"] == s and r["policy"] == p), np.nan) for s in scen]
            errs = [next((r[key + "_ci95"] for r in rows if r["scenario"] == s and r["policy"] == p), np.nan)
                    for s in scen]
            ax.bar(np.arange(len(scen)) + j * width, vals, width, yerr=errs, label=p, capsize=2)
        ax.set_xticks(np.arange(len(scen)) + width * (len(pols) - 1) / 2)
        ax.set_xticklabels(scen, rotation=20, fontsize=8)
        ax.set_ylabel(label)
    axes[0].legend(fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    png = out.with_suffix(".png")
    fig.savefig(png, dpi=110)
    plt.close(fig)
    return {"md": md, "json": js, "png": png}
