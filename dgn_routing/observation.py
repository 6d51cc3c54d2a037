"""Per-packet observations, neighbourhoods and action masks, built for a whole batch.

Feature vector of one packet (``ObsSpec.n_features`` numbers, float32), version
``OBS_VERSION``. No raw ids: everything is either a flag, a normalised quantity, or a
one-hot block.

- own (5): in_transit flag, remaining transit steps / length_scale, size,
  shortest distance from the current router (the one heading to while in transit) to the
  target / dist_scale, at_target flag;
- per link slot k = 0..max_degree-1 of the current router (5 each): slot exists, the link's
  load / capacity, its length / length_scale, shortest distance from its far end to the
  target / dist_scale, on_shortest_path flag (the slot is the shortest-path next hop).
  Slots beyond the router's degree are all zero;
- optional (``router_ids = R``): one-hot current router (R) then one-hot target (R). Only
  for models tied to one topology; off for models meant to generalise.

Neighbourhood: the first K other packets, by index, whose current router is the packet's
router or adjacent to it (``neighbours`` (B, P, K) int, ``neighbour_mask`` (B, P, K) bool,
padding index 0 where masked). Action mask (B, P, 1 + max_degree): stay is always allowed,
send on slot k where the router has a k-th link.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from .sim import BatchedRoutingSim
from .topology import Topology

__all__ = ["OBS_VERSION", "ObsSpec", "Observation", "observe", "neighbourhoods"]

OBS_VERSION = 1
OWN_FEATURES = 5
SLOT_FEATURES = 5


@dataclass(frozen=True)
class ObsSpec:
    """What a model was built for; saved with checkpoints and checked on load."""

    max_degree: int = 3
    neighbours: int = 3
    router_ids: int = 0  # width of each one-hot router block, 0 = no ids
    length_scale: float = 5.0
    dist_scale: float = 20.0
    version: int = OBS_VERSION

    @property
    def n_features(self) -> int:
        return OWN_FEATURES + SLOT_FEATURES * self.max_degree + 2 * self.router_ids

    @property
    def n_actions(self) -> int:
        return 1 + self.max_degree

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def for_topology(cls, topology: Topology, neighbours: int = 3, router_ids: bool = False, **kw) -> "ObsSpec":
        return cls(
            max_degree=topology.max_degree,
            neighbours=neighbours,
            router_ids=topology.n_routers if router_ids else 0,
            **kw,
        )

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
    slot_load: np.ndarray  # (B, P, D) load of the current router's links, 0 beyond degree


def neighbourhoods(node: np.ndarray, topology: Topology, k: int) -> tuple[np.ndarray, np.ndarray]:
    """First ``k`` other packets by index at the same or an adjacent router, for every
    packet of every network, without a loop over packets.

    Only the first k + 1 packets of each router's bucket can be among the first k of any
    neighbourhood (k others, plus possibly the packet itself), so each packet merges
    (1 + degree) short sorted buckets instead of scanning all P packets.
    """
    b, p = node.shape
    r = topology.n_routers
    if k == 0:
        return np.zeros((b, p, 0), np.int64), np.zeros((b, p, 0), bool)
    idx_dtype = np.int16 if p < 2**15 - 1 else np.int32
    sentinel = p
    key = (np.arange(b)[:, None] * r + node).reshape(-1)
    order = np.argsort(key, kind="stable")
    sk = key[order]
    counts = np.bincount(sk, minlength=b * r)
    rank = np.arange(sk.size) - (np.cumsum(counts) - counts)[sk]
    first = np.full((b * r + 1, k + 1), sentinel, idx_dtype)  # last row: padding router
    keep = rank <= k
    first[sk[keep], rank[keep]] = (order[keep] % p).astype(idx_dtype)
    around = np.concatenate([node[:, :, None], topology.nbr_of[node]], axis=2)  # (B, P, 1+D)
    rows = np.where(around >= 0, np.arange(b)[:, None, None] * r + around, b * r)
    cand = first[rows].reshape(b, p, -1)
    cand[cand == np.arange(p, dtype=idx_dtype)[None, :, None]] = sentinel  # not itself
    cand.sort(axis=2)
    nb = cand[:, :, :k].astype(np.int64)
    mask = nb < sentinel
    if nb.shape[2] < k:  # fewer candidates than k (tiny graphs)
        pad = k - nb.shape[2]
        nb = np.pad(nb, ((0, 0), (0, 0), (0, pad)), constant_values=sentinel)
        mask = np.pad(mask, ((0, 0), (0, 0), (0, pad)))
    nb[~mask] = 0
    return nb, mask


def observe(sim: BatchedRoutingSim, spec: ObsSpec | None = None) -> Observation:
    """Build the observation of every packet of every network in ``sim``."""
    topo = sim.topology
    sc = sim.scenario
    if spec is None:
        spec = ObsSpec.for_topology(topo, neighbours=sc.neighbours)
    d = spec.max_degree
    node, target = sim.node, sim.target
    b, p = node.shape
    in_transit = sim.remaining > 0

    link_of = topo.link_of[node]  # (B, P, Dt)
    nbr_of = topo.nbr_of[node]
    exists = link_of >= 0
    safe_link = np.maximum(link_of, 0)
    slot_load = np.where(exists, np.take_along_axis(sim.load, safe_link.reshape(b, -1), axis=1).reshape(link_of.shape), 0.0)
    dist_far = np.where(exists, topo.dist[np.maximum(nbr_of, 0), target[:, :, None]], 0)
    best = topo.next_action[node, target]  # 0 at target
    on_path = exists & (np.arange(link_of.shape[2])[None, None, :] + 1 == best[:, :, None])

    feats = np.zeros((b, p, spec.n_features), np.float32)
    feats[:, :, 0] = in_transit
    feats[:, :, 1] = sim.remaining / spec.length_scale
    feats[:, :, 2] = sim.size
    feats[:, :, 3] = topo.dist[node, target] / spec.dist_scale
    feats[:, :, 4] = node == target
    dt = link_of.shape[2]
    slots = feats[:, :, OWN_FEATURES : OWN_FEATURES + SLOT_FEATURES * d].reshape(b, p, d, SLOT_FEATURES)
    slots[:, :, :dt, 0] = exists
    slots[:, :, :dt, 1] = slot_load / sc.capacity
    slots[:, :, :dt, 2] = np.where(exists, topo.lengths[safe_link], 0) / spec.length_scale
    slots[:, :, :dt, 3] = dist_far / spec.dist_scale
    slots[:, :, :dt, 4] = on_path
    if spec.router_ids:
        base = OWN_FEATURES + SLOT_FEATURES * d
        bi, pi = np.indices((b, p))
        feats[bi, pi, base + node] = 1.0
        feats[bi, pi, base + spec.router_ids + target] = 1.0

    nb, nb_mask = neighbourhoods(node, topo, spec.neighbours)
    action_mask = np.zeros((b, p, 1 + d), bool)
    action_mask[:, :, 0] = True
    action_mask[:, :, 1 : 1 + dt] = exists
    loads = np.zeros((b, p, d))
    loads[:, :, :dt] = slot_load
    return Observation(feats, nb, nb_mask, action_mask, node, target, in_transit, sim.size, loads)
