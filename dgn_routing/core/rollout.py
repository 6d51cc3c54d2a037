"""Run a policy on a batch of simulated networks and collect its metrics."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .metrics import Summary, summarize
from .observation import ObsSpec, observe
from .policies import Policy
from .sim import BatchedRoutingSim, Scenario, StepResult
from .topology import Topology

__all__ = ["RunResult", "policy_rng", "policy_setting", "policy_step", "run_policy"]


def policy_rng(seed: int) -> np.random.Generator:
    """The policy's own random stream, separate from the traffic's (same seed, other key)."""
    return np.random.default_rng([seed, 1])


@dataclass
class RunResult:
    topology: str
    policy: str
    scenario: Scenario
    steps: int
    warmup: int
    batch: int
    seed: int
    summary: Summary
    accounting: dict[str, int]
    delivered_counted: int

    def as_dict(self) -> dict:
        """The metrics JSON shared by every policy (baselines and learned)."""
        s = self.summary.as_dict()
        return {
            "policy": self.policy,
            "topology": self.topology,
            "packets": self.scenario.packets,
            "arrival": self.scenario.arrival,
            "steps": self.steps,
            "warmup": self.warmup,
            "counted_steps": self.steps - self.warmup,
            "batch": self.batch,
            "seed": self.seed,
            **s,
            # whole-run totals over all networks: injected = delivered + dropped + lost_to_faults + in_flight
            "injected": self.accounting["injected"],
            "delivered": self.accounting["delivered"],
            "dropped": self.accounting["dropped"],
            "lost_to_faults": self.accounting.get("lost_to_faults", 0),
            "in_flight": self.accounting["in_flight"],
            "delivered_counted": self.delivered_counted,
        }


def policy_setting(policy: Policy, scenario: Scenario, spec: ObsSpec | None = None) -> tuple[Scenario, ObsSpec | None]:
    """The scenario and observation spec a policy runs under: capacity lifted for the
    Floyd lower bound, a learned policy's own spec (and its neighbourhood size)."""
    if policy.ignores_capacity:
        scenario = scenario.with_(enforce_capacity=False)
    spec = spec or getattr(policy, "spec", None)
    if spec is not None and spec.neighbours != scenario.neighbours:
        scenario = scenario.with_(neighbours=spec.neighbours)
    return scenario, spec


def policy_step(sim: BatchedRoutingSim, policy: Policy, rng: np.random.Generator, spec: ObsSpec | None) -> StepResult:
    """Observe, act and step once, calling a learning policy's before/after hooks."""
    before, after = getattr(policy, "before_step", None), getattr(policy, "after_step", None)
    if before is not None:
        before(sim)
    result = sim.step(policy.act(observe(sim, spec), rng))
    if after is not None:
        after(sim, result)
    return result


def run_policy(
    topology: Topology,
    scenario: Scenario,
    policy: Policy,
    steps: int,
    warmup: int = 0,
    batch: int = 1,
    seed: int = 0,
    spec: ObsSpec | None = None,
    on_step: Callable[[int], None] | None = None,
    faults: dict | None = None,
) -> RunResult:
    """Run ``steps`` steps; metrics count the steps after the first ``warmup``.

    The policy runs under :func:`policy_setting`; ``faults`` is the simulator's fault
    schedule (``{step: (down links, down routers)}``, every network alike).
    """
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    if not 0 <= warmup < steps:
        raise ValueError(f"warmup must be in 0..steps-1, got {warmup} for {steps} steps")
    scenario, spec = policy_setting(policy, scenario, spec)
    sim = BatchedRoutingSim(topology, scenario, batch=batch, seed=seed, faults=faults)
    rng = policy_rng(seed)
    for t in range(steps):
        if t == warmup:
            sim.stats.reset()
        policy_step(sim, policy, rng, spec)
        if on_step is not None:
            on_step(t + 1)
    acc = sim.accounting()
    totals = {
        "injected": int(acc["injected"].sum()),
        "delivered": int(acc["delivered"].sum()),
        "dropped": int(acc["dropped"].sum()),
        "lost_to_faults": int(acc["lost"].sum()),
        "in_flight": int((acc["in_transit"] + acc["at_router"]).sum()),
    }
    return RunResult(
        topology.name, policy.name, scenario, steps, warmup, batch, seed,
        summarize(sim.stats), totals, int(sim.stats.delivered.sum()),
    )
