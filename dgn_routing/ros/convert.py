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
    InferenceRequest,
    Packet,
    RouterExchange,
    TickReport,
)

from ..core.features import RELATION_KINDS
from ..core.observation import OBS_VERSION
from ..protocol.distributed import Ended, LocalTable, PacketState
from ..protocol.payloads import ClaimsPayload, ObsRow, Phase, ProtocolViolation, RelayPayload, RowsPayload

__all__ = ["BadMessage", "SCHEMA_VERSION", "exchange_msg", "exchange_parts", "packet_msg",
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


def exchange_msg(process: int, parts: list[tuple[int, int, int, object]]) -> RouterExchange:
    """One message for a process's round payloads, ``(phase, tick, sender, payload)``
    parts, in flat arrays (only the fields its rounds use are filled)."""
    rows, relayed, claims, neighbours = [], [], [], []
    counts = []  # (rows, relayed rows, claims) of each part
    width = 0  # slots in a neighbourhood
    for phase, _tick, _sender, payload in parts:
        if phase == Phase.OBS:
            part_rows, part_relayed, part_claims = payload.rows, (), ()
        elif phase == Phase.RELAY:
            part_rows, part_relayed, part_claims = payload.rows, payload.relayed, ()
            for row in payload.rows:
                neighbours.extend(row.neighbours)
                width = len(row.neighbours)
        elif phase == Phase.CLAIMS:
            part_rows, part_relayed, part_claims = (), (), payload.claims
        else:
            raise ValueError(f"unknown phase {phase}")
        rows.extend(part_rows)
        relayed.extend(part_relayed)
        claims.extend(part_claims)
        counts.append((len(part_rows), len(part_relayed), len(part_claims)))
    n_rows, n_relayed, n_claims = (list(c) for c in zip(*counts)) if counts else ([], [], [])
    msg = RouterExchange(
        schema_version=SCHEMA_VERSION, obs_version=OBS_VERSION, process=process,
        sender=array.array("H", [p[2] for p in parts]), tick=array.array("I", [p[1] for p in parts]),
        phase=array.array("B", [p[0] for p in parts]), n_rows=array.array("I", n_rows),
        n_relayed=array.array("I", n_relayed), n_claims=array.array("I", n_claims))
    if rows or relayed:
        msg.n_features = int((rows or relayed)[0].features.size)
    if rows:
        _put_rows(msg, "", rows)
    if relayed:
        _put_rows(msg, "relayed_", relayed)
    if neighbours:
        msg.n_neighbours = width
        msg.neighbours = array.array("i", neighbours)
    if claims:
        msg.claim_link = array.array("i", [lk for lk, _ in claims])
        for name, code in _CLAIM_FIELDS:
            setattr(msg, f"claim_{name}", array.array(code, [getattr(p, name) for _, p in claims]))
    return msg


def _put_rows(msg: RouterExchange, prefix: str, rows: list[ObsRow]) -> None:
    """Rows' slots and features into the message's ``{prefix}slots`` and ``{prefix}features``."""
    setattr(msg, f"{prefix}slots", array.array("H", [r.slot for r in rows]))
    setattr(msg, f"{prefix}features", array.array("f", np.concatenate([r.features for r in rows]).astype(
        np.float32, copy=False).tobytes()))


# the claimed packets' fields, as the message's claim_* arrays hold them
_CLAIM_FIELDS = (("pid", "I"), ("slot", "H"), ("source", "H"), ("target", "H"), ("size", "d"), ("born", "I"),
                 ("hops", "H"))
_ROUNDS = {int(p) for p in Phase}


def exchange_parts(msg: RouterExchange, n_routers: int, n_links: int, packets: int, n_features: int, k: int,
                   wanted=None) -> list[tuple[int, int, int, object]]:
    """Decode and validate a process's exchange message into ``(tick, phase, sender,
    payload)`` parts, the core's payloads; ``wanted(sender, tick)`` picks the parts to build
    (the others are for other processes: checked with the whole message, not built)."""
    who = f"exchange from process {msg.process}"
    check_version(msg, who)
    if msg.obs_version != OBS_VERSION:
        raise BadMessage(f"{who}: observation spec version {msg.obs_version}, this node builds {OBS_VERSION}")
    sender, tick, phase = msg.sender.tolist(), msg.tick.tolist(), msg.phase.tolist()
    n_rows, n_relayed, n_claims = msg.n_rows.tolist(), msg.n_relayed.tolist(), msg.n_claims.tolist()
    if not len(sender) == len(tick) == len(phase) == len(n_rows) == len(n_relayed) == len(n_claims):
        raise BadMessage(f"{who}: part arrays of different lengths")
    if sender and max(sender) >= n_routers:
        raise BadMessage(f"{who}: a part from router {max(sender)}, not in the network")
    if not set(phase) <= _ROUNDS:
        raise BadMessage(f"{who}: unknown round in {sorted(set(phase) - _ROUNDS)}")
    relay_rows = 0
    for ph, nr, nrel, ncl in zip(phase, n_rows, n_relayed, n_claims):
        if (ph == Phase.CLAIMS and (nr or nrel)) or (ph != Phase.CLAIMS and ncl) or (ph == Phase.OBS and nrel):
            raise BadMessage(f"{who}: a part carries entries its round has none of")
        relay_rows += nr if ph == Phase.RELAY else 0

    def slots_ok(values, n: int) -> np.ndarray:
        if len(values) != n:
            raise BadMessage(f"{who}: {len(values)} slots for {n} entries")
        s = np.frombuffer(values, np.uint16) if n else np.zeros(0, np.uint16)
        if n and int(s.max()) >= packets:
            raise BadMessage(f"{who}: slot {int(s.max())} out of range (the network has {packets})")
        return s

    def rows(slot_field, feature_field, n: int) -> tuple[list[int], np.ndarray]:
        slots = slots_ok(slot_field, n).tolist()
        if n and msg.n_features != n_features:
            raise BadMessage(f"{who}: rows of {msg.n_features} features, need {n_features}")
        if len(feature_field) != n * n_features:
            raise BadMessage(f"{who}: {len(feature_field)} feature values for {n} rows")
        f = np.frombuffer(feature_field, np.float32) if n else np.zeros(0, np.float32)
        if n and not np.isfinite(f).all():
            raise BadMessage(f"{who}: non-finite feature values")
        return slots, f.reshape(n, n_features)

    slots, feats = rows(msg.slots, msg.features, sum(n_rows))
    r_slots, r_feats = rows(msg.relayed_slots, msg.relayed_features, sum(n_relayed))
    if (relay_rows and msg.n_neighbours != k) or len(msg.neighbours) != relay_rows * k:
        raise BadMessage(f"{who}: neighbourhoods of {msg.n_neighbours} slots ({len(msg.neighbours)} values for "
                         f"{relay_rows} rows), need {k} each")
    nb = np.frombuffer(msg.neighbours, np.int32) if relay_rows else np.zeros(0, np.int32)
    if relay_rows and (int(nb.max()) >= packets or int(nb.min()) < -1):
        raise BadMessage(f"{who}: a neighbourhood names a slot out of range")
    nb = nb.reshape(relay_rows, k).tolist()
    total = sum(n_claims)
    names = [name for name, _ in _CLAIM_FIELDS]
    if len(msg.claim_link) != total or any(len(getattr(msg, f"claim_{name}")) != total for name in names):
        raise BadMessage(f"{who}: claim arrays of different lengths, or not the parts' claims")
    links, cols = msg.claim_link.tolist(), {name: getattr(msg, f"claim_{name}").tolist() for name in names}
    if total:
        slots_ok(msg.claim_slot, total)
        if min(links) < 0 or max(links) >= n_links:
            raise BadMessage(f"{who}: a claim on a link out of range")
        if max(max(cols["source"]), max(cols["target"])) >= n_routers:
            raise BadMessage(f"{who}: a claimed packet's source or target is out of range")
        if not all(0.0 <= x < 1.0 for x in cols["size"]):  # (False for NaN)
            raise BadMessage(f"{who}: a claimed packet's size is not in [0, 1)")

    parts = []
    row0 = rel0 = nb0 = cl0 = 0
    for s, t, ph, nr, nrel, ncl in zip(sender, tick, phase, n_rows, n_relayed, n_claims):
        if wanted is None or wanted(s, t):
            if ph == Phase.OBS:
                payload = RowsPayload([ObsRow(x, feats[row0 + i], []) for i, x in enumerate(slots[row0:row0 + nr])])
            elif ph == Phase.RELAY:
                payload = RelayPayload(
                    [ObsRow(x, feats[row0 + i], nb[nb0 + i]) for i, x in enumerate(slots[row0:row0 + nr])],
                    [ObsRow(x, r_feats[rel0 + i], []) for i, x in enumerate(r_slots[rel0:rel0 + nrel])])
            else:
                payload = ClaimsPayload([(links[j], PacketState(**{name: cols[name][j] for name in names},
                                                                remaining=0, link=-1))
                                         for j in range(cl0, cl0 + ncl)])
            parts.append((t, ph, s, payload))
        row0, rel0, cl0 = row0 + nr, rel0 + nrel, cl0 + ncl
        nb0 += nr if ph == Phase.RELAY else 0
    return parts


def _array(typecode: str, values: np.ndarray) -> array.array:
    """A numpy array as the array.array a message field holds, copied as bytes (the
    generated constructors copy element by element: measured as the request's main cost)."""
    return array.array(typecode, np.ascontiguousarray(values, _DTYPES[typecode]).tobytes())


_DTYPES = {"f": np.float32, "d": np.float64, "i": np.int32, "I": np.uint32, "H": np.uint16, "B": np.uint8}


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
    # (n,) each row's packet in its tick as one number, where the tables are known to come
    # from one set of rules (a co-located policy's own process), so that a packet's rows
    # agree: the forward pass may then run once per packet (None: a request's, unknown)
    packets: np.ndarray | None = None


def table_rows(tables: list[tuple[int, LocalTable]], ticks: list[int] | None = None) -> RequestRows:
    """Several routers' tables as the arrays a request carries (what :func:`request_rows`
    decodes): how a policy in the routers' own process is asked, with no message between.
    ``ticks``: each table's tick, which makes the rows' ``packets`` keys."""
    cat = np.concatenate
    packets = None
    if ticks is not None:  # (a slot is below 2**32: tick and slot in one int64)
        packets = cat([(int(tick) << 32) + t.slots for (_, t), tick in zip(tables, ticks)])
    return RequestRows(cat([t.features for _, t in tables]),
                       cat([np.where(t.neighbour_mask, t.neighbours, -1) for _, t in tables]),
                       cat([t.action_mask for _, t in tables]),
                       np.array([t.features.shape[0] for _, t in tables], np.int64),
                       np.array([t.n_own for _, t in tables], np.int64), packets)


def request_rows(msg: InferenceRequest, n_features: int, k: int, n_actions: int, n_routers: int,
                 relations_start: int | None = None) -> RequestRows:
    """Decode and validate an inference request against the policy's observation spec
    (BadMessage naming the problem); ``relations_start``: where the rows' relation codes
    begin, for a policy that reads them."""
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
    if relations_start is not None:  # whole codes, each about one of the router's link slots at most
        codes = feats.reshape(n, n_features)[:, relations_start:]
        if ((codes != np.rint(codes)) | (codes < 0) | (codes >= RELATION_KINDS * (n_actions))).any():
            raise BadMessage(f"request {msg.request_id}: a relation code that is not a whole number in "
                             f"[0, {RELATION_KINDS * n_actions})")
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
    # (array.array straight from the lists: a dozen numbers a field, where numpy costs more)
    return TickReport(
        schema_version=SCHEMA_VERSION, tick=tick, router=router,
        ended=[Delivery(pid=e.pid, slot=e.slot, source=e.source, target=e.target, injected_at=e.born, tick=e.tick,
                        delay=e.delay, hops=e.hops, reason=e.reason, router=e.router) for e in ended],
        blocked=array.array("H", blocked), decisions=decisions, policy_name=policy_name,
        policy_version=policy_version, fallback=fallback, latency_ms=float(latency_ms),
        links=array.array("i", link_ids), loads=array.array("f", [links[lk] for lk in link_ids]),
        holding=array.array("H", [p.slot for p in held]), holding_link=array.array("i", [p.link for p in held]),
        holding_remaining=array.array("H", [p.remaining for p in held]),
        holding_born=array.array("I", [p.born for p in held]),
    )
