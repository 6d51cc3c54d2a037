"""Per-packet observations, neighbourhoods and action masks, built for a whole batch.

Feature vector of one packet (``ObsSpec.n_features`` numbers, float32), version
``OBS_VERSION``. No raw ids: everything is either a flag, a normalised quantity, or a
one-hot block. The columns have names in :mod:`dgn_routing.core.features` (``Own``, ``Slot``,
``slot_columns``), which every reader and writer of a column uses.

- own (6): in_transit flag, remaining transit steps / length_scale, size,
  shortest distance from the current router (the one heading to while in transit) to the
  target / dist_scale, at_target flag, priority (packet slot index / P: lower indices
  claim capacity first, so a packet needs it to reason about contention);
- per link slot k = 0..max_degree-1 of the current router (6 each): slot exists, the link's
  load / capacity, its length / length_scale, shortest distance from its far end to the
  target / dist_scale, on_shortest_path flag (the slot is the shortest-path next hop),
  releasing: the load of packets that finish crossing the link in the coming step /
  capacity (both end routers know it). Slots beyond the router's degree are all zero;
- optional (``router_ids = R``): one-hot current router (R) then one-hot target (R). Only
  for models tied to one topology; off for models meant to generalise;
- with ``info = "original"`` (the original code's information: router ids, and per link the
  far router, length and load): the shortest-distance and next-hop columns (target_dist,
  far_dist, on_shortest_path) read 0, and after the ids comes one one-hot far router (R) per
  link slot (0 for a slot beyond the degree). Needs ``router_ids``;
- optional (``competitors``), an experiment's ceiling, not an observation a router can build
  from its neighbours' messages: per link slot, the load that lower-index packets at either
  end claim on the link this step, were they to take their shortest path (/ capacity), then
  per link slot a flag: this packet's claim would fit after theirs (load - releasing + their
  claims + size <= capacity). Zero for packets in transit. It tells whether knowing the other
  packets' intentions could help at all, before any communicating model is trained.

Neighbourhood: the first K other packets, by index, whose current router is the packet's
router or adjacent to it (``neighbours`` (B, P, K) int, ``neighbour_mask`` (B, P, K) bool,
padding index 0 where masked). With ``neighbourhood = "relevance"`` the packets that compete
for the router's links come first (by index), then the others (by index): a competitor waits
at the router with a next hop, or waits at a neighbouring router with its next hop over the
link to this one (the next hop read from its on_shortest_path columns, so a router knows it
from its neighbours' rows; with ``info = "original"`` nobody is known to compete).

Relations (``relations``): K more columns at the row's end, the relation of each neighbour
to the packet, one code each (0 where masked): ``kind + 8 * competes + 16 * (slot + 1)``,
``slot`` the packet's link slot the relation is about (-1: none), ``kind``
(:class:`Relation`): waiting at the same router (slot: the link it will claim, if it
competes); arriving on my link; leaving on my link; waiting at the far end of my link;
beyond (heading to a neighbouring router on a link not mine). A model reads these columns
as codes, never as quantities (:func:`relation_parts`).

Action mask (B, P, 1 + max_degree): stay is always allowed, send on slot k where the router
has a k-th link.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace

import numpy as np

from .features import (COMPETES, OWN_FEATURES, RELATION_KINDS, SLOT_FEATURES, Own, Relation, Slot, ids_start,
                       slot_columns)
from .kernels import observe_core, owned, relate_core, row_word
from .sim import BatchedRoutingSim
from .topology import Topology, shortest_path_tables

__all__ = ["NEIGHBOURHOODS", "OBS_INFO", "OBS_VERSION", "ObsSpec", "Observation", "Observer", "compatible", "embed",
           "neighbourhoods", "observe", "relate", "relate_compiled", "write_dynamic_features"]

OBS_VERSION = 1
OBS_INFO = ("shortest", "original")
NEIGHBOURHOODS = ("index", "relevance")


@dataclass(frozen=True)
class ObsSpec:
    """What a model was built for; saved with checkpoints and checked on load."""

    max_degree: int = 3
    neighbours: int = 3
    router_ids: int = 0  # width of each one-hot router block, 0 = no ids
    length_scale: float = 5.0
    dist_scale: float = 20.0
    version: int = OBS_VERSION
    # the model reads link slots as a set (one encoder for every slot): it runs on routers of
    # any degree, and max_degree is only the layout it was trained with
    any_degree: bool = False
    competitors: bool = False  # the privileged columns after the ids (see the module docstring)
    # "shortest": distance and next-hop columns; "original": the original code's information
    # (router ids, far routers; see the module docstring)
    info: str = "shortest"
    neighbourhood: str = "index"  # "relevance": the packets that compete for my links first
    relations: bool = False  # K relation codes at the row's end (see the module docstring)

    def __post_init__(self) -> None:
        if self.info not in OBS_INFO:
            raise ValueError(f"observation info {self.info!r}: choose one of {', '.join(OBS_INFO)}")
        if self.neighbourhood not in NEIGHBOURHOODS:
            raise ValueError(f"neighbourhood {self.neighbourhood!r}: choose one of {', '.join(NEIGHBOURHOODS)}")
        if self.info == "original" and not self.router_ids:
            raise ValueError("observation info 'original' names routers by id: it needs router_ids")

    @property
    def far_ids_start(self) -> int:
        """The first column of the per-slot far-router one-hots (``info="original"``)."""
        return ids_start(self.max_degree) + 2 * self.router_ids

    @property
    def competitors_start(self) -> int:
        return self.far_ids_start + (self.max_degree * self.router_ids if self.info == "original" else 0)

    @property
    def relations_start(self) -> int:
        return self.competitors_start + (2 * self.max_degree if self.competitors else 0)

    @property
    def n_features(self) -> int:
        return self.relations_start + (self.neighbours if self.relations else 0)

    @property
    def n_actions(self) -> int:
        return 1 + self.max_degree

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def for_topology(cls, topology: Topology, neighbours: int = 3, router_ids: bool = False, **kw) -> ObsSpec:
        return cls(
            max_degree=topology.max_degree,
            neighbours=neighbours,
            router_ids=topology.n_routers if router_ids else 0,
            **kw,
        )

    def fitted(self, max_degree: int) -> ObsSpec:
        """The spec a model of this spec observes a network of ``max_degree`` with: its
        own, or, for an ``any_degree`` model, the same with the network's degree."""
        return replace(self, max_degree=max_degree) if self.any_degree else self

    def check(self, topology: Topology, neighbours: int) -> None:
        """Raise ValueError naming the mismatch if this spec cannot observe the topology."""
        if self.version != OBS_VERSION:
            raise ValueError(f"observation spec version {self.version}, this code builds version {OBS_VERSION}")
        if topology.max_degree > self.max_degree:
            raise ValueError(
                f"{topology.name} has a router of degree {topology.max_degree}, "
                f"the spec allows at most {self.max_degree}"
            )
        if self.router_ids and self.router_ids != topology.n_routers:
            raise ValueError(
                f"the spec one-hot encodes {self.router_ids} routers, {topology.name} has {topology.n_routers}"
            )
        if neighbours != self.neighbours:
            raise ValueError(f"the spec has {self.neighbours} neighbours, the scenario {neighbours}")


