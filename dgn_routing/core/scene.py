"""What a picture of the network shows at one tick, as numbers: routers, links with their
load, packets where they are. No ROS, no matplotlib.

One geometry serves every view: the PNG figures (:mod:`dgn_routing.tools.figures`, from the
simulator), the live markers for RViz and Foxglove (:mod:`dgn_routing.ros.viz_node`, from
the routers' tick reports) and the animation ``analyze --out`` writes (from a recording).
So the same tick looks the same in all three, which a test checks.

- A router is drawn at its topology position; a packet at its router (the one it is at,
  or heading to), fanned out on a small circle so packets do not overlap, or along its
  link by the fraction of the transit done.
- Colours: a link by its load against capacity (green to red), a down link or router
  grey; a packet by its delay so far (ticks since it was injected).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Scene", "packet_xy", "make_scene", "load_rgb", "age_rgb", "DOWN_RGB"]

DOWN_RGB = (0.45, 0.45, 0.45)


def packet_xy(positions: np.ndarray, edges: np.ndarray, lengths: np.ndarray, node: np.ndarray, link: np.ndarray,
              remaining: np.ndarray) -> np.ndarray:
    """(P, 2) drawing positions of packets at ``node`` (at it: ``link`` -1; else heading to
    it on ``link`` with ``remaining`` transit ticks left)."""
    node, link, remaining = (np.asarray(a, np.int64).reshape(-1) for a in (node, link, remaining))
    out = positions[node].astype(float).copy()
    span = float(np.ptp(positions, axis=0).max()) or 1.0
    at = link < 0
    for r in np.unique(node[at]):
        here = np.flatnonzero(at & (node == r))
        angle = 2 * np.pi * np.arange(len(here)) / max(len(here), 1)
        out[here] += 0.025 * span * np.stack([np.cos(angle), np.sin(angle)], axis=1)
    moving = np.flatnonzero(~at)
    if moving.size:
        ends = edges[link[moving]]
        origin = np.where(ends[:, 0] == node[moving], ends[:, 1], ends[:, 0])
        done = 1.0 - remaining[moving] / lengths[link[moving]]
        out[moving] = positions[origin] + (positions[node[moving]] - positions[origin]) * done[:, None]
    return out


def load_rgb(fraction: np.ndarray) -> np.ndarray:
    """Green (idle) through yellow to red (full), per link."""
    f = np.clip(np.asarray(fraction, float), 0.0, 1.0)[:, None]
    return np.concatenate([np.minimum(1.0, 2 * f), np.minimum(1.0, 2 * (1 - f)), np.zeros_like(f)], axis=1)


def age_rgb(age: np.ndarray, scale: float = 30.0) -> np.ndarray:
    """Blue (just injected) to magenta (``scale`` ticks old or more), per packet."""
    f = np.clip(np.asarray(age, float) / scale, 0.0, 1.0)[:, None]
    return np.concatenate([0.2 + 0.8 * f, 0.3 * (1 - f), np.ones_like(f)], axis=1)


@dataclass
class Scene:
    tick: int
    router_xy: np.ndarray  # (R, 2)
    router_down: np.ndarray  # (R,) bool
    link_segments: np.ndarray  # (L, 2, 2)
    link_load: np.ndarray  # (L,) load / capacity
    link_down: np.ndarray  # (L,) bool: cut, or an end router down
    packet_slot: np.ndarray  # (P,) in slot order
    packet_xy: np.ndarray  # (P, 2)
    packet_age: np.ndarray  # (P,) ticks since injected
    text: str = ""

    def same_picture(self, other: Scene, tol: float = 1e-9) -> bool:
        """The same routers, links (load, state) and packets (where, how old)."""
        return (np.array_equal(self.packet_slot, other.packet_slot)
                and np.array_equal(self.router_down, other.router_down)
                and np.array_equal(self.link_down, other.link_down)
                and np.allclose(self.link_load, other.link_load, atol=1e-6)
                and np.allclose(self.packet_xy, other.packet_xy, atol=tol)
                and np.array_equal(self.packet_age, other.packet_age))


def make_scene(topology, tick: int, slot, node, link, remaining, born, link_load, down_links=(), down_routers=(),
               capacity: float = 1.0, text: str = "") -> Scene:
    """The picture at ``tick``: packets given as parallel arrays (any order; sorted by slot
    here), ``link_load`` a (L,) array of the sizes on each link."""
    slot = np.asarray(slot, np.int64).reshape(-1)
    order = np.argsort(slot, kind="stable")
    node, link, remaining, born = (np.asarray(a, np.int64).reshape(-1)[order] for a in (node, link, remaining, born))
    router_down = np.zeros(topology.n_routers, bool)
    router_down[list(down_routers)] = True
    link_down = np.zeros(topology.n_links, bool)
    link_down[list(down_links)] = True
    link_down |= router_down[topology.edges].any(axis=1)
    return Scene(
        tick=int(tick), router_xy=topology.positions.astype(float), router_down=router_down,
        link_segments=topology.positions[topology.edges].astype(float),
        link_load=np.asarray(link_load, float) / capacity, link_down=link_down, packet_slot=slot[order],
        packet_xy=packet_xy(topology.positions, topology.edges, topology.lengths, node, link, remaining),
        packet_age=int(tick) - born, text=text)
