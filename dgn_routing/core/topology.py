"""Network graphs of routers: the original dgn20, seeded generators and GraphML import.

A :class:`Topology` is immutable and holds everything the simulator needs as arrays:
links in creation order (action k at a router sends on its k-th link), link lengths in
time steps, per-router link tables padded to the maximum degree, and all-pairs
shortest-path tables. Nothing here assumes a fixed degree.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import networkx as nx
import numpy as np

ROUTER_ASSIGNMENTS = ("partition", "consecutive")  # how Topology.router_groups groups routers into processes

__all__ = [
    "DEFAULT_LENGTH",
    "GENERATORS",
    "Topology",
    "TopologyError",
    "dgn20",
    "load_graphml",
    "load_topology",
    "nearest_neighbour",
    "random_regular",
    "waxman",
]

#: Length (time steps) given to a link with an end that has no coordinates: the middle
#: of dgn20's 1..5 range.
DEFAULT_LENGTH = 3


class TopologyError(ValueError):
    """A topology that cannot be used, with a message that names the problem."""


def unit_square_length(distance: np.ndarray | float) -> np.ndarray:
    """The original's link length rule: ``int(int(10 * d) / 2 + 1)`` steps for distance d
    in the unit square (1 to 8 steps)."""
    d = np.asarray(distance, dtype=np.float64)
    return (np.floor(np.floor(10.0 * d) / 2.0 + 1.0)).astype(np.int64)


class Topology:
    """An undirected, connected graph of routers with integer link lengths.

    Args:
        edges: (L, 2) router pairs in creation order; a router's links keep this order.
        lengths: (L,) transit time of each link in steps (>= 1).
        positions: (R, 2) drawing coordinates (also the source of lengths where generated).
        name: a label for reports.
        labels: optional router names (GraphML labels).
        notes: the import rules that were applied (parallel links merged, ...).
    """

    def __init__(
        self,
        edges: np.ndarray,
        lengths: np.ndarray,
        positions: np.ndarray,
        name: str = "topology",
        labels: tuple[str, ...] | None = None,
        notes: tuple[str, ...] = (),
    ) -> None:
        edges = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
        lengths = np.asarray(lengths, dtype=np.int64).reshape(-1)
        positions = np.asarray(positions, dtype=np.float64).reshape(-1, 2)
        n = positions.shape[0]
        if n < 2:
            raise TopologyError(f"{name}: a topology needs at least 2 routers, got {n}")
        if edges.shape[0] == 0:
            raise TopologyError(f"{name}: the topology has no links")
        if lengths.shape[0] != edges.shape[0]:
            raise TopologyError(f"{name}: {edges.shape[0]} links but {lengths.shape[0]} lengths")
        if edges.min() < 0 or edges.max() >= n:
            raise TopologyError(f"{name}: a link names a router outside 0..{n - 1}")
        if np.any(edges[:, 0] == edges[:, 1]):
            raise TopologyError(f"{name}: self-loop at router {int(edges[edges[:, 0] == edges[:, 1]][0, 0])}")
        if np.any(lengths < 1):
            raise TopologyError(f"{name}: link lengths must be >= 1 step")
        pairs = np.sort(edges, axis=1)
        if np.unique(pairs, axis=0).shape[0] != pairs.shape[0]:
            raise TopologyError(f"{name}: parallel links (merge them before building a Topology)")

        self.name = name
        self.edges = edges
        self.lengths = lengths
        self.positions = positions
        self.labels = labels if labels is not None else tuple(str(i) for i in range(n))
        self.notes = tuple(notes)
        self.n_routers = n
        self.n_links = edges.shape[0]

        degree = np.bincount(edges.ravel(), minlength=n)
        self.degree = degree
        self.max_degree = int(degree.max())
        # link_of[r, k]: id of router r's k-th link; nbr_of[r, k]: the router at its far end.
        self.link_of = np.full((n, self.max_degree), -1, dtype=np.int64)
        self.nbr_of = np.full((n, self.max_degree), -1, dtype=np.int64)
        fill = np.zeros(n, dtype=np.int64)
        for link, (a, b) in enumerate(edges):
            self.link_of[a, fill[a]], self.nbr_of[a, fill[a]] = link, b
            self.link_of[b, fill[b]], self.nbr_of[b, fill[b]] = link, a
            fill[a] += 1
            fill[b] += 1

        # the router itself then its neighbours, padded with -1 (neighbourhood lookups)
        self.closed_nbhd = np.concatenate([np.arange(n)[:, None], self.nbr_of], axis=1)

        graph = self.to_networkx()
        if not nx.is_connected(graph):
            k = nx.number_connected_components(graph)
            raise TopologyError(
                f"{name}: the graph is disconnected ({k} components); "
                "keep the largest with --largest-component"
            )
        self.dist, self.next_action = _shortest_path_tables(self)
        self.diameter = int(self.dist.max())

    @property
    def max_length(self) -> int:
        return int(self.lengths.max())

    def neighbours_of(self, router: int) -> list[int]:
        """``router``'s neighbour routers, in link-slot order."""
        return [int(x) for x in self.nbr_of[router, : self.degree[router]]]

    def link_between(self, a: int, b: int) -> int:
        """The id of the link between routers ``a`` and ``b``; ValueError naming the problem."""
        for r in (a, b):
            if not 0 <= r < self.n_routers:
                raise ValueError(f"router {r} is not in {self.name} (routers 0-{self.n_routers - 1})")
        links = [k for k, (x, y) in enumerate(self.edges) if {int(x), int(y)} == {a, b}]
        if not links:
            raise ValueError(f"routers {a} and {b} share no link in {self.name}")
        return links[0]

    def usable(self, down_links=(), down_routers=()) -> np.ndarray:
        """(R, Dt) bool: the link slots that carry packets when these links are cut and these
        routers are down (a link is down when cut or when either end is down)."""
        down_links, down_routers = list(map(int, down_links)), list(map(int, down_routers))
        return (self.link_of >= 0) & ~np.isin(self.link_of, down_links) & ~np.isin(self.nbr_of, down_routers)

    def components(self, down_links=(), down_routers=()) -> np.ndarray:
        """(R,) label of each router's part of the network over live routers and links
        (the smallest router id in it), -1 for a router that is down: a packet can reach its
        target only within its part."""
        down_links, down_routers = set(map(int, down_links)), set(map(int, down_routers))
        label = np.full(self.n_routers, -1, np.int64)
        for start in range(self.n_routers):
            if label[start] >= 0 or start in down_routers:
                continue
            label[start], stack = start, [start]
            while stack:
                r = stack.pop()
                for link, nbr in zip(self.link_of[r], self.nbr_of[r]):
                    if link >= 0 and label[nbr] < 0 and int(link) not in down_links and int(nbr) not in down_routers:
                        label[nbr] = start
                        stack.append(int(nbr))
        return label

    def to_networkx(self) -> nx.Graph:
        graph = nx.Graph()
        graph.add_nodes_from(range(self.n_routers))
        for link, ((a, b), length) in enumerate(zip(self.edges, self.lengths)):
            graph.add_edge(int(a), int(b), length=int(length), link=link)
        return graph

    def router_groups(self, routers, size: int, assignment: str = "partition") -> list[list[int]]:
        """``routers`` (ids) in groups of ``size`` (the last may be smaller), each sorted.
        ``consecutive``: in id order. ``partition``: groups that cut as few links between
        them as recursive Kernighan-Lin bisection finds (each message over a cut link crosses
        processes; inside a group it is a handover), the same groups for the same input."""
        if assignment not in ROUTER_ASSIGNMENTS:
            raise ValueError(f"router assignment {assignment!r}: choose {' or '.join(ROUTER_ASSIGNMENTS)}")
        ids = sorted(int(r) for r in routers)
        if assignment == "consecutive" or len(ids) <= size:
            return [ids[i:i + size] for i in range(0, len(ids), size)]
        graph = self.to_networkx()
        groups: list[list[int]] = []

        def split(part: list[int]) -> None:
            n_groups = -(-len(part) // size)
            if n_groups <= 1:
                groups.append(sorted(part))
                return
            sub = graph.subgraph(part)
            # a start of the wanted sizes (full groups on the left) in breadth-first order, so
            # each side starts near one piece; the swaps keep the sizes
            order = [r for comp in sorted(nx.connected_components(sub), key=min)
                     for r in nx.bfs_tree(sub, min(comp)) if r in comp]
            left = (n_groups // 2) * size
            a, b = nx.algorithms.community.kernighan_lin_bisection(
                sub, partition=(set(order[:left]), set(order[left:])), weight=None, seed=0)
            split(sorted(a) if len(a) == left else sorted(b))
            split(sorted(b) if len(a) == left else sorted(a))

        split(ids)
        return sorted(groups, key=min)

    def links_between(self, groups) -> int:
        """How many links join two groups, or a group to a router in none (on another host)."""
        where = {int(r): i for i, g in enumerate(groups) for r in g}
        return sum(int(a) in where or int(b) in where for a, b in self.edges
                   if where.get(int(a), -1) != where.get(int(b), -2))

    def describe(self) -> str:
        return (
            f"{self.name}: {self.n_routers} routers, {self.n_links} links, degree "
            f"{int(self.degree.min())}..{self.max_degree}, lengths {int(self.lengths.min())}.."
            f"{self.max_length}, diameter {self.diameter} steps"
        )

    def __repr__(self) -> str:
        return f"Topology({self.describe()})"


def all_pairs_shortest(n: int, edges: np.ndarray, weights: np.ndarray, inf) -> np.ndarray:
    """Floyd-Warshall over undirected weighted links; ``inf`` where unreachable (pick it so
    that inf + inf does not overflow the weights' dtype)."""
    dist = np.full((n, n), inf, dtype=np.asarray(weights).dtype)
    np.fill_diagonal(dist, 0)
    a, b = edges[:, 0], edges[:, 1]
    dist[a, b] = weights
    dist[b, a] = weights
    for k in range(n):
        np.minimum(dist, dist[:, k : k + 1] + dist[k : k + 1, :], out=dist)
    return dist


def _shortest_path_tables(topo: Topology, usable: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """All-pairs shortest path by length (Floyd-Warshall) and the next action on it.

    ``next_action[r, t]`` is 0 at the target and otherwise 1 + the link slot of the first
    hop; ties go to the lowest slot, i.e. the link created first. ``usable`` (R, D) leaves
    out link slots that cannot carry packets (a cut link, a dead neighbour): the slot
    layout stays, unreachable targets get distance ``inf`` and next action 0 (wait).
    """
    inf = np.iinfo(np.int64).max // 4
    valid = topo.link_of >= 0
    edges, lengths = topo.edges, topo.lengths
    if usable is not None:
        valid = valid & usable
        # a link carries packets only if both its ends can use it: a dead router's own row
        # may still list its links, and routing through it made packets loop for ever
        ok_links = np.zeros(topo.n_links, bool)
        ok_links[topo.link_of[valid]] = True
        ok_links[topo.link_of[(topo.link_of >= 0) & ~valid]] = False
        valid = valid & ok_links[np.maximum(topo.link_of, 0)]
        edges, lengths = edges[ok_links], lengths[ok_links]
    dist = all_pairs_shortest(topo.n_routers, edges, lengths, inf)
    slot_len = np.where(valid, topo.lengths[np.maximum(topo.link_of, 0)], inf)  # (R, D)
    via = slot_len[:, :, None] + dist[np.maximum(topo.nbr_of, 0)]  # (R, D, T)
    via = np.where(valid[:, :, None], via, inf)
    next_action = 1 + np.argmin(via, axis=1)  # argmin keeps the first (lowest slot) tie
    next_action[via.min(axis=1) >= inf] = 0  # unreachable: wait
    np.fill_diagonal(next_action, 0)
    return dist, next_action.astype(np.int64)


def shortest_path_tables(topo: Topology, usable: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``(dist, next_action)`` of the topology, or of its usable links only (see above)."""
    if usable is None:
        return topo.dist, topo.next_action
    return _shortest_path_tables(topo, usable)


# --------------------------------------------------------------------------- dgn20


def _nearest_neighbour_links(positions: np.ndarray, degree: int) -> list[tuple[int, int]]:
    """The original procedure: router i, in index order, walks the others by increasing
    squared distance and links to each that still has fewer than ``degree`` links."""
    n = positions.shape[0]
    links: list[tuple[int, int]] = []
    adjacent: list[set[int]] = [set() for _ in range(n)]
    for i in range(n):
        d2 = ((positions - positions[i]) ** 2).sum(axis=1)
        for j in np.argsort(d2, kind="stable"):
            j = int(j)
            if len(adjacent[i]) >= degree:
                break
            if j == i or j in adjacent[i] or len(adjacent[j]) >= degree:
                continue
            adjacent[i].add(j)
            adjacent[j].add(i)
            links.append((i, j))
    return links


def _from_positions(
    positions: np.ndarray,
    links: list[tuple[int, int]],
    name: str,
    largest_component: bool,
) -> Topology:
    edges = np.array(links, dtype=np.int64).reshape(-1, 2)
    d = np.linalg.norm(positions[edges[:, 0]] - positions[edges[:, 1]], axis=1)
    return _build(edges, unit_square_length(d), positions, name, None, [], largest_component)


def dgn20() -> Topology:
    """The original 20-router graph exactly: positions from NumPy's legacy global
    generator seeded with 476 (x then y per router), nearest-neighbour links capped at 3,
    lengths by :func:`unit_square_length`.

    The legacy ``RandomState(476)`` is used, not the global generator, so the caller's
    global NumPy state is left alone; the stream is the same.
    """
    rng = np.random.RandomState(476)
    positions = np.array([[rng.random_sample(), rng.random_sample()] for _ in range(20)])
    return _from_positions(positions, _nearest_neighbour_links(positions, 3), "dgn20", False)


def nearest_neighbour(n: int = 20, degree: int = 3, seed: int = 0, largest_component: bool = False) -> Topology:
    """The original procedure for any size and degree cap, seeded (NumPy ``default_rng``).
    Some routers may end with fewer than ``degree`` links, and the graph may be disconnected."""
    _check_size(n, degree)
    positions = np.random.default_rng(seed).random((n, 2))
    links = _nearest_neighbour_links(positions, degree)
    return _from_positions(positions, links, f"nearest:n={n},degree={degree},seed={seed}", largest_component)


def random_regular(n: int = 20, degree: int = 3, seed: int = 0, largest_component: bool = False) -> Topology:
    """A random ``degree``-regular graph (networkx) over routers placed uniformly in the
    unit square; lengths from the positions as in dgn20."""
    _check_size(n, degree)
    if (n * degree) % 2:
        raise TopologyError(f"regular: n * degree must be even (n={n}, degree={degree})")
    rng = np.random.default_rng(seed)
    positions = rng.random((n, 2))
    graph = nx.random_regular_graph(degree, n, seed=int(rng.integers(2**31)))
    links = sorted((min(a, b), max(a, b)) for a, b in graph.edges())
    return _from_positions(positions, links, f"regular:n={n},degree={degree},seed={seed}", largest_component)


def waxman(
    n: int = 20, alpha: float = 0.4, beta: float = 0.1, seed: int = 0, largest_component: bool = False
) -> Topology:
    """Waxman random graph (networkx) in the unit square: P(link u-v) =
    beta * exp(-d / (alpha * L)), L the largest distance; lengths as in dgn20."""
    _check_size(n, 1)
    if not (0 < alpha <= 1 and 0 < beta <= 1):
        raise TopologyError(f"waxman: alpha and beta must be in (0, 1], got alpha={alpha}, beta={beta}")
    graph = nx.waxman_graph(n, beta=beta, alpha=alpha, seed=seed)  # places routers itself
    positions = np.array([graph.nodes[i]["pos"] for i in range(n)], dtype=np.float64)
    links = sorted((min(a, b), max(a, b)) for a, b in graph.edges())
    if not links:
        raise TopologyError(f"waxman:n={n},seed={seed} produced no links; raise alpha or beta")
    name = f"waxman:n={n},alpha={alpha},beta={beta},seed={seed}"
    return _from_positions(positions, links, name, largest_component)


def torus(rows: int = 6, cols: int = 6, length: int = 2, largest_component: bool = False) -> Topology:
    """A ``rows`` x ``cols`` grid whose rows and columns wrap around, every link ``length``
    steps: every router has degree 4 and most pairs many shortest paths of equal length
    (a scenario where packets must spread over equal choices, not follow one best path)."""
    if rows < 3 or cols < 3:
        raise TopologyError(f"torus: rows and cols must be at least 3 (got {rows} x {cols})")
    if length < 1:
        raise TopologyError(f"torus: length must be >= 1 step, got {length}")
    at = lambda r, c: (r % rows) * cols + c % cols  # noqa: E731
    links = sorted({tuple(sorted((at(r, c), other))) for r in range(rows) for c in range(cols)
                    for other in (at(r, c + 1), at(r + 1, c))})
    positions = np.array([[c / cols, r / rows] for r in range(rows) for c in range(cols)], dtype=np.float64)
    edges = np.array(links, dtype=np.int64)
    return _build(edges, np.full(len(edges), length, np.int64), positions, f"torus:rows={rows},cols={cols},"
                  f"length={length}", None, [], largest_component)


def _check_size(n: int, degree: int) -> None:
    if n < 2:
        raise TopologyError(f"a generated topology needs n >= 2 routers, got {n}")
    if degree < 1 or degree >= n:
        raise TopologyError(f"degree must be in 1..n-1, got degree={degree} for n={n}")


GENERATORS = {"nearest": nearest_neighbour, "regular": random_regular, "waxman": waxman, "torus": torus}


# --------------------------------------------------------------------------- GraphML


def _haversine_km(lat1: float, lon1: float, lat2: float, lon2: float) -> float:
    p1, p2 = math.radians(lat1), math.radians(lat2)
    dp, dl = p2 - p1, math.radians(lon2 - lon1)
    h = math.sin(dp / 2) ** 2 + math.cos(p1) * math.cos(p2) * math.sin(dl / 2) ** 2
    return 2 * 6371.0 * math.asin(min(1.0, math.sqrt(h)))


def _edges_in_file_order(path: Path) -> list[tuple[str, str]]:
    """(source, target) of every <edge> in document order: networkx iterates edges by
    adjacency, and a router's link order is its action order, so it must be the file's."""
    edges = []
    for _, elem in ET.iterparse(path):
        if elem.tag.rsplit("}", 1)[-1] == "edge":
            edges.append((elem.get("source"), elem.get("target")))
    return edges


def load_graphml(
    path: str | Path,
    largest_component: bool = False,
    km_per_step: float | None = None,
    default_length: int = DEFAULT_LENGTH,
) -> Topology:
    """Import a GraphML network (e.g. the Internet Topology Zoo) with explicit rules:

    - parallel links between the same two routers are merged into one link (the scenario
      has one capacity per router pair); the count is noted;
    - self-loops are dropped (staying at a router is already an action); noted;
    - a disconnected graph is an error unless ``largest_component`` keeps the largest
      component (ties: the one holding the lowest-index node); the dropped routers are noted;
    - link length from geographic distance when both ends have ``Latitude``/``Longitude``:
      by default the network's coordinates are projected (equirectangular) and scaled so
      its larger extent is 1, then dgn20's rule applies (1..8 steps); with ``km_per_step``,
      ``max(1, round(great_circle_km / km_per_step))``. Links with an end lacking coordinates
      get ``default_length`` steps; noted. Drawing positions of such routers come from a
      seeded spring layout.
    """
    path = Path(path)
    if not path.is_file():
        raise TopologyError(f"topology file not found: {path}")
    try:
        raw = nx.read_graphml(path)
    except Exception as exc:  # networkx raises several types for malformed XML
        raise TopologyError(f"{path.name}: not a readable GraphML file ({type(exc).__name__}: {exc})") from None
    if raw.is_directed():
        raw = raw.to_undirected()
    notes: list[str] = []
    order = list(raw.nodes())
    index = {node: i for i, node in enumerate(order)}

    pairs: dict[tuple[int, int], None] = {}
    self_loops = parallel = 0
    for u, v in _edges_in_file_order(path):
        a, b = index[u], index[v]
        if a == b:
            self_loops += 1
            continue
        key = (min(a, b), max(a, b))
        if key in pairs:
            parallel += 1
            continue
        pairs[key] = None
    if self_loops:
        notes.append(f"dropped {self_loops} self-loop(s)")
    if parallel:
        notes.append(f"merged {parallel} parallel link(s) into the first link of each pair")
    if not pairs:
        raise TopologyError(f"{path.name}: the graph has no links between distinct routers")

    coords = []
    for node in order:
        data = raw.nodes[node]
        lat, lon = data.get("Latitude"), data.get("Longitude")
        try:
            coords.append((float(lat), float(lon)) if lat is not None and lon is not None else None)
        except (TypeError, ValueError):
            coords.append(None)
    missing = sum(c is None for c in coords)

    have = [c for c in coords if c is not None]
    positions = np.zeros((len(order), 2))
    if have:
        lat0 = math.radians(float(np.mean([c[0] for c in have])))
        proj = np.array([[c[1] * math.cos(lat0), c[0]] if c else [np.nan, np.nan] for c in coords])
        lo = np.nanmin(proj, axis=0)
        extent = float(np.nanmax(np.nanmax(proj, axis=0) - lo)) or 1.0
        positions = (proj - lo) / extent
    if missing:
        positions = _place_unlocated(positions, [c is not None for c in coords], list(pairs))
        notes.append(f"{missing} router(s) without coordinates: their links get the default length {default_length}")

    edges = np.array(list(pairs), dtype=np.int64)
    lengths = np.empty(len(edges), dtype=np.int64)
    for k, (a, b) in enumerate(edges):
        ca, cb = coords[a], coords[b]
        if ca is None or cb is None:
            lengths[k] = default_length
        elif km_per_step is not None:
            lengths[k] = max(1, round(_haversine_km(*ca, *cb) / km_per_step))
        else:
            lengths[k] = int(unit_square_length(np.linalg.norm(positions[a] - positions[b])))
    labels = tuple(str(raw.nodes[n].get("label", n)) for n in order)
    return _build(edges, lengths, positions, path.stem, labels, notes, largest_component)


def _place_unlocated(positions: np.ndarray, located: list[bool], pairs: list[tuple[int, int]]) -> np.ndarray:
    """Drawing positions for routers without coordinates: the mean of their placed
    neighbours (repeated so chains fill in), else a circle. Only for figures; lengths of
    their links use the default length."""
    n = len(located)
    pos = positions.copy()
    placed = np.array(located)
    if not placed.any():
        angle = 2 * np.pi * np.arange(n) / n
        return 0.5 + 0.45 * np.stack([np.cos(angle), np.sin(angle)], axis=1)
    nbrs: list[list[int]] = [[] for _ in range(n)]
    for a, b in pairs:
        nbrs[a].append(b)
        nbrs[b].append(a)
    for _ in range(n):
        todo = [i for i in range(n) if not placed[i] and any(placed[j] for j in nbrs[i])]
        if not todo:
            break
        for i in todo:
            pos[i] = pos[[j for j in nbrs[i] if placed[j]]].mean(axis=0) + 0.02 * np.array([np.cos(i), np.sin(i)])
        placed[todo] = True
    rest = np.flatnonzero(~placed)  # routers not linked to any placed router
    pos[rest] = np.stack([np.linspace(0, 1, len(rest)), np.full(len(rest), -0.1)], axis=1) if len(rest) else pos[rest]
    return pos


def _build(
    edges: np.ndarray,
    lengths: np.ndarray,
    positions: np.ndarray,
    name: str,
    labels: tuple[str, ...] | None,
    notes: list[str],
    largest_component: bool,
) -> Topology:
    """Make a Topology, keeping only the largest component when asked (renumbered in
    original order, link order kept)."""
    n = positions.shape[0]
    graph = nx.Graph()
    graph.add_nodes_from(range(n))
    graph.add_edges_from(map(tuple, edges))
    components = sorted(nx.connected_components(graph), key=lambda c: (-len(c), min(c)))
    if len(components) > 1:
        if not largest_component:
            sizes = ", ".join(str(len(c)) for c in components[:5])
            raise TopologyError(
                f"{name}: the graph is disconnected ({len(components)} components of sizes {sizes}"
                f"{', ...' if len(components) > 5 else ''}); keep the largest with --largest-component"
            )
        keep = sorted(components[0])
        renumber = -np.ones(n, dtype=np.int64)
        renumber[keep] = np.arange(len(keep))
        inside = (renumber[edges[:, 0]] >= 0) & (renumber[edges[:, 1]] >= 0)
        notes = notes + [f"kept the largest component: {len(keep)} of {n} routers ({n - len(keep)} dropped)"]
        edges, lengths = renumber[edges[inside]], lengths[inside]
        positions = positions[keep]
        labels = tuple(labels[i] for i in keep) if labels else None
    return Topology(edges, lengths, positions, name=name, labels=labels, notes=tuple(notes))


# --------------------------------------------------------------------------- specs



@dataclass(frozen=True)
class _GeneratorSpec:
    name: str
    params: dict[str, float | int]


def _parse_generator(spec: str) -> _GeneratorSpec:
    name, _, rest = spec.partition(":")
    if name not in GENERATORS:
        raise TopologyError(
            f"unknown topology or generator {name!r}: use dgn20, a .graphml file, or one of "
            + ", ".join(f"{g}:n=..,..." for g in GENERATORS)
        )
    params: dict[str, float | int] = {}
    for item in filter(None, rest.split(",")):
        key, eq, value = item.partition("=")
        if not eq:
            raise TopologyError(f"{spec!r}: expected key=value, got {item!r}")
        try:
            params[key.strip()] = float(value) if key.strip() in ("alpha", "beta") else int(value)
        except ValueError:
            raise TopologyError(f"{spec!r}: {key}={value!r} is not a number") from None
    allowed = set(GENERATORS[name].__code__.co_varnames[: GENERATORS[name].__code__.co_argcount]) - {
        "largest_component"
    }
    unknown = set(params) - allowed
    if unknown:
        raise TopologyError(f"{spec!r}: unknown parameter(s) {sorted(unknown)}; {name} takes {sorted(allowed)}")
    return _GeneratorSpec(name, params)


def load_topology(
    spec: str,
    largest_component: bool = False,
    km_per_step: float | None = None,
    default_length: int = DEFAULT_LENGTH,
) -> Topology:
    """Resolve a topology spec: ``dgn20``, a GraphML file path, or a generator spec such as
    ``nearest:n=50,degree=4,seed=1``, ``regular:n=30,degree=3,seed=2``,
    ``waxman:n=40,alpha=0.4,beta=0.2,seed=0`` or ``torus:rows=6,cols=6,length=2``."""
    if spec == "dgn20":
        return dgn20()
    if spec.startswith("zoo:"):  # a Topology Zoo network shipped with the package (CC BY 4.0)
        shipped = Path(__file__).resolve().parents[1] / "topologies" / f"{spec[4:]}.graphml"
        if not shipped.is_file():
            names = sorted(p.stem for p in shipped.parent.glob("*.graphml"))
            raise TopologyError(f"{spec!r}: no shipped Topology Zoo network of that name (shipped: {', '.join(names)})")
        return load_graphml(shipped, largest_component, km_per_step, default_length)
    if spec.lower().endswith((".graphml", ".xml")) or Path(spec).is_file():
        return load_graphml(spec, largest_component, km_per_step, default_length)
    gen = _parse_generator(spec)
    return GENERATORS[gen.name](**gen.params, largest_component=largest_component)
