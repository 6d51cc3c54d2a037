"""The ROS trainer's population: M DQN learners fine-tuning one deployed model from the
one shared buffer of the routers' network-steps (``evo-shared``, online).

:class:`OnlinePopulation` holds the members in this process;
:class:`~dgn_routing.learn.population_ray.RayOnlinePopulation` holds each in a Ray actor
(``trainer_backend: ray``), with the same methods, so that the trainer node drives either:

- ``add(record, link)``: one network-step (features, neighbours, their mask, actions,
  rewards, ended flags), linked to the one before unless ``link`` is false;
- ``train(owed)``: take up to ``owed`` recorded ticks' rounds of updates (one update per
  member a round, none before ``learning_starts`` records); the number taken. In this process
  one round at a time, so the node's timer stays short; on Ray up to ``ROUNDS_PER_CALL``
  owed rounds in one call that the node does not wait for;
- ``busy()``: whether a call started by ``train`` is still running;
- ``take_losses()``, ``fitness(...)``, ``evolve(best, copies)``, ``model(i)``, ``nodes``, ``close()``.
"""

from __future__ import annotations

import platform

import numpy as np
from torch import nn

from ..core.kernels import compiled_unavailable, warm
from ..core.observation import ObsSpec
from ..core.rollout import run_policy
from ..core.sim import Scenario
from ..core.topology import Topology
from .dgn import RoutingQNet
from .hparams import DQNConfig
from .learner import DQNLearner
from .policy import QNetPolicy
from .replay import StepReplay

__all__ = ["OnlinePopulation", "OnlineLearners", "fitness"]


def fitness(model: nn.Module, spec: ObsSpec, topology: Topology, scenario: Scenario, steps: int, seed: int) -> float:
    """A member's fitness: its greedy reward per step over ``steps`` steps of the core
    simulator (+10 per delivery, -0.2 per refused claim), two networks of ``seed``."""
    model.eval()
    res = run_policy(topology, scenario, QNetPolicy(model, spec, "member"), steps, steps // 5, 2, seed)
    model.train()
    m = res.as_dict()
    return float(10.0 * m["throughput"] - 0.2 * m["blocked_per_step"])


class OnlineLearners:
    """Learners that all start from ``base`` and learn from one replay (what a Ray actor
    holds one of, with its own copy of the replay; this process holds them all)."""

    def __init__(self, base: RoutingQNet, spec: ObsSpec, cfg: DQNConfig, members: int, seed) -> None:
        self.spec, self.cfg = spec, cfg
        # the simulator's kernels for fitness(), loaded or compiled now, before the trainer
        # listens: a first generation that compiled them stalled 12 s mid-run (an empty cache)
        if compiled_unavailable() is None:
            warm()
        self.learners = []
        for _ in range(members):
            model = RoutingQNet(base.config)
            model.load_state_dict(base.state_dict())
            model.train()
            self.learners.append(DQNLearner(cfg, spec, model))
        self.replay = StepReplay(cfg.buffer_size, cfg.packets, spec.n_features, spec.neighbours, spec.max_degree)
        self.rng = np.random.default_rng(seed)
        self.prev_idx = None
        self.losses: list[float] = []

    def add(self, record: tuple, link: bool) -> None:
        idx = self.replay.add(*record)
        if link and self.prev_idx is not None:
            self.replay.link(self.prev_idx, idx)
        self.prev_idx = idx

    def rounds(self, n: int) -> None:
        """``n`` rounds of one update a learner (none before ``learning_starts`` records)."""
        for _ in range(n):
            if self.replay.size < self.cfg.learning_starts or not self.replay.valid().size:
                return
            for learner in self.learners:
                self.losses.append(learner.update(self.replay, self.rng))

    def take_losses(self) -> list[float]:
        out, self.losses = self.losses, []
        return out


class OnlinePopulation:
    """The members in this process (see the module docstring)."""

    def __init__(self, base: RoutingQNet, spec: ObsSpec, cfg: DQNConfig, members: int, seed) -> None:
        self.spec = spec
        self.here = OnlineLearners(base, spec, cfg, members, seed)
        self.nodes = [platform.node()] * members
        self.bytes_moved = 0  # nothing leaves the process

    @property
    def records(self) -> int:
        return self.here.replay.size

    def add(self, record: tuple, link: bool) -> None:
        self.here.add(record, link)

    def train(self, owed: int) -> int:
        taken = min(owed, 1)
        self.here.rounds(taken)
        return taken

    def busy(self) -> bool:
        return False

    def take_losses(self) -> list[float]:
        return self.here.take_losses()

    def fitness(self, topology: Topology, scenario: Scenario, steps: int, seed: int) -> list[float]:
        return [fitness(lr.model, self.spec, topology, scenario, steps, seed) for lr in self.here.learners]

    def evolve(self, best: int, copies: list[int]) -> None:
        for i in copies:
            self.here.learners[i].take_from(self.here.learners[best])

    def model(self, i: int) -> RoutingQNet:
        return self.here.learners[i].model

    def close(self) -> None:
        pass
