"""The inspection problem every planner and the workbench receive (OMPL's ProblemDefinition, pymoo's
Problem): the structure, settings, candidate grid, coverage engine, energy and collision model.

Plans are waypoint sequences, given as grid IDs or as (N, 3) positions. Both objectives are minimised:
coverage_score = 1 - covered_area / total_area, and energy (with collision penalties).

With quality limits (settings max_incidence_deg, max_gsd_mm) a triangle is covered only where a
counting pixel sees it (coverage/views.py): the engines apply them, the edge memo and the score are
unchanged. `gsd_stats` gives a plan's per-triangle best GSD and its area-weighted percentiles.
"""

from __future__ import annotations

import copy
import math
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np

from mocpp_app.coverage.cache import EdgeCache, EdgeRecord, edge_keys
from mocpp_app.coverage.service import VisibilityService
from mocpp_app.energy import path_energy
from mocpp_app.errors import MocppError
from mocpp_app.geometry.distance import MeshDistance
from mocpp_app.geometry.grid import CandidateGrid, build_grid
from mocpp_app.geometry.headings import look_directions, yaw_degrees
from mocpp_app.geometry.structure import Structure
from mocpp_app.settings import ModelSettings

Plan = Sequence[int] | np.ndarray


@dataclass(frozen=True)
class Evaluation:
    """Scores of one plan."""

    coverage_score: float
    energy: float
    collisions: int
    covered: np.ndarray  # (F,) bool: triangles seen by some non-colliding edge
    covered_area: float
    total_area: float
    edge_collides: np.ndarray  # (E,) bool

    @property
    def objectives(self) -> tuple[float, float]:
        return (self.coverage_score, self.energy)

    def to_dict(self) -> dict[str, Any]:
        return {
            "coverage_score": round(self.coverage_score, 6),
            "energy": round(self.energy, 6),
            "collisions": self.collisions,
            "covered_area": round(self.covered_area, 6),
            "total_area": round(self.total_area, 6),
        }


def dedupe_consecutive(points: np.ndarray, ids: np.ndarray | None = None):
    """Drop waypoints equal to their predecessor (a zero-length edge carries no meaning)."""
    if len(points) == 0:
        return points, ids
    keep = np.r_[True, np.any(np.abs(np.diff(points, axis=0)) > 1e-9, axis=1)]
    return points[keep], (None if ids is None else ids[keep])


