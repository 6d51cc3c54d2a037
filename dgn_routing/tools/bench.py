"""Speed benchmarks of the simulator (called by ``dgn-routing bench`` and benchmarks/).

A "full step" is what training needs each step: observation + neighbourhood
construction, a random policy's actions, and the simulator step. Ratios are quoted
against :class:`OriginalLoop`, the original code's environment step as plainly as it is
written there; the project's own richer reference loop is a second baseline.
"""

from __future__ import annotations

import random
import time
import tracemalloc

import numpy as np

from ..core.observation import ObsSpec, observe
from ..core.policies import RandomPolicy
from ..core.reference import ReferenceLoopSim
from ..core.sim import BatchedRoutingSim, Scenario
from ..core.topology import Topology

__all__ = ["OriginalLoop", "bench_original", "bench_reference", "bench_sim"]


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
    engine: str | None = None,
    spec: ObsSpec | None = None,
) -> dict:
    """Packet-steps per second of full batched steps (observing with ``spec``, default the
    scenario's), and the peak traced memory of one step (NumPy reports its buffers to
    tracemalloc), measured in a separate short run so tracing does not slow the timed one."""
    sim = BatchedRoutingSim(topology, scenario, batch=batch, seed=seed, engine=engine)
    policy = RandomPolicy()
    rng = np.random.default_rng(seed)

    def step() -> None:
        sim.step(policy.act(observe(sim, spec), rng))

    n, elapsed = _timed_steps(step, steps, min_seconds)
    tracemalloc.start()
    probe = BatchedRoutingSim(topology, scenario, batch=batch, seed=seed, engine=engine)
    for _ in range(3):
        probe.step(policy.act(observe(probe, spec), rng))
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    result = {
        "topology": topology.name,
        "engine": sim.engine,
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


def bench_reference(topology: Topology, scenario: Scenario, steps: int, seed: int = 0,
                    min_seconds: float = 0.5) -> dict:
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


class _Router:
    __slots__ = ("edges", "neighbours")


class _Link:
    __slots__ = ("a", "b", "count", "length", "load")


class _Data:
    __slots__ = ("edge", "now", "size", "target", "time")


class OriginalLoop:
    """The original code's environment loop, as plainly as it is written there: Python
    objects per router, link and packet; each step a 35-number observation per packet
    (own: current router, target, current link, size, index; per link of the router: id,
    both ends, length, load; the first 3 other packets by index at the same or an adjacent
    router, 5 numbers each, -1 padding), a uniform random action per packet, and one loop
    over packets in index order (true arrival, shared capacity, replacement). It is the
    baseline the speed ratios are quoted against, so it keeps the original's cost
    structure, not this project's richer features."""

    def __init__(self, topology: Topology, packets: int, seed: int = 0) -> None:
        self.random = random.Random(seed)
        self.routers = []
        for r in range(topology.n_routers):
            router = _Router()
            router.edges = [int(x) for x in topology.link_of[r] if x >= 0]
            router.neighbours = [int(x) for x in topology.nbr_of[r] if x >= 0]
            self.routers.append(router)
        self.links = []
        for (a, b), length in zip(topology.edges, topology.lengths):
            link = _Link()
            link.a, link.b, link.length, link.load, link.count = int(a), int(b), int(length), 0.0, 0
            self.links.append(link)
        self.data = [_Data() for _ in range(packets)]
        for d in self.data:
            self._new(d)

    def _new(self, d: _Data) -> None:
        n = len(self.routers)
        d.now, d.target, d.size = self.random.randrange(n), self.random.randrange(n), self.random.random()
        d.edge, d.time = -1, 0

    def observation(self) -> list[list[float]]:
        obs = []
        data, routers, links = self.data, self.routers, self.links
        for i, d in enumerate(data):
            o = [d.now, d.target, d.edge, d.size, i]
            for e in routers[d.now].edges:
                link = links[e]
                o += [e, link.a, link.b, link.length, link.load]
            near = routers[d.now].neighbours
            found = 0
            for j, q in enumerate(data):
                if found == 3:
                    break
                if j != i and (q.now == d.now or q.now in near):
                    o += [q.now, q.target, q.edge, q.size, j]
                    found += 1
            o += [-1] * (5 * (3 - found))
            obs.append(o)
        return obs

    def step(self, actions: list[int]) -> float:
        reward = 0.0
        for d, a in zip(self.data, actions):
            if d.edge != -1:
                d.time -= 1
                if d.time == 0:
                    link = self.links[d.edge]
                    link.load -= d.size
                    link.count -= 1
                    d.edge = -1
                    if d.now == d.target:
                        reward += 10
                        self._new(d)
                continue
            if d.now == d.target:
                reward += 10
                self._new(d)
                continue
            if a == 0:
                continue
            e = self.routers[d.now].edges[a - 1]
            link = self.links[e]
            if link.load + d.size > 1:
                reward -= 0.2
                continue
            link.load += d.size
            link.count += 1
            d.edge, d.time = e, link.length
            d.now = link.b if link.a == d.now else link.a
        return reward

    def full_step(self) -> None:
        self.observation()
        randrange = self.random.randrange
        routers = self.routers
        self.step([randrange(len(routers[d.now].edges) + 1) for d in self.data])


def bench_original(topology: Topology, packets: int, steps: int, seed: int = 0, min_seconds: float = 0.5) -> dict:
    """Packet-steps per second of :class:`OriginalLoop`'s full step."""
    loop = OriginalLoop(topology, packets, seed)
    n, elapsed = _timed_steps(loop.full_step, steps, min_seconds)
    return {"packets": packets, "steps": n, "packet_steps_per_s": n * packets / elapsed}
