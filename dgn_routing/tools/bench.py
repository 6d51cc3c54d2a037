"""Speed benchmarks of the simulator (called by ``dgn-routing bench`` and benchmarks/).

A "full step" is what training needs each step: observation + neighbourhood
construction, a random policy's actions, and the simulator step. Ratios are quoted
against :class:`OriginalLoop`, the original code's environment step as plainly as it is
written there; the same loop without NumPy in its per-packet path (:class:`PythonOnlyLoop`)
and the project's own richer reference loop are further rows.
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

__all__ = ["OriginalLoop", "PythonOnlyLoop", "bench_original", "bench_reference", "bench_sim"]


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
    """The original code's environment loop (``Routing/routers.py``), as plainly as it is
    written there: plain Python objects per router, link and packet, sizes and new packets
    drawn one at a time from NumPy's legacy generator, a replacement pass over the
    packets at the start of each step, each packet's 35-number observation built as a list
    and turned into an array (own: current router, target, current link, size, index; per
    link of the router: id, both ends, length, load; the first 3 other packets by index at
    the same or an adjacent router, 5 numbers each, -1 padding) with its neighbourhood as a
    list of indices, a uniform random action per packet, and one loop over packets in index
    order with a reward and a done flag per packet. Left out, in its favour: the one-hot
    adjacency matrices (``to_categorical``) the original builds from those lists for its
    model's input. Two deliberate changes, neither of them a cost: true arrival (a packet is
    done when its last transit ends) and degrees other than 3. It is the baseline the speed
    ratios are quoted against; :class:`PythonOnlyLoop` is a faster re-statement without
    NumPy in the per-packet path, a second row."""

    def __init__(self, topology: Topology, packets: int, seed: int = 0, neighbours: int = 3) -> None:
        self.np_random, self.random = np.random.RandomState(seed), random.Random(seed)
        self.neighbours = neighbours
        self.router = []
        for r in range(topology.n_routers):
            router = _PlainRouter()
            router.edge = [int(x) for x in topology.link_of[r] if x >= 0]
            router.neighbor = [int(x) for x in topology.nbr_of[r] if x >= 0]
            self.router.append(router)
        self.edges = [_PlainEdge(int(a), int(b), int(length))
                      for (a, b), length in zip(topology.edges, topology.lengths)]
        n = len(self.router)
        self.data = [_PlainData(self.np_random.randint(n), self.np_random.randint(n), self.np_random.random(), i)
                     for i in range(packets)]
        self.times = [0] * packets

    def replace(self) -> None:
        """The start of the original's step: a packet at its target gets a new source,
        target and size."""
        n_router, data = len(self.router), self.data
        for i in range(len(data)):
            self.times[i] = self.times[i] + 1
            if data[i].now == data[i].target and data[i].edge == -1:
                data[i].now = self.np_random.randint(n_router)
                data[i].target = self.np_random.randint(n_router)
                data[i].time = 0
                data[i].size = self.np_random.rand()
                data[i].edge = -1
                self.times[i] = 0

    def observation(self) -> list:
        router, edges, data = self.router, self.edges, self.data
        k = self.neighbours
        obs = []
        for i in range(len(data)):
            ob = []
            ob.append(data[i].now)
            ob.append(data[i].target)
            ob.append(data[i].edge)
            ob.append(data[i].size)
            ob.append(data[i].priority)
            for j in router[data[i].now].edge:
                ob.append(j)
                ob.append(edges[j].start)
                ob.append(edges[j].end)
                ob.append(edges[j].len)
                ob.append(edges[j].load)
            count = 0
            data[i].neigh = []
            data[i].neigh.append(i)
            for j in range(len(data)):
                if j == i:
                    continue
                if (data[j].now in router[data[i].now].neighbor) | (data[j].now == data[i].now):
                    count += 1
                    ob.append(data[j].now)
                    ob.append(data[j].target)
                    ob.append(data[j].edge)
                    ob.append(data[j].size)
                    ob.append(data[i].priority)  # the original's quirk: the observer's own index
                    data[i].neigh.append(j)
                if count == k:
                    break
            for j in range(k - count):
                data[i].neigh.append(-1)
                for _ in range(5):
                    ob.append(-1)
            obs.append(np.array(ob))
        return obs

    def set_action(self, act) -> tuple[list, list]:
        router, edges, data = self.router, self.edges, self.data
        reward, done = [0] * len(data), [False] * len(data)
        for i in range(len(data)):
            if data[i].edge != -1:
                data[i].time -= 1
                if data[i].time == 0:
                    edges[data[i].edge].load -= data[i].size
                    data[i].edge = -1
            elif act[i] == 0:
                continue
            else:
                t = router[data[i].now].edge[act[i] - 1]
                if edges[t].load + data[i].size > 1:
                    reward[i] = -0.2
                else:
                    data[i].edge = t
                    data[i].time = edges[t].len
                    edges[t].load += data[i].size
                    if edges[t].start == data[i].now:
                        data[i].now = edges[t].end
                    else:
                        data[i].now = edges[t].start
            if data[i].now == data[i].target and data[i].edge == -1:  # true arrival
                reward[i] = 10
                done[i] = True
        return reward, done

    def full_step(self) -> None:
        self.replace()
        self.observation()
        act = [self.random.randrange(len(self.router[d.now].edge) + 1) for d in self.data]
        self.set_action(act)


class _PlainRouter:
    def __init__(self) -> None:
        self.neighbor, self.edge = [], []


class _PlainEdge:
    def __init__(self, x: int, y: int, length: int) -> None:
        self.start, self.end, self.len, self.load = x, y, length, 0


class _PlainData:
    def __init__(self, x, y, size, priority: int) -> None:
        self.now, self.target, self.size, self.priority = x, y, size, priority
        self.time, self.edge, self.neigh = 0, -1, [priority, -1, -1, -1]


class PythonOnlyLoop:
    """The original's loop with NumPy taken out of the per-packet path: Python floats and
    ``random`` for the draws, the observation left as lists, no one-hot adjacency, slotted
    objects. What a careful Python programmer would write; it is faster than the original,
    so ratios against it are the conservative second row."""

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


def bench_original(topology: Topology, packets: int, steps: int, seed: int = 0, min_seconds: float = 0.5,
                   loop: type = OriginalLoop) -> dict:
    """Packet-steps per second of ``loop``'s full step (:class:`OriginalLoop` or
    :class:`PythonOnlyLoop`)."""
    instance = loop(topology, packets, seed)
    n, elapsed = _timed_steps(instance.full_step, steps, min_seconds)
    return {"packets": packets, "steps": n, "packet_steps_per_s": n * packets / elapsed}