class InspectionProblem:
    """Structure + settings + grid + coverage engine + energy model; evaluates plans (thread-safe)."""

    def __init__(
        self,
        structure: Structure,
        settings: ModelSettings | None = None,
        engine: str = "auto",
        workers: int = 1,
        cache_bytes: int = 2 * 1024**3,
        proxy: Structure | None = None,
        on_note: Callable[[str], None] | None = None,
    ) -> None:
        """`proxy` (geometry/proxy.py): a decimated copy of `structure` that the cameras see instead
        of it (coverage scores are then the proxy's); grid, distances and collisions stay on
        `structure`, and `full()` scores plans on it. `on_note` gets one-line notes for the operator
        (e.g. a grid that cannot meet the GSD limit)."""
        self.on_note = on_note
        self.structure = structure
        self.settings = settings or ModelSettings()
        self.cache = EdgeCache(cache_bytes)
        self.proxy = proxy
        seen = proxy if proxy is not None else structure
        self.visibility = VisibilityService(
            seen.vertices, seen.faces, self.settings, structure.centre, engine, workers
        )
        self._lock = threading.Lock()
        self._made = (engine, workers, cache_bytes)
        self._full: InspectionProblem | None = None
        self._coarse: dict[int, InspectionProblem | None] = {}
        self.proxy_model: dict[str, Any] | None = None  # calibrate_proxy's fit (None: plain weights)

    # -- model parts -------------------------------------------------------------------------
    @cached_property
    def distance(self) -> MeshDistance:
        return MeshDistance(self.structure)

    @cached_property
    def grid(self) -> CandidateGrid:
        grid = build_grid(self.structure, self.settings, self.distance)
        message = self._gsd_grid_note(grid)
        if message and self.on_note is not None:
            self.on_note(message)
        return grid

    def _gsd_grid_note(self, grid: CandidateGrid) -> str | None:
        """Why the grid cannot meet the GSD limit, and what would, or None: a waypoint images the
        surface at the limit head-on only within `reach` = limit / pixel angle (the best camera)."""
        s = self.settings
        reach = s.gsd_reach()
        if not math.isfinite(reach):
            return None
        limit = f"--max-gsd-mm {s.max_gsd_mm:g} is met head-on only within {reach:.3g} m of the surface"
        if s.buffer >= reach or s.safety_buffer >= reach:
            return (
                f"warning: {limit}, but no candidate waypoint is closer than --buffer {s.buffer:g} m"
                f" and edges closer than --safety-buffer {s.safety_buffer:g} m collide: no plan can"
                f" cover anything; use a --buffer (and --safety-buffer) below {reach:.3g} m, a finer"
                " camera (--resolution, --fov-deg, --cameras) or a coarser limit"
            )
        if grid.count == 0:
            return None
        closest = float(np.min(self.distance.nearest(grid.points, 2.0 * reach + grid.spacing)))
        if closest > reach:
            band = max(reach - s.buffer, 1e-3)
            scaling = s.volume_scaling * (grid.spacing / band) ** 3
            high = ModelSettings.__dataclass_fields__["volume_scaling"].metadata["high"]
            denser = (
                f"--volume-scaling {scaling:.3g} or more (spacing under {band:.3g} m), or "
                if scaling <= high
                else ""
            )
            return (
                f"warning: {limit}, but the closest candidate waypoint is {closest:.3g} m away (grid"
                f" spacing {grid.spacing:.3g} m, --buffer {s.buffer:g} m): try {denser}a smaller --buffer"
                f" (below {reach:.3g} m, with --safety-buffer under it)"
            )
        return None

    @cached_property
    def _ray_scene(self):
        from mocpp_app.geometry.raycast import RayScene

        return RayScene(self.structure.vertices, self.structure.faces)

    def inside_bodies(self, points: np.ndarray) -> np.ndarray:
        """True for points inside a body of a closed outward mesh: along one of the six axis
        directions, the first surface met is a back face. All False for other meshes, which have no
        inside."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        if len(points) == 0 or not self.structure.closed_outward:
            return np.zeros(len(points), dtype=bool)
        dirs = np.vstack([np.eye(3), -np.eye(3)])
        hit = self._ray_scene.first_hits_from(points, dirs)  # (P, 6)
        facing = np.einsum("pdj,dj->pd", self.structure.mesh.face_normals[np.maximum(hit, 0)], dirs)
        return ((hit >= 0) & (facing > 0)).any(axis=1)

    @property
    def collision_penalty(self) -> float:
        return self.settings.collision_factor * self.structure.longest_side

    @cached_property
    def face_areas(self) -> np.ndarray:
        """Area of each triangle coverage is computed on: the structure's, or with a proxy the full
        mesh's area each proxy triangle stands for (geometry/proxy.area_weights), so coverage scores
        on the proxy are fractions of the full mesh's area, spread as on the full mesh."""
        if self.proxy is None:
            return self.structure.face_areas
        from mocpp_app.geometry.proxy import area_weights

        return area_weights(self.structure, self.proxy)

    # -- the proxy path (geometry/proxy.py): plan on a decimated mesh, score on the full one ----------
    def full(self) -> InspectionProblem:
        """This problem scored on the full mesh (itself when there is no proxy): the same settings,
        grid and distances (shared, not rebuilt); its own coverage engine and edge cache."""
        if self.proxy is None:
            return self
        if self._full is None:
            engine, workers, cache_bytes = self._made
            full = InspectionProblem(self.structure, self.settings, engine, workers, cache_bytes)
            full.__dict__["distance"] = self.distance  # cached_property values: shared
            full.__dict__["grid"] = self.grid
            if "_ray_scene" in self.__dict__:
                full.__dict__["_ray_scene"] = self.__dict__["_ray_scene"]
            self._full = full
        return self._full

    # -- a coarse screen (planners/refine.py): the same problem seen through smaller images -------
    def coarse(self, pixels: int) -> InspectionProblem | None:
        """This problem with camera images of about `pixels` a side (ModelSettings.coarse), or None
        when they are that small already: about (resolution / pixels)^2 cheaper per frame, for a
        search that scores many candidates of which most fail and wants to render only the hopeful
        ones at full fidelity. It renders on this problem's workers (a view carries its camera, so
        there is no second pool, and no second copy of the mesh) and shares the grid, distances and
        proxy; it has its own edge memo (a quarter of this one's budget)."""
        pixels = int(pixels)
        if pixels not in self._coarse:
            settings = self.settings.coarse(pixels)
            view = None
            if settings is not None:
                for part in ("distance", "grid", "face_areas"):  # computed once, shared by the copy
                    getattr(self, part)
                view = copy.copy(self)
                view.settings = settings
                view.cache = EdgeCache(self.cache.max_bytes // 4)
                view.visibility = _ScreenVisibility(self.visibility, settings)
                view._lock = threading.Lock()
                view._full, view._coarse = None, {}
                view.screen_trial = {}  # what a screen's user (planners/refine.py) learnt of it here
            with self._lock:  # two threads asking at once share the first one made
                self._coarse.setdefault(pixels, view)
        view = self._coarse[pixels]
        if view is not None:
            view.proxy_model = self.proxy_model  # calibrate_proxy may have run since
        return view

    @cached_property
    def _proxy_pairs(self) -> tuple[np.ndarray, np.ndarray]:
        """(a, b): pairs of proxy triangles sharing an edge (coincident corners welded)."""
        from mocpp_app.geometry.structure import _merged_ids

        f = _merged_ids(self.proxy.vertices)[self.proxy.faces]
        e = np.sort(np.stack([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]], axis=1).reshape(-1, 2), axis=1)
        key = e[:, 0] * (np.int64(f.max()) + 1) + e[:, 1]
        order = np.argsort(key, kind="stable")
        same = np.flatnonzero(key[order][1:] == key[order][:-1])
        return order[same] // 3, order[same + 1] // 3

    def _rim(self, covered: np.ndarray) -> np.ndarray:
        """Covered proxy triangles with an uncovered neighbour: the edge of the seen region, where a
        proxy triangle is seen only in part (its full-mesh triangles, about half of them)."""
        a, b = self._proxy_pairs
        n = len(covered)
        open_side = np.bincount(a, weights=~covered[b], minlength=n) + np.bincount(
            b, weights=~covered[a], minlength=n
        )
        return covered & (open_side > 0)

    def _proxy_covered_area(self, covered: np.ndarray) -> float:
        """Covered area on the proxy: the weights of its covered triangles, or with a calibrated
        model (calibrate_proxy) alpha x the interior ones' + beta x the rim ones'."""
        areas = self.face_areas
        if self.proxy_model is None:
            return float(areas[covered].sum())
        rim = self._rim(covered)
        inner = float(areas[covered & ~rim].sum())
        estimate = self.proxy_model["alpha"] * inner + self.proxy_model["beta"] * float(areas[rim].sum())
        return min(estimate, float(areas.sum()))

    def calibrate_proxy(self, edges: int = 24, seed: int = 0) -> dict[str, Any] | None:
        """Fit how much of a proxy-covered region the full mesh really shows, so the search's scores
        estimate full-mesh scores: a proxy triangle seen anywhere counts whole, but on the full mesh
        only the parts of it in view count (at the rim of the seen region, about half), and fine
        relief (a scan's noise) hides some of its small triangles even inside. `edges` random clear
        grid edges are rendered on both meshes; over single edges and unions of them, the full
        mesh's covered area is fitted as alpha x interior + beta x rim proxy weight (least squares).
        Returns the fit (also in `proxy_model`), None without a proxy or edges."""
        if self.proxy is None or self.grid.count < 2:
            return None
        rng = np.random.default_rng(seed)
        pts = self.grid.points
        i, j = rng.integers(0, len(pts), (2, 8 * edges))
        keep = (i != j) & self.distance.segments_clear(pts[i], pts[j], self.settings.safety_buffer)
        a, b = pts[i[keep]][:edges], pts[j[keep]][:edges]
        if len(a) == 0:
            return None
        with self._lock:
            on_proxy = self.edge_records(a, b)
        full = self.full()
        with full._lock:
            on_full = full.edge_records(a, b)
        groups = [[k] for k in range(len(a))]
        for size in (2, 4, 8, 16, len(a)):
            groups += [rng.choice(len(a), size=min(size, len(a)), replace=False) for _ in range(4)]
        rows, target = [], []
        areas, full_areas = self.face_areas, self.structure.face_areas
        for g in groups:
            seen = [on_proxy[k].visible for k in g if not on_proxy[k].collides]
            if not seen:
                continue
            covered = np.zeros(len(areas), dtype=bool)
            covered[np.concatenate(seen)] = True
            truth = np.zeros(len(full_areas), dtype=bool)
            truth[np.concatenate([on_full[k].visible for k in g])] = True
            rim = self._rim(covered)
            rows.append((areas[covered & ~rim].sum(), areas[rim].sum()))
            target.append(full_areas[truth].sum())
        x, y = np.asarray(rows, dtype=float).reshape(-1, 2), np.asarray(target, dtype=float)
        if len(y) < 2 or not np.isfinite(x).all():
            return None
        (alpha, beta), *_ = np.linalg.lstsq(x, y, rcond=None)
        alpha, beta = float(np.clip(alpha, 0.0, 1.5)), float(np.clip(beta, 0.0, 1.5))
        total = float(self.face_areas.sum())
        rms = float(np.sqrt(np.mean((x @ [alpha, beta] - y) ** 2)) / total)
        plain = float(np.sqrt(np.mean((x.sum(axis=1) - y) ** 2)) / total)
        self.proxy_model = {
            "alpha": round(alpha, 6),
            "beta": round(beta, 6),
            "edges": len(a),
            "samples": len(y),
            "rms_score_error": round(rms, 6),
            "rms_score_error_uncalibrated": round(plain, 6),
        }
        return self.proxy_model

    def score_on_full(self, plans: Sequence[Plan]) -> tuple[list[Evaluation], dict[str, Any]]:
        """Full-mesh scores of plans found on the proxy, and what the proxy got wrong: per plan the
        coverage score on the full mesh minus the proxy's, and the worst (largest) absolute one.
        Without a proxy: this problem's scores and an empty report."""
        full = self.full()
        scores = full.evaluate_many(plans)
        if full is self:
            return scores, {}
        proxy_scores = self.evaluate_many(plans)
        diff = [round(f.coverage_score - p.coverage_score, 6) for f, p in zip(scores, proxy_scores)]
        worst = int(np.argmax(np.abs(diff))) if diff else -1
        return scores, {
            "proxy_triangles": self.proxy.triangles,
            "full_triangles": self.structure.triangles,
            "coverage_score_full_minus_proxy": diff,
            "worst_abs_difference": abs(diff[worst]) if diff else 0.0,
            "worst_plan": worst,
            "model": self.proxy_model,
        }

    def describe(self) -> dict[str, Any]:
        return {"structure": self.structure.describe(), "settings": self.settings.to_dict()}

    # -- plans ---------------------------------------------------------------------------------
    def positions(self, plan: Plan) -> tuple[np.ndarray, np.ndarray | None]:
        """(N, 3) positions and grid IDs (None for free positions), consecutive duplicates removed."""
        arr = np.asarray(plan)
        if arr.ndim == 2 and arr.shape[1] == 3:
            points = arr.astype(np.float64)
            if not np.isfinite(points).all():
                raise MocppError("plan has NaN or infinite waypoint coordinates")
            return dedupe_consecutive(points)
        if arr.ndim == 1 and (arr.size == 0 or np.issubdtype(arr.dtype, np.integer)):
            ids = arr.astype(np.int64)
            if ids.size and (ids.min() < 0 or ids.max() >= self.grid.count):
                raise MocppError(f"plan refers to waypoint IDs outside 0..{self.grid.count - 1}")
            return dedupe_consecutive(self.grid.points[ids], ids)
        raise MocppError("a plan is a list of waypoint IDs or a list of [x, y, z] positions")

    def yaw_degrees(self, points: np.ndarray) -> np.ndarray:
        """Heading of the horizontal camera on each edge (what the robot does on the edge)."""
        if len(points) < 2:
            return np.zeros(0)
        return yaw_degrees(look_directions(points[:-1], points[1:], self.structure.centre))

    # -- edges -----------------------------------------------------------------------------------
    def edge_records(self, a: np.ndarray, b: np.ndarray) -> list[EdgeRecord]:
        """Records of edges a[i]-b[i], computing (in one batch) only those not cached yet."""
        keys = edge_keys(a, b)
        records: dict = {}
        missing: dict = {}
        for k, p, q in zip(keys, a, b):
            if k in records or k in missing:
                continue
            rec = self.cache.get(k)
            if rec is None:
                missing[k] = (p, q)
            else:
                records[k] = rec
        if missing:
            mk = list(missing)
            pa = np.array([missing[k][0] for k in mk])
            pb = np.array([missing[k][1] for k in mk])
            clear = self.distance.segments_clear(pa, pb, self.settings.safety_buffer)
            # An edge inside a body (far from its walls) collides too: the robot cannot be there, and
            # the coverage engine may assume every camera is outside the bodies (back-face culling).
            ends = np.concatenate([pa[clear], pb[clear]])
            inside = self.inside_bodies(ends).reshape(2, -1).any(axis=0)
            clear[np.flatnonzero(clear)[inside]] = False
            todo = [i for i in range(len(mk)) if clear[i]]
            sets = self.visibility.compute([(pa[i], pb[i]) for i in todo])
            empty = np.zeros(0, dtype=np.uint32)
            computed = dict(zip(todo, sets))
            for i, k in enumerate(mk):
                rec = EdgeRecord(computed.get(i, empty), not bool(clear[i]))
                self.cache.put(k, rec)
                records[k] = rec
        return [records[k] for k in keys]

    # -- evaluation --------------------------------------------------------------------------------
    def evaluate(self, plan: Plan) -> Evaluation:
        return self.evaluate_many([plan])[0]

    def evaluate_many(self, plans: Sequence[Plan]) -> list[Evaluation]:
        """Score plans; all their uncached edges are computed together (in parallel with workers)."""
        paths = [self.positions(p)[0] for p in plans]
        a = [pts[:-1] for pts in paths]
        b = [pts[1:] for pts in paths]
        flat_a = np.concatenate(a) if a else np.zeros((0, 3))
        flat_b = np.concatenate(b) if b else np.zeros((0, 3))
        with self._lock:
            records = self.edge_records(flat_a, flat_b) if len(flat_a) else []
        out, start = [], 0
        for pts in paths:
            n = max(len(pts) - 1, 0)
            out.append(self._score(pts, records[start : start + n]))
            start += n
        return out

    def _score(self, points: np.ndarray, records: list[EdgeRecord]) -> Evaluation:
        areas = self.face_areas
        covered = np.zeros(len(areas), dtype=bool)
        collides = np.array([r.collides for r in records], dtype=bool)
        seen = [r.visible for r in records if not r.collides]
        if seen:
            covered[np.concatenate(seen)] = True
        covered_area = (
            float(areas[covered].sum()) if self.proxy is None else self._proxy_covered_area(covered)
        )
        total = float(areas.sum())
        n_coll = int(collides.sum())
        energy = path_energy(points, self.settings.w_trans, self.settings.w_rot)
        return Evaluation(
            coverage_score=1.0 - covered_area / total,
            energy=energy + n_coll * self.collision_penalty,
            collisions=n_coll,
            covered=covered,
            covered_area=covered_area,
            total_area=total,
            edge_collides=collides,
        )

    # -- inspection quality ----------------------------------------------------------------------
    def best_gsd(self, plan: Plan) -> tuple[np.ndarray, str]:
        """(F,) per triangle the smallest GSD (mm) of a counting pixel over the plan's non-colliding
        edges (inf: not covered), and the engine that measured it (see VisibilityService.best_gsd)."""
        points = self.positions(plan)[0]
        if len(points) < 2:
            return np.full(len(self.face_areas), np.inf), self.visibility.engine_name
        with self._lock:
            records = self.edge_records(points[:-1], points[1:])
        edges = [(p, q) for p, q, r in zip(points[:-1], points[1:], records) if not r.collides]
        if not edges:
            return np.full(len(self.face_areas), np.inf), self.visibility.engine_name
        return self.visibility.best_gsd(edges)

    def gsd_stats(self, plan: Plan) -> dict[str, Any]:
        """Area-weighted median and 95th percentile of the best GSD (mm) over the covered area, the
        coverage the GSD map gives, and the engine that measured it."""
        gsd, engine = self.best_gsd(plan)
        areas = self.face_areas
        seen = np.isfinite(gsd)
        out: dict[str, Any] = {"gsd_engine": engine}
        out["gsd_covered_area"] = round(float(areas[seen].sum()), 6)
        if not seen.any():
            out["gsd_median_mm"] = out["gsd_p95_mm"] = None
            return out
        order = np.argsort(gsd[seen], kind="stable")
        g, w = gsd[seen][order], areas[seen][order]
        cum = np.cumsum(w) / w.sum()

        def q(p: float) -> float:
            return round(float(g[min(int(np.searchsorted(cum, p)), len(g) - 1)]), 4)

        out["gsd_median_mm"] = q(0.5)
        out["gsd_p95_mm"] = q(0.95)
        return out

    def close(self) -> None:
        self.visibility.close()
        if self._full is not None:
            self._full.close()

    def __enter__(self) -> InspectionProblem:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class _ScreenVisibility:
    """A VisibilityService's workers rendering another problem's cameras (InspectionProblem.coarse);
    closing it leaves the service to its owner."""

    def __init__(self, service: VisibilityService, settings: ModelSettings) -> None:
        self.service = service
        self.settings = settings

    def compute(self, edges: list[tuple[np.ndarray, np.ndarray]]) -> list[np.ndarray]:
        return self.service.compute(edges, self.settings)

    @property
    def engine_name(self) -> str:
        return self.service.engine_name

    @property
    def frames(self) -> int:
        """Frames rendered for screens so far (the service's `screen_frames`)."""
        return self.service.screen_frames

    @property
    def workers(self) -> int:
        return self.service.workers

    def best_gsd(self, edges: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, str]:
        raise MocppError("a coarse screen does not measure GSD: ask the problem it was made from")

    def close(self) -> None:
        pass
