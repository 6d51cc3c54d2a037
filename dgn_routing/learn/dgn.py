"""DGN and its ablations/baselines as one PyTorch module family.

All share one weight set across packets (the paper's parameter sharing) and take the
batch's arrays as they come from :mod:`dgn_routing.core.observation`:

- ``features`` (N, P, F) float, ``neighbours`` (N, P, K) long, ``neighbour_mask``
  (N, P, K) bool, ``action_mask`` (N, P, A) bool; N independent networks (or replay
  records) of P packets.

Kinds:

- ``dgn``: encoder MLP (2 x hidden, ReLU); two relation layers of multi-head dot-product
  attention over each packet's neighbourhood (itself + up to K neighbours; masked slots
  are left out of the softmax, so any degree works); Q head on [encoder, layer 1, layer 2].
  (``dgn-r`` is the same network trained with the temporal relation regulariser.)
- ``dgn-m``: the relation layers average V over the neighbourhood instead of attending.
- With ``relations`` (``ModelConfig.relations`` = K), the row's last K columns are each
  neighbour's relation code (:mod:`dgn_routing.core.observation`); attention adds a learned
  offset per relation kind, and a linear map of the receiver's link slot the relation is
  about, to that neighbour's key and value. No layer reads the codes as features.
- ``dqn``: encoder and Q head only, no communication.
- ``commnet``: two communication layers ``h' = relu(W_h h + W_c mean(neighbours' h))``, Q
  head on the last one (Sukhbaatar et al. 2016, over the same neighbourhoods).

Encoders: ``flat`` (the default) is one MLP over the whole row, whose width fixes the
degree; ``slots`` encodes the packet's own columns and each link slot with one shared
layer, pooled (mean) over the slots that exist, so the model with the per-slot Q head
runs on routers of any degree (its checkpoints say ``any_degree`` in their spec).

With ``allow_stay=False`` action 0 (stay) is masked: the packet always asks for a link
and waits only when the simulator refuses it (a full link).

``forward`` returns (Q values with masked actions at -inf-like, attention weights per
relation layer (N, P, heads, 1 + K), or empty for kinds without attention).
"""

from __future__ import annotations

import math

import torch
from torch import nn

from ..core.features import OWN_FEATURES as OWN_FEATURES_IN
from ..core.features import RELATION_KINDS, Slot
from ..core.features import SLOT_FEATURES as SLOT_FEATURES_IN
from .model_config import ENCODERS, MASKED_Q, MODEL_KINDS, ModelConfig, relation_inputs, slot_blocks

__all__ = ["ENCODERS", "MASKED_Q", "MODEL_KINDS", "ModelConfig", "RoutingQNet", "SlotSetEncoder",
           "gather_neighbourhood", "slot_blocks"]

