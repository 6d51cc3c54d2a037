"""Speed benchmarks of the simulator (called by ``dgn-routing bench`` and benchmarks/).

A "full step" is what training needs each step: observation + neighbourhood
construction, a random policy's actions, and the simulator step.
"""

from __future__ import annotations

import time
import tracemalloc

import numpy as np

from .observation import ObsSpec, observe
from .policies import RandomPolicy
from .reference import ReferenceLoopSim
from .sim import BatchedRoutingSim, Scenario
from .topology import Topology

__all__ = ["bench_reference", "bench_sim"]


def _timed_steps(step, steps: int, min_seconds: float) -> tuple[int, float]:
    for _ in range(min(10, steps)):  # warm caches and the observer tables
        step()
    n, start = 0, time.perf_counter()
    while n < steps or time.perf_counter() - start < min_seconds:
        step()
        n += 1
    return n, time.perf_counter() - start


def bench_sim(
    topology: Topology,
    scenario: Scenario,
    batch: int,
    steps: int,
    seed: int = 0,
    reference: bool = False,
    min_seconds: float = 0.5,
) -> dict:
    """Packet-steps per second of full batched steps, and the peak traced memory of one
    step (NumPy reports its buffers to tracemalloc), measured in a separate short run so
    tracing does not slow the timed one."""
    sim = BatchedRoutingSim(topology, scenario, batch=batch, seed=seed)
    policy = RandomPolicy()
    rng = np.random.default_rng(seed)

    def step() -> None:
        sim.step(policy.act(observe(sim), rng))

    n, elapsed = _timed_steps(step, steps, min_seconds)
    tracemalloc.start()
    probe = BatchedRoutingSim(topology, scenario, batch=batch, seed=seed)
    for _ in range(3):
        probe.step(policy.act(observe(probe), rng))
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    result = {
        "topology": topology.name,
        "packets": scenario.packets,
        "batch": batch,
        "steps": n,
        "seconds": round(elapsed, 4),
        "steps_per_s": n / elapsed,
        "packet_steps_per_s": n * batch * scenario.packets / elapsed,
        "peak_traced_mb": round(peak / 2**20, 2),
    }
    if reference:
        ref = bench_reference(topology, scenario, max(1, steps // 10), seed, min_seconds)
        result["reference_packet_steps_per_s"] = ref["packet_steps_per_s"]
        result["speedup_vs_reference"] = result["packet_steps_per_s"] / ref["packet_steps_per_s"]
    return result


def bench_reference(topology: Topology, scenario: Scenario, steps: int, seed: int = 0, min_seconds: float = 0.5) -> dict:
    """The same full step as a plain per-packet Python loop (the original's structure)."""
    sim = ReferenceLoopSim(topology, scenario, seed=seed)
    spec = ObsSpec.for_topology(topology, neighbours=scenario.neighbours)
    rng = np.random.default_rng(seed)
    degree = topology.degree

    def step() -> None:
        sim.observe(spec)
        sim.step([int(rng.integers(0, degree[p.now] + 1)) for p in sim.packets])

    n, elapsed = _timed_steps(step, steps, min_seconds)
    return {"packets": scenario.packets, "steps": n, "packet_steps_per_s": n * scenario.packets / elapsed}
