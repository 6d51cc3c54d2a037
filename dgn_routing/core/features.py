"""The observation's feature layout, by name (see :mod:`dgn_routing.core.observation` for what
each column means and how it is scaled).

One packet's row is its own features, then one block per link slot of its current router
(slot k at ``slot_column(k, field)``), then, with ``router_ids``, the one-hot current router
and target. Only the standard library is imported, so the kernels, the protocol, the replay
and the learners all read columns from here.
"""

from __future__ import annotations

from enum import IntEnum

__all__ = ["OWN_FEATURES", "SLOT_FEATURES", "Own", "Slot", "ids_start", "slot_column", "slot_columns"]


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