def gather_neighbourhood(h: torch.Tensor, neighbours: torch.Tensor,
                         mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Rows of ``h`` (N, P, D) for each packet's neighbourhood, itself first:
    (N, P, 1 + K, D) and the matching mask (N, P, 1 + K)."""
    n, p, d = h.shape
    k = neighbours.shape[2]
    self_idx = torch.arange(p, device=h.device).view(1, p, 1).expand(n, p, 1)
    idx = torch.cat([self_idx, neighbours], dim=2)  # (N, P, 1+K)
    # whole rows of the flattened (N * P, D) by index_select: the same values as a gather
    # along dim 1 with the index expanded over D, several times faster on CPU
    flat = (idx + torch.arange(n, device=h.device).view(n, 1, 1) * p).reshape(-1)
    rows = h.reshape(n * p, d).index_select(0, flat)
    full_mask = torch.cat([torch.ones(n, p, 1, dtype=torch.bool, device=h.device), mask], dim=2)
    return rows.view(n, p, 1 + k, d), full_mask


class AttentionRelation(nn.Module):
    """One DGN convolution: multi-head dot-product attention of each packet (query) over
    its neighbourhood (keys/values), heads concatenated, then a dense ReLU layer."""

    def __init__(self, hidden: int, heads: int, mean_kernel: bool = False, relations: bool = False) -> None:
        super().__init__()
        self.heads, self.dh = heads, hidden // heads
        self.mean_kernel = mean_kernel
        self.q = nn.Linear(hidden, hidden)
        self.k = nn.Linear(hidden, hidden)
        self.v = nn.Linear(hidden, hidden)
        self.out = nn.Linear(hidden, hidden)
        if relations:  # a neighbour's key|value moves by its relation to me and by my link it is about
            self.rel_kind = nn.Embedding(RELATION_KINDS, 2 * hidden)
            self.rel_slot = nn.Linear(SLOT_FEATURES_IN, 2 * hidden, bias=False)

    def forward(self, h, neighbours, mask, relations=None):
        # project every packet once, then gather its neighbourhood's keys and values
        # (the same maths as projecting the gathered rows, 1 + K times cheaper)
        kv = torch.cat([self.k(h), self.v(h)], dim=-1)
        if relations is None:
            rows, full_mask = gather_neighbourhood(torch.relu(kv), neighbours, mask)  # (N,P,1+K,2D)
        else:  # the relation is the pair's, so it is added after the gather
            kind, slot = relations
            rows, full_mask = gather_neighbourhood(kv, neighbours, mask)
            rows = torch.relu(rows + self.rel_kind(kind) + self.rel_slot(slot))
        out, weights = self._attend(h, rows, full_mask)
        return out, weights.permute(0, 1, 3, 2)  # attention (N,P,H,1+K)

    def _attend(self, h, rows, full_mask):
        """Queries ``h`` (..., D) over their neighbourhoods' keys|values ``rows``
        (..., 1+K, 2D); returns the layer output and the weights (..., 1+K, H)."""
        lead, d = h.shape[:-1], h.shape[-1]
        v = rows[..., d:].reshape(*lead, -1, self.heads, self.dh)
        if self.mean_kernel:
            w = full_mask.float() / full_mask.float().sum(dim=-1, keepdim=True)
            weights = w.unsqueeze(-1).expand(*lead, w.shape[-1], self.heads)
        else:
            q = torch.relu(self.q(h)).view(*lead, 1, self.heads, self.dh)
            k = rows[..., :d].reshape(*lead, -1, self.heads, self.dh)
            scores = (q * k).sum(-1) / math.sqrt(self.dh)  # (...,1+K,H)
            scores = scores.masked_fill(~full_mask.unsqueeze(-1), float("-inf"))
            weights = torch.softmax(scores, dim=-2)
        # the weighted sum over the neighbourhood (1 + K terms): a broadcast product and a
        # sum, about 3x faster on CPU than einsum's batched tiny matrix products
        mixed = (weights.unsqueeze(-1) * v).sum(-3).reshape(*lead, d)
        return torch.relu(self.out(mixed)), weights


class CommRelation(nn.Module):
    """CommNet step: own state plus the mean of the neighbours' states (self excluded)."""

    def __init__(self, hidden: int) -> None:
        super().__init__()
        self.h = nn.Linear(hidden, hidden)
        self.c = nn.Linear(hidden, hidden, bias=False)

    def forward(self, h, neighbours, mask, relations=None):
        rows, full_mask = gather_neighbourhood(h, neighbours, mask)
        return self._combine(h, rows, full_mask), None

    def _combine(self, h, rows, full_mask):
        others = full_mask[..., 1:].float()
        comm = (rows[..., 1:, :] * others.unsqueeze(-1)).sum(-2) / others.sum(-1, keepdim=True).clamp(min=1.0)
        return torch.relu(self.h(h) + self.c(comm))


class SlotSetEncoder(nn.Module):
    """A packet's representation from its own columns and the set of its router's links:
    ``relu(W2 relu(W_own own + mean_k relu(W_slot slot_k)))``, the mean over the slots that
    exist (padding and down links read as absent), so the degree is not part of the model."""

    def __init__(self, hidden: int) -> None:
        super().__init__()
        self.own = nn.Linear(OWN_FEATURES_IN, hidden)
        self.slot = nn.Linear(SLOT_FEATURES_IN, hidden)
        self.out = nn.Linear(hidden, hidden)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        slots = slot_blocks(features)
        exists = (slots[..., Slot.EXISTS] > 0.5).to(features.dtype)
        per_slot = torch.relu(self.slot(slots)) * exists.unsqueeze(-1)
        pooled = per_slot.sum(-2) / exists.sum(-1, keepdim=True).clamp(min=1.0)
        return torch.relu(self.out(torch.relu(self.own(features[..., :OWN_FEATURES_IN]) + pooled)))


class SlotQHead(nn.Module):
    """Per-slot Q values from the packet's representation z and each slot's own features
    (``slots`` None: every slot the row holds)."""

    def __init__(self, z_dim: int, hidden: int, slots: int | None, slot_features: int) -> None:
        super().__init__()
        self.slots, self.slot_features = slots, slot_features
        self.stay = nn.Linear(z_dim, 1)
        self.score = nn.Sequential(nn.Linear(z_dim + slot_features, hidden), nn.ReLU(), nn.Linear(hidden, 1))

    def forward(self, z: torch.Tensor, features: torch.Tensor) -> torch.Tensor:
        slot = slot_blocks(features, self.slots)
        zz = z.unsqueeze(-2).expand(*z.shape[:-1], slot.shape[-2], z.shape[-1])
        send = self.score(torch.cat([zz, slot], dim=-1)).squeeze(-1)
        return torch.cat([self.stay(z), send], dim=-1)


class RoutingQNet(nn.Module):
    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        c = config
        if c.any_degree:
            self.encoder = SlotSetEncoder(c.hidden)
        else:
            self.encoder = nn.Sequential(
                nn.Linear(c.row_features, c.hidden), nn.ReLU(), nn.Linear(c.hidden, c.hidden), nn.ReLU()
            )
        if c.kind in ("dgn", "dgn-m"):
            layers = [AttentionRelation(c.hidden, c.heads, mean_kernel=c.kind == "dgn-m", relations=bool(c.relations))
                      for _ in range(c.relation_layers)]
        elif c.kind == "commnet":
            layers = [CommRelation(c.hidden) for _ in range(c.relation_layers)]
        else:
            layers = []
        self.relations = nn.ModuleList(layers)
        if c.kind in ("dgn", "dgn-m"):
            head_in = c.hidden * (1 + len(layers))  # concatenation of every layer's output
        else:
            head_in = c.hidden
        if c.slot_head:
            # Q(send on slot k) = g([z, features of slot k]) with one g for every slot, and
            # Q(stay) = linear(z): the same link gets the same score whatever its slot number,
            # which is what lets one model serve routers of any degree and link order.
            self.q_head = SlotQHead(head_in, c.hidden, None if c.any_degree else c.n_actions - 1, SLOT_FEATURES_IN)
        else:
            self.q_head = nn.Linear(head_in, c.n_actions)

    def _q(self, outputs: list, features, action_mask):
        """The Q head on the layer outputs (DGN: their concatenation; else the last), masked."""
        z = torch.cat(outputs, dim=-1) if self.config.kind in ("dgn", "dgn-m") else outputs[-1]
        if not self.config.allow_stay:  # every router has a link, so one action always remains
            action_mask = action_mask.clone()
            action_mask[..., 0] = False
        q = self.q_head(z, features) if self.config.slot_head else self.q_head(z)
        return q.masked_fill(~action_mask, MASKED_Q)

    def submodules(self) -> dict[str, nn.Module]:
        """Named parts (encoder, each relation layer, Q head): the units of evolution's
        per-module copy."""
        parts: dict[str, nn.Module] = {"encoder": self.encoder}
        for i, layer in enumerate(self.relations):
            parts[f"relations.{i}"] = layer
        parts["q_head"] = self.q_head
        return parts

    def forward(self, features, neighbours, neighbour_mask, action_mask, return_hidden: bool = False):
        features, relations = relation_inputs(features, self.config, torch)
        h = self.encoder(features)
        outputs, attentions = [h], []
        for layer in self.relations:
            h, attn = layer(h, neighbours, neighbour_mask, relations)
            outputs.append(h)
            if attn is not None:
                attentions.append(attn)
        q = self._q(outputs, features, action_mask)
        if return_hidden:
            return q, attentions, outputs
        return q, attentions
