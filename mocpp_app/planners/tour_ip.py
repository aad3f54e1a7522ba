"""The sampling planner's integer program: a minimum-cost closed walk on a roadmap that observes
every triangle any roadmap edge observes (after Englot & Hover), solved with PuLP + CBC, and the
Euler tour that turns the chosen edge multiset into an ordered waypoint sequence.

Variables: an integer traversal count x_e in {0, 1, 2} per edge (an optimal closed walk never needs
an edge three times) and an integer y_v per vertex with sum_{e at v} x_e = 2 y_v (even degree).
Cover: sum of x_e over the edges seeing a triangle >= 1, one row per distinct set of edges (rows
that are supersets of another row are implied and dropped). Connectivity to the root q0 is enforced
lazily: when the solution splits, every component S without the root gets cuts
sum_{e in delta(S)} x_e >= x_f for its used edges f (valid because any closed walk through q0 that
uses f must cross delta(S), and an even-degree subgraph crosses it an even number of times).

Determinism: the same graph gives the same walk on any machine load. CBC runs on one thread and each
solve is bounded by a node count (`max_nodes`) and the cut loop by a round count; the wall-time limit
is only a backstop, counted in CPU seconds (this process and CBC) so that a loaded machine rarely reaches
it; a solve it stops is marked `time_limited`, and only such a walk may depend on load.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field

import numpy as np
import pulp
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components, dijkstra


@dataclass
class TourGraph:
    """A roadmap as the IP sees it: V positions, E undirected edges (i < j or any order), edge costs,
    each edge's visible triangle IDs, and the root vertex the walk must start and end at."""

    positions: np.ndarray  # (V, 3)
    edges: np.ndarray  # (E, 2) int
    costs: np.ndarray  # (E,)
    visible: list[np.ndarray]  # per edge, triangle IDs
    root: int = 0

    @property
    def n_vertices(self) -> int:
        return len(self.positions)


@dataclass
class TourSolution:
    """The chosen traversal counts and how the solve went (sizes, rounds, time, optimality)."""

    counts: np.ndarray  # (E,) int traversals per edge
    cost: float
    optimal: bool
    rounds: int
    cuts: int
    variables: int
    constraints: int  # at the last solve, cuts included
    cover_rows: int
    triangles: int  # triangles the walk must observe
    seconds: float
    status: str
    messages: list[str] = field(default_factory=list)
    cbc_seconds: float = 0.0  # inside CBC (the rest: building the model, cover rows, cuts, repairs)
    time_limited: bool = False  # the wall-time backstop ended a solve: the walk may depend on load
    nodes_limited: bool = False  # some solve stopped at max_nodes (deterministic, maybe not optimal)


try:
    import resource

    _HAVE_RUSAGE = True
except ImportError:  # pragma: no cover - Windows
    _HAVE_RUSAGE = False


def cpu_seconds() -> float:
    """CPU seconds of this process and its finished children (CBC runs as a child): the IP's time
    budget, which a loaded machine stretches far less than wall time (wall time off POSIX)."""
    if not _HAVE_RUSAGE:
        return time.perf_counter()
    child = resource.getrusage(resource.RUSAGE_CHILDREN)
    return time.process_time() + child.ru_utime + child.ru_stime


def cover_rows(visible: list[np.ndarray], n_edges: int) -> tuple[list[np.ndarray], int]:
    """Distinct, non-dominated cover rows (each an array of edge indices) and the triangle count.

    Triangles seen by exactly the same edges share one row; a row that contains another row is
    implied by it and dropped. This keeps the model small (thousands of triangles, few rows).
    """
    counts = np.array([len(v) for v in visible], dtype=np.int64)
    if n_edges == 0 or counts.sum() == 0:
        return [], 0
    tri = np.concatenate([np.asarray(v, dtype=np.int64) for v in visible])
    edge = np.repeat(np.arange(n_edges), counts)
    uniq_tri, col = np.unique(tri, return_inverse=True)
    m = sp.csr_matrix((np.ones(len(tri), dtype=np.int32), (col, edge)), shape=(len(uniq_tri), n_edges))
    m.sum_duplicates()
    m.data[:] = 1
    m.sort_indices()
    seen: dict[bytes, int] = {}
    rows: list[np.ndarray] = []
    for r in range(m.shape[0]):
        idx = m.indices[m.indptr[r] : m.indptr[r + 1]]
        key = idx.tobytes()
        if key not in seen:
            seen[key] = len(rows)
            rows.append(idx.copy())
    # Dominance: row B is implied when some row A is a strict subset of it.
    r_mat = sp.csr_matrix(
        (
            np.ones(sum(len(r) for r in rows), dtype=np.int32),
            np.concatenate(rows),
            np.r_[0, np.cumsum([len(r) for r in rows])],
        ),
        shape=(len(rows), n_edges),
    )
    sizes = np.array([len(r) for r in rows])
    implied = np.zeros(len(rows), dtype=bool)
    rt = r_mat.T.tocsc()
    block = 512
    for s in range(0, len(rows), block):
        inter = (r_mat[s : s + block] @ rt).tocoo()  # |A ∩ B| for A in block, all B
        a = inter.row + s
        hit = (inter.data == sizes[a]) & (sizes[inter.col] > sizes[a])
        implied[inter.col[hit]] = True
    return [r for r, imp in zip(rows, implied) if not imp], len(uniq_tri)


