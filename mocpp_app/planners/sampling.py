"""Sampling-based inspection planner (after Englot & Hover 2010), generalised to a sweep of coverage
targets f: the one planner that guarantees coverage (where f is reachable).

Per start q0 a roadmap grows from a scrambled Sobol sequence over the padded box: each valid sample
(above the base, farther than the safety buffer from the mesh, not enclosed) joins its k nearest
earlier vertices by collision-free edges, whose observations come from the problem's coverage engine.
It stops when the edges connected to q0 observe f of the area; within epsilon of f (or when the Sobol
samples stop adding coverage) it switches to AddMissingView: a random unobserved triangle, a random
vertex near it joined to the graph, kept if its edges see something new; a different triangle each
time, and a capped number of attempts, so an unreachable f ends with a message instead of a hang.
An integer program then picks the cheapest closed walk through q0 observing everything the roadmap
observes (planners/tour_ip.py), and its Euler tour is scored with the real energy model.

f values are processed in increasing order on one growing roadmap per start: the roadmap for f_i is
exactly the prefix the sequential algorithm would have built (samples computed ahead in a batch stay
pending), so the sweep costs about one roadmap instead of eleven.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial import cKDTree
from scipy.stats import qmc

from mocpp_app.errors import MocppError
from mocpp_app.planners.base import (
    Param,
    Planner,
    PlannerResult,
    PlanRecord,
    Progress,
    ProgressCallback,
    Termination,
)
from mocpp_app.planners.tour_ip import TourGraph, euler_tour, solve_tour

START_MARGIN = 10.0  # random starts lie outside the bounding box, within this distance of it


def sweep_values(f_max: float, count: int = 11, f_min: float = 0.1) -> tuple[float, ...]:
    """`count` coverage targets evenly spaced in [f_min, f_max] (the published sweep)."""
    if count <= 1:
        return (round(float(f_max), 6),)
    return tuple(round(float(v), 6) for v in np.linspace(min(f_min, f_max), f_max, count))


def sampling_box(problem) -> tuple[np.ndarray, np.ndarray]:
    """The padded box samples are drawn from: the grid's box (pad in x, y and on top, base below)."""
    lo, hi = problem.structure.bounds.copy()
    pad = problem.settings.pad
    lo[:2] -= pad
    hi[:2] += pad
    hi[2] += pad
    return lo, hi


def valid_positions(problem, points: np.ndarray) -> np.ndarray:
    """True where a configuration is allowed: not below the base, farther than the safety buffer
    from the mesh and not enclosed by it."""
    from mocpp_app.geometry.grid import enclosed

    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    ok = points[:, 2] >= problem.structure.base_z
    if ok.any():
        ok[ok] = problem.distance.points_clear(points[ok], problem.settings.safety_buffer)
    if ok.any():
        ok[ok] = ~enclosed(problem.structure, points[ok])
    return ok


def random_start(problem, rng: np.random.Generator, margin: float = START_MARGIN) -> np.ndarray:
    """A valid start outside the structure's bounding box but within `margin` of it."""
    lo, hi = problem.structure.bounds
    base = problem.structure.base_z
    big_lo = np.array([lo[0] - margin, lo[1] - margin, base])
    big_hi = hi + margin
    for _ in range(200):
        cand = rng.uniform(big_lo, big_hi, size=(64, 3))
        outside = np.any((cand < lo) | (cand > hi), axis=1)
        gap = np.linalg.norm(np.maximum(np.maximum(lo - cand, cand - hi), 0.0), axis=1)
        cand = cand[outside & (gap <= margin)]
        if len(cand):
            ok = valid_positions(problem, cand)
            if ok.any():
                return cand[np.argmax(ok)]
    raise MocppError("found no valid start position within 10 m of the structure's bounding box")


@dataclass
class GrowReport:
    """How the roadmap reached (or failed to reach) a target."""

    reached: bool
    sobol_samples: int
    missing_attempts: int
    message: str = ""


