"""What a model is, apart from torch: its configuration, the names and shapes of its
weights, and the slicing of link slots. The policy nodes serve models from these and NumPy
alone (:mod:`dgn_routing.learn.inference`); :mod:`dgn_routing.learn.dgn` builds the torch
modules from the same configuration, and a test holds :func:`state_shapes` to their
``state_dict``."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from ..core.features import OWN_FEATURES, RELATION_KINDS, SLOT_FEATURES, relation_parts

__all__ = ["ENCODERS", "MASKED_Q", "MODEL_KINDS", "ModelConfig", "relation_inputs", "slot_blocks", "state_shapes"]

MODEL_KINDS = ("dgn", "dgn-m", "dqn", "commnet")
ENCODERS = ("flat", "slots")
MASKED_Q = -1e9  # Q of a disallowed action: never the argmax, finite so losses stay finite


@dataclass(frozen=True)
class ModelConfig:
    kind: str = "dgn"
    n_features: int = 20
    n_actions: int = 4
    hidden: int = 128
    heads: int = 8
    relation_layers: int = 2
    allow_stay: bool = True  # False: the policy never idles on purpose; it waits only when refused
    slot_head: bool = False  # True: one shared scorer per link slot (see RoutingQNet)
    encoder: str = "flat"  # "slots": link slots as a set (SlotSetEncoder), any degree
    # the row's last columns hold this many relation codes (ObsSpec.relations: one per
    # neighbour), which attention adds to its keys and values; no layer reads them as features
    relations: int = 0

    def __post_init__(self) -> None:
        if self.kind not in MODEL_KINDS:
            raise ValueError(f"unknown model kind {self.kind!r}; choose one of {MODEL_KINDS}")
        if self.encoder not in ENCODERS:
            raise ValueError(f"unknown encoder {self.encoder!r}; choose one of {ENCODERS}")
        if self.encoder == "slots" and not self.slot_head:
            raise ValueError("encoder 'slots' needs the per-slot Q head (slot_head true): "
                             "a linear head fixes the degree")
        if self.kind in ("dgn", "dgn-m") and self.hidden % self.heads:
            raise ValueError(f"hidden ({self.hidden}) must be divisible by heads ({self.heads})")
        if self.relations and self.kind not in ("dgn", "dgn-m"):
            raise ValueError(f"relations feed attention: model kind {self.kind!r} has none (use dgn or dgn-m)")

    @property
    def row_features(self) -> int:
        """The columns a layer reads as features: the row without its relation codes."""
        return self.n_features - self.relations

    @property
    def any_degree(self) -> bool:
        return self.encoder == "slots"

    def to_dict(self) -> dict:
        return asdict(self)


def slot_blocks(features, slots: int | None = None):
    """The link slots' blocks of each row, (..., slots, SLOT_FEATURES); ``slots`` None: as
    many as the row holds (a row without router ids: an any-degree model's). A tensor or a
    NumPy array (the policy nodes' inference slices the same way)."""
    if slots is None:
        slots = (features.shape[-1] - OWN_FEATURES) // SLOT_FEATURES
    block = features[..., OWN_FEATURES : OWN_FEATURES + slots * SLOT_FEATURES]
    return block.reshape(*features.shape[:-1], slots, SLOT_FEATURES)


def relation_inputs(features, config: ModelConfig, xp):
    """Split a row into (features, relations): relations None without them, else (kind
    (..., 1 + K) int, the receiver's slot block each is about (..., 1 + K, SLOT_FEATURES),
    zero for none), with the packet itself first (kind 0, no slot). ``xp``: numpy or torch."""
    if not config.relations:
        return features, None
    codes, features = features[..., -config.relations:], features[..., :-config.relations]
    kind, slot = relation_parts(codes)
    blocks = slot_blocks(features, None if config.any_degree else config.n_actions - 1)
    lead = tuple(kind.shape[:-1])
    if xp.__name__ == "torch":
        kind = xp.cat([xp.zeros(lead + (1,), dtype=kind.dtype), kind], -1)
        slot = xp.cat([xp.full(lead + (1,), -1, dtype=slot.dtype), slot], -1)
        picked = xp.take_along_dim(blocks, slot.clamp(min=0).unsqueeze(-1), dim=-2)
        return features, (kind, picked * (slot >= 0).unsqueeze(-1).to(blocks.dtype))
    kind = np.concatenate([np.zeros(lead + (1,), kind.dtype), kind], -1)
    slot = np.concatenate([np.full(lead + (1,), -1, slot.dtype), slot], -1)
    picked = np.take_along_axis(blocks, np.maximum(slot, 0)[..., None], -2)
    return features, (kind, picked * (slot >= 0)[..., None])


def state_shapes(c: ModelConfig) -> dict[str, tuple[int, ...]]:
    """The model's weights, by ``state_dict`` name, and their shapes (``RoutingQNet``'s)."""
    shapes: dict[str, tuple[int, ...]] = {}

    def linear(name: str, n_in: int, n_out: int, bias: bool = True) -> None:
        shapes[f"{name}.weight"] = (n_out, n_in)
        if bias:
            shapes[f"{name}.bias"] = (n_out,)

    h = c.hidden
    if c.any_degree:
        linear("encoder.own", OWN_FEATURES, h)
        linear("encoder.slot", SLOT_FEATURES, h)
        linear("encoder.out", h, h)
    else:
        linear("encoder.0", c.row_features, h)
        linear("encoder.2", h, h)
    layers = 0 if c.kind == "dqn" else c.relation_layers
    for i in range(layers):
        if c.kind == "commnet":
            linear(f"relations.{i}.h", h, h)
            linear(f"relations.{i}.c", h, h, bias=False)
        else:
            for part in ("q", "k", "v", "out"):
                linear(f"relations.{i}.{part}", h, h)
            if c.relations:  # each relation kind's key|value offset, and one from my slot it is about
                shapes[f"relations.{i}.rel_kind.weight"] = (RELATION_KINDS, 2 * h)
                linear(f"relations.{i}.rel_slot", SLOT_FEATURES, 2 * h, bias=False)
    head_in = h * (1 + layers) if c.kind in ("dgn", "dgn-m") else h
    if c.slot_head:
        linear("q_head.stay", head_in, 1)
        linear("q_head.score.0", head_in + SLOT_FEATURES, h)
        linear("q_head.score.2", h, 1)
    else:
        linear("q_head", head_in, c.n_actions)
    return shapes
