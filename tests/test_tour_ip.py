"""The closed-walk integer program and the Euler tour on small graphs with known optima."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from mocpp_app.planners.tour_ip import TourGraph, connect_walk, cover_rows, euler_tour, solve_tour


def two_squares() -> TourGraph:
    """Root square 0-3, a far square 4-7 joined by 1-4 and 2-7; triangle 0 seen only on 4-5,
    triangle 1 only on 0-1. Optimum: 0-1-4-5-4-1-0, cost 2 * (1 + 4 + 1) = 12."""
    pos = np.array(
        [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [5, 0, 0], [6, 0, 0], [6, 1, 0], [5, 1, 0]], float
    )
    edges = np.array([[0, 1], [1, 2], [2, 3], [3, 0], [1, 4], [4, 5], [5, 6], [6, 7], [7, 4], [2, 7]])
    cost = np.linalg.norm(pos[edges[:, 0]] - pos[edges[:, 1]], axis=1)
    vis = [np.zeros(0, dtype=np.uint32) for _ in edges]
    vis[5] = np.array([0], dtype=np.uint32)
    vis[0] = np.array([1], dtype=np.uint32)
    return TourGraph(pos, edges, cost, vis, root=0)


def brute_force(graph: TourGraph) -> float:
    """Cheapest feasible counts in {0,1,2}^E by enumeration (tiny graphs only)."""
    best = np.inf
    n = graph.n_vertices
    for counts in itertools.product((0, 1, 2), repeat=len(graph.edges)):
        c = np.array(counts)
        deg = np.bincount(graph.edges.ravel(), weights=np.repeat(c, 2), minlength=n)
        if np.any(deg % 2) or deg[graph.root] == 0:
            continue
        seen = set()
        for e in np.flatnonzero(c):
            seen.update(int(t) for t in graph.visible[e])
        need = set(int(t) for v in graph.visible for t in v)
        if seen != need:
            continue
        try:
            euler_tour(graph.positions, graph.edges, c, graph.root)
        except ValueError:
            continue  # not connected
        best = min(best, float(graph.costs @ c))
    return best


def test_ip_returns_the_known_optimum_on_two_squares():
    g = two_squares()
    sol = solve_tour(g, time_limit=20)
    assert sol.optimal
    assert sol.cost == pytest.approx(12.0)
    assert list(sol.counts) == [2, 0, 0, 0, 2, 2, 0, 0, 0, 0]
    assert sol.cuts >= 1 or sol.rounds == 1  # disconnected first solutions are cut off lazily


def test_ip_matches_brute_force_on_random_small_graphs():
    rng = np.random.default_rng(3)
    for _ in range(4):
        pos = rng.uniform(0, 10, size=(6, 3))
        pairs = [(i, j) for i in range(6) for j in range(i + 1, 6)]
        pick = rng.choice(len(pairs), size=9, replace=False)
        edges = np.array([pairs[i] for i in sorted(pick)])
        # make it connected: a path through all vertices
        edges = np.unique(np.vstack([[[i, i + 1] for i in range(5)], edges]), axis=0)[:8]
        cost = np.linalg.norm(pos[edges[:, 0]] - pos[edges[:, 1]], axis=1) + 0.5
        vis = [np.unique(rng.integers(0, 6, size=rng.integers(0, 3))).astype(np.uint32) for _ in edges]
        g = TourGraph(pos, edges, cost, vis, root=0)
        if not any(len(v) for v in vis):
            continue
        sol = solve_tour(g, time_limit=20)
        assert sol.cost == pytest.approx(brute_force(g))


def test_euler_tour_is_closed_starts_at_root_and_uses_every_copy():
    g = two_squares()
    counts = np.array([1, 1, 1, 1, 2, 1, 1, 1, 1, 0])  # both squares, the bridge twice
    seq = euler_tour(g.positions, g.edges, counts, 0)
    assert seq[0] == seq[-1] == 0
    assert len(seq) == counts.sum() + 1
    used = {}
    for a, b in zip(seq[:-1], seq[1:]):
        key = (min(a, b), max(a, b))
        used[key] = used.get(key, 0) + 1
    expected = {(int(min(a, b)), int(max(a, b))): int(c) for (a, b), c in zip(g.edges, counts) if c}
    assert used == expected


def test_euler_tour_rejects_a_disconnected_edge_set():
    g = two_squares()
    counts = np.zeros(len(g.edges), dtype=np.int64)
    counts[0] = 2
    counts[[5, 6, 7, 8]] = 1  # the far square alone, plus 0-1 twice
    with pytest.raises(ValueError):
        euler_tour(g.positions, g.edges, counts, 0)


def test_connect_walk_repairs_a_split_solution_with_doubled_paths():
    g = two_squares()
    counts = np.zeros(len(g.edges), dtype=np.int64)
    counts[[0]] = 2
    counts[[5, 6, 7, 8]] = 1
    fixed = connect_walk(g, counts)
    seq = euler_tour(g.positions, g.edges, fixed, 0)
    assert seq[0] == seq[-1] == 0 and fixed[4] == 2


def test_cover_rows_groups_identical_and_drops_implied_rows():
    vis = [np.array([0, 1, 2]), np.array([0, 1]), np.array([2, 3])]
    rows, n_tri = cover_rows(vis, 3)
    # triangles 0 and 1: edges {0, 1}; triangle 2: {0, 2}; triangle 3: {2} (implies {0, 2})
    assert n_tri == 4
    assert sorted(tuple(r) for r in rows) == [(0, 1), (2,)]


def random_roadmap(seed: int = 5, n: int = 24, k: int = 4, triangles: int = 60) -> TourGraph:
    """A connected random geometric roadmap whose edges see random triangle sets (hard enough that
    CBC branches)."""
    rng = np.random.default_rng(seed)
    pos = rng.uniform(0, 10, size=(n, 3))
    d = np.linalg.norm(pos[:, None] - pos[None], axis=2)
    pairs = {(i, i + 1) for i in range(n - 1)}
    for i in range(n):
        for j in np.argsort(d[i])[1 : k + 1]:
            pairs.add((min(i, int(j)), max(i, int(j))))
    edges = np.array(sorted(pairs))
    cost = d[edges[:, 0], edges[:, 1]] * 0.1 + 0.5
    vis = [np.unique(rng.integers(0, triangles, size=3)).astype(np.uint32) for _ in edges]
    return TourGraph(pos, edges, cost, vis, root=0)


def test_node_limited_ip_is_deterministic_and_still_a_closed_walk():
    """With one CBC thread and a node limit the walk depends only on the graph (no wall time
    involved): two solves give the same counts, and the walk is closed and covers every row."""
    g = random_roadmap()
    a = solve_tour(g, time_limit=600, max_nodes=3)
    b = solve_tour(g, time_limit=600, max_nodes=3)
    assert not a.time_limited and not b.time_limited
    assert np.array_equal(a.counts, b.counts) and a.cost == b.cost
    seq = euler_tour(g.positions, g.edges, a.counts, g.root)
    assert seq[0] == seq[-1] == g.root
    rows, _ = cover_rows(g.visible, len(g.edges))
    assert all(a.counts[r].sum() >= 1 for r in rows)
    assert a.nodes_limited and not a.optimal  # the limit did bind on this graph


def test_a_wall_time_stop_is_flagged():
    g = random_roadmap(seed=6, n=40, k=5, triangles=150)
    sol = solve_tour(g, time_limit=0.01)
    assert sol.time_limited and not sol.optimal
