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
    parts, in flat arrays."""
    rows, relayed, claims, neighbours = [], [], [], []
    counts = []
    for phase, _tick, _sender, payload in parts:
        if phase == Phase.OBS:
            r, rel, cl = payload.rows, (), ()
        elif phase == Phase.RELAY:
            r, rel, cl = payload.rows, payload.relayed, ()
            neighbours.extend(row.neighbours for row in r)
        elif phase == Phase.CLAIMS:
            r, rel, cl = (), (), payload.claims
        else:
            raise ValueError(f"unknown phase {phase}")
        rows.extend(r)
        relayed.extend(rel)
        claims.extend(cl)
        counts.append((len(r), len(rel), len(cl)))
    n_rows, n_relayed, n_claims = zip(*counts) if counts else ((), (), ())
    msg = RouterExchange(
        schema_version=SCHEMA_VERSION, obs_version=OBS_VERSION, process=process,
        n_features=int((rows or relayed)[0].features.size) if rows or relayed else 0,
        n_neighbours=len(neighbours[0]) if neighbours else 0,
        sender=_array("H", np.array([p[2] for p in parts])), tick=_array("I", np.array([p[1] for p in parts])),
        phase=_array("B", np.array([p[0] for p in parts])), n_rows=_array("I", np.array(n_rows)),
        n_relayed=_array("I", np.array(n_relayed)), n_claims=_array("I", np.array(n_claims)),
        neighbours=_array("i", np.array(neighbours, np.int64).reshape(-1)),
        claim_link=_array("i", np.array([lk for lk, _ in claims], np.int64)))
    _put_rows(msg, "", rows)
    _put_rows(msg, "relayed_", relayed)
    for name, code in _CLAIM_FIELDS:
        setattr(msg, f"claim_{name}", _array(code, np.array([getattr(p, name) for _, p in claims])))
    return msg


def _put_rows(msg: RouterExchange, prefix: str, rows: list[ObsRow]) -> None:
    """Rows' slots and features into the message's ``{prefix}slots`` and ``{prefix}features``."""
    setattr(msg, f"{prefix}slots", _array("H", np.array([r.slot for r in rows], np.int64)))
    setattr(msg, f"{prefix}features", _array("f", np.array([r.features for r in rows], np.float32).reshape(-1)))


# the claimed packets' fields, as the message's claim_* arrays hold them
_CLAIM_FIELDS = (("pid", "I"), ("slot", "H"), ("source", "H"), ("target", "H"), ("size", "d"), ("born", "I"),
                 ("hops", "H"))


def exchange_parts(msg: RouterExchange, n_routers: int, n_links: int, packets: int, n_features: int, k: int,
                   wanted=None) -> list[tuple[int, int, int, object]]:
    """Decode and validate a process's exchange message into ``(tick, phase, sender,
    payload)`` parts, the core's payloads; ``wanted(sender, tick)`` picks the parts to build (the
    others are for other processes: checked with the whole message, not built)."""
    who = f"exchange from process {msg.process}"
    check_version(msg, who)
    if msg.obs_version != OBS_VERSION:
        raise BadMessage(f"{who}: observation spec version {msg.obs_version}, this node builds {OBS_VERSION}")
    sender = np.asarray(msg.sender, np.int64)
    tick = np.asarray(msg.tick, np.int64)
    phase = np.asarray(msg.phase, np.int64)
    counts = [np.asarray(c, np.int64) for c in (msg.n_rows, msg.n_relayed, msg.n_claims)]
    if any(a.size != sender.size for a in (tick, phase, *counts)):
        raise BadMessage(f"{who}: part arrays of different lengths")
    if sender.size and sender.max() >= n_routers:
        raise BadMessage(f"{who}: a part from router {int(sender.max())}, not in the network")
    if not np.isin(phase, [int(p) for p in Phase]).all():
        raise BadMessage(f"{who}: unknown round in {sorted(set(phase.tolist()))}")
    relay = phase == Phase.RELAY
    if (counts[0][phase == Phase.CLAIMS] != 0).any() or (counts[1][~relay] != 0).any() \
            or (counts[2][phase != Phase.CLAIMS] != 0).any():
        raise BadMessage(f"{who}: a part carries entries its round has none of")

    def slots_ok(values, n: int) -> np.ndarray:
        s = np.asarray(values, np.int64)
        if s.size != n:
            raise BadMessage(f"{who}: {s.size} slots for {n} entries")
        if s.size and s.max() >= packets:
            raise BadMessage(f"{who}: slot {int(s.max())} out of range (the network has {packets})")
        return s

    def rows(slot_field, feature_field, n: int) -> tuple[np.ndarray, np.ndarray]:
        slots = slots_ok(slot_field, n)
        f = np.asarray(feature_field, np.float32)
        if slots.size and msg.n_features != n_features:
            raise BadMessage(f"{who}: rows of {msg.n_features} features, need {n_features}")
        if f.size != slots.size * n_features or not np.isfinite(f).all():
            raise BadMessage(f"{who}: {f.size} feature values for {slots.size} rows, or non-finite values")
        return slots, f.reshape(slots.size, n_features)

    slots, feats = rows(msg.slots, msg.features, int(counts[0].sum()))
    r_slots, r_feats = rows(msg.relayed_slots, msg.relayed_features, int(counts[1].sum()))
    nb = np.asarray(msg.neighbours, np.int64)
    n_relay_rows = int(counts[0][relay].sum())
    if (n_relay_rows and msg.n_neighbours != k) or nb.size != n_relay_rows * k:
        raise BadMessage(f"{who}: neighbourhoods of {msg.n_neighbours} slots ({nb.size} values for "
                         f"{n_relay_rows} rows), need {k} each")
    if nb.size and (nb.max() >= packets or nb.min() < -1):
        raise BadMessage(f"{who}: a neighbourhood names a slot out of range")
    nb = nb.reshape(n_relay_rows, k)
    cols = {name: np.asarray(getattr(msg, f"claim_{name}")) for name, _ in _CLAIM_FIELDS}
    links = np.asarray(msg.claim_link, np.int64)
    if links.size != int(counts[2].sum()) or any(c.size != links.size for c in cols.values()):
        raise BadMessage(f"{who}: claim arrays of different lengths, or not the parts' claims")
    slots_ok(cols["slot"], links.size)
    if links.size and (links.min() < 0 or links.max() >= n_links):
        raise BadMessage(f"{who}: a claim on a link out of range")
    if links.size and max(cols["source"].max(), cols["target"].max()) >= n_routers:
        raise BadMessage(f"{who}: a claimed packet's source or target is out of range")
    size = cols["size"].astype(np.float64)
    if not (np.isfinite(size) & (size >= 0.0) & (size < 1.0)).all():
        raise BadMessage(f"{who}: a claimed packet's size is not in [0, 1)")
    cols["size"] = size
    names = [name for name, _ in _CLAIM_FIELDS]

    parts = []
    row0 = rel0 = nb0 = cl0 = 0
    for i, (s, t, ph) in enumerate(zip(sender.tolist(), tick.tolist(), phase.tolist())):
        nr, nrel, ncl = int(counts[0][i]), int(counts[1][i]), int(counts[2][i])
        if wanted is None or wanted(s, t):
            if ph == Phase.OBS:
                payload = RowsPayload([ObsRow(int(x), f, []) for x, f in zip(slots[row0:row0 + nr],
                                                                            feats[row0:row0 + nr])])
            elif ph == Phase.RELAY:
                payload = RelayPayload(
                    [ObsRow(int(x), f, n.tolist()) for x, f, n in zip(slots[row0:row0 + nr], feats[row0:row0 + nr],
                                                                      nb[nb0:nb0 + nr])],
                    [ObsRow(int(x), f, []) for x, f in zip(r_slots[rel0:rel0 + nrel], r_feats[rel0:rel0 + nrel])])
            else:
                # Python numbers, as the rules use them
                fields = zip(*(cols[name][cl0:cl0 + ncl].tolist() for name in names))
                payload = ClaimsPayload([(lk, PacketState(**dict(zip(names, values)), remaining=0, link=-1))
                                         for lk, values in zip(links[cl0:cl0 + ncl].tolist(), fields)])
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
