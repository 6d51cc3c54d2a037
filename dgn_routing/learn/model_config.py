"""What a model is, apart from torch: its configuration, the names and shapes of its
weights, and the slicing of link slots. The policy nodes serve models from these and NumPy
alone (:mod:`dgn_routing.learn.inference`); :mod:`dgn_routing.learn.dgn` builds the torch
modules from the same configuration, and a test holds :func:`state_shapes` to their
``state_dict``."""

from __future__ import annotations

from dataclasses import asdict, dataclass

from ..core.features import OWN_FEATURES, SLOT_FEATURES

__all__ = ["ENCODERS", "MASKED_Q", "MODEL_KINDS", "ModelConfig", "slot_blocks", "state_shapes"]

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
        linear("encoder.0", c.n_features, h)
        linear("encoder.2", h, h)
    layers = 0 if c.kind == "dqn" else c.relation_layers
    for i in range(layers):
        if c.kind == "commnet":
            linear(f"relations.{i}.h", h, h)
            linear(f"relations.{i}.c", h, h, bias=False)
        else:
            for part in ("q", "k", "v", "out"):
                linear(f"relations.{i}.{part}", h, h)
    head_in = h * (1 + layers) if c.kind in ("dgn", "dgn-m") else h
    if c.slot_head:
        linear("q_head.stay", head_in, 1)
        linear("q_head.score.0", head_in + SLOT_FEATURES, h)
        linear("q_head.score.2", h, 1)
    else:
        linear("q_head", head_in, c.n_actions)
    return shapes
