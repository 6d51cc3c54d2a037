"""Rule-based routing policies.

A policy maps an :class:`~dgn_routing.core.observation.Observation` of a batch to actions of
shape (B, P). A policy that learns while it routes (Q-routing) may also define
``before_step(sim)`` and ``after_step(sim, result)``; the rollout calls them. Learned
policies and the names every tool resolves are in :mod:`dgn_routing.learn.registry`.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from .features import Slot, slot_columns
from .kernels import compiled_unavailable, random_allowed, random_allowed_words, row_word
from .observation import Observation, ObsSpec
from .topology import Topology

__all__ = ["BASELINES", "AdaptivePolicy", "Policy", "RandomPolicy", "ShortestPathPolicy", "make_baseline"]


class Policy(Protocol):
    name: str
    #: run with link capacity lifted (the "Floyd, ignoring bandwidth" lower bound)
    ignores_capacity: bool

    def act(self, obs: Observation, rng: np.random.Generator) -> np.ndarray: ...


class RandomPolicy:
    """Uniform over the allowed actions (stay or any usable link)."""

    name = "random"
    ignores_capacity = False

    def act(self, obs: Observation, rng: np.random.Generator) -> np.ndarray:
        allowed = obs.action_mask
        u = rng.random(allowed.shape[:-1])
        if compiled_unavailable() is None:  # the same rule, compiled: this choice costs more than a sim step
            out = np.empty(u.shape, np.int64)
            allowed = np.ascontiguousarray(allowed)
            word = row_word(allowed.shape[-1])
            if np.dtype(word).itemsize == allowed.shape[-1]:  # a row of 1, 2, 4 or 8 bools read as one int
                random_allowed_words(u, allowed, allowed.view(word)[..., 0], out)
            else:
                random_allowed(u, allowed, out)
            return out
        pick = (u * allowed.sum(axis=-1)).astype(np.int64)
        # the pick-th allowed action (with no fault the allowed ones are 0..degree, so pick itself)
        return (np.cumsum(allowed, axis=-1) <= pick[..., None]).sum(axis=-1)


class ShortestPathPolicy:
    """Next hop on the shortest path by length (Floyd-Warshall tables of the topology).

    ``bandwidth_limit=True`` ("shortest-bl", the paper's Floyd with bandwidth limit): the
    packet keeps asking for its shortest-path link and waits while the link is full (the
    simulator refuses the claim, counted as a blocked attempt). ``False`` ("shortest",
    the paper's Floyd): the same route, simulated with link capacity lifted.
    """

    ignores_capacity: bool

    def __init__(self, topology: Topology, bandwidth_limit: bool = True) -> None:
        self.next_action = topology.next_action
        self.ignores_capacity = not bandwidth_limit
        self.name = "shortest-bl" if bandwidth_limit else "shortest"

    def act(self, obs: Observation, rng: np.random.Generator) -> np.ndarray:
        if obs.next_hop is not None:  # the tables of the links usable now
            return obs.next_hop
        return self.next_action[obs.node, obs.target]


class AdaptivePolicy:
    """Shortest path with an expected wait per link ("adaptive"): the congestion-aware rule
    a network engineer tries before RL, from what the packet's router knows locally.

    Each usable link k costs ``length_k + 1`` (the hop) + the far end's shortest distance to
    the target + ``wait_weight`` x the steps the packet expects to wait for room on k: 0 if
    it fits once the load leaving this step has left (a release frees room for the claims
    after it in the same step), else half the link's length (a packet on it is halfway
    across, on average). The packet claims its cheapest link, as shortest-bl claims its one
    (waiting instead cost a third of the throughput: a claim can win room freed that step).
    Every quantity is a column of the packet's observation (the same fault-aware distances
    and loads the learned policies see), so it runs on any network and under faults.
    """

    ignores_capacity = False

    def __init__(self, topology: Topology, wait_weight: float = 1.0, capacity: float = 1.0) -> None:
        self.spec = ObsSpec.for_topology(topology)
        self.wait_weight, self.capacity = wait_weight, capacity
        self.name = "adaptive" if wait_weight == 1.0 else f"adaptive:{wait_weight:g}"

    def act(self, obs: Observation, rng: np.random.Generator) -> np.ndarray:
        f, d, spec = obs.features, self.spec.max_degree, self.spec
        col = lambda field: f[..., slot_columns(d, field)]  # noqa: E731
        usable = obs.action_mask[..., 1 : 1 + d]
        length = col(Slot.LENGTH) * spec.length_scale
        size = (obs.size / self.capacity)[..., None]
        load, leaving = col(Slot.LOAD), col(Slot.RELEASING)
        wait = np.where(load - leaving + size <= 1.0 + 1e-9, 0.0, length / 2)
        cost = length + 1.0 + col(Slot.FAR_DIST) * spec.dist_scale + self.wait_weight * wait
        cost = np.where(usable, cost, np.inf)
        return np.where(usable.any(-1), cost.argmin(-1) + 1, 0).astype(np.int64)


BASELINES = ("random", "shortest", "shortest-bl", "adaptive")


def make_baseline(name: str, topology: Topology) -> Policy | None:
    """The rule-based policy ``name`` (one of :data:`BASELINES`, or ``adaptive:W`` for another
    wait weight), or None for another name."""
    if name == "random":
        return RandomPolicy()
    if name in ("shortest", "shortest-bl"):
        return ShortestPathPolicy(topology, bandwidth_limit=name == "shortest-bl")
    if name == "adaptive" or name.startswith("adaptive:"):
        try:
            weight = float(name.partition(":")[2] or 1.0)
        except ValueError:
            raise ValueError(f"policy {name!r}: adaptive:W needs a number W (the wait weight)") from None
        if not weight >= 0.0:
            raise ValueError(f"policy {name!r}: the wait weight must be >= 0")
        return AdaptivePolicy(topology, weight)
    return None
