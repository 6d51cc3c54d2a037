"""Learned policies: a Q network acting greedily, and the ``dgn:<name>`` resolver.

``dgn:<name>`` loads a shipped checkpoint by name (``dgn:dgn20``, ``dgn:general``, see
``dgn_routing/checkpoints/``) or a checkpoint path (``dgn:runs/x/final`` with or without
``.safetensors``).
"""

from __future__ import annotations

from functools import cached_property

import numpy as np
import torch

from ..core.observation import Observation, ObsSpec
from ..core.topology import Topology
from .checkpoint import load_checkpoint
from .dgn import RoutingQNet
from .inference import NumpyQNet
from .registry import resolve_checkpoint
from .weights import fit_to

__all__ = ["QNetPolicy", "load_policy", "q_values"]

def q_values(model: RoutingQNet, obs: Observation) -> torch.Tensor:
    with torch.no_grad():
        q, _ = model(
            torch.from_numpy(obs.features),
            torch.from_numpy(obs.neighbours),
            torch.from_numpy(obs.neighbour_mask),
            torch.from_numpy(obs.action_mask),
        )
    return q


class QNetPolicy:
    """Greedy actions of a Q network over the allowed actions."""

    ignores_capacity = False

    def __init__(self, model: RoutingQNet, spec: ObsSpec, name: str, sidecar: dict | None = None) -> None:
        self.model, self.spec, self.name = model, spec, name
        self.sidecar = sidecar or {}  # what the checkpoint says about itself (training, metrics)

    def act(self, obs: Observation, rng: np.random.Generator) -> np.ndarray:
        return q_values(self.model, obs).argmax(dim=-1).numpy()

    @cached_property
    def numpy_net(self) -> NumpyQNet:
        """The model's weights as NumPy inference (what the policy nodes run; taken once)."""
        return NumpyQNet(self.model.config, {k: v.detach().cpu().numpy() for k, v in self.model.state_dict().items()})


def load_policy(name: str, topology: Topology) -> QNetPolicy:
    # Inference runs on a few hundred packets a step: one thread is fastest, and more
    # threads oversubscribe cores shared with other processes (measured: 1.8 ms vs 88 ms a
    # step with two training processes on the 2-core machine).
    torch.set_num_threads(1)
    path = resolve_checkpoint(name)
    model, spec, sidecar = load_checkpoint(path)
    return QNetPolicy(model, fit_to(spec, topology, path.name), f"dgn:{name}", sidecar)