@dataclass
class Observation:
    """One step's observation of a batch; raw fields are kept for rule-based policies."""

    features: np.ndarray  # (B, P, F) float32
    neighbours: np.ndarray  # (B, P, K) int64
    neighbour_mask: np.ndarray  # (B, P, K) bool
    action_mask: np.ndarray  # (B, P, 1 + D) bool
    node: np.ndarray  # (B, P) current router
    target: np.ndarray  # (B, P)
    in_transit: np.ndarray  # (B, P) bool
    size: np.ndarray  # (B, P)
    degree: np.ndarray  # (B, P) links of the current router: actions 0..degree are allowed
    next_hop: np.ndarray | None = None  # (B, P) shortest-path action over the usable links


def neighbourhoods(node: np.ndarray, topology: Topology, k: int,
                   present: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """First ``k`` other packets by index at the same or an adjacent router, for every
    packet of every network, without a loop over packets. ``present`` (B, P) bool: slots
    that hold a packet (a slot vacant after a fault is nobody's neighbour, and has none).

    Only the first k + 1 packets of each router's bucket can be among the first k + 1 of
    any router's closed neighbourhood, so the k + 1 nearest-by-index packets of each
    (network, router) are found by merging (1 + degree) short buckets; a packet then takes
    its router's list without itself.
    """
    b, p = node.shape
    if k == 0:
        return np.zeros((b, p, 0), np.int64), np.zeros((b, p, 0), bool)
    if p <= 64:
        nb, mask = _neighbourhoods_bitmask(node, topology, k, present)
    else:
        nb, mask = _neighbourhoods_sorted(node, topology, k, present)
    if present is not None:
        mask &= present[:, :, None]
        nb[~mask] = 0
    return nb, mask


def _neighbourhoods_sorted(node: np.ndarray, topology: Topology, k: int,
                           present: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    b, p = node.shape
    r = topology.n_routers
    idx_dtype = np.int8 if p < 127 else np.int16 if p < 2**15 - 1 else np.int32
    sentinel = p
    key = (np.arange(b)[:, None] * r + node).reshape(-1)
    if present is not None:  # absent packets go to a bucket of their own, beyond the padding router
        key = np.where(present.reshape(-1), key, b * r + 1)
    if b * r + 2 < 2**16:  # radix sort for small keys
        key = key.astype(np.uint16)
    order = np.argsort(key, kind="stable")
    sk = key[order].astype(np.int64)
    counts = np.bincount(sk, minlength=b * r + 2)
    rank = np.arange(sk.size) - (np.cumsum(counts) - counts)[sk]
    # first[g, j]: the j-th packet (by index) of bucket g; column k + 1 collects the rest
    first = np.full((b * r + 2, k + 2), sentinel, idx_dtype)  # row b * r: padding router
    first.reshape(-1)[sk * (k + 2) + np.minimum(rank, k + 1)] = (order % p).astype(idx_dtype)
    first = first[: b * r + 1, : k + 1]
    rows = np.where(topology.closed_nbhd >= 0, np.arange(b)[:, None, None] * r + topology.closed_nbhd, b * r)
    near = np.take(first, rows.reshape(-1), axis=0).reshape(b * r, -1)  # (1+D)(k+1) per router
    near.sort(axis=1)
    if near.shape[1] < k + 1:  # tiny graphs: fewer candidates than k + 1
        near = np.pad(near, ((0, 0), (0, k + 1 - near.shape[1])), constant_values=sentinel)
    near = np.ascontiguousarray(near[:, : k + 1])
    cand = np.take(near, (np.arange(b)[:, None] * r + node).reshape(-1), axis=0).reshape(b, p, k + 1)
    me = np.arange(p, dtype=idx_dtype)[None, :]
    # columns unrolled over k (small): has_self, then shift past self where present
    cols = [cand[:, :, j] for j in range(k + 1)]
    has_self = cols[0] == me
    for j in range(1, k + 1):
        has_self |= cols[j] == me
    nb = np.empty((b, p, k), np.int64)
    for j in range(k):
        nb[:, :, j] = np.where(has_self & (cols[j] >= me), cols[j + 1], cols[j])
    mask = nb < sentinel
    nb[~mask] = 0
    return nb, mask


_BIT = np.left_shift(np.uint64(1), np.arange(64, dtype=np.uint64))
_HALF_WEIGHTS: dict[int, tuple[np.ndarray, np.ndarray]] = {}


def _half_weights(p: int) -> tuple[np.ndarray, np.ndarray]:
    """2**i split into the low and high 32 bits, per packet index i < p (cached)."""
    if p not in _HALF_WEIGHTS:
        i = np.arange(p)
        _HALF_WEIGHTS[p] = (np.where(i < 32, np.ldexp(1.0, i), 0.0), np.where(i >= 32, np.ldexp(1.0, i - 32), 0.0))
    return _HALF_WEIGHTS[p]


def _neighbourhoods_bitmask(node: np.ndarray, topology: Topology, k: int,
                            present: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The same answer for P <= 64 packets: each (network, router) bucket as a 64-bit set of
    packet indices (summing distinct powers of two is an OR; two float64 bincounts of 32-bit
    halves keep the sums exact), the closed neighbourhood as the OR of its buckets, then the
    k lowest set bits of each packet's set without itself."""
    b, p = node.shape
    r = topology.n_routers
    key = (np.arange(b)[:, None] * r + node).reshape(-1)
    w_lo, w_hi = np.tile(_half_weights(p)[0], b), np.tile(_half_weights(p)[1], b)
    if present is not None:  # an absent packet is in no bucket
        w_lo, w_hi = w_lo * present.reshape(-1), w_hi * present.reshape(-1)
    lo = np.bincount(key, weights=w_lo, minlength=b * r)
    hi = np.bincount(key, weights=w_hi, minlength=b * r)
    bucket = np.empty(b * r + 1, np.uint64)
    bucket[:-1] = lo.astype(np.uint64) | (hi.astype(np.uint64) << np.uint64(32))
    bucket[-1] = 0  # padding router: empty
    rows = np.where(topology.closed_nbhd >= 0, np.arange(b)[:, None, None] * r + topology.closed_nbhd, b * r)
    gathered = np.take(bucket, rows)  # (B, R, 1 + D)
    near = gathered[:, :, 0].copy()
    for j in range(1, gathered.shape[2]):
        near |= gathered[:, :, j]
    m = np.take(near, key).reshape(b, p) & ~_BIT[:p][None, :]
    found = []
    for _ in range(k):  # k lowest set bits, one per pass
        low = m & (~m + np.uint64(1))
        found.append(low)
        m ^= low
    lows = np.stack(found, axis=2)
    mask = lows != 0
    # the index i of a power of two 2**i: the set bits of 2**i - 1 (NumPy's popcount)
    nb = np.bitwise_count(lows - np.uint64(1)).astype(np.int64)
    nb[~mask] = 0
    return nb, mask


def write_dynamic_features(feats: np.ndarray, remaining: np.ndarray, size: np.ndarray, priority: np.ndarray,
                           slot_load: np.ndarray, slot_releasing: np.ndarray, spec: ObsSpec, capacity: float) -> None:
    """Write the columns that change every step into rows whose static part is set (the
    observer's batch, a router's own packets in the protocol): transit state, size and
    priority per row, and the load and releasing load of the current router's first
    ``slot_load.shape[-1]`` link slots (one value per slot, for every row alike or per row).
    The compiled kernel writes the same columns in its own loop."""
    feats[..., Own.IN_TRANSIT] = remaining > 0
    feats[..., Own.TRANSIT_LEFT] = remaining * (1.0 / spec.length_scale)
    feats[..., Own.SIZE] = size
    feats[..., Own.PRIORITY] = priority
    degree = slot_load.shape[-1]
    feats[..., slot_columns(degree, Slot.LOAD)] = slot_load * (1.0 / capacity)
    feats[..., slot_columns(degree, Slot.RELEASING)] = slot_releasing * (1.0 / capacity)


# as plain ints: NumPy converts an IntEnum member slowly, several times a step
_SAME, _ARRIVING, _LEAVING, _FAR, _BEYOND = (int(x) for x in (Relation.SAME, Relation.ARRIVING, Relation.LEAVING,
                                                             Relation.FAR, Relation.BEYOND))


def _slot_tables(topology: Topology) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(R, L + 1): the slot of each link at each router, -1 where it is not the router's
    (column L: no link); (R, R): the slot at each router of its link to each neighbour, -1
    for a router that is none; (R, D + 1): ``nbr_of`` with a column of -1; (R, R) bool: the
    closed neighbourhoods. Made once a topology."""
    cached = topology.__dict__.get("_slot_tables")
    if cached is None:
        r = topology.n_routers
        link_slot = np.full((r, topology.n_links + 1), -1, np.int64)
        rows, slots = np.nonzero(topology.link_of >= 0)
        link_slot[rows, topology.link_of[rows, slots]] = slots
        slot_to = np.full((r, r), -1, np.int64)
        slot_to[rows, topology.nbr_of[rows, slots]] = slots
        nbr_of = np.concatenate([topology.nbr_of, np.full((r, 1), -1)], axis=1)
        closed = (slot_to >= 0) | np.eye(r, dtype=bool)
        cached = topology.__dict__["_slot_tables"] = (link_slot, slot_to, nbr_of, closed)
    return cached


def relate(features: np.ndarray, node: np.ndarray, link: np.ndarray, spec: ObsSpec, topology: Topology,
           present: np.ndarray | None = None,
           by_index: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Relevance-first neighbourhoods (``neighbours`` (B, P, K), their mask), or the given
    ``by_index`` ones, and the relation codes of their members (B, P, K), from the
    observation's rows and the packets' routers and transit links (see the module
    docstring). A packet competes at two routers at most, its own and its next hop's, so
    each (network, router) ranks its candidates once: (B, R, P), then each packet takes its
    router's list without itself."""
    b, p = node.shape
    k = spec.neighbours
    link_slot, slot_to, nbr_of, closed = _slot_tables(topology)
    dt = topology.max_degree
    transit = features[..., Own.IN_TRANSIT] > 0.5
    on_path = features[..., slot_columns(spec.max_degree, Slot.ON_PATH)] > 0.5
    hop = np.where(on_path.any(-1), on_path.argmax(-1), dt)  # next slot at its router (dt: none)
    wants = ~transit & (hop < dt)  # it will claim a link this step
    if present is not None:
        wants &= present
    ahead = nbr_of[node, np.minimum(hop, dt)]  # the router at the far end of that link (-1: none)
    nets = np.arange(b)[:, None, None]
    if by_index is not None:
        nb, mask = by_index
    else:
        r = topology.n_routers
        routers = np.arange(r)[None, :, None]
        near = closed[routers, node[:, None, :]]  # (B, R, P): packet j at or next to router u
        if present is not None:
            near &= present[:, None, :]
        competes = wants[:, None, :] & ((node[:, None, :] == routers) | (ahead[:, None, :] == routers))
        j = np.arange(p)[None, None, :]
        key = np.where(competes, j, np.where(near, p + j, 2 * p + j))
        first = min(k + 1, p)
        order = np.argsort(key, axis=-1, kind="stable")[..., :first]  # each router's first k + 1
        ok = np.take_along_axis(key, order, -1) < 2 * p
        cand = order[nets, node[:, :, None], np.arange(first)]  # (B, P, k + 1): the packet's router's
        cand_ok = ok[nets, node[:, :, None], np.arange(first)]
        me = np.arange(p)[None, :, None]
        past = np.cumsum(cand == me, axis=-1) > 0  # at or after itself in its router's list
        nb = np.zeros((b, p, k), np.int64)
        mask = np.zeros((b, p, k), bool)
        shift = np.concatenate([cand[..., 1:], np.zeros((b, p, 1), cand.dtype)], -1)
        shift_ok = np.concatenate([cand_ok[..., 1:], np.zeros((b, p, 1), bool)], -1)
        take = min(k, first)
        nb[..., :take] = np.where(past, shift, cand)[..., :take]
        mask[..., :take] = np.where(past, shift_ok, cand_ok)[..., :take]
        if present is not None:
            mask &= present[:, :, None]
        nb = np.where(mask, nb, 0)
    # the members' relations to the packet: (B, P, K)
    u = node[:, :, None]
    jj = nb
    v = node[nets, jj]
    tr = transit[nets, jj]
    lk = np.where(tr, link[nets, jj], topology.n_links)
    same = v == u
    slot_transit = link_slot[u, lk]
    comp = wants[nets, jj] & (same | (ahead[nets, jj] == u))
    hop_j = hop[nets, jj]
    to_v = slot_to[u, v]
    kind = np.where(same, np.where(tr, _ARRIVING, _SAME),
                    np.where(tr, np.where(slot_transit >= 0, _LEAVING, _BEYOND), _FAR))
    slot = np.where(same, np.where(tr, slot_transit, np.where(comp, hop_j, -1)), np.where(tr, slot_transit, to_v))
    code = kind + COMPETES * comp + RELATION_KINDS * (slot + 1)
    return nb, mask, np.where(mask, code, 0)


def relate_compiled(features: np.ndarray, node: np.ndarray, link: np.ndarray, spec: ObsSpec, topology: Topology,
                    present: np.ndarray | None = None,
                    by_index: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`relate` by the compiled kernel (:func:`dgn_routing.core.kernels.relate_core`):
    one pass a network instead of (B, R, P) arrays, the same results."""
    b, p = node.shape
    k = spec.neighbours
    link_slot, slot_to, nbr_of, _ = _slot_tables(topology)
    on_path = np.arange(spec.max_degree) * SLOT_FEATURES + OWN_FEATURES + Slot.ON_PATH
    if by_index is None:
        nb, mask = np.empty((b, p, k), np.int64), np.empty((b, p, k), bool)
    else:
        nb, mask = (np.ascontiguousarray(a) for a in by_index)
    codes = np.empty((b, p, k), np.int64)
    relate_core.get()(np.ascontiguousarray(features), int(Own.IN_TRANSIT), on_path, node, link,
                      np.ones((b, p), bool) if present is None else np.ascontiguousarray(present),
                      link_slot, slot_to, nbr_of, owned(topology.closed_nbhd), owned(topology.degree),
                      topology.n_links, topology.max_degree, by_index is not None, nb, mask, codes)
    return nb, mask, codes


class Observer:
    """Builds observations for one (topology, spec, capacity). Everything that depends
    only on (current router, target) is precomputed in one table, so a step costs one
    gather plus the dynamic parts (transit state, size, link loads, neighbourhoods)."""

    def __init__(self, topology: Topology, spec: ObsSpec, capacity: float = 1.0, neighbours: int | None = None,
                 usable: np.ndarray | None = None) -> None:
        """``usable`` (R, Dt) bool: link slots that can carry packets (default: every link).
        A slot that cannot (a cut link, a dead neighbour) reads as absent, and distances
        and shortest-path flags come from the usable links only (unreachable: capped)."""
        spec.check(topology, spec.neighbours if neighbours is None else neighbours)
        self.topology, self.spec, self.capacity = topology, spec, capacity
        r, d, dt = topology.n_routers, spec.max_degree, topology.max_degree
        exists = topology.link_of >= 0  # (R, Dt)
        if usable is not None:
            exists = exists & usable
        dist, best = shortest_path_tables(topology, None if usable is None else exists)
        if usable is not None:  # unreachable targets read as one diameter beyond the farthest
            dist = np.minimum(dist, 2 * topology.diameter + 1)
        self.dist, self.next_action = dist, best
        lengths = np.where(exists, topology.lengths[np.maximum(topology.link_of, 0)], 0)
        dist_far = np.where(exists[:, :, None], dist[np.maximum(topology.nbr_of, 0)], 0)  # (R, Dt, T)
        static = np.zeros((r, r, spec.n_features), np.float32)
        shortest = spec.info == "shortest"  # "original": no distance or next-hop columns
        static[:, :, Own.TARGET_DIST] = dist / spec.dist_scale if shortest else 0.0
        static[:, :, Own.AT_TARGET] = np.eye(r)
        slots = static[:, :, OWN_FEATURES : ids_start(d)].reshape(r, r, d, SLOT_FEATURES)
        slots[:, :, :dt, Slot.EXISTS] = exists[:, None, :]
        slots[:, :, :dt, Slot.LENGTH] = (lengths / spec.length_scale)[:, None, :]
        if shortest:
            slots[:, :, :dt, Slot.FAR_DIST] = dist_far.transpose(0, 2, 1) / spec.dist_scale
            slots[:, :, :dt, Slot.ON_PATH] = exists[:, None, :] & (np.arange(dt)[None, None, :] + 1 == best[:, :, None])
        if spec.router_ids:
            base = ids_start(d)
            here, target = np.indices((r, r))
            static[here, target, base + here] = 1.0
            static[here, target, base + r + target] = 1.0
        if spec.info == "original":  # one-hot far router per usable link slot
            for k in range(dt):
                at = np.flatnonzero(exists[:, k])
                static[at, :, spec.far_ids_start + k * r + topology.nbr_of[at, k]] = 1.0
        self.static_flat = static.reshape(r * r, -1)  # row node * R + target
        # link slots padded with a column that always reads load 0
        self._link_of = np.where(exists, topology.link_of, topology.n_links)
        # allowed actions per router: stay, then one per usable link slot
        self._allowed = np.zeros((r, 1 + d), bool)
        self._allowed[:, 0] = True
        self._allowed[:, 1 : 1 + dt] = exists
        self._mask_word = row_word(1 + d)  # the compiled kernel copies action masks by words (dgn20: one)
        self._n_features = spec.n_features
        self._kernel_tables: tuple | None = None

    def __call__(self, sim: BatchedRoutingSim) -> Observation:
        obs = self._compiled(sim) if getattr(sim, "engine", "numpy") == "compiled" else self._numpy(sim)
        if self.spec.competitors:
            self._write_competitors(obs, getattr(sim, "vacant", None))
        if self.spec.neighbourhood == "relevance" or self.spec.relations:
            vacant = getattr(sim, "vacant", None)
            by_index = None if self.spec.neighbourhood == "relevance" else (obs.neighbours, obs.neighbour_mask)
            rule = relate_compiled if getattr(sim, "engine", "numpy") == "compiled" else relate
            obs.neighbours, obs.neighbour_mask, codes = rule(obs.features, sim.node, sim.link, self.spec,
                                                             self.topology, None if vacant is None else ~vacant,
                                                             by_index)
            if self.spec.relations:
                obs.features[..., self.spec.relations_start:] = codes
        return obs

    def _write_competitors(self, obs: Observation, vacant: np.ndarray | None) -> None:
        """The privileged columns (see the module docstring), from the step's observation."""
        b, p = obs.node.shape
        d, dt, n_links = self.spec.max_degree, self.topology.max_degree, self.topology.n_links
        here = ~obs.in_transit if vacant is None else ~obs.in_transit & ~vacant
        hop = obs.next_hop
        wants = np.where(here & (hop > 0), self._link_of[obs.node, np.maximum(hop - 1, 0)], n_links)
        claimed = np.zeros((b, p, n_links + 1))
        np.put_along_axis(claimed, wants[..., None], obs.size[..., None], axis=2)
        claimed[..., n_links] = 0.0  # (no claim, or a slot beyond the degree)
        before = np.cumsum(claimed, axis=1) - claimed  # by the packets of lower index
        claims = np.take_along_axis(before, self._link_of[obs.node], axis=2) / self.capacity  # (B, P, Dt)
        f = obs.features
        free = f[..., slot_columns(dt, Slot.EXISTS)] > 0.5
        load = f[..., slot_columns(dt, Slot.LOAD)] - f[..., slot_columns(dt, Slot.RELEASING)]
        fits = free & (load + claims + (obs.size / self.capacity)[..., None] <= 1.0 + 1e-9)
        start = self.spec.competitors_start
        f[..., start : start + dt] = np.where(here[..., None] & free, claims, 0.0)
        f[..., start + d : start + d + dt] = here[..., None] & fits

    def _numpy(self, sim: BatchedRoutingSim) -> Observation:
        node, target = sim.node, sim.target
        b, p = node.shape
        in_transit = sim.remaining > 0
        r = self.topology.n_routers
        feats = np.take(self.static_flat, (node * r + target).reshape(-1), axis=0).reshape(b, p, -1)
        n_links = self.topology.n_links
        load_ext = np.concatenate([sim.load, np.zeros((b, 1))], axis=1)
        # load leaving each link in the coming step: packets one step from the end, and ghosts
        ending = np.flatnonzero(sim.remaining == 1)
        releasing = np.bincount((ending // p) * (n_links + 1) + np.take(sim.link, ending),
                                weights=np.take(sim.size, ending),
                                minlength=b * (n_links + 1)).astype(np.float64, copy=False).reshape(b, n_links + 1)
        releasing[:, :n_links] += sim.ghost_release(sim.t + 1)
        flat_node = (np.arange(b)[:, None] * r + node).reshape(-1)
        # per router first (B, R, Dt), then one row per packet
        def per_packet(per_link: np.ndarray) -> np.ndarray:
            return np.take(np.take(per_link, self._link_of, axis=1).reshape(b * r, -1), flat_node,
                           axis=0).reshape(b, p, -1)

        slot_load = per_packet(load_ext)
        slot_rel = per_packet(releasing)
        write_dynamic_features(feats, sim.remaining, sim.size, np.arange(p) / p, slot_load, slot_rel, self.spec,
                               self.capacity)
        vacant = getattr(sim, "vacant", None)
        present = None if vacant is None or not vacant.any() else ~vacant
        nb, nb_mask = neighbourhoods(node, self.topology, self.spec.neighbours, present)
        degree = np.take(self.topology.degree, node)
        action_mask = np.take(self._allowed, node, axis=0)  # stay, then one action per (usable) link
        next_hop = np.take(self.next_action.reshape(-1), node * r + target)
        return Observation(feats, nb, nb_mask, action_mask, node, target, in_transit, sim.size, degree, next_hop)


    def _compiled(self, sim: BatchedRoutingSim) -> Observation:
        """The same observation by the compiled kernel (:mod:`dgn_routing.core.kernels`)."""
        b, p = sim.node.shape
        if self._kernel_tables is None:  # what the kernel reads besides the sim's state, built once
            topo = self.topology
            self._kernel_tables = (self.static_flat, self._link_of, self._allowed.view(self._mask_word),
                                   owned(self.next_action.reshape(-1)),
                                   owned(topo.degree), owned(topo.closed_nbhd), topo.n_routers, topo.max_degree,
                                   1.0 / self.spec.length_scale, 1.0 / self.capacity,
                                   # relevance-first neighbourhoods come from relate: none by index here
                                   0 if self.spec.neighbourhood == "relevance" else self.spec.neighbours)
        k, d, n_features = self.spec.neighbours, self.spec.max_degree, self._n_features
        feats = np.empty((b, p, n_features), np.float32)
        nb = np.empty((b, p, k), np.int64)
        nb_mask = np.empty((b, p, k), bool)
        action_mask = np.empty((b, p, 1 + d), bool)
        degree = np.empty((b, p), np.int64)
        next_hop = np.empty((b, p), np.int64)
        observe_core.get()(sim.ghost_release(sim.t + 1), sim.node, sim.target, sim.size, sim.remaining, sim.link,
                           sim.load, sim.vacant, *self._kernel_tables, feats, nb, nb_mask,
                           action_mask.view(self._mask_word), degree, next_hop)
        return Observation(feats, nb, nb_mask, action_mask, sim.node, sim.target, sim.remaining > 0, sim.size,
                           degree, next_hop)


def observe(sim: BatchedRoutingSim, spec: ObsSpec | None = None) -> Observation:
    """Build the observation of every packet of every network in ``sim`` (the Observer for
    the sim's topology, spec and fault state is made once and kept on the sim)."""
    cache = sim.__dict__.setdefault("_observers", {})
    key = (spec, sim.fault_key)  # (None, ...): the default spec, found without building it each step
    observer = cache.get(key)
    if observer is None:
        full = spec if spec is not None else ObsSpec.for_topology(sim.topology, neighbours=sim.scenario.neighbours)
        observer = cache.get((full, sim.fault_key))
        if observer is None:
            observer = Observer(sim.topology, full, sim.scenario.capacity, sim.scenario.neighbours, usable=sim.usable)
            cache[(full, sim.fault_key)] = observer
        cache[key] = observer
    return observer(sim)


def compatible(spec: ObsSpec, model_spec: ObsSpec) -> str | None:
    """Why observations built with ``spec`` cannot feed a model built for ``model_spec``
    (None if they can: same version, neighbourhood size, scales and ids, and a model
    degree at least the observations', or an ``any_degree`` model; the extra link slots are
    then zero, exactly what the model would see on a router of that lower degree)."""
    if spec.version != model_spec.version:
        return f"observation spec version {model_spec.version}, the routers build {spec.version}"
    for key in ("neighbours", "router_ids", "length_scale", "dist_scale", "competitors", "info", "neighbourhood",
                "relations"):
        if getattr(spec, key) != getattr(model_spec, key):
            return f"{key} {getattr(model_spec, key)}, the routers use {getattr(spec, key)}"
    if (spec.info == "original" or spec.competitors) and spec.max_degree != model_spec.max_degree:
        # their blocks' widths follow the degree
        return f"model max degree {model_spec.max_degree}, the network's {spec.max_degree} (per-slot blocks)"
    if model_spec.max_degree < spec.max_degree and not model_spec.any_degree:
        return f"model max degree {model_spec.max_degree} below the network's {spec.max_degree}"
    return None


def embed(features: np.ndarray, action_mask: np.ndarray, spec: ObsSpec,
          model_spec: ObsSpec) -> tuple[np.ndarray, np.ndarray]:
    """Features and action masks of ``spec`` laid out for ``model_spec`` (see :func:`compatible`)."""
    d, big = spec.max_degree, model_spec.max_degree
    if d >= big:  # (above it only for an any_degree model, see compatible)
        return features, action_mask
    lead = features.shape[:-1]
    out = np.zeros(lead + (model_spec.n_features,), np.float32)
    out[..., : ids_start(d)] = features[..., : ids_start(d)]
    # what follows the link slots (router ids, relation codes) does not depend on the degree
    out[..., ids_start(big) :] = features[..., ids_start(d) :]
    mask = np.zeros(lead + (model_spec.n_actions,), bool)
    mask[..., : 1 + d] = action_mask
    return out, mask
