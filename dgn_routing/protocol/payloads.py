"""What routers send their neighbours in each phase of a tick (:mod:`.distributed` says
when and why): frozen dataclasses, so a payload's fields have names and a message is
built from it field by field (``ros/convert.py``)."""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np

__all__ = ["EventsPayload", "ForwardBroadcast", "ForwardPayload", "GhostLoad", "GrantAnswer", "GrantsPayload",
           "LinkEvent", "LinkLoad", "LinksPayload", "ObsRow", "PacketSummary", "Phase", "ProtocolViolation",
           "RowsPayload"]


class ProtocolViolation(ValueError):
    """A message that breaks the protocol: its sender's fault, so its receiver drops it and
    goes on. The one error a node catches from a message; any other is a bug, and ends the
    process (``respawn`` restarts it)."""


class Phase(IntEnum):
    """A tick's exchange phases, in order; the values are the messages' ``PHASE_*``
    constants (``ros/convert.py`` checks that they agree)."""

    LINKS = 1  # packets, and the links the sender arbitrates
    OBS = 2  # its packets' observations and neighbourhoods
    RELAY = 3  # what its neighbours sent in OBS (two hops of context)
    EVENTS = 4  # releases and claims, to each link's arbiter
    GRANTS = 5  # the arbiter's answers
    FORWARD = 6  # packets handed over, ghosts for the arbiters


@dataclass(frozen=True, slots=True)
class PacketSummary:
    """Phase ``links``: a packet the sender holds, as its neighbours' observations need it."""

    slot: int
    target: int
    size: float
    remaining: int  # transit steps left, 0 at the router
    link: int  # the link it is in transit on, -1 at the router


@dataclass(frozen=True, slots=True)
class LinkLoad:
    """Phase ``links``: a link the sender arbitrates, its load and the ghost load leaving now."""

    link: int
    load: float
    ghost_release: float


@dataclass(frozen=True)
class LinksPayload:
    packets: list[PacketSummary] = field(default_factory=list)
    links: list[LinkLoad] = field(default_factory=list)


@dataclass(frozen=True, slots=True)
class ObsRow:
    """Phases ``obs`` and ``relay``: a packet's features and its neighbourhood (slots, -1 where masked)."""

    slot: int
    features: np.ndarray
    neighbours: list[int]


@dataclass(frozen=True)
class RowsPayload:
    rows: list[ObsRow] = field(default_factory=list)


@dataclass(frozen=True, slots=True)
class LinkEvent:
    """Phase ``events``: a release (an arrival) or a claim on a link the receiver arbitrates."""

    link: int
    slot: int
    size: float
    is_claim: bool


@dataclass(frozen=True)
class EventsPayload:
    events: list[LinkEvent] = field(default_factory=list)


@dataclass(frozen=True, slots=True)
class GrantAnswer:
    """Phase ``grants``: the arbiter's answer to the other end's claim."""

    link: int
    slot: int
    ok: bool


@dataclass(frozen=True)
class GrantsPayload:
    grants: list[GrantAnswer] = field(default_factory=list)


@dataclass(frozen=True, order=True, slots=True)
class GhostLoad:
    """The load of a packet that left a link early (dispatch delivery, TTL, a fault): it
    stays on the link until ``release_tick``, when its transit would have ended. Ordered as
    the simulator adds them (slot first)."""

    slot: int
    link: int
    release_tick: int
    size: float


@dataclass(frozen=True)
class ForwardPayload:
    """Phase ``forward``: packets now heading to the receiver, and ghosts for links it arbitrates."""

    packets: list = field(default_factory=list)  # PacketState
    ghosts: list[GhostLoad] = field(default_factory=list)


@dataclass(frozen=True)
class ForwardBroadcast:
    """Phase ``forward`` as the one message a router sends all its neighbours: each packet
    with its receiver, and the ghosts (each receiver keeps those of the links it arbitrates)."""

    packets: list  # (receiver, PacketState)
    ghosts: list[GhostLoad]
