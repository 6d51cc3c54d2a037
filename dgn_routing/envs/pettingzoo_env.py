"""PettingZoo ``ParallelEnv`` over one simulated network (a thin adapter, no rules here).

Agents are the P packet *slots* ``packet_0 .. packet_{P-1}``: the task is continuing, so
a delivered packet's slot immediately holds a new packet and the agent stays alive
(``infos[agent]["delivered"]`` marks the step its packet was delivered, with its delay).
All agents are truncated together after ``max_cycles`` steps.

Observation of an agent: a dict with ``observation`` (the feature vector of
:mod:`dgn_routing.core.observation`), ``action_mask`` (int8, 1 + max degree) and
``neighbours`` (K packet-slot indices, -1 where absent). An action outside the mask
is treated as "stay" and flagged in ``infos[agent]["invalid_action"]``.
"""

from __future__ import annotations

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from ..core.observation import ObsSpec, observe
from ..core.sim import BatchedRoutingSim, Scenario
from ..core.topology import Topology, dgn20

__all__ = ["RoutingParallelEnv"]


class RoutingParallelEnv(ParallelEnv):
    metadata = {"name": "dgn_routing_v0", "render_modes": []}

    def __init__(
        self,
        topology: Topology | None = None,
        scenario: Scenario | None = None,
        max_cycles: int = 1000,
        spec: ObsSpec | None = None,
    ) -> None:
        self.topology = topology or dgn20()
        self.scenario = scenario or Scenario()
        self.max_cycles = max_cycles
        self.spec = spec or ObsSpec.for_topology(self.topology, neighbours=self.scenario.neighbours)
        self.possible_agents = [f"packet_{i}" for i in range(self.scenario.packets)]
        self.agents: list[str] = []
        self._sim: BatchedRoutingSim | None = None
        self._obs_space = spaces.Dict(
            {
                "observation": spaces.Box(0.0, np.inf, (self.spec.n_features,), np.float32),
                "action_mask": spaces.Box(0, 1, (self.spec.n_actions,), np.int8),
                "neighbours": spaces.Box(-1, self.scenario.packets - 1, (self.spec.neighbours,), np.int64),
            }
        )
        self._act_space = spaces.Discrete(self.spec.n_actions)

    def observation_space(self, agent: str) -> spaces.Space:
        return self._obs_space  # the same object every call, as the API test requires

    def action_space(self, agent: str) -> spaces.Space:
        return self._act_space

    def reset(self, seed: int | None = None, options: dict | None = None):
        if seed is None:
            seed = 0 if self._sim is None else self._sim.seed + 1
        self._sim = BatchedRoutingSim(self.topology, self.scenario, batch=1, seed=seed)
        self.agents = list(self.possible_agents)
        self._cycle = 0
        obs, mask = self._observe()
        return obs, {a: {} for a in self.agents}

    def _observe(self) -> tuple[dict, np.ndarray]:
        o = observe(self._sim, self.spec)
        nb = np.where(o.neighbour_mask[0], o.neighbours[0], -1)
        mask = o.action_mask[0].astype(np.int8)
        obs = {
            a: {"observation": o.features[0, i], "action_mask": mask[i], "neighbours": nb[i]}
            for i, a in enumerate(self.agents)
        }
        return obs, mask

    def step(self, actions: dict[str, int]):
        sim = self._sim
        if sim is None:
            raise RuntimeError("call reset() before step()")
        mask = observe(sim, self.spec).action_mask[0]
        a = np.zeros(self.scenario.packets, np.int64)
        invalid = np.zeros(self.scenario.packets, bool)
        for i, agent in enumerate(self.agents):
            act = int(actions.get(agent, 0))
            if 0 <= act < mask.shape[1] and mask[i, act]:
                a[i] = act
            else:
                invalid[i] = True
        result = sim.step(a[None])
        self._cycle += 1
        obs, _ = self._observe()
        rewards = {agent: float(result.rewards[0, i]) for i, agent in enumerate(self.agents)}
        terminations = {agent: False for agent in self.agents}
        done = self._cycle >= self.max_cycles
        truncations = {agent: done for agent in self.agents}
        infos = {
            agent: {
                "delivered": bool(result.delivered[0, i]),
                "delay": int(result.delays[0, i]),
                "blocked": bool(result.blocked[0, i]),
                "invalid_action": bool(invalid[i]),
            }
            for i, agent in enumerate(self.agents)
        }
        if done:
            self.agents = []
        return obs, rewards, terminations, truncations, infos
