import numpy as np
import pytest

from dgn_routing.core.topology import (
    DEFAULT_LENGTH,
    TopologyError,
    dgn20,
    load_graphml,
    load_topology,
    nearest_neighbour,
    random_regular,
    waxman,
)


def original_dgn20():
    """The scenario document's procedure, written as the original does it: NumPy's
    *global* legacy generator seeded with 476."""
    np.random.seed(476)
    pos = [(np.random.random(), np.random.random()) for _ in range(20)]
    links, nbrs = [], [[] for _ in range(20)]
    for i in range(20):
        others = sorted(range(20), key=lambda j: (pos[i][0] - pos[j][0]) ** 2 + (pos[i][1] - pos[j][1]) ** 2)
        for j in others:
            if len(nbrs[i]) == 3:
                break
            if j != i and j not in nbrs[i] and len(nbrs[j]) < 3:
                nbrs[i].append(j)
                nbrs[j].append(i)
                links.append((i, j))
    lengths = [int(int(10 * np.hypot(pos[a][0] - pos[b][0], pos[a][1] - pos[b][1])) / 2 + 1) for a, b in links]
    return np.array(pos), links, lengths, nbrs


def test_dgn20_is_the_original_graph():
    pos, links, lengths, nbrs = original_dgn20()
    t = dgn20()
    assert np.allclose(t.positions, pos)
    assert [tuple(e) for e in t.edges] == links
    assert list(t.lengths) == lengths
    assert t.n_links == 30 and set(t.degree) == {3}
    assert t.lengths.min() == 1 and t.lengths.max() == 5
    # action k at router r sends on the k-th link created at r, towards nbrs[r][k]
    for r in range(20):
        assert list(t.nbr_of[r]) == nbrs[r]


def test_dgn20_leaves_global_numpy_state_alone():
    np.random.seed(1)
    expected = np.random.random()
    np.random.seed(1)
    dgn20()
    assert np.random.random() == expected


def test_shortest_path_tables_are_consistent():
    t = load_topology("waxman:n=30,alpha=0.3,beta=0.5,seed=3")
    import networkx as nx

    ref = dict(nx.all_pairs_dijkstra_path_length(t.to_networkx(), weight="length"))
    for s in range(t.n_routers):
        for d in range(t.n_routers):
            assert t.dist[s, d] == ref[s][d]
            a = t.next_action[s, d]
            if s == d:
                assert a == 0
            else:  # the first hop lies on a shortest path
                k = a - 1
                assert t.lengths[t.link_of[s, k]] + t.dist[t.nbr_of[s, k], d] == t.dist[s, d]


@pytest.mark.parametrize("make", [nearest_neighbour, random_regular])
def test_generators_are_seeded_and_respect_degree(make):
    a = make(n=40, degree=4, seed=7, largest_component=True)
    b = make(n=40, degree=4, seed=7, largest_component=True)
    c = make(n=40, degree=4, seed=8, largest_component=True)
    assert np.array_equal(a.edges, b.edges) and np.array_equal(a.lengths, b.lengths)
    assert not (a.edges.shape == c.edges.shape and np.array_equal(a.edges, c.edges))
    assert a.max_degree <= 4
    assert a.link_of.shape == (a.n_routers, a.max_degree)


def test_random_regular_is_regular():
    t = random_regular(n=30, degree=5, seed=1)
    assert set(t.degree) == {5}


