"""Messages <-> the routing core's payloads, with validation.

Every decoder checks the schema version and the values it will use (ids in range, sizes
finite, array lengths consistent) and raises :class:`BadMessage` naming the problem; the
nodes count, log once per sender, and drop such a message.
"""

from __future__ import annotations

import array
import math
from dataclasses import dataclass

import numpy as np
from dgn_routing_msgs.msg import (
    Delivery,
    Ghost,
    Grant,
    InferenceRequest,
    LinkEvent,
    LinkState,
    ObservationRow,
    Packet,
    RouterExchange,
    TickReport,
)

from ..core.observation import OBS_VERSION
from ..protocol import payloads
from ..protocol.distributed import Ended, LocalTable, PacketState
from ..protocol.payloads import (
    EventsPayload,
    ForwardBroadcast,
    GhostLoad,
    GrantAnswer,
    GrantsPayload,
    LinkLoad,
    LinksPayload,
    ObsRow,
    PacketSummary,
    ProtocolViolation,
    Phase,
    RowsPayload,
)

__all__ = ["BadMessage", "SCHEMA_VERSION", "ForwardBroadcast", "exchange_msg", "exchange_payload", "packet_msg",
           "packet_state", "request_msg", "RequestRows", "request_rows", "table_rows", "report_msg", "check_version"]

SCHEMA_VERSION = RouterExchange.SCHEMA_VERSION
if any(getattr(RouterExchange, f"PHASE_{ph.name}") != ph for ph in Phase):  # one numbering: the protocol's
    raise ImportError("dgn_routing_msgs' RouterExchange.PHASE_* constants differ from protocol.payloads.Phase")


class BadMessage(ProtocolViolation):
    """A message that cannot be used (the reason is the text)."""


def check_version(msg, what: str) -> None:
    if msg.schema_version != SCHEMA_VERSION:
        raise BadMessage(f"{what}: schema version {msg.schema_version}, this node speaks {SCHEMA_VERSION}")


def packet_msg(p: PacketState) -> Packet:
    return Packet(pid=p.pid, slot=p.slot, source=p.source, target=p.target, size=float(p.size), injected_at=p.born,
                  hops=p.hops, remaining=p.remaining, link=p.link)


def packet_state(m: Packet, n_routers: int, n_links: int, packets: int) -> PacketState:
    if m.slot >= packets or m.source >= n_routers or m.target >= n_routers:
        raise BadMessage(f"packet {m.pid}: slot/source/target out of range")
    if not (math.isfinite(m.size) and 0.0 <= m.size < 1.0):
        raise BadMessage(f"packet {m.pid}: size {m.size} is not in [0, 1)")
    if m.link >= n_links or m.link < -1:
        raise BadMessage(f"packet {m.pid}: link {m.link} out of range")
    return PacketState(int(m.slot), int(m.pid), int(m.source), int(m.target), float(m.size), int(m.injected_at),
                       int(m.remaining), int(m.link), int(m.hops))


def exchange_msg(phase: int, tick: int, sender: int, payload) -> RouterExchange:
    """The message for one phase's payload, field by field."""
    msg = RouterExchange(schema_version=SCHEMA_VERSION, obs_version=OBS_VERSION, tick=tick, phase=phase, sender=sender)
    if phase == Phase.LINKS:
        msg.packets = [Packet(slot=q.slot, target=q.target, size=float(q.size), remaining=q.remaining, link=q.link)
                       for q in payload.packets]
        msg.links = [LinkState(link=ls.link, load=float(ls.load), ghost_release=float(ls.ghost_release))
                     for ls in payload.links]
    elif phase in (Phase.OBS, Phase.RELAY):
        msg.rows = [ObservationRow(slot=r.slot, features=np.asarray(r.features, np.float32),
                                   neighbours=np.asarray(r.neighbours, np.int32)) for r in payload.rows]
    elif phase == Phase.EVENTS:
        msg.events = [LinkEvent(link=e.link, slot=e.slot, size=float(e.size), is_claim=bool(e.is_claim))
                      for e in payload.events]
    elif phase == Phase.GRANTS:
        msg.grants = [Grant(link=g.link, slot=g.slot, ok=bool(g.ok)) for g in payload.grants]
    elif phase == Phase.FORWARD:
        msg.packets = [packet_msg(p) for _, p in payload.packets]
        msg.packet_to = [int(to) for to, _ in payload.packets]
        msg.ghosts = [Ghost(slot=g.slot, link=g.link, release_tick=g.release_tick, size=float(g.size))
                      for g in payload.ghosts]
    else:
        raise ValueError(f"unknown phase {phase}")
    return msg