class Roadmap:
    """A growing roadmap rooted at q0, with the coverage of the edges connected to q0.

    Vertices are only appended, and each joins k nearest *earlier* vertices, so any prefix of it is
    the roadmap the sequential algorithm had at that moment.
    """

    def __init__(
        self,
        problem,
        q0: np.ndarray,
        seed: int,
        k: int = 8,
        batch: int = 32,
        max_samples: int = 8192,
        k_missing: int = 4,
    ) -> None:
        self.problem = problem
        self.k = int(k)
        self.k_missing = int(k_missing)
        self.batch = int(batch)
        self.max_samples = int(max_samples)
        self.areas = problem.face_areas
        self.total_area = float(self.areas.sum())
        self.points = np.zeros((0, 3))
        self.edges: list[tuple[int, int]] = []
        self.visible: list[np.ndarray] = []
        self.lengths: list[float] = []
        self._parent: list[int] = []
        self._mask: dict[int, np.ndarray] = {}
        self._edge_set: set[tuple[int, int]] = set()
        self.rng = np.random.default_rng(seed)
        lo, hi = sampling_box(problem)
        self.lo, self.hi = lo, hi
        m = int(np.ceil(np.log2(max(self.max_samples, 2))))
        self._sobol = qmc.Sobol(3, scramble=True, rng=np.random.default_rng(seed)).random_base2(m)
        self._sobol = lo + self._sobol * (hi - lo)
        self._sobol_next = 0
        self.sobol_used = 0
        self._pending: list[np.ndarray] = []
        self.tried: set[int] = set()
        self.missing_attempts = 0
        self.edge_evaluations = 0
        self.seconds = 0.0
        self._add_vertex(np.asarray(q0, dtype=np.float64), [], [])

    # -- union-find with per-component observed masks ------------------------------------------
    def _find(self, v: int) -> int:
        parent = self._parent
        while parent[v] != v:
            parent[v] = parent[parent[v]]
            v = parent[v]
        return v

    def _union(self, a: int, b: int) -> int:
        ra, rb = self._find(a), self._find(b)
        if ra == rb:
            return ra
        ma, mb = self._mask.pop(ra, None), self._mask.pop(rb, None)
        self._parent[rb] = ra
        if ma is None:
            ma = mb
        elif mb is not None:
            ma |= mb
        if ma is not None:
            self._mask[ra] = ma
        return ra

    def observed(self) -> np.ndarray:
        """(F,) bool: triangles seen by some edge connected to q0."""
        m = self._mask.get(self._find(0))
        return np.zeros(len(self.areas), dtype=bool) if m is None else m

    def coverage(self) -> float:
        return float(self.areas[self.observed()].sum() / self.total_area)

    @property
    def n_vertices(self) -> int:
        return len(self.points)

    def _add_vertex(self, p: np.ndarray, nbrs: list[int], records: list) -> int:
        v = len(self.points)
        self.points = np.vstack([self.points, p[None]])
        self._parent.append(v)
        for u, rec in zip(nbrs, records):
            if rec.collides or (u, v) in self._edge_set:
                continue
            self._edge_set.add((u, v))
            self.edges.append((u, v))
            self.visible.append(rec.visible)
            self.lengths.append(float(np.linalg.norm(self.points[u] - p)))
            r = self._union(u, v)
            mask = self._mask.get(r)
            if mask is None:
                mask = self._mask[r] = np.zeros(len(self.areas), dtype=bool)
            mask[rec.visible] = True
        return v

    # -- Sobol phase -----------------------------------------------------------------------------
    def _next_samples(self, n: int) -> list[np.ndarray]:
        """The next `n` valid Sobol samples (pending ones first)."""
        out = self._pending[:n]
        self._pending = self._pending[n:]
        while len(out) < n and self._sobol_next < len(self._sobol):
            need = n - len(out)
            raw = self._sobol[self._sobol_next : self._sobol_next + 4 * need]
            good = np.flatnonzero(valid_positions(self.problem, raw))[:need]
            consumed = int(good[-1]) + 1 if len(good) == need else len(raw)
            self._sobol_next += consumed
            self.sobol_used += consumed
            out.extend(raw[i] for i in good)
        return out

    def _neighbour_lists(
        self, cands: np.ndarray, allowed: np.ndarray | None = None, chain: bool = True, k: int | None = None
    ) -> list[list[int]]:
        """For candidate j, its k nearest earlier vertices: existing ones (only `allowed` ones if
        given) and, with `chain`, the candidates before it (which get indices n, n + 1, ...)."""
        n = self.n_vertices
        pts = np.vstack([self.points, cands])
        k = self.k if k is None else k
        kk = min(len(pts), k + len(cands) + (0 if allowed is None else n))
        _, idx = cKDTree(pts).query(cands, k=kk)
        idx = np.asarray(idx).reshape(len(cands), -1)
        ok_existing = np.ones(n, dtype=bool) if allowed is None else allowed
        out = []
        for j in range(len(cands)):
            row = idx[j][idx[j] < len(pts)]
            later = (row < n + j) if chain else np.zeros(len(row), dtype=bool)
            keep = np.where(row < n, ok_existing[np.minimum(row, n - 1)], later)
            out.append([int(u) for u in row[keep][:k]])
        return out

    def _edge_records(self, starts: np.ndarray, ends: np.ndarray) -> list:
        if len(starts) == 0:
            return []
        t0 = time.perf_counter()
        recs = self.problem.edge_records(np.asarray(starts), np.asarray(ends))
        self.edge_evaluations += len(starts)
        self.seconds += time.perf_counter() - t0
        return recs

    def _commit(self, cands: list[np.ndarray], nbrs: list[list[int]], target: float) -> int:
        """Compute every candidate's edges in one batch, then add candidates in order until the
        coverage reaches `target`; returns how many were added (the rest stay pending)."""
        n = self.n_vertices
        pts = np.vstack([self.points, np.array(cands)])
        a = [pts[u] for j, lst in enumerate(nbrs) for u in lst]
        b = [cands[j] for j, lst in enumerate(nbrs) for _ in lst]
        recs = self._edge_records(np.array(a).reshape(-1, 3), np.array(b).reshape(-1, 3))
        pos = 0
        for j, lst in enumerate(nbrs):
            rs = recs[pos : pos + len(lst)]
            pos += len(lst)
            v = self._add_vertex(cands[j], lst, rs)
            assert v == n + j
            if self.coverage() >= target:
                self._pending = list(cands[j + 1 :]) + self._pending
                return j + 1
        return len(cands)

    def grow_sobol(
        self, target: float, stall_samples: int = 64, stall_gain: float = 0.005, should_stop=None
    ) -> str:
        """Add Sobol samples until coverage >= target; 'reached', 'stalled' (recent samples added less
        than `stall_gain`), 'exhausted' (max_samples used) or 'stopped'."""
        history: list[tuple[int, float]] = [(self.n_vertices, self.coverage())]
        while self.coverage() < target:
            if should_stop is not None and should_stop():
                return "stopped"
            # Small batches while the roadmap is small: samples computed ahead are wasted at the end.
            cands = self._next_samples(int(np.clip(self.n_vertices // 2, 4, self.batch)))
            if not cands:
                return "exhausted"
            nbrs = self._neighbour_lists(np.array(cands))
            self._commit(cands, nbrs, target)
            history.append((self.n_vertices, self.coverage()))
            old = [c for nv, c in history if nv <= self.n_vertices - stall_samples]
            if old and self.coverage() - old[-1] < stall_gain and self.coverage() < target:
                return "stalled"
        return "reached"

    # -- AddMissingView ----------------------------------------------------------------------------
    def _near_triangle(self, tri: int, tries: int = 24) -> np.ndarray | None:
        """A random valid position facing triangle `tri`, within the camera's reach of it."""
        s = self.problem.structure
        settings = self.problem.settings
        corners = s.vertices[s.faces[tri]]
        c = corners.mean(axis=0)
        nrm = np.cross(corners[1] - corners[0], corners[2] - corners[0])
        nrm /= max(float(np.linalg.norm(nrm)), 1e-12)
        sign = self.rng.choice([-1.0, 1.0], size=tries)[:, None]
        jitter = self.rng.normal(size=(tries, 3)) * 0.6
        d = sign * nrm[None] + jitter
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        dist = self.rng.uniform(
            settings.safety_buffer + 0.3,
            max(settings.safety_buffer + 0.6, 0.6 * settings.far),
            size=(tries, 1),
        )
        cand = c[None] + dist * d
        inside = np.all((cand >= self.lo) & (cand <= self.hi), axis=1)
        cand = cand[inside]
        if len(cand) == 0:
            return None
        ok = valid_positions(self.problem, cand)
        return cand[np.argmax(ok)] if ok.any() else None

    def grow_missing(
        self,
        target: float,
        attempts: int,
        prefer: np.ndarray | None = None,
        group: int = 8,
        should_stop=None,
    ) -> bool:
        """AddMissingView until coverage >= target or `attempts` triangles were tried; True if reached.

        Each attempt picks a random unobserved, untried triangle (those in `prefer` first, e.g. the
        reachable mask), a random valid vertex near it joined to its k nearest vertices connected to
        q0; the vertex is kept if its edges see something new. Attempts are batched `group` at a
        time (one parallel edge computation), then decided in order.
        """
        used = 0
        while self.coverage() < target and used < attempts:
            if should_stop is not None and should_stop():
                return False
            obs = self.observed()
            pool = ~obs
            if self.tried:
                pool[list(self.tried)] = False
            if prefer is not None and (pool & prefer).any():
                pool &= prefer
            ids = np.flatnonzero(pool)
            if len(ids) == 0:
                return False
            picks = self.rng.choice(ids, size=min(group, attempts - used, len(ids)), replace=False)
            used += len(picks)
            self.missing_attempts += len(picks)
            self.tried.update(int(t) for t in picks)
            cands = [p for p in (self._near_triangle(int(t)) for t in picks) if p is not None]
            if not cands:
                continue
            root = self._find(0)
            in_root = np.array([self._find(v) == root for v in range(self.n_vertices)])
            nbrs = self._neighbour_lists(np.array(cands), allowed=in_root, chain=False, k=self.k_missing)
            a = [self.points[u] for lst in nbrs for u in lst]
            b = [cands[j] for j, lst in enumerate(nbrs) for _ in lst]
            recs = iter(self._edge_records(np.array(a).reshape(-1, 3), np.array(b).reshape(-1, 3)))
            for j, own in enumerate(nbrs):
                rs = [next(recs) for _ in own]
                obs = self.observed()
                new = any(not r.collides and not obs[r.visible].all() for r in rs)
                if new:
                    self._add_vertex(cands[j], own, rs)
                    if self.coverage() >= target:
                        return True
        return self.coverage() >= target

    def grow(
        self,
        f: float,
        epsilon: float,
        attempts: int,
        prefer: np.ndarray | None = None,
        should_stop=None,
        stall_samples: int = 64,
        stall_gain: float = 0.005,
    ) -> GrowReport:
        """Grow until the edges connected to q0 observe f: Sobol samples to within epsilon of f (or
        until the last `stall_samples` samples added less than `stall_gain`), then AddMissingView."""
        state = self.grow_sobol(max(f - epsilon, 0.0), stall_samples, stall_gain, should_stop)
        if state == "stopped":
            return GrowReport(False, self.sobol_used, self.missing_attempts, "stopped")
        if self.coverage() < f:
            self.grow_missing(f, attempts, prefer, should_stop=should_stop)
            if should_stop is not None and should_stop() and self.coverage() < f:
                return GrowReport(False, self.sobol_used, self.missing_attempts, "stopped")
            if self.coverage() < f:
                return GrowReport(
                    False,
                    self.sobol_used,
                    self.missing_attempts,
                    f"f={f:.4g} unreachable: the roadmap observed {self.coverage():.4f} of the area after "
                    f"{self.sobol_used} Sobol samples (Sobol phase {state}) and {self.missing_attempts} "
                    "AddMissingView attempts",
                )
        return GrowReport(True, self.sobol_used, self.missing_attempts)

    # -- the IP's view ---------------------------------------------------------------------------
    def tour_graph(self, w_trans: float, w_rot: float, turn_cost: float) -> tuple[TourGraph, np.ndarray]:
        """The component of q0 as a TourGraph (root 0) and the roadmap vertex index of each vertex."""
        root = self._find(0)
        comp = np.array([self._find(v) == root for v in range(self.n_vertices)])
        keep = np.flatnonzero(comp)
        remap = np.full(self.n_vertices, -1)
        remap[keep] = np.arange(len(keep))
        e = np.array(self.edges, dtype=np.int64).reshape(-1, 2)
        use = np.flatnonzero(comp[e[:, 0]] & comp[e[:, 1]]) if len(e) else np.zeros(0, dtype=np.int64)
        lengths = np.array(self.lengths)[use] if len(use) else np.zeros(0)
        graph = TourGraph(
            positions=self.points[keep],
            edges=remap[e[use]] if len(use) else np.zeros((0, 2), dtype=np.int64),
            costs=w_trans * lengths + w_rot * turn_cost,
            visible=[self.visible[i] for i in use],
            root=int(remap[0]),
        )
        return graph, keep


def shortcut_walk(problem, graph: TourGraph, seq: list[int]) -> np.ndarray:
    """Straighten the Euler tour without losing any observation: drop an interior waypoint b of
    a -> b -> c when the triangles seen on a-b and b-c are all seen elsewhere on the walk and the
    straight a-c is collision-free (its own observations only add). Greedy by energy saved; a spur
    a -> b -> a whose edge is redundant disappears entirely. Keeps start and end at the root."""
    from mocpp_app.energy import path_energy

    edge_of = {}
    for i, (a, b) in enumerate(graph.edges):
        edge_of[(int(a), int(b))] = edge_of[(int(b), int(a))] = i
    pts = [graph.positions[v] for v in seq]
    vis: list[np.ndarray] = [graph.visible[edge_of[(a, b)]] for a, b in zip(seq[:-1], seq[1:])]
    count = np.zeros(problem.structure.triangles, dtype=np.int64)
    for v in vis:
        count[v] += 1
    s = problem.settings

    def energy(window: list[np.ndarray]) -> float:
        return path_energy(np.array(window), s.w_trans, s.w_rot)

    improved = True
    while improved and len(pts) > 3:
        improved = False
        cands = []
        for i in range(1, len(pts) - 1):
            inside = np.concatenate([vis[i - 1], vis[i]])
            if len(inside):
                need = np.bincount(inside, minlength=0)
                ids = np.flatnonzero(need)
                if np.any(count[ids] <= need[ids]):
                    continue
            lo, hi = max(i - 2, 0), min(i + 3, len(pts))
            before = energy(pts[lo:hi])
            window = pts[lo:i] + pts[i + 1 : hi]
            spur = np.allclose(pts[i - 1], pts[i + 1])
            if spur:
                window = pts[lo:i] + pts[i + 2 : hi]
            saved = before - energy(window)
            if saved > 1e-9:
                cands.append((saved, i, spur))
        if not cands:
            break
        cands.sort(key=lambda t: -t[0])
        a = np.array([pts[i - 1] for _, i, sp in cands if not sp]).reshape(-1, 3)
        c = np.array([pts[i + 1] for _, i, sp in cands if not sp]).reshape(-1, 3)
        clear = iter(problem.distance.segments_clear(a, c, s.safety_buffer) if len(a) else [])
        ok = {i: (True if sp else bool(next(clear))) for _, i, sp in cands}
        for _, i, spur in cands:
            if not ok[i] or (spur and (i + 1 >= len(pts) - 1)):
                continue
            for v in (vis[i - 1], vis[i]):
                count[v] -= 1
            if spur:  # a -> b -> a: drop b and the second a
                del pts[i : i + 2]
                del vis[i - 1 : i + 1]
            else:
                del pts[i]
                vis[i - 1 : i + 1] = [np.zeros(0, dtype=np.int64)]  # the new edge: counted as seeing nothing
            improved = True
            break  # indices moved: re-rank
    return np.array(pts)


def _hypervolume(problem, front: np.ndarray) -> float:
    """The front's hypervolume at the structure's reference point (0 if that is unavailable)."""
    try:
        from mocpp_app.analysis.hypervolume import hypervolume, reference_point
    except ImportError:  # pragma: no cover - analysis package missing
        return 0.0
    return float(hypervolume(front, reference_point(problem)))


class SamplingPlanner(Planner):
    name = "sampling"
    label = "Sampling-based roadmap + integer program (Englot & Hover)"
    params = (
        Param("f", (), "coverage targets, comma separated (default: f_count values in [0.1, f_max])"),
        Param("f_max", 0.0, "largest coverage target (0: the structure's reachable coverage)", 0.0, 1.0),
        Param("f_count", 11, "number of evenly spaced targets when f is not given", 1, 101),
        Param("starts", 20, "number of random start configurations", 1, 1000),
        Param("start", (), "one start position x,y,z instead of random starts"),
        Param("k", 8, "roadmap: each sample joins this many nearest neighbours", 1, 64),
        Param("k_missing", 4, "AddMissingView: a new view joins this many nearest vertices", 1, 64),
        Param("epsilon", 0.05, "switch to AddMissingView within this of f", 0.0, 1.0),
        Param("stall_gain", 0.005, "also switch when 64 Sobol samples add less coverage than this", 0.0, 1.0),
        Param(
            "missing_attempts", 120, "AddMissingView triangles tried per target before giving up", 0, 100000
        ),
        Param("max_samples", 8192, "Sobol samples per start before giving up", 16, 1 << 20),
        Param("batch", 32, "samples whose edges are computed together (parallel)", 1, 4096),
        Param("turn_cost", 0.5, "IP turn-cost estimate per traversal, in units of w_rot", 0.0, 2.0),
        Param("shortcut", True, "drop waypoints whose edges only see what the rest of the walk sees"),
        Param("ip_time_limit", 10.0, "seconds per integer program (best walk kept)", 0.5, 3600.0),
    )
    progress_properties = ("generation", "evaluations", "hypervolume", "fraction")
    needs_grid = False  # samples the padded box itself

    def targets(self, problem, params: dict[str, Any]) -> tuple[tuple[float, ...], float | None]:
        """The sorted f values and the reachable estimate (when it was needed for f_max)."""
        reach = None
        if params["f"]:
            fs = tuple(sorted(float(v) for v in params["f"]))
            if fs[0] <= 0.0 or fs[-1] > 1.0:
                raise MocppError("coverage targets f must lie in (0, 1]")
            return fs, reach
        f_max = float(params["f_max"])
        if f_max <= 0.0:
            from mocpp_app.geometry.reachable import reachable_coverage

            reach, _ = reachable_coverage(problem)
            f_max = reach
        return sweep_values(f_max, int(params["f_count"])), reach

    def solve(
        self,
        problem,
        params: dict[str, Any],
        seed: int,
        termination: Termination,
        callback: ProgressCallback | None = None,
    ) -> PlannerResult:
        """One plan per (start, f): per start a roadmap grown through the sorted targets, an IP per f."""
        t0 = time.monotonic()
        params = dict(params)
        fs, reach = self.targets(problem, params)
        prefer = None
        if reach is not None:
            from mocpp_app.geometry.reachable import reachable_coverage

            prefer = reachable_coverage(problem)[1]
        if params["start"]:
            if len(params["start"]) != 3:
                raise MocppError("start must be three numbers x,y,z")
            q = np.array(params["start"], dtype=np.float64)
            if not valid_positions(problem, q[None])[0]:
                at = ", ".join(f"{v:g}" for v in q)
                raise MocppError(f"start ({at}) is below the base, inside or within the safety buffer")
            starts = [q]
        else:
            starts = [None] * int(params["starts"])
        total = len(starts) * len(fs)
        plans: list[PlanRecord] = []
        history: list[Progress] = []
        reports: list[dict[str, Any]] = []
        cancelled = False
        evaluations = 0
        s = problem.settings

        def stop() -> bool:
            return termination.should_stop(len(plans), evaluations)

        for si, q0 in enumerate(starts):
            if stop():
                cancelled = termination.cancel.is_set()
                break
            sub_seed = int(np.random.SeedSequence([int(seed), si]).generate_state(1)[0])
            if q0 is None:
                q0 = random_start(problem, np.random.default_rng(sub_seed))
            roadmap = Roadmap(
                problem,
                q0,
                sub_seed,
                params["k"],
                params["batch"],
                params["max_samples"],
                params["k_missing"],
            )
            for f in fs:
                if stop():
                    cancelled = termination.cancel.is_set()
                    break
                tg = time.perf_counter()
                grown = roadmap.grow(
                    f,
                    params["epsilon"],
                    params["missing_attempts"],
                    prefer,
                    stop,
                    stall_gain=params["stall_gain"],
                )
                if grown.message == "stopped":
                    cancelled = termination.cancel.is_set()
                    break
                grow_s = time.perf_counter() - tg
                graph, _ = roadmap.tour_graph(s.w_trans, s.w_rot, params["turn_cost"])
                sol = solve_tour(graph, params["ip_time_limit"])
                seq = euler_tour(graph.positions, graph.edges, sol.counts, graph.root)
                pts = graph.positions[seq]
                if params["shortcut"]:
                    pts = shortcut_walk(problem, graph, seq)
                ev = problem.evaluate(pts)
                evaluations += 1
                plans.append(PlanRecord(pts, None, ev.coverage_score, ev.energy, ev.collisions))
                achieved = 1.0 - ev.coverage_score
                reports.append(
                    {
                        "start": si,
                        "q0": [round(float(v), 4) for v in q0],
                        "f": f,
                        "reachable": grown.reached,
                        "message": grown.message,
                        "roadmap_coverage": round(roadmap.coverage(), 6),
                        "achieved_coverage": round(achieved, 6),
                        "energy": round(ev.energy, 6),
                        "waypoints": len(pts),
                        "roadmap_vertices": roadmap.n_vertices,
                        "roadmap_edges": len(roadmap.edges),
                        "component_vertices": graph.n_vertices,
                        "component_edges": len(graph.edges),
                        "sobol_samples": grown.sobol_samples,
                        "missing_attempts": grown.missing_attempts,
                        "edge_evaluations": roadmap.edge_evaluations,
                        "roadmap_s": round(grow_s, 3),
                        "ip_variables": sol.variables,
                        "ip_constraints": sol.constraints,
                        "ip_cover_rows": sol.cover_rows,
                        "ip_triangles": sol.triangles,
                        "ip_rounds": sol.rounds,
                        "ip_cuts": sol.cuts,
                        "ip_optimal": sol.optimal,
                        "ip_status": sol.status,
                        "ip_s": round(sol.seconds, 3),
                        "solve_s": round(time.perf_counter() - tg, 3),
                    }
                )
                history.append(self._progress(problem, plans, evaluations, t0, total, reports[-1]))
                if callback is not None:
                    callback(history[-1])
            else:
                continue
            break
        return PlannerResult(
            planner=self.name,
            params=params,
            seed=seed,
            plans=plans,
            history=history,
            evaluations=evaluations,
            runtime_s=time.monotonic() - t0,
            cancelled=cancelled,
            extra={
                "f": list(fs),
                "reachable_coverage": None if reach is None else round(reach, 6),
                "per_f": reports,
                "unreachable": [r["message"] for r in reports if not r["reachable"]],
            },
        )

    @staticmethod
    def _progress(problem, plans, evaluations, t0, total, report) -> Progress:
        obj = np.array([p.objectives for p in plans], dtype=float).reshape(-1, 2)
        import moocore

        nd = np.asarray(moocore.is_nondominated(obj), dtype=bool)
        front = obj[nd]
        msg = (
            f"start {report['start']} f={report['f']:.3f}: coverage {report['achieved_coverage']:.4f}, "
            f"energy {report['energy']:.2f}"
        )
        if not report["reachable"]:
            msg += " (f unreachable)"
        return Progress(
            generation=len(plans),
            evaluations=evaluations,
            elapsed_s=time.monotonic() - t0,
            population=obj,
            front=front,
            hypervolume=_hypervolume(problem, front),
            fraction=len(plans) / total if total else 1.0,
            message=msg,
            plans=tuple(p for p, keep in zip(plans, nd) if keep),
        )
