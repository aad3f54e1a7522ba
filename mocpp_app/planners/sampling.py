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
observes (planners/tour_ip.py), and its Euler tour is scored with the real energy model. The tour
runs through random roadmap vertices, so it zig-zags; with `refine` (the default) each plan is then
straightened by the project's local search (planners/refine.py: coverage score no worse, energy
lower, re-scored by the coverage engine) within a per-start evaluation budget.

f values are processed in increasing order on one growing roadmap per start: the roadmap for f_i is
exactly the prefix the sequential algorithm would have built (samples computed ahead in a batch stay
pending), so the sweep costs about one roadmap instead of eleven.

Starts are independent and depend only on (seed, start index): they run in turn, in `parallel` spawned
processes, or as Dask tasks (planners/sampling_dask.py), with the same plans. That needs a
deterministic IP: CBC runs on one thread with a node limit per solve (`ip_max_nodes`); the wall-time
limit (`ip_time_limit`) is only a backstop, and a plan it cut short says so (`ip_time_limited`).
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial import cKDTree
from scipy.stats import qmc

from mocpp_app.coverage.reachable import ReachableCancelled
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
        tries_per_triangle: int = 4,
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
        self.sobol_used = 0  # Sobol points drawn up to the last sample added (valid or not)
        self._pending: list[tuple[int, np.ndarray]] = []  # (Sobol index, point) computed ahead
        self._tries = np.zeros(len(self.areas), dtype=np.int32)  # AddMissingView aims per triangle
        self.tries_per_triangle = int(tries_per_triangle)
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
    def _next_samples(self, n: int) -> list[tuple[int, np.ndarray]]:
        """The next `n` valid Sobol samples with their Sobol indices (pending ones first)."""
        out = self._pending[:n]
        self._pending = self._pending[n:]
        while len(out) < n and self._sobol_next < len(self._sobol):
            need = n - len(out)
            raw = self._sobol[self._sobol_next : self._sobol_next + 4 * need]
            good = np.flatnonzero(valid_positions(self.problem, raw))[:need]
            consumed = int(good[-1]) + 1 if len(good) == need else len(raw)
            out.extend((self._sobol_next + int(i), raw[i]) for i in good)
            self._sobol_next += consumed
        return out

    def _ahead(self) -> int:
        """Sobol samples whose edges are computed together. Samples computed ahead of the target are
        wasted, so only a pool of several coverage workers gets a batch (growing with the roadmap, up
        to `batch`); one engine in this process (a parallel start) computes each sample when needed.
        The roadmap, and so the plan, is the same either way."""
        if getattr(self.problem.visibility, "workers", 1) <= 1:
            return 1
        return int(np.clip(self.n_vertices // 2, 4, self.batch))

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

    def _commit(self, cands: list[tuple[int, np.ndarray]], nbrs: list[list[int]], done) -> bool:
        """Compute every candidate's edges in one batch, then add candidates in order until
        `done()` (checked after each); the rest stay pending. True when `done()` stopped it."""
        n = self.n_vertices
        points = [p for _, p in cands]
        pts = np.vstack([self.points, np.array(points)])
        a = [pts[u] for j, lst in enumerate(nbrs) for u in lst]
        b = [points[j] for j, lst in enumerate(nbrs) for _ in lst]
        recs = self._edge_records(np.array(a).reshape(-1, 3), np.array(b).reshape(-1, 3))
        pos = 0
        for j, lst in enumerate(nbrs):
            rs = recs[pos : pos + len(lst)]
            pos += len(lst)
            v = self._add_vertex(points[j], lst, rs)
            assert v == n + j
            self.sobol_used = cands[j][0] + 1
            if done():
                self._pending = list(cands[j + 1 :]) + self._pending
                return True
        return False

    def grow_sobol(
        self, target: float, stall_samples: int = 64, stall_gain: float = 0.005, should_stop=None
    ) -> str:
        """Add Sobol samples until coverage >= target; 'reached', 'stalled' (the last `stall_samples`
        samples added less than `stall_gain`), 'exhausted' (max_samples used) or 'stopped'. Both tests
        run after every sample, so the result does not depend on how many are computed together."""
        n0 = self.n_vertices
        history = [self.coverage()]  # coverage after n0, n0 + 1, ... vertices

        def done() -> bool:
            cov = self.coverage()
            history.append(cov)
            k = self.n_vertices - n0
            return cov >= target or (k >= stall_samples and cov - history[k - stall_samples] < stall_gain)

        while self.coverage() < target:
            if should_stop is not None and should_stop():
                return "stopped"
            cands = self._next_samples(self._ahead())
            if not cands:
                return "exhausted"
            nbrs = self._neighbour_lists(np.array([p for _, p in cands]))
            if self._commit(cands, nbrs, done) and self.coverage() < target:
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
            max(settings.safety_buffer + 0.6, 0.6 * settings.camera_far),
            size=(tries, 1),
        )
        cand = c[None] + dist * d
        inside = np.all((cand >= self.lo) & (cand <= self.hi), axis=1)
        cand = cand[inside]
        if len(cand) == 0:
            return None
        ok = valid_positions(self.problem, cand)
        return cand[np.argmax(ok)] if ok.any() else None

    def _witness_pair(self, tri: int, reach, attempt: int) -> list[np.ndarray] | None:
        """Two vertices 2 x snapshot_spacing apart centred on a waypoint that sees `tri`, along the
        direction whose edge gives the camera the heading it sees `tri` with (the edge's middle
        snapshot is that waypoint's view). Later attempts use other witnesses, then jitter."""
        from mocpp_app.coverage.reachable import waypoint_views

        wit = reach.witnesses[tri]
        wit = wit[wit >= 0]
        if len(wit) == 0:
            return None
        w = self.problem.grid.points[int(wit[attempt % len(wit)])].copy()
        if attempt >= len(wit):
            w = w + self.rng.normal(size=3) * 0.5
        s = self.problem.structure
        c = s.vertices[s.faces[tri]].mean(axis=0)
        best, look = -np.inf, None
        for views in waypoint_views(self.problem, w[None], reach.stats.get("headings", 8)):
            cam = views.camera
            d = c - views.eyes
            z = np.einsum("vj,vj->v", d, views.forward)
            x = np.abs(np.einsum("vj,vj->v", d, views.right))
            y = np.abs(np.einsum("vj,vj->v", d, views.up))
            t = cam.tan_half_fov
            ok = (z > cam.near) & (z < cam.far) & (x <= t * z) & (y <= t * z)
            score = np.where(ok, z / np.maximum(np.linalg.norm(d, axis=1), 1e-12), -np.inf)
            k = int(np.argmax(score))
            if score[k] > best:
                # the horizontal look direction: forward for the horizontal camera, up for the down one
                best, look = score[k], views.forward[k] if cam.pitch_deg > -89.999 else views.up[k]
        if look is None:
            return None
        e = np.array([-look[1], look[0], 0.0])
        e /= max(float(np.linalg.norm(e)), 1e-12)
        h = self.problem.settings.snapshot_spacing
        return [w - h * e, w + h * e]

    def _pool(self, reach) -> np.ndarray:
        """Triangles AddMissingView may still aim at: unobserved, reachable (when known) and tried
        fewer than `tries_per_triangle` times."""
        pool = ~self.observed() & (self._tries < self.tries_per_triangle)
        if reach is not None:
            pool &= reach.mask
        return pool

    def grow_missing(self, target: float, attempts: int, reach=None, group: int = 8, should_stop=None) -> str:
        """AddMissingView until coverage >= target: 'reached', 'exhausted' (no unobserved reachable
        triangle left to try), 'budget' (`attempts` used; 0 = no budget) or 'stopped'.

        Each attempt picks an unobserved, reachable triangle (area-weighted, so large gaps first)
        and adds, at a waypoint known to see it (reach.witnesses), a short edge with the heading that
        sees it, joined to the k_missing nearest vertices connected to q0; without a known witness,
        a random valid vertex near the triangle. A new view is kept if its edges see something new
        and it connects. Attempts are batched `group` at a time (one parallel edge computation)."""
        used = 0
        while self.coverage() < target:
            if attempts and used >= attempts:
                return "budget"
            if should_stop is not None and should_stop():
                return "stopped"
            ids = np.flatnonzero(self._pool(reach))
            if len(ids) == 0:
                return "exhausted"
            weight = self.areas[ids] / self.areas[ids].sum()
            size = min(group, len(ids), attempts - used if attempts else group)
            picks = self.rng.choice(ids, size=size, replace=False, p=weight)
            used += len(picks)
            self.missing_attempts += len(picks)
            cands: list[list[np.ndarray]] = []
            for t in picks:
                t = int(t)
                pair = self._witness_pair(t, reach, int(self._tries[t])) if reach is not None else None
                self._tries[t] += 1
                if pair is not None:
                    ok = valid_positions(self.problem, np.array(pair))
                    pair = pair if ok.all() else [pair[0]] if ok[0] else [pair[1]] if ok[1] else None
                if pair is None:
                    near = self._near_triangle(t)
                    pair = None if near is None else [near]
                if pair is not None:
                    cands.append(pair)
            if not cands:
                continue
            root = self._find(0)
            in_root = np.array([self._find(v) == root for v in range(self.n_vertices)])
            flat = np.array([p for pair in cands for p in pair])
            nbrs = self._neighbour_lists(flat, allowed=in_root, chain=False, k=self.k_missing)
            a = [self.points[u] for lst in nbrs for u in lst]
            b = [flat[j] for j, lst in enumerate(nbrs) for _ in lst]
            pair_a = [pair[0] for pair in cands if len(pair) == 2]
            pair_b = [pair[1] for pair in cands if len(pair) == 2]
            recs = iter(
                self._edge_records(np.array(a + pair_a).reshape(-1, 3), np.array(b + pair_b).reshape(-1, 3))
            )
            own = [[next(recs) for _ in lst] for lst in nbrs]
            inner = {j: next(recs) for j, pair in enumerate(cands) if len(pair) == 2}
            pos = 0
            for j, pair in enumerate(cands):
                lists, rs = nbrs[pos : pos + len(pair)], own[pos : pos + len(pair)]
                pos += len(pair)
                obs = self.observed()
                all_recs = [r for lst in rs for r in lst] + ([inner[j]] if j in inner else [])
                new = any(not r.collides and not obs[r.visible].all() for r in all_recs)
                joined = [any(not r.collides for r in lst) for lst in rs]
                if len(pair) == 2 and inner[j].collides:  # the pair's own edge is lost: keep one end
                    if not any(joined):
                        continue
                    keep = 0 if joined[0] else 1
                    pair, lists, rs, joined = [pair[keep]], [lists[keep]], [rs[keep]], [True]
                    new = any(not r.collides and not obs[r.visible].all() for r in rs[0])
                if not new or not any(joined):
                    continue
                v1 = self._add_vertex(pair[0], lists[0], rs[0])
                if len(pair) == 2:
                    self._add_vertex(pair[1], [v1, *lists[1]], [inner[j], *rs[1]])
                if self.coverage() >= target:
                    return "reached"
        return "reached"

    def grow(
        self,
        f: float,
        epsilon: float,
        attempts: int,
        reach=None,
        should_stop=None,
        stall_samples: int = 64,
        stall_gain: float = 0.005,
    ) -> GrowReport:
        """Grow until the edges connected to q0 observe f: Sobol samples to within epsilon of f (or
        until the last `stall_samples` samples added less than `stall_gain`), then AddMissingView
        until f or until no reachable, unobserved triangle is left to aim at. An f above the reachable
        coverage (what the grid waypoints see, united with what the roadmap saw) is reported at once."""
        if reach is not None:
            upper = float(self.areas[reach.mask | self.observed()].sum() / self.total_area)
            if f > upper + 1e-12:
                return GrowReport(
                    False,
                    self.sobol_used,
                    self.missing_attempts,
                    f"f={f:.4g} unreachable: above the reachable coverage {upper:.4f} (what both cameras "
                    f"see from every candidate waypoint at every heading, and what the roadmap saw); "
                    f"the roadmap observes {self.coverage():.4f}",
                )
        state = self.grow_sobol(max(f - epsilon, 0.0), stall_samples, stall_gain, should_stop)
        if state == "stopped":
            return GrowReport(False, self.sobol_used, self.missing_attempts, "stopped")
        missing = "not needed"
        if self.coverage() < f:
            missing = self.grow_missing(f, attempts, reach, should_stop=should_stop)
            if missing == "stopped" and self.coverage() < f:
                return GrowReport(False, self.sobol_used, self.missing_attempts, "stopped")
            if self.coverage() < f:
                why = {
                    "exhausted": "every unobserved reachable triangle was aimed at "
                    f"{self.tries_per_triangle} times"
                    if reach is not None
                    else "every unobserved triangle was aimed at",
                    "budget": f"the AddMissingView budget of {attempts} attempts is spent",
                }.get(missing, missing)
                extra = "" if reach is None else f" (reachable coverage {reach.fraction:.4f})"
                return GrowReport(
                    False,
                    self.sobol_used,
                    self.missing_attempts,
                    f"f={f:.4g} unreachable: the roadmap observed {self.coverage():.4f} of the area{extra} "
                    f"after {self.sobol_used} Sobol samples (Sobol phase {state}) and "
                    f"{self.missing_attempts} AddMissingView attempts: {why}",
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


def _reachable(problem, cancel=None):
    from mocpp_app.coverage.reachable import reachable

    return reachable(problem, cancel=cancel)


class _StartRefiner:
    """Refines a start's plans (planners/refine.py) within the start's budget: `refine_evaluations`
    candidate plans shared by its targets in order (each gets an equal share of what is left, and
    what one leaves unused passes on), so the plans depend only on (seed, start); `refine_seconds`
    caps the start's refinement wall time (a safety limit). A tour equal to the last one (the
    roadmap did not change) gets the last refined plan again without spending budget."""

    def __init__(self, problem, params: dict[str, Any], targets: int, stop) -> None:
        self.problem = problem
        self.on = bool(params.get("refine"))
        self.left = int(params.get("refine_evaluations", 0))
        self.deadline = time.monotonic() + float(params.get("refine_seconds", 0.0))
        self.targets = targets
        self.cancel = _StopFlag(stop)
        self.last: tuple[np.ndarray, PlanRecord, dict[str, Any]] | None = None

    def refine(self, fi: int, pts: np.ndarray, tour) -> tuple[PlanRecord, dict[str, Any] | None]:
        """The plan for target `fi` from its tour `pts` (scored `tour`), and what refinement did."""
        from mocpp_app.planners.refine import refine_plan

        plan = PlanRecord(pts, None, tour.coverage_score, tour.energy, tour.collisions)
        if not self.on or len(pts) < 4:  # q0, one waypoint, q0: nothing to straighten
            return plan, None
        if self.last is not None and np.array_equal(self.last[0], pts):
            return self.last[1], {**self.last[2], "reused": True}
        share = self.left // max(1, self.targets - fi)
        left_s = self.deadline - time.monotonic()
        if share < 1 or left_s <= 0 or self.cancel.is_set():
            return plan, None
        closed = ClosedAt(self.problem, pts[0])
        res = refine_plan(closed, pts[1:-1], max_seconds=left_s, max_evaluations=share, cancel=self.cancel)
        self.left -= res.evaluations
        info = res.to_dict()
        if res.energy < tour.energy and res.coverage_score <= tour.coverage_score:
            walk = closed.close(res.waypoints)
            plan = PlanRecord(walk, None, res.coverage_score, res.energy, res.collisions)
        self.last = (pts, plan, info)
        return plan, info


class ClosedAt:
    """The problem as refinement sees a closed walk from q0: a plan is the walk's interior, scored
    with q0 before and after it. refine_plan moves, drops and reorders a path's end points like any
    others; through this view the walk still starts and ends at q0, and every candidate is priced
    and scored with its closing edges."""

    def __init__(self, problem, q0: np.ndarray) -> None:
        self._problem = problem
        self.q0 = np.asarray(q0, dtype=np.float64)

    def close(self, plan) -> np.ndarray:
        """q0, the interior, q0 (consecutive duplicates removed)."""
        inner, _ = self._problem.positions(plan)
        return self._problem.positions(np.vstack([self.q0[None], inner, self.q0[None]]))[0]

    def evaluate(self, plan):
        return self._problem.evaluate(self.close(plan))

    def evaluate_many(self, plans):
        return self._problem.evaluate_many([self.close(p) for p in plans])

    def __getattr__(self, name: str):
        if name.startswith("evaluate"):  # a scoring method this view does not close: refuse, not misprice
            raise AttributeError(f"ClosedAt does not close plans for {name}")
        return getattr(self._problem, name)  # settings, face_areas, cache, positions, ...


class _StopFlag:
    """`stop()` as the event refine_plan polls (is_set)."""

    def __init__(self, stop) -> None:
        self._stop = stop

    def is_set(self) -> bool:
        return bool(self._stop())


def run_start(problem, params: dict[str, Any], fs, seed: int, si: int, q0, reach, stop, on_plan) -> bool:
    """Start `si`: its roadmap grown through the sorted targets `fs`, one plan per f handed to
    `on_plan(si, fi, plan, report)`; False when `stop()` ended it early. Depends only on (seed, si),
    so any process gives the same plans."""
    s = problem.settings
    sub_seed = int(np.random.SeedSequence([int(seed), si]).generate_state(1)[0])
    if q0 is None:
        q0 = random_start(problem, np.random.default_rng(sub_seed))
    roadmap = Roadmap(
        problem, q0, sub_seed, params["k"], params["batch"], params["max_samples"], params["k_missing"]
    )
    visibility = problem.visibility
    last: tuple[int, int, Any] | None = None  # (vertices, edges, solution) of the last IP
    refiner = _StartRefiner(problem, params, len(fs), stop)
    for fi, f in enumerate(fs):
        if stop():
            return False
        tg = time.perf_counter()
        edges0, frames0, cov_s0 = roadmap.edge_evaluations, visibility.frames_rendered, visibility.seconds
        grown = roadmap.grow(
            f, params["epsilon"], params["missing_attempts"], reach, stop, stall_gain=params["stall_gain"]
        )
        if grown.message == "stopped":
            return False
        grow_s = time.perf_counter() - tg
        graph, _ = roadmap.tour_graph(s.w_trans, s.w_rot, params["turn_cost"])
        size = (roadmap.n_vertices, len(roadmap.edges))
        if last is not None and last[:2] == size:
            sol, reused = last[2], True  # the roadmap did not change (e.g. f above the reachable coverage)
        else:
            sol = solve_tour(graph, params["ip_time_limit"], max_nodes=params["ip_max_nodes"] or None)
            reused = False
        last = (*size, sol)
        seq = euler_tour(graph.positions, graph.edges, sol.counts, graph.root)
        pts = graph.positions[seq]
        if params["shortcut"]:
            pts = shortcut_walk(problem, graph, seq)
        tour = problem.evaluate(pts)
        tr, cov_r, frames_r = time.perf_counter(), visibility.seconds, visibility.frames_rendered
        plan, refined = refiner.refine(fi, pts, tour)
        refine_s, refine_cov_s = time.perf_counter() - tr, visibility.seconds - cov_r
        report = {
            "start": si,
            "q0": [round(float(v), 4) for v in q0],
            "f": f,
            "reachable": grown.reached,
            "message": grown.message,
            "roadmap_coverage": round(roadmap.coverage(), 6),
            "achieved_coverage": round(1.0 - plan.coverage_score, 6),
            "energy": round(plan.energy, 6),
            "tour_energy": round(tour.energy, 6),
            "tour_coverage": round(1.0 - tour.coverage_score, 6),
            "waypoints": len(plan.waypoints),
            "tour_waypoints": len(pts),
            "roadmap_vertices": roadmap.n_vertices,
            "roadmap_edges": len(roadmap.edges),
            "component_vertices": graph.n_vertices,
            "component_edges": len(graph.edges),
            "sobol_samples": grown.sobol_samples,
            "missing_attempts": grown.missing_attempts,
            "edge_evaluations": roadmap.edge_evaluations,
            "new_edge_evaluations": roadmap.edge_evaluations - edges0,
            "frames": frames_r - frames0,
            "coverage_s": round(cov_r - cov_s0, 3),
            "roadmap_s": round(grow_s, 3),
            "ip_reused": reused,
            "ip_variables": sol.variables,
            "ip_constraints": sol.constraints,
            "ip_cover_rows": sol.cover_rows,
            "ip_triangles": sol.triangles,
            "ip_rounds": sol.rounds,
            "ip_cuts": sol.cuts,
            "ip_optimal": sol.optimal,
            "ip_time_limited": sol.time_limited,
            "ip_nodes_limited": sol.nodes_limited,
            "ip_status": sol.status,
            "ip_s": 0.0 if reused else round(sol.seconds, 3),
            "ip_cbc_s": 0.0 if reused else round(sol.cbc_seconds, 3),
            "refine": refined,
            "refine_s": round(refine_s, 3),
            "refine_coverage_s": round(refine_cov_s, 3),
            "refine_frames": visibility.frames_rendered - frames_r,
            "solve_s": round(time.perf_counter() - tg, 3),
        }
        on_plan(si, fi, plan, report)
    return True


_start_state: dict[str, Any] = {}


def _start_init(
    structure, settings, engine: str, params, fs, seed: int, reach, queue, cancel, workers: int = 1
) -> None:
    """A start worker: its own problem (one coverage process: the workers are the parallelism)."""
    import atexit

    from mocpp_app.problem import InspectionProblem

    # One render thread per start process: llvmpipe would otherwise start a thread per core in each
    # of them (read when the GL context is made; GPU drivers ignore it).
    os.environ.setdefault("LP_NUM_THREADS", str(max(1, (os.cpu_count() or 1) // max(1, workers))))
    problem = InspectionProblem(structure, settings, engine=engine, workers=1)
    problem.visibility.engine  # noqa: B018 - the GL context now, not inside the first start
    atexit.register(problem.close)
    _start_state.update(
        problem=problem, params=params, fs=fs, seed=seed, reach=reach, queue=queue, cancel=cancel
    )


def _start_job(si: int, q0) -> bool:
    st = _start_state
    queue = st["queue"]

    def on_plan(si_: int, fi: int, plan: PlanRecord, report: dict[str, Any]) -> None:
        queue.put((si_, fi, plan, report))

    return run_start(
        st["problem"], st["params"], st["fs"], st["seed"], si, q0, st["reach"], st["cancel"].is_set, on_plan
    )


def _run_parallel(problem, params, fs, seed, starts, reach, workers: int, stop, on_plan) -> bool:
    """Run the starts in `workers` spawned processes; plans come back through a queue as they are
    made (one progress stream). Returns True when cancelled."""
    import multiprocessing
    import queue as queue_mod
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    ctx = multiprocessing.get_context("spawn")  # never fork a process holding a GL context
    q = ctx.Queue()
    cancel = ctx.Event()
    args = (
        problem.structure,
        problem.settings,
        problem.visibility.engine_name,
        params,
        fs,
        seed,
        reach,
        q,
        cancel,
        workers,
    )
    cancelled = False
    with ProcessPoolExecutor(workers, ctx, _start_init, args) as pool:
        pending = {pool.submit(_start_job, si, q0) for si, q0 in enumerate(starts)}
        while True:
            try:
                while True:
                    on_plan(*q.get(timeout=0.2))
            except queue_mod.Empty:
                pass
            if stop() and not cancelled:
                cancelled = True
                cancel.set()
                for fut in pending:
                    fut.cancel()
            if not pending:
                break
            finished, pending = wait(pending, timeout=0.0, return_when=FIRST_COMPLETED)
            for fut in finished:
                if not fut.cancelled():
                    fut.result()  # a worker's error is this run's error
        while True:  # plans sent just before the last job ended
            try:
                on_plan(*q.get(timeout=0.2))
            except queue_mod.Empty:
                break
    return cancelled


def _hypervolume(problem, front: np.ndarray) -> float:
    """The front's hypervolume at the structure's reference point (0 if that is unavailable)."""
    try:
        from mocpp_app.indicators import hypervolume
        from mocpp_app.planners.reference import reference_point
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
            "missing_attempts",
            0,
            "AddMissingView attempts per target before giving up (0: until no reachable triangle is left)",
            0,
            1000000,
        ),
        Param("max_samples", 8192, "Sobol samples per start before giving up", 16, 1 << 20),
        Param("batch", 32, "samples whose edges are computed together (parallel)", 1, 4096),
        Param("turn_cost", 0.5, "IP turn-cost estimate per traversal, in units of w_rot", 0.0, 2.0),
        Param("shortcut", True, "drop waypoints whose edges only see what the rest of the walk sees"),
        Param(
            "refine",
            True,
            "refine each plan with the local search (lower energy, coverage score no worse, re-scored "
            "by the coverage engine)",
        ),
        Param(
            "refine_evaluations",
            400,
            "candidate plans the refinement scores per start, shared by its targets (deterministic)",
            0,
            1_000_000,
        ),
        Param("refine_seconds", 600.0, "wall-time cap of a start's refinement (a safety limit)", 0.0, 3600.0),
        Param(
            "ip_max_nodes",
            2000,
            "branch-and-bound nodes per CBC solve (0: no limit); with one CBC thread this keeps the plans "
            "independent of machine load",
            0,
            1 << 30,
        ),
        Param(
            "ip_time_limit",
            120.0,
            "CPU seconds per integer program (CBC's included), a backstop (best walk kept; a walk it cut "
            "short may depend on load)",
            0.5,
            3600.0,
        ),
        Param(
            "reachable",
            True,
            "compare f with the structure's reachable coverage and aim AddMissingView at reachable "
            "triangles (computed once per structure and model, cached on disk)",
        ),
        Param("parallel", 0, "processes running starts in parallel (0: one per core, 1: in turn)", 0, 64),
    )
    progress_properties = ("generation", "evaluations", "hypervolume", "fraction")
    needs_grid = False  # samples the padded box itself

    def targets(self, problem, params: dict[str, Any], reach=None) -> tuple[float, ...]:
        """The sorted f values (f_max 0: the structure's reachable coverage)."""
        if params["f"]:
            fs = tuple(sorted(float(v) for v in params["f"]))
            if fs[0] <= 0.0 or fs[-1] > 1.0:
                raise MocppError("coverage targets f must lie in (0, 1]")
            return fs
        f_max = float(params["f_max"])
        if f_max <= 0.0:
            f_max = reach.fraction if reach is not None else _reachable(problem).fraction
        return sweep_values(f_max, int(params["f_count"]))

    def solve(
        self,
        problem,
        params: dict[str, Any],
        seed: int,
        termination: Termination,
        callback: ProgressCallback | None = None,
    ) -> PlannerResult:
        """One plan per (start, f): per start a roadmap grown through the sorted targets, an IP per f.
        Starts are independent (each has its own seed): with `parallel` > 1 they run in that many
        worker processes, with the same plans as one after another."""
        from mocpp_app.planners.sampling_dask import connect, dask_address, run_dask

        t0 = time.monotonic()
        params = dict(params)
        if params["start"]:
            if len(params["start"]) != 3:
                raise MocppError("start must be three numbers x,y,z")
            q = np.array(params["start"], dtype=np.float64)
            if not valid_positions(problem, q[None])[0]:
                raise MocppError(f"start {tuple(q)} is below the base, inside or within the safety buffer")
            starts: list[np.ndarray | None] = [q]
        else:
            starts = [None] * int(params["starts"])
        if params["f"]:
            self.targets(problem, params)  # a bad target is refused before anything long starts
        address = dask_address()
        client = connect(address) if address is not None else None  # before the long work: fail fast
        try:
            needed = params["reachable"] or float(params["f_max"]) <= 0.0
            reach = _reachable(problem, termination.cancel) if needed else None
            fs = self.targets(problem, params, reach)
        except ReachableCancelled:  # stopped while the reachable coverage was computed: no plans yet
            if client is not None:
                client.close()
            return PlannerResult(
                planner=self.name,
                params=params,
                seed=seed,
                plans=[],
                history=[],
                evaluations=0,
                runtime_s=time.monotonic() - t0,
                cancelled=True,
                extra={"stopped": "during the reachable coverage, before any start"},
            )
        except BaseException:
            if client is not None:
                client.close()
            raise
        use = reach if params["reachable"] else None
        total = len(starts) * len(fs)
        done: dict[tuple[int, int], tuple[PlanRecord, dict[str, Any]]] = {}
        history: list[Progress] = []
        cancelled = False

        def stop() -> bool:
            return termination.should_stop(len(done), len(done))

        def on_plan(si: int, fi: int, plan: PlanRecord, report: dict[str, Any]) -> None:
            done[(si, fi)] = (plan, report)
            ordered = [done[k] for k in sorted(done)]
            history.append(self._progress(problem, [p for p, _ in ordered], len(done), t0, total, report))
            if callback is not None:
                callback(history[-1])

        workers = int(params["parallel"]) or min(len(starts), os.cpu_count() or 1)
        workers = max(1, min(workers, len(starts)))
        if address is not None:
            cancelled = run_dask(problem, params, fs, seed, starts, use, client, stop, on_plan, run_start)
        elif workers > 1:
            cancelled = _run_parallel(problem, params, fs, seed, starts, use, workers, stop, on_plan)
        else:
            for si, q0 in enumerate(starts):
                if stop():
                    break
                if not run_start(problem, params, fs, seed, si, q0, use, stop, on_plan):
                    break
            cancelled = termination.cancel.is_set()
        keys = sorted(done)
        plans = [done[k][0] for k in keys]
        reports = [done[k][1] for k in keys]
        return PlannerResult(
            planner=self.name,
            params=params,
            seed=seed,
            plans=plans,
            history=history,
            evaluations=len(plans),
            runtime_s=time.monotonic() - t0,
            cancelled=cancelled,
            extra={
                "f": list(fs),
                "reachable_coverage": None if reach is None else round(reach.fraction, 6),
                "reachable": None if reach is None else reach.stats,
                "parallel": workers,
                "executor": "dask" if address is not None else "processes" if workers > 1 else "in turn",
                "per_f": reports,
                "unreachable": [r["message"] for r in reports if not r["reachable"]],
                **(
                    {"refined": [{"plan": i, **r["refine"]} for i, r in enumerate(reports) if r["refine"]]}
                    if params["refine"]
                    else {}
                ),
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