def exchange_payload(msg: RouterExchange, n_routers: int, n_links: int, packets: int, n_features: int,
                     k: int):
    """Decode and validate one exchange message into the core's payload for its phase
    (:class:`ForwardBroadcast` for ``forward``)."""
    check_version(msg, f"exchange from router {msg.sender}")
    if msg.obs_version != OBS_VERSION:
        raise BadMessage(f"exchange from router {msg.sender}: observation spec version {msg.obs_version}, "
                         f"this node builds {OBS_VERSION}")
    ph = msg.phase

    def link_ok(lk: int) -> int:
        if not 0 <= lk < n_links:
            raise BadMessage(f"exchange from router {msg.sender}: link {lk} out of range")
        return int(lk)

    def slot_ok(s: int) -> int:
        if not 0 <= s < packets:
            raise BadMessage(f"exchange from router {msg.sender}: slot {s} out of range")
        return int(s)

    def size_ok(z: float) -> float:
        if not (math.isfinite(z) and -1e-9 <= z <= 1e6):
            raise BadMessage(f"exchange from router {msg.sender}: non-finite or negative quantity {z}")
        return float(z)

    if ph == Phase.LINKS:
        return LinksPayload([PacketSummary(slot_ok(p.slot), int(p.target), size_ok(p.size), int(p.remaining),
                                           int(p.link)) for p in msg.packets],
                            [LinkLoad(link_ok(s.link), size_ok(s.load), size_ok(s.ghost_release)) for s in msg.links])
    if ph in (Phase.OBS, Phase.RELAY):
        rows = []
        for r in msg.rows:
            f = np.asarray(r.features, np.float32)
            if f.shape != (n_features,) or not np.isfinite(f).all():
                raise BadMessage(f"exchange from router {msg.sender}: observation of slot {r.slot} has "
                                 f"{f.size} features (need {n_features}) or non-finite values")
            nb = [int(x) for x in r.neighbours]
            if len(nb) != k or any(x >= packets or x < -1 for x in nb):
                raise BadMessage(f"exchange from router {msg.sender}: bad neighbourhood for slot {r.slot}")
            rows.append(ObsRow(slot_ok(r.slot), f, nb))
        return RowsPayload(rows)
    if ph == Phase.EVENTS:
        return EventsPayload([payloads.LinkEvent(link_ok(e.link), slot_ok(e.slot), size_ok(e.size), bool(e.is_claim))
                              for e in msg.events])
    if ph == Phase.GRANTS:
        return GrantsPayload([GrantAnswer(link_ok(g.link), slot_ok(g.slot), bool(g.ok)) for g in msg.grants])
    if ph == Phase.FORWARD:
        if len(msg.packet_to) != len(msg.packets):
            raise BadMessage(f"exchange from router {msg.sender}: {len(msg.packets)} packets, "
                             f"{len(msg.packet_to)} receivers")
        return ForwardBroadcast([(int(to), packet_state(p, n_routers, n_links, packets))
                                 for p, to in zip(msg.packets, msg.packet_to)],
                                [GhostLoad(slot_ok(g.slot), link_ok(g.link), int(g.release_tick), size_ok(g.size))
                                 for g in msg.ghosts])
    raise BadMessage(f"exchange from router {msg.sender}: unknown phase {ph}")


def _array(typecode: str, values: np.ndarray) -> array.array:
    """A numpy array as the array.array a message field holds, copied as bytes (the
    generated constructors copy element by element: measured as the request's main cost)."""
    return array.array(typecode, np.ascontiguousarray(values, _DTYPES[typecode]).tobytes())


_DTYPES = {"f": np.float32, "i": np.int32, "H": np.uint16, "B": np.uint8}


def request_msg(tables: list[tuple[int, LocalTable]], request_id: int, reply_to: int, tick: int) -> InferenceRequest:
    """One request for the tables of several routers (``(router, table)`` pairs)."""
    r = table_rows(tables)
    return InferenceRequest(
        schema_version=SCHEMA_VERSION, obs_version=OBS_VERSION, request_id=request_id, router=reply_to, tick=tick,
        routers=_array("H", np.array([router for router, _ in tables])),
        rows=_array("H", r.rows), own=_array("H", r.own),
        n_features=r.features.shape[1], n_neighbours=r.neighbours.shape[1], n_actions=r.action_mask.shape[1],
        features=_array("f", r.features.reshape(-1)), neighbours=_array("i", r.neighbours.reshape(-1)),
        action_mask=r.action_mask.reshape(-1).astype(np.uint8).tobytes(),
        slots=_array("H", np.concatenate([t.slots for _, t in tables])),
    )


