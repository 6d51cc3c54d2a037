"""Greedy-action inference of a :class:`RoutingQNet` in NumPy, for the policy nodes.

A policy node needs Q only for the routers' own packets, the first rows of each table: this
computes ``RoutingQNet.forward``'s values at chosen rows, each layer only at the rows a later
one looks at (the last layer at those rows, each one before also at their neighbours, the
encoder where the first layer looks), on the weights copied out once. At a few hundred rows
a step torch spends most of its time in per-operation overhead (``forward_ms`` against
``numpy_q_rows_ms`` in ``benchmarks/bench_ros_parts.py``). Keys and values are one fused
matrix product per layer.

Float32 throughout; the values match the torch forward's to rounding (a test holds them to
1e-5 for every model kind), so the greedy actions are the same.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from ..core.features import OWN_FEATURES, SLOT_FEATURES, Slot
from .dgn import MASKED_Q, AttentionRelation, CommRelation, RoutingQNet, SlotQHead, SlotSetEncoder, slot_blocks

__all__ = ["NumpyQNet"]


def _linear(layer) -> tuple[torch.Tensor, np.ndarray | None]:
    """(W^T as a contiguous float32 tensor, b as an array) of a torch Linear (b None without a bias)."""
    w = layer.weight.detach().cpu().float().t().contiguous()
    b = None if layer.bias is None else layer.bias.detach().cpu().numpy().astype(np.float32)
    return w, b


def _apply(x: np.ndarray, wb, relu: bool = False) -> np.ndarray:
    w, b = wb
    # the product through torch: its thread count is the process's (one, in the nodes),
    # where NumPy's BLAS would start threads of its own on a machine whose cores are taken
    y = torch.mm(torch.from_numpy(np.ascontiguousarray(x)), w).numpy()
    if b is not None:
        y += b
    return np.maximum(y, 0.0, out=y) if relu else y


def _distinct(idx: np.ndarray, n: int) -> np.ndarray:
    """The distinct row indices in ``idx`` (below ``n``), ascending."""
    marked = np.zeros(n, bool)
    marked[idx] = True
    return np.flatnonzero(marked)


class NumpyQNet:
    """A snapshot of a model's weights with ``q_rows`` in NumPy (rebuild it after the
    weights change: it copies them)."""

    def __init__(self, model: RoutingQNet) -> None:
        c = model.config
        self.kind, self.allow_stay = c.kind, c.allow_stay
        if isinstance(model.encoder, SlotSetEncoder):
            enc = model.encoder
            self.encoder = ("slots", _linear(enc.own), _linear(enc.slot), _linear(enc.out))
        else:
            self.encoder = ("flat", _linear(model.encoder[0]), _linear(model.encoder[2]))
        self.relations = []
        for layer in model.relations:
            if isinstance(layer, AttentionRelation):
                (wk, bk), (wv, bv) = _linear(layer.k), _linear(layer.v)
                self.relations.append(("attention", layer.heads, layer.mean_kernel,
                                       (torch.cat([wk, wv], 1).contiguous(), np.concatenate([bk, bv])),
                                       _linear(layer.q), _linear(layer.out)))
            elif isinstance(layer, CommRelation):
                self.relations.append(("comm", _linear(layer.h), _linear(layer.c)))
            else:  # pragma: no cover - a new layer kind must be added here too
                raise TypeError(f"no NumPy inference for {type(layer).__name__}")
        head = model.q_head
        if isinstance(head, SlotQHead):
            w1, b1 = _linear(head.score[0])
            z_dim = w1.shape[0] - head.slot_features
            self.head = ("slot", head.slots, head.slot_features, _linear(head.stay),
                         (w1[:z_dim].contiguous(), b1), (w1[z_dim:].contiguous(), None),
                         _linear(head.score[2]))
        else:
            self.head = ("linear", _linear(head))

    def q_rows(self, features: np.ndarray, neighbours: np.ndarray, neighbour_mask: np.ndarray,
               action_mask: np.ndarray, rows: np.ndarray) -> np.ndarray:
        """Q (R, A) of the packets ``rows`` of one network: ``features`` (P, F) float32,
        ``neighbours``/``neighbour_mask`` (P, K), ``action_mask`` (P, A); the values of
        ``RoutingQNet.forward`` at those rows."""
        p = features.shape[0]
        rows = np.asarray(rows, np.int64)
        if len(rows) == 0:
            return np.zeros((0, action_mask.shape[1]), np.float32)
        # where each layer is needed: the last at ``rows``, each one before also at the
        # neighbours of where the next is needed; the encoder where the first layer looks
        queried = [rows]
        for _ in range(len(self.relations)):
            r = queried[0]
            queried.insert(0, _distinct(np.concatenate([r, neighbours[r][neighbour_mask[r]]]), p))
        at = queried[0]
        h = np.zeros((p, self.encoder[-1][0].shape[1]), np.float32)
        h[at] = self._encode(features[at])
        outputs = [h[rows]]
        for layer, at in zip(self.relations, queried[1:]):
            out = self._relation(layer, h, neighbours, neighbour_mask, at)
            h = np.zeros((p, out.shape[1]), np.float32)
            h[at] = out
            outputs.append(out if at is rows else h[rows])
        z = np.concatenate(outputs, axis=1) if self.kind in ("dgn", "dgn-m") else outputs[-1]
        q = self._head(z, features[rows])
        mask = action_mask[rows]
        if not self.allow_stay:
            mask = mask.copy()
            mask[:, 0] = False
        q[~mask] = MASKED_Q
        return q

    def _encode(self, features: np.ndarray) -> np.ndarray:
        if self.encoder[0] == "flat":
            return _apply(_apply(features, self.encoder[1], relu=True), self.encoder[2], relu=True)
        _, own, slot, out = self.encoder
        n = len(features)
        slots = slot_blocks(features)  # (the torch model's slicing, on arrays)
        exists = (slots[..., Slot.EXISTS] > 0.5).astype(np.float32)
        per_slot = _apply(slots.reshape(-1, SLOT_FEATURES), slot, relu=True).reshape(n, slots.shape[1], -1)
        pooled = (per_slot * exists[..., None]).sum(1) / np.maximum(exists.sum(1, keepdims=True), 1.0)
        inner = _apply(features[:, :OWN_FEATURES], own) + pooled
        return _apply(np.maximum(inner, 0.0, out=inner), out, relu=True)

    @staticmethod
    def _relation(layer, h: np.ndarray, neighbours: np.ndarray, neighbour_mask: np.ndarray,
                  at: np.ndarray) -> np.ndarray:
        idx = np.concatenate([at[:, None], neighbours[at]], axis=1)  # (n, 1+K): itself first
        full = np.concatenate([np.ones((len(at), 1), bool), neighbour_mask[at]], axis=1)
        if layer[0] == "comm":
            _, wh, wc = layer
            others = full[:, 1:].astype(np.float32)
            comm = (h[idx[:, 1:]] * others[..., None]).sum(1) / np.maximum(others.sum(1, keepdims=True), 1.0)
            y = _apply(h[at], wh) + _apply(comm, wc)
            return np.maximum(y, 0.0, out=y)
        _, heads, mean_kernel, wkv, wq, wo = layer
        d = h.shape[1]
        dh = d // heads
        need = _distinct(idx[full], h.shape[0])
        kv = np.zeros((h.shape[0], 2 * d), np.float32)
        kv[need] = _apply(h[need], wkv, relu=True)
        g = kv[idx]  # (n, 1+K, 2D): keys | values of the neighbourhood
        n = len(at)
        v = g[..., d:].reshape(n, -1, heads, dh)
        if mean_kernel:
            w = full.astype(np.float32)
            w = np.broadcast_to((w / w.sum(1, keepdims=True))[..., None], (n, w.shape[1], heads))
        else:
            q = _apply(h[at], wq, relu=True).reshape(n, heads, dh)
            k = g[..., :d].reshape(n, -1, heads, dh)
            s = np.einsum("nkhd,nhd->nkh", k, q) * np.float32(1.0 / math.sqrt(dh))
            s[~full] = -np.inf
            s -= s.max(axis=1, keepdims=True)
            w = np.exp(s)
            w /= w.sum(axis=1, keepdims=True)
        mixed = np.einsum("nkh,nkhd->nhd", w, v).reshape(n, d)
        return _apply(mixed, wo, relu=True)

    def _head(self, z: np.ndarray, features: np.ndarray) -> np.ndarray:
        if self.head[0] == "linear":
            return _apply(z, self.head[1])
        _, slots, sf, stay, w1z, w1s, w2 = self.head
        slot = slot_blocks(features, slots)
        slots = slot.shape[1]
        # [z, slot] @ W1 as two products: z's part once a packet, the slot's once a slot
        hidden = _apply(z, w1z)[:, None, :] + _apply(slot.reshape(-1, sf), w1s).reshape(len(z), slots, -1)
        send = _apply(np.maximum(hidden, 0.0, out=hidden).reshape(len(z) * slots, -1), w2).reshape(len(z), slots)
        return np.concatenate([_apply(z, stay), send], axis=1)
