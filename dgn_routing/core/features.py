"""The observation's feature layout, by name (see :mod:`dgn_routing.core.observation` for what
each column means and how it is scaled).

One packet's row is its own features, then one block per link slot of its current router
(slot k at ``slot_column(k, field)``), then, with ``router_ids``, the one-hot current router
and target. Only the standard library is imported, so the kernels, the protocol, the replay
and the learners all read columns from here.
"""

from __future__ import annotations

from enum import IntEnum

__all__ = ["COMPETES", "OWN_FEATURES", "RELATION_KINDS", "SLOT_FEATURES", "Own", "Relation", "Slot", "ids_start",
           "relation_code", "relation_parts", "slot_column", "slot_columns"]


class Own(IntEnum):
    """A packet's own columns."""

    IN_TRANSIT = 0  # flag
    TRANSIT_LEFT = 1  # remaining transit steps / length_scale
    SIZE = 2
    TARGET_DIST = 3  # shortest distance from the current router to the target / dist_scale
    AT_TARGET = 4  # flag
    PRIORITY = 5  # packet slot index / P: lower indices claim capacity first


class Slot(IntEnum):
    """The columns of each link slot's block."""

    EXISTS = 0  # flag
    LOAD = 1  # the link's load / capacity
    LENGTH = 2  # / length_scale
    FAR_DIST = 3  # shortest distance from the link's far end to the target / dist_scale
    ON_PATH = 4  # flag: the slot is the shortest-path next hop
    RELEASING = 5  # load of packets that finish crossing the link in the coming step / capacity


OWN_FEATURES = len(Own)
SLOT_FEATURES = len(Slot)


def slot_column(k: int, field: Slot) -> int:
    """The column of ``field`` in link slot ``k``'s block."""
    return OWN_FEATURES + SLOT_FEATURES * k + field


def slot_columns(max_degree: int, field: Slot) -> slice:
    """``field`` of every link slot 0..max_degree-1, as a slice of a row's columns."""
    return slice(OWN_FEATURES + field, OWN_FEATURES + SLOT_FEATURES * max_degree, SLOT_FEATURES)


def ids_start(max_degree: int) -> int:
    """The first column of the one-hot router ids (the row's end without them)."""
    return OWN_FEATURES + SLOT_FEATURES * max_degree


class Relation(IntEnum):
    """How a neighbour stands to a packet (the packet's current router: the one it waits at
    or heads to); see the module docstring."""

    SAME = 1  # waiting at the same router
    ARRIVING = 2  # in transit on one of my router's links, towards it
    LEAVING = 3  # in transit on one of my router's links, away from it
    FAR = 4  # waiting at the far end of one of my router's links
    BEYOND = 5  # heading to a neighbouring router on a link not my router's


COMPETES = 8  # added to the kind: it waits to claim one of my router's links this step
RELATION_KINDS = 16  # distinct (kind, competes) values, 0 (self or none) included


def relation_code(kind: int, competes: bool, slot: int) -> int:
    """One neighbour's relation as its column holds it (``slot`` -1: none)."""
    return int(kind) + COMPETES * bool(competes) + RELATION_KINDS * (slot + 1)


def relation_parts(codes):
    """(kind index in [0, RELATION_KINDS), slot or -1) of relation codes (an array of
    integers or of their float columns; NumPy or torch alike)."""
    codes = codes.round()
    codes = codes.long() if hasattr(codes, "long") else codes.astype("int64")  # (torch, NumPy)
    return codes % RELATION_KINDS, codes // RELATION_KINDS - 1
