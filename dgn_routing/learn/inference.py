"""Greedy-action inference of a :class:`RoutingQNet` in NumPy, for the policy nodes.

A policy node needs Q only for the routers' own packets, the first rows of each table: this
computes ``RoutingQNet.forward``'s values at chosen rows, each layer only at the rows a later
one looks at (the last layer at those rows, each one before also at their neighbours, the
encoder where the first layer looks), on the weights copied out once. It needs no torch:
the policy nodes serve checkpoints read by :mod:`dgn_routing.learn.weights` (torch alone
added about 200 MB and seconds of start-up to every process that served). At a few hundred rows
a step torch spends most of its time in per-operation overhead (``forward_ms`` against
``numpy_q_rows_ms`` in ``benchmarks/bench_ros_parts.py``). Keys and values are one fused
matrix product per layer.

Float32 throughout; the values match the torch forward's to rounding (a test holds them to
1e-5 for every model kind), so the greedy actions are the same.
"""

from __future__ import annotations

import math

import numpy as np

from ..core.features import OWN_FEATURES, SLOT_FEATURES, Slot
from ..core.observation import ObsSpec
from ..core.topology import Topology
from .model_config import MASKED_Q, ModelConfig, relation_inputs, slot_blocks
from .registry import resolve_checkpoint
from .weights import fit_to, read_checkpoint_files, weights_from_bytes

__all__ = ["NumpyQNet", "ServedPolicy", "load_served_policy"]

Linear = tuple[np.ndarray, "np.ndarray | None"]  # (W^T contiguous, b or None)


def _apply(x: np.ndarray, wb: Linear, relu: bool = False) -> np.ndarray:
    w, b = wb
    y = x @ w  # (BLAS threads: the launcher starts nodes with OPENBLAS_NUM_THREADS=1)
    if b is not None:
        y += b
    return np.maximum(y, 0.0, out=y) if relu else y


def _distinct(idx: np.ndarray, n: int) -> np.ndarray:
    """The distinct row indices in ``idx`` (below ``n``), ascending."""
    marked = np.zeros(n, bool)
    marked[idx] = True
    return np.flatnonzero(marked)


class NumpyQNet:
    """A model's weights (``state_dict`` names, already checked: see
    :func:`~dgn_routing.learn.weights.check_weights`) with ``q_rows`` in NumPy. It copies
    them: rebuild it after the weights change."""

    def __init__(self, config: ModelConfig, weights: dict[str, np.ndarray]) -> None:
        c = config
        self.config, self.kind, self.allow_stay = c, c.kind, c.allow_stay

        def linear(name: str) -> Linear:
            bias = weights.get(f"{name}.bias")
            return (np.ascontiguousarray(weights[f"{name}.weight"].T, np.float32),
                    None if bias is None else np.asarray(bias, np.float32).copy())

        if c.any_degree:
            self.encoder = ("slots", linear("encoder.own"), linear("encoder.slot"), linear("encoder.out"))
        else:
            self.encoder = ("flat", linear("encoder.0"), linear("encoder.2"))
        self.relations = []
        for i in range(0 if c.kind == "dqn" else c.relation_layers):
            at = f"relations.{i}"
            if c.kind == "commnet":
                self.relations.append(("comm", linear(f"{at}.h"), linear(f"{at}.c")))
                continue
            (wk, bk), (wv, bv) = linear(f"{at}.k"), linear(f"{at}.v")
            rel = None
            if c.relations:  # (kind -> key|value offset table, my slot's block -> offset)
                rel = (np.asarray(weights[f"{at}.rel_kind.weight"], np.float32).copy(), linear(f"{at}.rel_slot"))
            self.relations.append(("attention", c.heads, c.kind == "dgn-m",
                                   (np.ascontiguousarray(np.concatenate([wk, wv], 1)), np.concatenate([bk, bv])),
                                   linear(f"{at}.q"), linear(f"{at}.out"), rel))
        if c.slot_head:
            w1, b1 = linear("q_head.score.0")
            z_dim = w1.shape[0] - SLOT_FEATURES
            slots = None if c.any_degree else c.n_actions - 1
            self.head = ("slot", slots, SLOT_FEATURES, linear("q_head.stay"),
                         (np.ascontiguousarray(w1[:z_dim]), b1), (np.ascontiguousarray(w1[z_dim:]), None),
                         linear("q_head.score.2"))
        else:
            self.head = ("linear", linear("q_head"))

    def q_rows(self, features: np.ndarray, neighbours: np.ndarray, neighbour_mask: np.ndarray,
               action_mask: np.ndarray, rows: np.ndarray) -> np.ndarray:
        """Q (R, A) of the packets ``rows`` of one network: ``features`` (P, F) float32,
        ``neighbours``/``neighbour_mask`` (P, K), ``action_mask`` (P, A); the values of
        ``RoutingQNet.forward`` at those rows."""
        p = features.shape[0]
        rows = np.asarray(rows, np.int64)
        if len(rows) == 0:
            return np.zeros((0, action_mask.shape[1]), np.float32)
        features, relations = relation_inputs(features, self.config, np)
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
            out = self._relation(layer, h, neighbours, neighbour_mask, at, relations)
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
                  at: np.ndarray, relations) -> np.ndarray:
        idx = np.concatenate([at[:, None], neighbours[at]], axis=1)  # (n, 1+K): itself first
        full = np.concatenate([np.ones((len(at), 1), bool), neighbour_mask[at]], axis=1)
        if layer[0] == "comm":
            _, wh, wc = layer
            others = full[:, 1:].astype(np.float32)
            comm = (h[idx[:, 1:]] * others[..., None]).sum(1) / np.maximum(others.sum(1, keepdims=True), 1.0)
            y = _apply(h[at], wh) + _apply(comm, wc)
            return np.maximum(y, 0.0, out=y)
        _, heads, mean_kernel, wkv, wq, wo, rel = layer
        d = h.shape[1]
        dh = d // heads
        need = _distinct(idx[full], h.shape[0])
        kv = np.zeros((h.shape[0], 2 * d), np.float32)
        kv[need] = _apply(h[need], wkv, relu=rel is None)
        g = kv[idx]  # (n, 1+K, 2D): keys | values of the neighbourhood
        n = len(at)
        if rel is not None:  # each pair's relation moves its key|value (after the gather)
            kind, slot = relations
            g += rel[0][kind[at]] + _apply(slot[at].reshape(-1, slot.shape[-1]), rel[1]).reshape(g.shape)
            np.maximum(g, 0.0, out=g)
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


class ServedPolicy:
    """A checkpoint as a policy node serves it, with no torch: its spec as it observes the
    network, its sidecar, and :class:`NumpyQNet` over its weights."""

    def __init__(self, config: ModelConfig, spec: ObsSpec, name: str, sidecar: dict,
                 weights: dict[str, np.ndarray]) -> None:
        self.config, self.spec, self.name, self.sidecar = config, spec, name, sidecar
        self.numpy_net = NumpyQNet(config, weights)


def load_served_policy(name: str, topology: Topology) -> ServedPolicy:
    """``dgn:<name>``'s checkpoint (``name`` without ``dgn:``) to serve on ``topology``,
    checked as every checkpoint is (:func:`~dgn_routing.learn.weights.weights_from_bytes`)."""
    data, sidecar, what = read_checkpoint_files(resolve_checkpoint(name))
    config, spec, sidecar, weights = weights_from_bytes(data, sidecar, what)
    return ServedPolicy(config, fit_to(spec, topology, what), f"dgn:{name}", sidecar, weights)