def _components(n: int, edges: np.ndarray, used: np.ndarray) -> tuple[int, np.ndarray]:
    e = edges[used]
    adj = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n))
    return connected_components(adj, directed=False)


def connect_walk(graph: TourGraph, counts: np.ndarray) -> np.ndarray:
    """Repair: join every used component to the root's by a doubled shortest path (keeps even
    degrees). Turns any even-degree cover into a feasible closed walk; used when time runs out."""
    counts = counts.copy()
    n = graph.n_vertices
    e = graph.edges
    w = sp.coo_matrix((graph.costs + 1e-9, (e[:, 0], e[:, 1])), shape=(n, n)).tocsr()
    w = w.maximum(w.T)
    edge_of = {(int(a), int(b)): i for i, (a, b) in enumerate(e)}
    edge_of.update({(int(b), int(a)): i for i, (a, b) in enumerate(e)})
    while True:
        used = counts > 0
        _, labels = _components(n, e, used)
        touched = np.zeros(n, dtype=bool)
        touched[e[used].ravel()] = True
        touched[graph.root] = True
        root_comp = labels[graph.root]
        others = touched & (labels != root_comp)
        if not others.any():
            return counts
        sources = np.flatnonzero(touched & (labels == root_comp))
        dist, pred, _src = dijkstra(
            w, directed=False, indices=sources, min_only=True, return_predecessors=True
        )
        targets = np.flatnonzero(others)
        t = int(targets[np.argmin(dist[targets])])
        if not np.isfinite(dist[t]):
            raise ValueError("roadmap is not connected: a used edge cannot be reached from the root")
        v = t
        while pred[v] >= 0:
            counts[edge_of[(int(pred[v]), v)]] += 2
            v = int(pred[v])


def greedy_walk(graph: TourGraph, rows: list[np.ndarray]) -> np.ndarray:
    """A feasible walk without the solver: greedy set cover of the rows by edges (most new rows per
    cost), each chosen edge taken twice (even degrees), joined to the root by doubled shortest paths.
    The IP's first incumbent, so a time limit always leaves a valid walk."""
    n_e = len(graph.edges)
    counts = np.zeros(n_e, dtype=np.int64)
    if not rows:
        return counts
    r_mat = sp.csr_matrix(
        (
            np.ones(sum(len(r) for r in rows)),
            np.concatenate(rows),
            np.r_[0, np.cumsum([len(r) for r in rows])],
        ),
        shape=(len(rows), n_e),
    )
    open_rows = np.ones(len(rows), dtype=bool)
    cost = np.maximum(np.asarray(graph.costs, dtype=float), 1e-9)
    while open_rows.any():
        gain = np.asarray(r_mat[open_rows].sum(axis=0)).ravel()
        e = int(np.argmax(gain / cost))
        if gain[e] <= 0:
            break
        counts[e] = 2
        open_rows &= ~(np.asarray(r_mat[:, e].todense()).ravel() > 0)
    return connect_walk(graph, counts)


def _variable(prob, name: str, upper: int):
    """An integer variable in [0, upper] (PuLP 3.3 attaches variables to the model)."""
    if hasattr(prob, "add_variable"):
        return prob.add_variable(name, 0, upper, cat=pulp.LpInteger)
    return pulp.LpVariable(name, 0, upper, cat=pulp.LpInteger)


def _add_set_cut(prob, x, e_arr: np.ndarray, s_mask: np.ndarray, root: int, seen: set[bytes]) -> int:
    """Add x(delta(S)) >= 2 for a vertex set S without the root (once per distinct S); returns 0 or 1."""
    if s_mask[root]:
        return 0
    key = np.packbits(s_mask).tobytes()
    if key in seen:
        return 0
    seen.add(key)
    cross = np.flatnonzero(s_mask[e_arr[:, 0]] != s_mask[e_arr[:, 1]])
    prob += pulp.lpSum(x[i] for i in cross) >= 2, f"set{len(seen)}"
    return 1


