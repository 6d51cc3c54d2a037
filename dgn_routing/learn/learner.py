"""One DQN learner: a Q network, its target, Adam, and the update. DQN, every member of an
evolutionary population and the ROS trainer node all learn through it.

- :meth:`DQNLearner.update` samples the replay, takes one TD step (double Q, potential-based
  shaping, and DGN-R's attention regulariser when the config asks) and soft-updates the target.
- :meth:`DQNLearner.take_from` copies another learner's sub-modules: the weights, the target's
  weights and the Adam state of those parameters (see :mod:`dgn_routing.learn.evolution` for why).
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ..core.features import Own
from ..core.observation import ObsSpec
from .dgn import ModelConfig, RoutingQNet
from .hparams import DQNConfig
from .replay import StepReplay

__all__ = ["DQNLearner", "attention_kl", "copy_params", "load_param_state", "model_config", "param_state", "potential",
           "soft_update"]


def model_config(cfg: DQNConfig, spec: ObsSpec) -> ModelConfig:
    """The model ``cfg.algo`` trains, for observations of ``spec``."""
    kind = "dgn" if cfg.algo == "dgn-r" else cfg.algo
    return ModelConfig(kind=kind, n_features=spec.n_features, n_actions=spec.n_actions, hidden=cfg.hidden,
                       heads=cfg.heads, allow_stay=cfg.allow_stay, slot_head=cfg.slot_head, encoder=cfg.encoder,
                       relations=spec.neighbours if spec.relations else 0)


def soft_update(target: nn.Module, online: nn.Module, tau: float) -> None:
    with torch.no_grad():
        for t, o in zip(target.parameters(), online.parameters()):
            t.mul_(1.0 - tau).add_(o, alpha=tau)


def param_state(module: nn.Module, opt: torch.optim.Optimizer | None = None) -> list[tuple]:
    """``module``'s parameters, in order, each with its Adam state (None: none yet), as copies:
    what :func:`load_param_state` puts into another module (in this process or, through Ray's
    object store, in another)."""
    out = []
    for p in module.parameters():
        state = opt.state.get(p) if opt is not None else None
        out.append((p.detach().clone(), {k: v.clone() for k, v in state.items()} if state else None))
    return out


def load_param_state(module: nn.Module, params: list[tuple], opt: torch.optim.Optimizer | None = None) -> None:
    """Set ``module``'s parameters (and, given its optimiser, their Adam state) from :func:`param_state`."""
    with torch.no_grad():
        for p, (value, state) in zip(module.parameters(), params, strict=True):
            p.copy_(value)
            if opt is None:
                continue
            if state:
                opt.state[p] = {k: v.clone() for k, v in state.items()}
            else:
                opt.state.pop(p, None)


def copy_params(dst: nn.Module, src: nn.Module, dst_opt: torch.optim.Optimizer | None = None,
                src_opt: torch.optim.Optimizer | None = None) -> None:
    """Copy ``src``'s parameters into ``dst`` (and, given optimisers, their Adam state)."""
    load_param_state(dst, param_state(src, src_opt), dst_opt)


def attention_kl(p_next: torch.Tensor, p_now: torch.Tensor) -> torch.Tensor:
    """KL(p_next || p_now) per packet and head, summed over the neighbourhood; masked
    slots have probability 0 in both and contribute nothing."""
    eps = 1e-8
    return (p_next * (torch.log(p_next + eps) - torch.log(p_now + eps))).sum(-1).mean()


def potential(features: torch.Tensor, spec: ObsSpec, weight: float) -> torch.Tensor:
    """-weight * (remaining transit steps + shortest distance to the target), read back
    from the own-state features."""
    return -weight * (features[..., Own.TRANSIT_LEFT] * spec.length_scale
                      + features[..., Own.TARGET_DIST] * spec.dist_scale)


class DQNLearner:
    """``model`` (a new one from ``cfg`` when not given), a target that starts as its copy,
    and Adam over the model's parameters."""

    def __init__(self, cfg: DQNConfig, spec: ObsSpec, model: RoutingQNet | None = None) -> None:
        self.cfg, self.spec = cfg, spec
        self.model = model if model is not None else RoutingQNet(model_config(cfg, spec))
        self.target = RoutingQNet(self.model.config)
        self.target.load_state_dict(self.model.state_dict())
        self.opt = torch.optim.Adam(self.model.parameters(), lr=cfg.lr)

    def update(self, replay: StepReplay, rng: np.random.Generator) -> float:
        """One TD step on a minibatch of ``replay``, then the target's soft update; the loss."""
        cfg, model, target = self.cfg, self.model, self.target
        s = replay.sample(cfg.minibatch, rng)
        t = torch.from_numpy
        q, attn = model(t(s.features), t(s.neighbours), t(s.neighbour_mask), t(s.action_mask))
        q_taken = q.gather(-1, t(s.actions).unsqueeze(-1)).squeeze(-1)
        not_done = 1.0 - t(s.done).float()
        with torch.no_grad():
            next_inputs = (t(s.next_features), t(s.next_neighbours), t(s.next_neighbour_mask), t(s.next_action_mask))
            q_next, _ = target(*next_inputs)
            if cfg.double_q:
                best = model(*next_inputs)[0].argmax(-1, keepdim=True)
                v_next = q_next.gather(-1, best).squeeze(-1)
            else:
                v_next = q_next.max(-1).values
            reward = t(s.rewards)
            if cfg.shaping:
                # potential-based shaping (Ng et al. 1999) keeps the optimal policy: r + g*phi(s') - phi(s),
                # phi = -c * (transit steps left + shortest distance to target), 0 once delivered
                phi = potential(t(s.features), self.spec, cfg.shaping)
                phi_next = potential(t(s.next_features), self.spec, cfg.shaping) * not_done
                reward = reward + cfg.gamma * phi_next - phi
            y = reward + cfg.gamma * not_done * v_next
        loss = F.smooth_l1_loss(q_taken, y)
        if cfg.algo == "dgn-r" and attn:
            # top layer's attention at t+1 over step t's neighbourhood (held fixed), from the
            # target network, against the online attention at t
            with torch.no_grad():
                _, attn_next = target(t(s.next_features), t(s.neighbours), t(s.neighbour_mask), t(s.next_action_mask))
            loss = loss + cfg.reg_lambda * attention_kl(attn_next[-1], attn[-1])
        self.opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
        self.opt.step()
        soft_update(target, model, cfg.tau)
        return float(loss.item())

    def parts(self) -> list[str]:
        """The sub-modules an evolutionary step can copy one by one."""
        return list(self.model.submodules())

    def take_from(self, other: DQNLearner, names: list[str] | None = None) -> None:
        """Take ``other``'s sub-modules ``names`` (all when None): weights, target and Adam state."""
        self.take_parts(other.export_parts(names))

    def export_parts(self, names: list[str] | None = None) -> dict:
        """Sub-modules ``names`` (all when None) as copies: weights with their Adam state, and the target's."""
        mine, target = self.model.submodules(), self.target.submodules()
        names = names if names is not None else list(mine)
        return {"model": {n: param_state(mine[n], self.opt) for n in names},
                "target": {n: param_state(target[n]) for n in names}}

    def take_parts(self, parts: dict) -> None:
        """Set the sub-modules :meth:`export_parts` of another learner holds."""
        mine, target = self.model.submodules(), self.target.submodules()
        for name, params in parts["model"].items():
            load_param_state(mine[name], params, self.opt)
            load_param_state(target[name], parts["target"][name])
