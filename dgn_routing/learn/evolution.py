"""MAPPER-style evolutionary population training (Liu et al., IROS 2020, as the seed uses it).

A population of M members trains side by side in lockstep. At every simulator step each
member acts on its own parallel networks (its own traffic), stores the step, and makes one
update. **An episode** of the continuing task is a fixed window of ``episode_steps`` (T)
simulator steps; **a generation** is ``interval`` (K) episodes. At the end of a generation:

- R_i = member i's reward accumulated over the generation (sum over steps of the mean,
  over its parallel networks, of the packets' summed rewards: +10 per delivery, -0.2 per
  refused claim; exploration included, the same schedule for every member);
- Rn_i = R_i / (R_max - R_min) (all Rn_i = 0 when R_max == R_min);
- j = argmax R (ties: the lowest index); member i != j takes j's weights with probability
  p_i = 1 - exp(eta * (Rn_i - Rn_j)), one draw from the run's seeded generator
  (``evo-mutation``: one draw per sub-module: encoder, each relation layer, Q head).

A member that takes weights takes, for the same parameters, **the target network and the
Adam state too**: the target is the bootstrap of those weights (keeping the old one would
regress the new weights towards the replaced model's values) and Adam's moments are
scaled to the copied parameters' gradient history (keeping them would give the first
updates after a copy step sizes meant for another model). Its replay buffer, traffic
and random stream stay its own.

Variants: ``evo-independent`` (one replay per member), ``evo-shared`` (one
:class:`~dgn_routing.learn.replay.StepReplay` object that every member writes to, in member
order, and samples from), ``evo-mutation`` (independent buffers, per-sub-module copy),
``mapper-a2c`` (MAPPER's own scheme: independent learners, one small actor-critic per
agent, i.e. per packet slot, trained with advantage actor-critic, same evolutionary step).

``workers`` = 2 runs the members' act and update phases in two threads (PyTorch and
NumPy release the GIL in their kernels); writes to a shared buffer happen between the
phases in member order, so the result does not depend on thread timing.
"""

from __future__ import annotations

import json
import math
import shutil
import sys
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path

import numpy as np
import torch
from torch import nn

from ..core.features import Own
from ..core.files import CheckpointError, atomic_write_bytes
from ..core.observation import Observation, ObsSpec
from ..core.sim import Scenario
from ..core.topology import Topology, load_topology
from .checkpoint import save_checkpoint
from .dqn import ParallelNetworks, make_pool, select_actions, training_spec
from .eval_log import EvalLog
from .hparams import DQNConfig
from .dgn import RoutingQNet
from .learner import DQNLearner, load_param_state, model_config, param_state, potential
from .policy import QNetPolicy
from .replay import StepReplay
from .train_state import (config_differences, learner_tensors, load_learner_tensors, load_networks_state,
                          networks_state, prefixed, read_state, write_state)

__all__ = ["EVO_ALGOS", "AgentActorCritic", "EvoConfig", "Generation", "build_population", "select", "train_population"]

EVO_ALGOS = ("evo-independent", "evo-shared", "evo-mutation", "mapper-a2c")