@dataclass
class RequestRows:
    """An inference request's tables as the arrays they came in: every table's rows in
    order, each table's own packets first (what the policy node joins requests from)."""

    features: np.ndarray  # (n, F) float32
    neighbours: np.ndarray  # (n, K) int64: row index within its own table, -1 where absent
    action_mask: np.ndarray  # (n, A) bool
    rows: np.ndarray  # (T,) rows of each table
    own: np.ndarray  # (T,) own packets of each table


def table_rows(tables: list[tuple[int, LocalTable]]) -> RequestRows:
    """Several routers' tables as the arrays a request carries (what :func:`request_rows`
    decodes): how a policy in the routers' own process is asked, with no message between."""
    cat = np.concatenate
    return RequestRows(cat([t.features for _, t in tables]),
                       cat([np.where(t.neighbour_mask, t.neighbours, -1) for _, t in tables]),
                       cat([t.action_mask for _, t in tables]),
                       np.array([t.features.shape[0] for _, t in tables], np.int64),
                       np.array([t.n_own for _, t in tables], np.int64))


def request_rows(msg: InferenceRequest, n_features: int, k: int, n_actions: int, n_routers: int) -> RequestRows:
    """Decode and validate an inference request against the policy's observation spec
    (BadMessage naming the problem)."""
    check_version(msg, f"inference request {msg.request_id}")
    if msg.obs_version != OBS_VERSION:
        raise BadMessage(f"request {msg.request_id}: observation spec version {msg.obs_version}, "
                         f"policy has {OBS_VERSION}")
    if (msg.n_features, msg.n_neighbours, msg.n_actions) != (n_features, k, n_actions):
        raise BadMessage(f"request {msg.request_id}: shape (F={msg.n_features}, K={msg.n_neighbours}, "
                         f"A={msg.n_actions}) does not match the policy's ({n_features}, {k}, {n_actions})")
    routers = np.asarray(msg.routers, np.int64)
    rows = np.asarray(msg.rows, np.int64)
    own = np.asarray(msg.own, np.int64)
    if not (len(routers) == len(rows) == len(own)) or len(routers) == 0:
        raise BadMessage(f"request {msg.request_id}: {len(routers)} routers, {len(rows)} row counts, "
                         f"{len(own)} own counts (need one of each per router, at least one)")
    if (routers >= n_routers).any() or (own > rows).any():
        raise BadMessage(f"request {msg.request_id}: router id out of range or more own rows than rows")
    n = int(rows.sum())
    feats = np.asarray(msg.features, np.float32)
    nb = np.asarray(msg.neighbours, np.int64)
    am = np.frombuffer(bytes(msg.action_mask), np.uint8)
    if feats.size != n * n_features or nb.size != n * k or am.size != n * n_actions or len(msg.slots) != n:
        raise BadMessage(f"request {msg.request_id}: array lengths do not match {n} rows")
    if not np.isfinite(feats).all():
        raise BadMessage(f"request {msg.request_id}: non-finite features")
    nb = nb.reshape(n, k)
    bad = ((nb >= np.repeat(rows, rows)[:, None]) | (nb < -1)).any(axis=1)
    if bad.any():
        table = int(np.searchsorted(np.cumsum(rows), int(np.argmax(bad)), side="right"))
        raise BadMessage(f"request {msg.request_id}: router {routers[table]}: neighbour index out of its table's range")
    return RequestRows(feats.reshape(n, n_features), nb, am.reshape(n, n_actions) > 0, rows, own)


def report_msg(tick: int, router: int, ended: list[Ended], blocked: list[int], decisions: int, policy_name: str,
               policy_version: int, fallback: bool, latency_ms: float, links: dict[int, float] | None = None,
               holding: list | None = None) -> TickReport:
    """``holding``: the router's packets after the tick (``PacketState``), in slot order in the message."""
    link_ids = sorted(links or {})
    held = sorted(holding or [], key=lambda p: p.slot)
    return TickReport(
        schema_version=SCHEMA_VERSION, tick=tick, router=router,
        ended=[Delivery(pid=e.pid, slot=e.slot, source=e.source, target=e.target, injected_at=e.born, tick=e.tick,
                        delay=e.delay, hops=e.hops, reason=e.reason, router=e.router) for e in ended],
        blocked=blocked, decisions=decisions, policy_name=policy_name, policy_version=policy_version,
        fallback=fallback, latency_ms=float(latency_ms),
        links=_array("i", np.array(link_ids, np.int32)),
        loads=_array("f", np.array([links[lk] for lk in link_ids], np.float32)),
        holding=[p.slot for p in held],
        holding_link=_array("i", np.array([p.link for p in held], np.int32)),
        holding_remaining=[p.remaining for p in held],
        holding_born=[p.born for p in held],
    )