def test_a_torus_has_degree_4_equal_lengths_and_many_shortest_paths():
    import networkx as nx

    t = load_topology("torus:rows=4,cols=6,length=3")
    assert t.n_routers == 24 and t.n_links == 48 and set(t.degree) == {4} and set(t.lengths) == {3}
    assert t.diameter == 3 * (4 // 2 + 6 // 2)  # half way round each ring
    g = t.to_networkx()
    # to row 2, column 3: 2 rows down or up and 3 columns either way round, C(5, 2) orders each
    assert len(list(nx.all_shortest_paths(g, 0, 2 * 6 + 3))) == 4 * 10
    with pytest.raises(TopologyError, match="at least 3"):
        load_topology("torus:rows=2,cols=6")


def test_waxman_has_variable_degree_and_padding():
    t = waxman(n=40, alpha=0.4, beta=0.4, seed=0)
    assert t.degree.min() < t.max_degree
    low = int(np.argmin(t.degree))
    assert (t.link_of[low, t.degree[low]:] == -1).all()
    assert (t.link_of[low, : t.degree[low]] >= 0).all()


def test_generator_spec_errors_name_the_problem():
    with pytest.raises(TopologyError, match="unknown topology or generator 'ring'"):
        load_topology("ring:n=5")
    with pytest.raises(TopologyError, match="unknown parameter"):
        load_topology("nearest:n=10,colour=3")
    with pytest.raises(TopologyError, match="not a number"):
        load_topology("regular:n=ten")
    with pytest.raises(TopologyError, match="n \\* degree must be even"):
        load_topology("regular:n=5,degree=3")


def _write_graphml(path, nodes, edges, multigraph=False):
    """nodes: list of (id, lat, lon) with None for missing coordinates."""
    lines = [
        '<?xml version="1.0" encoding="utf-8"?>',
        '<graphml xmlns="http://graphml.graphdrawing.org/xmlns">',
        '<key attr.name="Latitude" attr.type="double" for="node" id="lat"/>',
        '<key attr.name="Longitude" attr.type="double" for="node" id="lon"/>',
        '<key attr.name="label" attr.type="string" for="node" id="label"/>',
        '<graph edgedefault="undirected">',
    ]
    for nid, lat, lon in nodes:
        data = f'<data key="label">R{nid}</data>'
        if lat is not None:
            data += f'<data key="lat">{lat}</data><data key="lon">{lon}</data>'
        lines.append(f'<node id="{nid}">{data}</node>')
    for k, (a, b) in enumerate(edges):
        lines.append(f'<edge id="e{k}" source="{a}" target="{b}"/>')
    lines += ["</graph>", "</graphml>"]
    path.write_text("\n".join(lines))
    return path


def test_graphml_rules_parallel_selfloop_missing_coords(tmp_path):
    f = _write_graphml(
        tmp_path / "quirks.graphml",
        [(0, 0.0, 0.0), (1, 0.0, 10.0), (2, 5.0, 5.0), (3, None, None)],
        [(0, 1), (1, 0), (1, 2), (2, 2), (2, 3), (3, 0)],
    )
    t = load_graphml(f)
    assert t.n_routers == 4 and t.n_links == 4  # one parallel merged, the self-loop dropped
    notes = " ".join(t.notes)
    assert "merged 1 parallel" in notes and "dropped 1 self-loop" in notes
    assert "1 router(s) without coordinates" in notes
    pairs = [tuple(sorted(e)) for e in t.edges]
    assert pairs == [(0, 1), (1, 2), (2, 3), (0, 3)]
    # links touching router 3 have the stated default length
    assert t.lengths[2] == DEFAULT_LENGTH and t.lengths[3] == DEFAULT_LENGTH
    # geographic scale: 0-1 spans the network's full extent, so dgn20's rule gives int(10/2+1) = 6
    assert t.lengths[0] == 6
    assert t.labels[3] == "R3"


def test_graphml_km_per_step(tmp_path):
    # 1 degree of longitude at the equator is about 111.2 km
    f = _write_graphml(tmp_path / "line.graphml", [(0, 0.0, 0.0), (1, 0.0, 1.0), (2, 0.0, 3.0)], [(0, 1), (1, 2)])
    t = load_graphml(f, km_per_step=50.0)
    assert list(t.lengths) == [2, 4]  # round(111.2/50), round(222.4/50)


def test_graphml_disconnected_needs_option(tmp_path):
    f = _write_graphml(
        tmp_path / "two.graphml",
        [(0, 0, 0), (1, 0, 1), (2, 1, 1), (3, 5, 5), (4, 5, 6)],
        [(0, 1), (1, 2), (3, 4)],
    )
    with pytest.raises(TopologyError, match="disconnected \\(2 components of sizes 3, 2\\).*--largest-component"):
        load_graphml(f)
    t = load_graphml(f, largest_component=True)
    assert t.n_routers == 3 and "kept the largest component: 3 of 5" in " ".join(t.notes)


def test_graphml_bad_files(tmp_path):
    with pytest.raises(TopologyError, match="not found"):
        load_topology(str(tmp_path / "nope.graphml"))
    bad = tmp_path / "bad.graphml"
    bad.write_text("<graphml><graph><node id='a'")
    with pytest.raises(TopologyError, match="not a readable GraphML"):
        load_topology(str(bad))


def test_topology_zoo_real_quirks(zoo):
    # Interoute has self-loops, Eunetworks parallel links and an isolated router,
    # Abvt a router without coordinates
    t = load_topology(str(zoo / "Interoute.graphml"), largest_component=True)
    assert any("self-loop" in n for n in t.notes)
    with pytest.raises(TopologyError, match="disconnected"):
        load_topology(str(zoo / "Eunetworks.graphml"))
    t = load_topology(str(zoo / "Eunetworks.graphml"), largest_component=True)
    assert t.n_routers == 14 and any("parallel" in n for n in t.notes)
    t = load_topology(str(zoo / "Abvt.graphml"))
    assert any("without coordinates" in n for n in t.notes)


def test_every_topology_zoo_network_loads(zoo):
    files = sorted(zoo.glob("*.graphml"))
    assert len(files) > 250
    for f in files:
        t = load_topology(str(f), largest_component=True)
        assert t.n_routers >= 2
        assert (t.dist < 10**9).all(), f.name  # connected
        assert t.lengths.min() >= 1


@pytest.mark.parametrize("name,size", [("dgn20", 5), ("dgn20", 10), ("dgn20", 3), ("Cogentco", 20), ("Colt", 8),
                                       ("Janetbackbone", 6)])
def test_router_groups_cut_fewer_links_than_consecutive_ids_each_router_once(zoo, name, size):
    t = load_topology(name if name == "dgn20" else str(zoo / f"{name}.graphml"), largest_component=True)

    def cut(groups):  # (what links_between counts, here by hand)
        where = {r: i for i, g in enumerate(groups) for r in g}
        return sum(where[int(a)] != where[int(b)] for a, b in t.edges)

    part = t.router_groups(range(t.n_routers), size)
    assert sorted(r for g in part for r in g) == list(range(t.n_routers))
    assert sorted(len(g) for g in part)[1:] == [size] * (len(part) - 1) and all(g == sorted(g) for g in part)
    assert part == t.router_groups(range(t.n_routers), size)  # the same groups every time
    consecutive = t.router_groups(range(t.n_routers), size, "consecutive")
    assert consecutive[0] == list(range(size))
    assert cut(part) < cut(consecutive), (cut(part), cut(consecutive))
    assert t.links_between(part) == cut(part) and t.links_between(consecutive) == cut(consecutive)


def test_router_groups_of_one_hosts_routers_and_bad_assignment():
    t = load_topology("dgn20")
    mine = [3, 4, 5, 11, 12, 17, 18, 19]  # one host's share, not connected among themselves
    groups = t.router_groups(mine, 3)
    assert sorted(r for g in groups for r in g) == mine and sorted(map(len, groups)) == [2, 3, 3]
    # a link to another host's router crosses processes too; one among neither host's does not
    mine_set = set(mine)
    expected = sum(1 for a, b in t.edges.tolist() if (a in mine_set or b in mine_set)
                   and not any(a in g and b in g for g in groups))
    assert t.links_between(groups) == expected > 0
    with pytest.raises(ValueError, match="router assignment 'random'"):
        t.router_groups(range(20), 5, "random")


def test_router_process_names_say_their_routers():
    from dgn_routing.ros.launch import process_name

    assert process_name([0, 1, 2, 3, 4]) == "routers_0-4"
    assert process_name([10, 2, 4, 11, 12, 13]) == "routers_2,4,10-13"
    assert process_name([7]) == "routers_7"


def test_zoo_split_validation_shares_no_operator_with_the_held_out_set(zoo, tmp_path):
    from dgn_routing.core.zoo_split import HELD_OUT, VALIDATION, operator, same_operator, split

    every, held, validation = split(zoo)
    assert (len(held), len(validation)) == (HELD_OUT, VALIDATION)
    assert all(10 <= c["routers"] <= 200 and 3 <= c["max_degree"] <= 20 for c in every)
    held_ops = {operator(c["name"]) for c in held}
    assert not any(same_operator(v["name"], op) for v in validation for op in held_ops)
    assert {c["name"] for c in validation} <= {c["name"] for c in every}
    # the sets span the degree order: both hold the lowest and near the highest degrees
    assert held[0]["max_degree"] == validation[0]["max_degree"] == every[0]["max_degree"]
    assert validation[-1]["max_degree"] >= 15
    assert split(zoo) == (every, held, validation)  # a fixed rule, not a draw
    assert same_operator("Garr201103", "Garr") and same_operator("RoedunetFibre", "Roedunet")
    assert not same_operator("Airtel", "Ai")  # Ai3's operator is Ai, not every name starting so
    with pytest.raises(FileNotFoundError, match="no Topology Zoo network"):
        split(tmp_path)