@dataclass
class EvoConfig:
    algo: str = "evo-shared"
    population: int = 4  # M
    interval: int = 2  # K: episodes per generation
    episode_steps: int = 100  # T: simulator steps per episode of the continuing task
    eta: float = 1.0  # evolution rate
    workers: int = 2  # 1: members one at a time (PyTorch may use both cores); 2: two threads
    a2c_rollout: int = 5  # mapper-a2c: steps per update (n-step returns)
    a2c_lr: float = 3e-3  # measured: 7e-4 had not left zero throughput after 1200 steps, 1e-2 unstable
    a2c_hidden: int = 64
    a2c_entropy: float = 0.01
    a2c_value: float = 0.5
    # generations between saved states that --resume goes on from; 0: the first generation's
    # end at or past each evaluation, and the last (a state holds every replay: it is big)
    state_every: int = 0
    dqn: DQNConfig = field(default_factory=DQNConfig)  # the members' own hyperparameters (algo dgn)

    @classmethod
    def keys(cls) -> tuple[str, ...]:
        return tuple(f.name for f in fields(cls) if f.name != "dqn")

    def __post_init__(self) -> None:
        if self.algo not in EVO_ALGOS:
            raise ValueError(f"unknown evolutionary algo {self.algo!r}; choose one of {EVO_ALGOS}")
        for name in ("population", "interval", "episode_steps", "workers", "a2c_rollout"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.population < 2:
            raise ValueError(f"a population needs at least 2 members, got {self.population}")
        if self.eta < 0:
            raise ValueError(f"eta must be >= 0, got {self.eta}")
        if self.state_every < 0:
            raise ValueError(f"state_every must be >= 0, got {self.state_every}")


@dataclass
class Generation:
    """One evolutionary step: inputs, probabilities, draws and who copied what from whom."""

    rewards: list[float]
    normalised: list[float]
    best: int
    probabilities: list[float]
    draws: list[list[float]]  # (M, parts)
    copies: list[list[bool]]  # (M, parts): member i takes part k from the best

    def as_dict(self) -> dict:
        return asdict(self)


def select(rewards, eta: float, rng: np.random.Generator, parts: int = 1) -> Generation:
    """The evolutionary step on accumulated rewards (see the module docstring)."""
    r = np.asarray(rewards, np.float64)
    if r.ndim != 1 or r.size < 2 or not np.isfinite(r).all():
        raise ValueError(f"rewards must be a finite vector of >= 2 members, got {rewards!r}")
    span = r.max() - r.min()
    rn = r / span if span > 0 else np.zeros_like(r)
    best = int(np.argmax(r))
    p = 1.0 - np.exp(eta * (rn - rn[best]))
    p[best] = 0.0  # the best never replaces itself
    draws = rng.random((r.size, parts))
    copies = draws < p[:, None]
    copies[best] = False
    return Generation(r.tolist(), rn.tolist(), best, p.tolist(), draws.tolist(), copies.tolist())


def _member_networks(cfg: DQNConfig, scenario: Scenario, spec: ObsSpec) -> ParallelNetworks:
    """A member's own parallel networks: its topology, or its graph pool (``mix:LO-HI`` or
    ``zoo:LO-HI:DIR``) of graphs up to the spec's degree, with its traffic seed."""
    pool = make_pool(cfg.topology, spec.max_degree, cfg.seed)
    fixed = None if pool else load_topology(cfg.topology)
    return ParallelNetworks(cfg, scenario, spec, fixed, pool)


class PopulationMember:
    """What every member does alike with its ``model``: take another's parts, act as a policy, save."""

    def take_from(self, best: PopulationMember, names: list[str]) -> None:
        self.take_parts(best.export_parts(names))

    def policy(self, name: str):
        return member_policy(self.cfg, self.spec, self.model, name)

    def save(self, path: Path, meta: dict) -> Path:
        return save_member(self.cfg, self.spec, self.model, path, meta)

    def state(self, with_replay: bool = True) -> tuple[dict, dict, dict]:
        """(tensors, arrays, JSON) that restore this member exactly at a generation's end:
        model, target and Adam, its networks, random stream and reward so far, its replay
        (unless ``with_replay`` is false: a shared one is saved once) or its rollout."""
        arrays, networks = networks_state(self.envs)
        meta = {"networks": networks, "rng": self.rng.bit_generator.state, "reward": self.reward,
                "losses": list(self.losses)}
        tensors = self._own_state(arrays, meta, with_replay)
        return tensors, arrays, meta

    def load_state(self, tensors: dict, arrays: dict, meta: dict) -> None:
        load_networks_state(self.envs, arrays, meta["networks"])
        self.rng.bit_generator.state = meta["rng"]
        self.reward, self.losses = float(meta["reward"]), list(meta["losses"])
        self._load_own_state(tensors, arrays, meta)


class _DQNMember(PopulationMember):
    """One DGN learner (:class:`DQNLearner`) with its own networks, random stream and
    replay (its own, or the population's shared one)."""

    def __init__(self, index: int, cfg: DQNConfig, spec: ObsSpec, scenario: Scenario, replay: StepReplay) -> None:
        self.index, self.cfg, self.spec = index, cfg, spec
        torch.manual_seed(cfg.seed)
        self.learner = DQNLearner(cfg, spec)
        self.model = self.learner.model
        self.envs = _member_networks(cfg, scenario, spec)
        self.rng = np.random.default_rng([cfg.seed, 3])
        self.replay = replay
        self.prev_idx: dict[int, int] = {}  # writer -> its newest step in the replay (see record_step)
        self.pending = None
        self.reward = 0.0  # accumulated over the current generation
        self.losses: list[float] = []

    def parts(self) -> list[str]:
        return self.learner.parts()

    def act(self, step: int) -> None:
        redrawn = self.envs.maybe_redraw(step)  # new graphs: this step does not follow the last one
        obs = self.envs.observe()
        actions = select_actions(self.cfg, self.model, obs, self.rng, step, self.spec)
        rewards, done, _, _ = self.envs.step(actions)
        self.pending = (obs[0], obs[1], obs[2], actions, rewards, done, redrawn)
        self.reward += float(rewards.sum(axis=1).mean())

    def store(self) -> None:
        record_step(self.replay, self.prev_idx, self.index, self.pending)
        self.pending = None

    def update(self, step: int) -> None:
        if step >= self.cfg.learning_starts and self.replay.valid().size:
            self.losses.append(self.learner.update(self.replay, self.rng))

    def export_parts(self, names: list[str]) -> dict:
        return self.learner.export_parts(names)

    def take_parts(self, parts: dict) -> None:
        self.learner.take_parts(parts)

    def _own_state(self, arrays: dict, meta: dict, with_replay: bool) -> dict:
        if with_replay:
            arrays.update({f"replay.{k}": v for k, v in self.replay.state_arrays().items()})
        meta["prev_idx"] = {str(w): [int(x) for x in idx] for w, idx in self.prev_idx.items()}
        return learner_tensors(self.model, self.learner.opt, self.learner.target)

    def _load_own_state(self, tensors: dict, arrays: dict, meta: dict) -> None:
        load_learner_tensors(tensors, self.model, self.learner.opt, self.learner.target)
        if "replay.meta" in arrays:
            self.replay.load_state_arrays(prefixed(arrays, "replay."))
        self.prev_idx = {int(w): np.array(idx, np.int64) for w, idx in meta["prev_idx"].items()}


def record_step(replay: StepReplay, prev_idx: dict[int, int], writer: int, pending: tuple) -> None:
    """Add one member's step (``act``'s pending) to ``replay`` and link it to that member's
    step before (unless its graphs were redrawn). A shared buffer and each Ray member's copy
    of it get every member's steps through this, in member order, so they hold the same."""
    *step, redrawn = pending
    idx = replay.add(*step)
    if writer in prev_idx and not redrawn:
        replay.link(prev_idx[writer], idx)
    prev_idx[writer] = idx


class AgentActorCritic(nn.Module):
    """One small actor-critic per agent (packet slot), as MAPPER's independent learners:
    the weights of all P agents are stacked, so every agent runs in one batched op, but no
    weight is shared. Input: the packet's own observation (no communication)."""

    def __init__(self, agents: int, n_features: int, n_actions: int, hidden: int) -> None:
        super().__init__()

        def stack(*shape: int, fan_in: int) -> nn.Parameter:
            bound = 1.0 / math.sqrt(fan_in)
            return nn.Parameter(torch.empty(agents, *shape).uniform_(-bound, bound))

        self.w1, self.b1 = stack(n_features, hidden, fan_in=n_features), stack(hidden, fan_in=n_features)
        self.w2, self.b2 = stack(hidden, hidden, fan_in=hidden), stack(hidden, fan_in=hidden)
        self.wp, self.bp = stack(hidden, n_actions, fan_in=hidden), stack(n_actions, fan_in=hidden)
        self.wv, self.bv = stack(hidden, 1, fan_in=hidden), stack(1, fan_in=hidden)

    def submodules(self) -> dict[str, nn.Module]:
        return {"agents": self}

    def forward(self, features: torch.Tensor, action_mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = torch.relu(torch.einsum("npf,pfh->nph", features, self.w1) + self.b1)
        h = torch.relu(torch.einsum("nph,phk->npk", h, self.w2) + self.b2)
        logits = torch.einsum("nph,pha->npa", h, self.wp) + self.bp
        value = (torch.einsum("nph,pho->npo", h, self.wv) + self.bv).squeeze(-1)
        return logits.masked_fill(~action_mask, -1e9), value


class _A2CPolicy:
    ignores_capacity = False

    def __init__(self, net: AgentActorCritic, spec: ObsSpec, name: str, allow_stay: bool) -> None:
        self.net, self.spec, self.name, self.allow_stay = net, spec, name, allow_stay

    def act(self, obs: Observation, rng: np.random.Generator) -> np.ndarray:
        am = torch.from_numpy(obs.action_mask).clone()
        if not self.allow_stay:
            am[..., 0] = False
        with torch.no_grad():
            logits, _ = self.net(torch.from_numpy(obs.features), am)
        return logits.argmax(-1).numpy()


class _A2CMember(PopulationMember):
    """MAPPER's learner: P independent actor-critics (one per packet slot), n-step A2C."""

    def __init__(self, index: int, cfg: DQNConfig, evo: EvoConfig, spec: ObsSpec, scenario: Scenario) -> None:
        self.index, self.cfg, self.evo, self.spec = index, cfg, evo, spec
        torch.manual_seed(cfg.seed)
        self.model = AgentActorCritic(cfg.packets, spec.n_features, spec.n_actions, evo.a2c_hidden)
        self.opt = torch.optim.Adam(self.model.parameters(), lr=evo.a2c_lr)
        self.envs = _member_networks(cfg, scenario, spec)
        self.rng = np.random.default_rng([cfg.seed, 3])
        self.rollout: list[tuple] = []
        self.reward = 0.0
        self.losses: list[float] = []

    def parts(self) -> list[str]:
        return ["agents"]

    def _mask(self, amask: np.ndarray) -> torch.Tensor:
        am = torch.from_numpy(amask).clone()
        if not self.cfg.allow_stay:
            am[..., 0] = False
        return am

    def act(self, step: int) -> None:
        if self.envs.maybe_redraw(step):
            self.rollout = []
        feats, _, _, amask, _ = self.envs.observe()
        am = self._mask(amask)
        with torch.no_grad():
            logits, _ = self.model(torch.from_numpy(feats), am)
        probs = torch.softmax(logits, -1).numpy().astype(np.float64)
        u = self.rng.random(probs.shape[:-1] + (1,))
        actions = np.minimum((probs.cumsum(-1) < u).sum(-1), probs.shape[-1] - 1)
        rewards, done, _, _ = self.envs.step(actions)
        self.reward += float(rewards.sum(axis=1).mean())
        self.rollout.append((feats, am, actions, rewards, done))

    def store(self) -> None:  # on-policy: nothing to share
        pass

    def update(self, step: int) -> None:
        if len(self.rollout) < self.evo.a2c_rollout:
            return
        cfg = self.cfg
        feats, am, actions, rewards, done = (np.stack(x) for x in zip(*self.rollout))  # (T, N, P, ...)
        t_n, n, p = actions.shape
        nxt, _, _, next_am, _ = self.envs.observe()
        f = torch.from_numpy(feats.reshape(t_n * n, p, -1))
        logits, values = self.model(f, torch.from_numpy(am.reshape(t_n * n, p, -1)))
        logits, values = logits.view(t_n, n, p, -1), values.view(t_n, n, p)
        with torch.no_grad():
            _, v_last = self.model(torch.from_numpy(nxt), self._mask(next_am))
        r = torch.from_numpy(rewards)
        not_done = 1.0 - torch.from_numpy(done).float()
        if cfg.shaping:  # the same potential-based shaping as the DQN learners
            phi = potential(torch.from_numpy(feats), self.spec, cfg.shaping)
            phi_next = torch.cat([phi[1:], potential(torch.from_numpy(nxt), self.spec, cfg.shaping)[None]]) * not_done
            r = r + cfg.gamma * phi_next - phi
        returns = torch.empty_like(r)
        running = v_last
        for t in reversed(range(t_n)):
            running = r[t] + cfg.gamma * not_done[t] * running
            returns[t] = running
        adv = returns - values
        logp = torch.log_softmax(logits, -1)
        taken = logp.gather(-1, torch.from_numpy(actions).long().unsqueeze(-1)).squeeze(-1)
        deciding = torch.from_numpy(feats[..., Own.IN_TRANSIT] < 0.5).float()  # packets in transit choose nothing
        pg = -(taken * adv.detach() * deciding).sum() / deciding.sum().clamp(min=1.0)
        entropy = -(logp.exp() * logp.clamp(min=-30)).sum(-1)
        ent = (entropy * deciding).sum() / deciding.sum().clamp(min=1.0)
        loss = pg + self.evo.a2c_value * adv.pow(2).mean() - self.evo.a2c_entropy * ent
        self.opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.model.parameters(), 10.0)
        self.opt.step()
        self.losses.append(float(loss.item()))
        self.rollout = []

    def export_parts(self, names: list[str]) -> dict:
        return {"agents": param_state(self.model, self.opt)} if names else {}

    def take_parts(self, parts: dict) -> None:
        if parts:
            load_param_state(self.model, parts["agents"], self.opt)

    def _own_state(self, arrays: dict, meta: dict, with_replay: bool) -> dict:
        # a rollout that a generation's end cut short goes on after a resume
        for t, (feats, am, actions, rewards, done) in enumerate(self.rollout):
            arrays.update({f"rollout{t}.feats": feats, f"rollout{t}.mask": am.numpy(), f"rollout{t}.actions": actions,
                           f"rollout{t}.rewards": rewards, f"rollout{t}.done": done})
        meta["rollout"] = len(self.rollout)
        return learner_tensors(self.model, self.opt)

    def _load_own_state(self, tensors: dict, arrays: dict, meta: dict) -> None:
        load_learner_tensors(tensors, self.model, self.opt)
        self.rollout = [(arrays[f"rollout{t}.feats"], torch.from_numpy(arrays[f"rollout{t}.mask"]),
                         arrays[f"rollout{t}.actions"], arrays[f"rollout{t}.rewards"], arrays[f"rollout{t}.done"])
                        for t in range(int(meta["rollout"]))]


def new_member_model(evo: EvoConfig, cfg: DQNConfig, spec: ObsSpec) -> nn.Module:
    """A member's model, freshly initialised (the driver's copy of a member that runs elsewhere)."""
    if evo.algo == "mapper-a2c":
        return AgentActorCritic(cfg.packets, spec.n_features, spec.n_actions, evo.a2c_hidden)
    return RoutingQNet(model_config(cfg, spec))


def member_policy(cfg: DQNConfig, spec: ObsSpec, model: nn.Module, name: str):
    if isinstance(model, AgentActorCritic):
        return _A2CPolicy(model, spec, name, cfg.allow_stay)
    return QNetPolicy(model, spec, name)


def save_member(cfg: DQNConfig, spec: ObsSpec, model: nn.Module, path: Path, meta: dict) -> Path:
    """A member's checkpoint: DGN variants as the DQN trainer's (``dgn:<path>``); mapper-a2c
    as its stacked weights and a JSON of its shape."""
    if not isinstance(model, AgentActorCritic):
        return save_checkpoint(path, model, spec, meta)
    from safetensors.torch import save as st_save

    weights = Path(str(path) + ".safetensors")
    atomic_write_bytes(weights, st_save({k: v.detach().contiguous() for k, v in model.state_dict().items()}))
    atomic_write_bytes(Path(str(path) + ".json"),
                       (json.dumps({"kind": "mapper-a2c", "agents": cfg.packets,
                                    "obs_spec": spec.to_dict(), **meta}, indent=2) + "\n").encode())
    return weights


@dataclass
class PopulationResult:
    out: Path
    final_checkpoint: Path
    history: list[dict]
    generations: list[dict]
    baseline: dict
    matched_at: dict | None
    backend: dict = field(default_factory=dict)  # nodes, bytes moved, evolutionary steps' time, actor startup


def member_config(evo: EvoConfig, i: int) -> DQNConfig:
    # members differ in initial weights, traffic and exploration: seed*1000 + i (member 0
    # of seed s shares the single-model run's traffic and initialisation)
    return replace(evo.dqn, algo="dgn", seed=evo.dqn.seed * 1000 + i)


def population_setup(evo: EvoConfig) -> tuple[ObsSpec, Scenario, Topology]:
    """The observation spec every member is built for, the scenario and the evaluation topology."""
    cfg = evo.dqn
    spec, _, _, eval_topo = training_spec(cfg)
    return spec, Scenario(cfg.packets, arrival=cfg.arrival, neighbours=cfg.neighbours), eval_topo


def new_replay(evo: EvoConfig, spec: ObsSpec) -> StepReplay:
    cfg = evo.dqn
    return StepReplay(cfg.buffer_size, cfg.packets, spec.n_features, cfg.neighbours, spec.max_degree)


def build_member(evo: EvoConfig, i: int, spec: ObsSpec, scenario: Scenario, replay: StepReplay | None = None):
    """Member i (DGN variants: with ``replay``, else a replay of its own)."""
    if evo.algo == "mapper-a2c":
        return _A2CMember(i, member_config(evo, i), evo, spec, scenario)
    return _DQNMember(i, member_config(evo, i), spec, scenario, replay or new_replay(evo, spec))


def build_population(evo: EvoConfig) -> tuple[list, ObsSpec, Scenario, Topology]:
    """The members (with their replay buffers: one shared object for ``evo-shared``),
    the observation spec, the scenario and the evaluation topology."""
    spec, scenario, eval_topo = population_setup(evo)
    shared = new_replay(evo, spec) if evo.algo == "evo-shared" else None
    members = [build_member(evo, i, spec, scenario, shared) for i in range(evo.population)]
    return members, spec, scenario, eval_topo


class LocalMembers:
    """The population in this process: ``workers`` threads step the members (see the module
    docstring). :class:`~dgn_routing.learn.population_ray.RayMembers` is the same interface
    over Ray actors; :func:`train_population` drives either."""

    def __init__(self, evo: EvoConfig) -> None:
        import platform

        self.members, self.spec, self.scenario, self.eval_topo = build_population(evo)
        self.shared = evo.algo == "evo-shared"
        self.pool = ThreadPoolExecutor(evo.workers) if evo.workers > 1 else None
        self.nodes = [platform.node()] * len(self.members)  # where each member runs
        self.bytes_moved = 0  # nothing leaves the process

    def _each(self, fn: Callable) -> None:
        if self.pool is None:
            for mb in self.members:
                fn(mb)
        else:
            list(self.pool.map(fn, self.members))  # list(): re-raises a member's exception here

    def parts(self) -> list[str]:
        return self.members[0].parts()

    def run(self, start: int, stop: int) -> list[float]:
        """Steps ``start`` to ``stop - 1``; per member, the sum over them of its generation's reward so far."""
        sums = [0.0] * len(self.members)
        for step in range(start, stop):
            self._each(lambda mb, s=step: mb.act(s))
            for mb in self.members:  # member order: a shared buffer's content is independent of threads
                mb.store()
            self._each(lambda mb, s=step: mb.update(s))
            for i, mb in enumerate(self.members):
                sums[i] += mb.reward
        return sums

    def rewards(self) -> list[float]:
        return [mb.reward for mb in self.members]

    def evolve(self, best: int, takes: dict[int, list[str]]) -> None:
        """Member i takes sub-modules ``takes[i]`` from ``best``; every generation reward restarts."""
        for i, names in takes.items():
            self.members[i].take_from(self.members[best], names)
        for mb in self.members:
            mb.reward = 0.0

    def take_restarts(self) -> list[dict]:
        return []  # (a member here fails with the process)

    def losses(self) -> list[float]:
        out = [x for mb in self.members for x in mb.losses]
        for mb in self.members:
            mb.losses = []
        return out

    def member(self, i: int):
        """Member i's model, with ``policy(name)`` and ``save(path, meta)``."""
        return self.members[i]

    def state(self) -> list[tuple]:
        """Each member's :meth:`~PopulationMember.state` (a shared buffer once: in member 0's)."""
        return [mb.state(with_replay=i == 0 or not self.shared) for i, mb in enumerate(self.members)]

    def load_state(self, states: list[tuple], generation: int, step: int) -> None:
        """Every member as :meth:`state` saved it at the end of ``generation`` (``step``)."""
        for mb, st in zip(self.members, states, strict=True):
            mb.load_state(*st)

    def close(self) -> None:
        if self.pool is not None:
            self.pool.shutdown()


def train_population(evo: EvoConfig, out: str | Path, progress: bool = True,
                     log: Callable[[str], None] | None = None, backend: str = "local",
                     address: str | None = None, resume: bool = False) -> PopulationResult:
    """Train a population; writes ``log.csv``, ``generations.jsonl``, TensorBoard (the
    DQN trainer's tags) and the best member's checkpoints ``best``/``latest``/``final``
    (DGN variants: loadable as ``dgn:<out>/final``). ``backend`` ``ray``: one Ray actor a
    member, on the cluster at ``address`` (None: a cluster of this machine); the same seed
    gives the same run as ``local``. At generations' ends (``state_every``) ``out/state``
    gets the whole run's state; ``resume`` goes on from there (on either backend) exactly as the
    run would have gone on."""
    cfg = evo.dqn
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    log = log or (lambda msg: print(msg, file=sys.stderr))
    saved = _load_population_state(out / "state", evo) if resume else None  # (before a cluster starts)
    torch.set_num_threads(1 if evo.workers > 1 or backend == "ray" else cfg.threads)
    if backend == "ray":
        from .population_ray import RayMembers

        pop = RayMembers(evo, address, log)
    elif backend == "local":
        pop = LocalMembers(evo)
    else:
        raise ValueError(f"backend must be local or ray, got {backend!r}")
    scenario, eval_topo = pop.scenario, pop.eval_topo
    m = evo.population
    evo_rng = np.random.default_rng([cfg.seed, 11])
    names = pop.parts()
    n_parts = len(names) if evo.algo == "evo-mutation" else 1
    gen_path = out / "generations.jsonl"
    generations: list[dict] = []
    best_member, step, reward_acc, wall_before = 0, 0, 0.0, 0.0
    if saved is None:
        (out / "config.json").write_text(json.dumps(_config_dict(evo), indent=2) + "\n")
        gen_path.write_text("")
        evals = EvalLog(out, cfg, eval_topo, scenario, "best_member")
    else:
        driver, states = saved
        pop.load_state(states, len(driver["generations"]), driver["step"])
        evo_rng.bit_generator.state = driver["evo_rng"]
        generations, step, best_member = driver["generations"], driver["step"], driver["best_member"]
        reward_acc, wall_before = driver["reward_acc"], driver["wall_s"]
        # rows written after the saved generation are redone, as they were
        gen_path.write_text("".join(json.dumps(g) + "\n" for g in generations))
        evals = EvalLog(out, cfg, eval_topo, scenario, "best_member", driver["history"], driver["matched_at"],
                        purge_step=step * cfg.envs * m + 1)
        log(f"dgn-routing train: resumed {out} at generation {len(generations)} (step {step}) on --backend {backend}")
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.steps, initial=step, desc=evo.algo, unit="step", file=sys.stderr, leave=False)
    gen_steps = evo.interval * evo.episode_steps
    t0 = rate_t = time.perf_counter()
    rate_step, evolve_s, saved_step = step, 0.0, step
    try:
        while step < cfg.steps:
            # up to the next generation's end or evaluation: a Ray member runs that far on its own
            stop = min(cfg.steps, (step // gen_steps + 1) * gen_steps, (step // cfg.eval_every + 1) * cfg.eval_every)
            sums = pop.run(step, stop)
            reward_acc += float(np.mean(sums))
            if bar is not None:
                bar.update(stop - step)
            step = stop
            if step % gen_steps == 0:
                g = select(pop.rewards(), evo.eta, evo_rng, n_parts)
                takes = {}
                for i, row in enumerate(g.copies):
                    take = [names[k] for k in range(n_parts) if row[k]] if n_parts > 1 else (names if row[0] else [])
                    if take:
                        takes[i] = take
                moved, evolve_t = pop.bytes_moved, time.perf_counter()
                pop.evolve(g.best, takes)
                evolve_s += time.perf_counter() - evolve_t
                best_member = g.best
                entry = {"generation": len(generations) + 1, "step": step, **g.as_dict(),
                         "copied_from_best": {str(i): v for i, v in takes.items()}, "nodes": list(pop.nodes),
                         "bytes_moved": pop.bytes_moved - moved, "restarts": pop.take_restarts()}
                generations.append(entry)
                with gen_path.open("a") as f:
                    f.write(json.dumps(entry) + "\n")
            if step % cfg.eval_every == 0 or step == cfg.steps:
                now = time.perf_counter()
                rate = (step - rate_step) * cfg.envs * m / max(now - rate_t, 1e-9)
                rate_t, rate_step = now, step
                if not generations:  # before the first generation: the best reward so far
                    best_member = int(np.argmax(pop.rewards()))
                mb = pop.member(best_member)
                losses = pop.losses()
                mb.model.eval()
                row = evals.evaluate(mb.policy(evo.algo), step=step, env_steps=step * cfg.envs * m,
                                     wall_s=round(wall_before + now - t0, 2), best_member=best_member,
                                     reward=reward_acc / cfg.eval_every,
                                     td_loss=float(np.mean(losses)) if losses else float("nan"), steps_per_s=rate)
                mb.model.train()
                reward_acc = 0.0
                if bar is not None:
                    bar.set_postfix(delay=f"{row['delay']:.2f}", thr=f"{row['throughput']:.2f}",
                                    bl=f"{evals.baseline['mean_delay']:.2f}", best=best_member)
                meta = _meta(evo, eval_topo, scenario, step, evals.metrics(row))
                evals.checkpoint(lambda path, mb=mb, meta=meta: mb.save(path, meta))
            due = (len(generations) % evo.state_every == 0 if evo.state_every else
                   step // cfg.eval_every > saved_step // cfg.eval_every or step == cfg.steps)
            if step % gen_steps == 0 and due:
                saved_step = step
                driver = {"config": _config_dict(evo), "step": step, "generations": generations,
                          "evo_rng": evo_rng.bit_generator.state, "best_member": best_member,
                          "reward_acc": reward_acc, "wall_s": wall_before + time.perf_counter() - t0,
                          "history": evals.history, "matched_at": evals.matched_at}
                _save_population_state(out / "state", len(generations), pop.state(), driver)
        meta = _meta(evo, eval_topo, scenario, step, evals.metrics(evals.history[-1] if evals.history else {}))
        final = pop.member(best_member).save(out / "final", meta)
    finally:
        pop.close()
        if bar is not None:
            bar.close()
    evals.close(generations=len(generations))
    stats = {"backend": backend, "nodes": sorted(set(pop.nodes)), "bytes_moved": pop.bytes_moved,
             "evolve_s": round(evolve_s, 4), "startup_s": round(getattr(pop, "startup_s", 0.0), 3)}
    return PopulationResult(out, final, evals.history, generations, evals.baseline, evals.matched_at, stats)


def _config_dict(evo: EvoConfig) -> dict:
    return {**asdict(evo), "dqn": asdict(evo.dqn)}


# what may change between a run and its resumption: how far it goes, how it is run
_RESUMABLE_CHANGES = {"steps", "workers", "state_every", "threads"}


def _save_population_state(folder: Path, generation: int, members: list[tuple], driver: dict) -> None:
    """``folder/gNNNNNN``: a folder a member, then the driver's ``driver.json`` (last: a
    generation's folder without it is not whole); the generations before go."""
    here = folder / f"g{generation:06d}"
    for i, (tensors, arrays, meta) in enumerate(members):
        write_state(here / f"member{i}", tensors, arrays, meta)
    atomic_write_bytes(here / "driver.json", (json.dumps(driver) + "\n").encode())
    for old in folder.glob("g*"):
        if old != here:
            shutil.rmtree(old, ignore_errors=True)


def _load_population_state(folder: Path, evo: EvoConfig) -> tuple[dict, list[tuple]]:
    """The newest whole generation's state under ``folder``, for this config."""
    whole = sorted(p for p in folder.glob("g*") if (p / "driver.json").is_file())
    if not whole:
        raise CheckpointError(f"nothing to resume: no whole generation's state under {folder}")
    driver = json.loads((whole[-1] / "driver.json").read_text())
    differs = config_differences(driver["config"], _config_dict(evo), _RESUMABLE_CHANGES)
    if differs:
        raise CheckpointError(f"cannot resume {folder.parent} with a different config: {differs}")
    return driver, [read_state(whole[-1] / f"member{i}") for i in range(evo.population)]


def _meta(evo: EvoConfig, eval_topo, scenario: Scenario, step: int, metrics: dict) -> dict:
    cfg = evo.dqn
    return {
        "algo": evo.algo,
        "command": None,
        "topology": cfg.topology,
        "eval_topology": eval_topo.name,
        "scenario": {"packets": scenario.packets, "arrival": scenario.arrival, "neighbours": scenario.neighbours},
        "training": {"steps": step, "env_steps": step * cfg.envs * evo.population, "seed": cfg.seed,
                     "population": evo.population, "interval": evo.interval, "episode_steps": evo.episode_steps,
                     "eta": evo.eta, "config": {**asdict(evo), "dqn": asdict(cfg)}},
        "metrics": metrics,
    }
