"""What routers send their neighbours in each round of a tick (:mod:`.distributed` says
when and why): frozen dataclasses, so a payload's fields have names and a message is
built from it field by field (``ros/convert.py``)."""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np

__all__ = ["ClaimsPayload", "GhostLoad", "ObsRow", "Phase", "ProtocolViolation", "RelayPayload", "RowsPayload"]


class ProtocolViolation(ValueError):
    """A message that breaks the protocol: its sender's fault, so its receiver drops it and
    goes on. The one error a node catches from a message; any other is a bug, and ends the
    process (``respawn`` restarts it)."""


class Phase(IntEnum):
    """A tick's exchange rounds, in order; the values are the messages' ``PHASE_*``
    constants (``ros/convert.py`` checks that they agree)."""

    OBS = 1  # the sender's packets' observations
    RELAY = 2  # their neighbourhoods, and what the sender's neighbours sent in OBS (two hops)
    CLAIMS = 3  # its packets' claims on its links, each carrying its packet


@dataclass(frozen=True, slots=True)
class ObsRow:
    """A packet's features and its neighbourhood (slots, -1 where masked; empty in the
    ``obs`` round, which comes before the neighbourhoods can be known)."""

    slot: int
    features: np.ndarray
    neighbours: list[int]


@dataclass(frozen=True)
class RowsPayload:
    """Round ``obs``: the sender's packets' rows, features only."""

    rows: list[ObsRow] = field(default_factory=list)


@dataclass(frozen=True)
class RelayPayload:
    """Round ``relay``: the sender's packets' rows with their neighbourhoods, and the rows
    its neighbours sent it in ``obs`` (features only: the receiver's second hop)."""

    rows: list[ObsRow] = field(default_factory=list)
    relayed: list[ObsRow] = field(default_factory=list)


@dataclass(frozen=True)
class ClaimsPayload:
    """Round ``claims``: (link, packet) for each of the sender's packets that claims a link,
    the packet as it is before the move. Both ends of a link settle its claims by the same
    rule, so a granted packet is handed over by its claim and needs no further message."""

    claims: list = field(default_factory=list)  # (link, PacketState)


@dataclass(frozen=True, order=True, slots=True)
class GhostLoad:
    """The load of a packet that left a link early (dispatch delivery, TTL, a fault): it
    stays on the link until ``release_tick``, when its transit would have ended. Ordered as
    the simulator adds them (slot first)."""

    slot: int
    link: int
    release_tick: int
    size: float