def solve_tour(
    graph: TourGraph,
    time_limit: float = 30.0,
    max_rounds: int = 200,
    gap: float | None = None,
    upfront_cuts: bool = True,
    threads: int | None = 1,
    options: list[str] | None = None,
    max_nodes: int | None = None,
) -> TourSolution:
    """Minimum-cost closed walk through the root observing every triangle any edge observes.

    Cut constraints are added lazily and the model re-solved until the solution is one connected
    closed walk through the root, or `max_rounds` / the time limit is spent (then the best repaired
    walk is kept). `max_nodes` bounds each CBC solve's branch-and-bound nodes: with one thread
    (the default) the result then depends only on the graph, as long as `time_limit` is not reached.
    """
    t0 = time.perf_counter()
    c0 = cpu_seconds()
    n, e_arr, costs = graph.n_vertices, np.asarray(graph.edges, dtype=np.int64), np.asarray(graph.costs)
    n_e = len(e_arr)
    rows, n_tri = cover_rows(graph.visible, n_e)
    prob = pulp.LpProblem("closed_walk", pulp.LpMinimize)
    x = [_variable(prob, f"x{i}", 2) for i in range(n_e)]
    incident: list[list[int]] = [[] for _ in range(n)]
    for i, (a, b) in enumerate(e_arr):
        incident[a].append(i)
        incident[b].append(i)
    active = [v for v in range(n) if incident[v]]
    y = {v: _variable(prob, f"y{v}", len(incident[v])) for v in active}
    prob += pulp.lpSum(float(c) * xi for c, xi in zip(costs, x))
    for v in active:
        prob += pulp.lpSum(x[i] for i in incident[v]) == 2 * y[v], f"deg{v}"
    for k, r in enumerate(rows):
        prob += pulp.lpSum(x[i] for i in r) >= 1, f"cov{k}"
    if incident[graph.root]:
        prob += pulp.lpSum(x[i] for i in incident[graph.root]) >= 2, "root"
    n_cons = len(active) + len(rows) + 1
    # Cover-connectivity cuts, known before solving: a row's edges lie inside the set S of their end
    # points; a walk through the root (outside S) that covers the row must enter and leave S.
    seen_sets: set[bytes] = set()
    for r in rows if upfront_cuts else []:
        s_mask = np.zeros(n, dtype=bool)
        s_mask[e_arr[r].ravel()] = True
        n_cons += _add_set_cut(prob, x, e_arr, s_mask, graph.root, seen_sets)
    best: np.ndarray | None = None
    best_cost = np.inf
    if rows:
        try:
            best = greedy_walk(graph, rows)
            best_cost = float(costs @ best)
        except ValueError:
            best = None
    optimal = False
    status = "not solved"
    messages: list[str] = []
    cuts = 0
    rounds = 0
    cbc_s = 0.0
    time_limited = False
    nodes_limited = False
    if not rows:  # nothing to observe: the empty walk (stay at the root)
        return TourSolution(
            np.zeros(n_e, dtype=np.int64),
            0.0,
            True,
            0,
            0,
            n_e + len(y),
            n_cons,
            0,
            0,
            time.perf_counter() - t0,
            "nothing to observe",
        )
    while rounds < max_rounds:
        remaining = time_limit - (cpu_seconds() - c0)
        if remaining <= 0.05:
            messages.append("IP time limit reached; kept the best connected walk")
            time_limited = True
            break
        rounds += 1
        warm = best is not None
        if warm:
            for i, xi in enumerate(x):
                xi.setInitialValue(int(best[i]))
            deg = np.bincount(e_arr.ravel(), weights=np.repeat(best, 2), minlength=n)
            for v in active:
                y[v].setInitialValue(int(deg[v] // 2))
        with warnings.catch_warnings():  # PuLP 3 flags the bundled CBC as deprecated (removed in 4.0)
            warnings.simplefilter("ignore", DeprecationWarning)
            solver = pulp.PULP_CBC_CMD(
                msg=False,
                timeLimit=max(1, int(np.ceil(remaining))),
                timeMode="cpu" if _HAVE_RUSAGE else "elapsed",
                warmStart=warm,
                gapRel=gap,
                threads=threads,
                options=options,
                maxNodes=max_nodes,
            )
        tc, cc = time.perf_counter(), cpu_seconds()
        prob.solve(solver)
        spent = cpu_seconds() - cc
        cbc_s += time.perf_counter() - tc
        if prob.sol_status != pulp.LpSolutionOptimal:
            # CBC stopped early: on the node limit (deterministic) or on the wall time (not)
            if spent >= max(1, int(np.ceil(remaining))) - 0.05:
                time_limited = True
            else:
                nodes_limited = True
        status = pulp.LpStatus[prob.status]
        if prob.sol_status not in (pulp.LpSolutionOptimal, pulp.LpSolutionIntegerFeasible):
            messages.append(f"CBC found no solution in round {rounds} ({status})")
            break
        counts = np.array([int(round(xi.value() or 0)) for xi in x], dtype=np.int64)
        used = counts > 0
        _, labels = _components(n, e_arr, used)
        touched = np.zeros(n, dtype=bool)
        touched[e_arr[used].ravel()] = True
        comps = set(labels[touched].tolist())
        root_comp = labels[graph.root]
        if comps <= {root_comp}:
            cost = float(costs @ counts)
            if cost <= best_cost:
                best, best_cost = counts, cost
            optimal = prob.sol_status == pulp.LpSolutionOptimal
            break
        # Lazy cuts for every component C without the root: x(delta(C)) >= x_f for its used edges f,
        # and x(delta(S)) >= 2 for S = C plus the end points of a row that only C's edges cover.
        for c in comps - {root_comp}:
            inside = labels == c
            cross = np.flatnonzero(inside[e_arr[:, 0]] != inside[e_arr[:, 1]])
            within = np.flatnonzero(inside[e_arr[:, 0]] & inside[e_arr[:, 1]] & used)
            cut = pulp.lpSum(x[i] for i in cross)
            for f in within:
                prob += cut >= x[f], f"cut{cuts}"
                cuts += 1
                n_cons += 1
            outside_used = used & ~(inside[e_arr[:, 0]] & inside[e_arr[:, 1]])
            for r in rows:
                if outside_used[r].any():
                    continue
                s_mask = inside.copy()
                s_mask[e_arr[r].ravel()] = True
                added = _add_set_cut(prob, x, e_arr, s_mask, graph.root, seen_sets)
                cuts += added
                n_cons += added
        try:
            repaired = connect_walk(graph, counts)
        except ValueError:
            repaired = None
        if repaired is not None:
            cost = float(costs @ repaired)
            if cost < best_cost:
                best, best_cost = repaired, cost
    else:
        messages.append(f"stopped after {max_rounds} cut rounds; kept the best connected walk")
    if best is None:
        raise ValueError("the integer program found no closed walk covering the roadmap's observations")
    return TourSolution(
        counts=best,
        cost=best_cost,
        optimal=optimal,
        rounds=rounds,
        cuts=cuts,
        variables=n_e + len(y),
        constraints=n_cons,
        cover_rows=len(rows),
        triangles=n_tri,
        seconds=time.perf_counter() - t0,
        status=status if optimal else f"{status} (not proven optimal)",
        messages=messages,
        cbc_seconds=cbc_s,
        time_limited=time_limited,
        nodes_limited=nodes_limited,
    )


def euler_tour(positions: np.ndarray, edges: np.ndarray, counts: np.ndarray, root: int) -> list[int]:
    """Closed vertex sequence root ... root using every edge `counts` times (Hierholzer on the
    multigraph). At each step it takes the unused edge that turns least, so the tour wastes little
    rotation energy; the result is a valid Euler circuit whatever the choices."""
    edges = np.asarray(edges, dtype=np.int64)
    copies = np.repeat(np.arange(len(edges)), np.asarray(counts, dtype=np.int64))
    if len(copies) == 0:
        return [root]
    adj: dict[int, list[int]] = {}
    for c, ei in enumerate(copies):
        a, b = edges[ei]
        adj.setdefault(int(a), []).append(c)
        adj.setdefault(int(b), []).append(c)
    if root not in adj:
        raise ValueError("the walk does not visit its start vertex")
    used = np.zeros(len(copies), dtype=bool)
    ptr = {v: 0 for v in adj}
    pos = np.asarray(positions, dtype=np.float64)
    stack: list[tuple[int, np.ndarray | None]] = [(root, None)]
    circuit: list[int] = []
    while stack:
        v, d_in = stack[-1]
        lst = adj[v]
        while ptr[v] < len(lst) and used[lst[ptr[v]]]:
            ptr[v] += 1
        free = [c for c in lst[ptr[v] :] if not used[c]]
        if not free:
            stack.pop()
            circuit.append(v)
            continue
        others = np.array(
            [edges[copies[c]][1] if edges[copies[c]][0] == v else edges[copies[c]][0] for c in free]
        )
        d = pos[others] - pos[v]
        d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
        # Least turn from the incoming direction; from the root, any (the first) edge.
        k = 0 if d_in is None else int(np.argmax(d @ d_in))
        used[free[k]] = True
        stack.append((int(others[k]), d[k]))
    circuit.reverse()
    if len(circuit) != len(copies) + 1:
        raise ValueError("the chosen edges do not form one connected closed walk")
    return circuit
