"""Figures: the network with its packets at two consecutive steps (the seed's Figures 6-7)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only, no display needed
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.collections import LineCollection

from ..core.observation import observe
from ..core.policies import Policy
from ..core.rollout import policy_rng, policy_setting, policy_step
from ..core.scene import Scene, make_scene, packet_xy
from ..core.sim import BatchedRoutingSim, Scenario
from ..core.topology import Topology

__all__ = ["draw_network", "draw_steps", "packet_positions", "sim_scene"]


def packet_positions(sim: BatchedRoutingSim, network: int = 0) -> np.ndarray:
    """Where each packet is drawn (:func:`dgn_routing.core.scene.packet_xy`, as the live markers)."""
    topo = sim.topology
    return packet_xy(topo.positions, topo.edges, topo.lengths, sim.node[network], sim.link[network],
                     sim.remaining[network])


def sim_scene(sim: BatchedRoutingSim, network: int = 0, text: str = "", held_only: bool = False) -> Scene:
    """The simulator's network at its current step as a :class:`~dgn_routing.core.scene.Scene`.
    ``held_only``: as the routers report it, without the packets injected in this step (in
    the ROS network those reach their routers with the clock's next tick)."""
    keep = sim.born[network] < sim.t if held_only else np.ones(sim.scenario.packets, bool)
    return make_scene(sim.topology, sim.t, np.flatnonzero(keep), sim.node[network][keep], sim.link[network][keep],
                      sim.remaining[network][keep], sim.born[network][keep], sim.load[network],
                      capacity=sim.scenario.capacity, text=text)


def _advance(topology: Topology, scenario: Scenario, policy: Policy, steps: int, seed: int):
    """One network run ``steps`` steps under the policy's own setting (as run_policy does)."""
    scenario, spec = policy_setting(policy, scenario)
    sim = BatchedRoutingSim(topology, scenario, batch=1, seed=seed)
    rng = policy_rng(seed)
    for _ in range(steps):
        policy_step(sim, policy, rng, spec)
    return sim, rng, spec


def draw_network(ax, sim: BatchedRoutingSim, title: str, network: int = 0, vmax: float = 1.0):
    """Links shaded by load, routers, and packets (waiting, blocked, in transit)."""
    topo = sim.topology
    pos = topo.positions
    segments = pos[topo.edges]
    load = sim.load[network] / sim.scenario.capacity
    lines = LineCollection(segments, cmap="YlOrRd", linewidths=1.5 + 3 * np.minimum(load, 1.0), zorder=1)
    lines.set_array(load)
    lines.set_clim(0.0, vmax)
    ax.add_collection(lines)
    ax.scatter(pos[:, 0], pos[:, 1], s=120, c="#dfe7f2", edgecolors="#3b4f6b", zorder=2)
    if topo.n_routers <= 40:
        for i, (x, y) in enumerate(pos):
            ax.annotate(str(i), (x, y), ha="center", va="center", fontsize=7, zorder=3)
    pp = packet_positions(sim, network)
    moving = sim.remaining[network] > 0
    ax.scatter(pp[~moving, 0], pp[~moving, 1], s=14, c="#1f77b4", label="at router", zorder=4)
    ax.scatter(pp[moving, 0], pp[moving, 1], s=14, c="#2ca02c", marker="s", label="in transit", zorder=4)
    ax.set_title(title, fontsize=10)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    return lines


def draw_steps(
    topology: Topology, scenario: Scenario, policy: Policy, steps: int, seed: int, out: str | Path
) -> Path:
    """Run ``policy`` for ``steps`` steps, then draw step t = steps and t + 1 side by side."""
    sim, rng, spec = _advance(topology, scenario, policy, steps, seed)
    fig, axes = plt.subplots(1, 2, figsize=(12, 6))
    draw_network(axes[0], sim, f"step {sim.t}")
    result = policy_step(sim, policy, rng, spec)
    lines = draw_network(axes[1], sim, f"step {sim.t}: {int(result.delivered.sum())} delivered, "
                         f"{int(result.blocked.sum())} blocked")
    axes[1].legend(loc="lower right", fontsize=8)
    fig.colorbar(lines, ax=axes, shrink=0.7, label="link load / capacity")
    fig.suptitle(f"{topology.name}, {scenario.packets} packets, policy {policy.name}, seed {seed}")
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def draw_learning_curves(runs: dict[str, str | Path], out: str | Path, baseline: dict | None = None) -> Path:
    """Delay, throughput and TD loss against environment steps for several training runs
    (each a run folder with log.csv), on shared axes; the baseline as a dashed line."""
    import csv

    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    for label, folder in runs.items():
        rows = list(csv.DictReader(open(Path(folder) / "log.csv")))
        if not rows:
            continue
        x = [float(r["env_steps"]) for r in rows]
        for ax, key in zip(axes, ("delay", "throughput", "td_loss")):
            y = [float(r[key]) if r[key] not in ("", "nan") else np.nan for r in rows]
            ax.plot(x, y, marker="o", ms=3, label=label)
        if baseline is None:
            baseline = {"delay": float(rows[0]["baseline_delay"]), "throughput": float(rows[0]["baseline_throughput"])}
    if baseline:
        axes[0].axhline(baseline["delay"], ls="--", c="k", lw=1, label="shortest-bl")
        axes[1].axhline(baseline["throughput"], ls="--", c="k", lw=1, label="shortest-bl")
    for ax, label in zip(axes, ("mean delay (greedy eval)", "throughput (greedy eval)", "TD loss (secondary)")):
        ax.set_xlabel("environment steps (network-steps, all parallel networks)")
        ax.set_ylabel(label)
    axes[2].set_yscale("log")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def draw_attention(topology: Topology, scenario: Scenario, policy, steps: int, seed: int, out: str | Path) -> Path:
    """One step's top-layer attention of a DGN policy: every packet linked to the
    neighbours it attends to, line width and opacity by the weight (mean over heads)."""
    import torch

    sim, _, spec = _advance(topology, scenario, policy, steps, seed)
    obs = observe(sim, spec)
    with torch.no_grad():
        _, attn = policy.model(torch.from_numpy(obs.features), torch.from_numpy(obs.neighbours),
                               torch.from_numpy(obs.neighbour_mask), torch.from_numpy(obs.action_mask))
    if not attn:
        raise ValueError(f"{policy.name} has no attention to draw")
    w = attn[-1][0].mean(dim=1).numpy()  # (P, 1+K)
    fig, ax = plt.subplots(figsize=(8, 7))
    draw_network(ax, sim, f"{topology.name}: top-layer attention at step {sim.t}, policy {policy.name}")
    pp = packet_positions(sim)
    segs, widths, alphas = [], [], []
    for i in range(scenario.packets):
        for k in range(obs.neighbours.shape[2]):
            if obs.neighbour_mask[0, i, k]:
                j = obs.neighbours[0, i, k]
                segs.append([pp[i], pp[j]])
                widths.append(0.5 + 5 * w[i, 1 + k])
                alphas.append(min(1.0, 0.15 + w[i, 1 + k]))
    if segs:
        colors = [(0.5, 0.0, 0.6, a) for a in alphas]
        ax.add_collection(LineCollection(segs, linewidths=widths, colors=colors, zorder=5))
    self_w = w[:, 0]
    ax.scatter(pp[:, 0], pp[:, 1], s=20 + 120 * self_w, facecolors="none", edgecolors="#7b1fa2", zorder=6,
               label="ring: weight on itself")
    ax.legend(loc="lower right", fontsize=8)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
