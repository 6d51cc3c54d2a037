"""Rule-based routing policies.

A policy maps an :class:`~dgn_routing.core.observation.Observation` of a batch to actions of
shape (B, P). A policy that learns while it routes (Q-routing) may also define
``before_step(sim)`` and ``after_step(sim, result)``; the rollout calls them. Learned
policies and the names every tool resolves are in :mod:`dgn_routing.learn.registry`.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from .kernels import compiled_unavailable, random_allowed
from .observation import Observation
from .topology import Topology

__all__ = ["BASELINES", "Policy", "RandomPolicy", "ShortestPathPolicy", "make_baseline"]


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
            random_allowed(u, np.ascontiguousarray(allowed), out)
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


BASELINES = ("random", "shortest", "shortest-bl")


def make_baseline(name: str, topology: Topology) -> Policy | None:
    """The rule-based policy ``name`` (one of :data:`BASELINES`), or None for another name."""
    if name == "random":
        return RandomPolicy()
    if name in ("shortest", "shortest-bl"):
        return ShortestPathPolicy(topology, bandwidth_limit=name == "shortest-bl")
    return None
