"""Dense and messy meshes: the duplicate-face tie rule in both engines, the planning proxy (budget,
re-scoring on the full mesh), and the two-sided single pass on an open mesh against embree."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from conftest import mesh_structure

from mocpp_app.coverage.engine import RASTER_MODES, make_engine
from mocpp_app.coverage.ties import duplicate_count, duplicate_winner
from mocpp_app.coverage.views import edge_views
from mocpp_app.errors import MocppError
from mocpp_app.geometry.proxy import DEFAULT_BUDGET, DEFAULT_TARGET, decimate, planning_proxy, proxy_target
from mocpp_app.problem import InspectionProblem
from mocpp_app.settings import ModelSettings


def _duplicated_box():
    """A 2 m box whose faces are all there twice (the copies first, reversed winding, so the
    lower index of each pair is the copy) plus a third copy of two faces."""
    box = trimesh.creation.box(extents=(2.0, 2.0, 2.0)).apply_translation([0, 0, 1.0])
    faces = np.vstack([box.faces[:, ::-1], box.faces, box.faces[:2]])
    return box.vertices, faces


def test_duplicate_winner_is_the_lowest_index():
    v, f = _duplicated_box()
    w = duplicate_winner(v, f)
    n = 12
    assert np.array_equal(w[:n], np.arange(n)) and np.array_equal(w[n : 2 * n], np.arange(n))
    assert np.array_equal(w[2 * n :], [0, 1])
    assert duplicate_count(v, f) == n + 2
    soup = v[f].reshape(-1, 3)  # unshared corners, as STL stores them: the same groups
    assert np.array_equal(duplicate_winner(soup, np.arange(len(soup)).reshape(-1, 3)), w)
    box = trimesh.creation.box()
    assert duplicate_winner(box.vertices, box.faces) is None


@pytest.mark.parametrize("engine", [*(f"raster:{m}" for m in RASTER_MODES), "embree"])
def test_engines_apply_the_tie_rule_on_duplicated_faces(engine):
    """Every engine sees exactly the lower-indexed copy of each duplicated face, and the same set."""
    v, f = _duplicated_box()
    settings = ModelSettings(resolution=64)
    cams = settings.cameras()
    views = edge_views(
        np.array([-4.0, -3.0, 3.5]), np.array([4.0, -3.0, 3.5]), cams, np.array([0, 0, 1.0]), 2.0
    )
    seen = make_engine(engine, v, f).visible(views)
    ref = make_engine("embree", v, f).visible(views)
    assert len(seen) > 0 and seen.max() < 12  # no copy with a higher index is ever seen
    assert np.array_equal(seen, ref)


def test_open_dense_mesh_agrees_with_embree():
    """An open, folded relief (both sides drawn in one pass, no depth bias): area agreement >= 0.995."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "assets"))
    import make_structures

    s = mesh_structure(make_structures.finish([make_structures.relief_dome(64, 40, 1.1, 3.2, 1.0)]))
    settings = ModelSettings(resolution=128)
    problem = InspectionProblem(s, settings)
    from mocpp_app.bench.coverage import random_clear_edges

    a, b = random_clear_edges(problem, 4, 1)
    raster = make_engine("raster", s.vertices, s.faces)
    assert not raster.cull_back
    embree = make_engine("embree", s.vertices, s.faces)
    both = only_r = only_e = 0.0
    for p, q in zip(a, b):
        views = edge_views(p, q, settings.cameras(), s.centre, settings.snapshot_spacing)
        r, e = raster.visible(views), embree.visible(views)
        both += s.face_areas[np.intersect1d(r, e)].sum()
        only_r += s.face_areas[np.setdiff1d(r, e)].sum()
        only_e += s.face_areas[np.setdiff1d(e, r)].sum()
    assert both > 0
    assert both / (both + only_e) >= 0.995 and both / (both + only_r) >= 0.995


def test_proxy_target_rules():
    assert proxy_target(DEFAULT_BUDGET) is None
    assert proxy_target(DEFAULT_BUDGET + 1) == DEFAULT_TARGET
    assert proxy_target(DEFAULT_BUDGET + 1, no_decimate=True) is None
    assert proxy_target(5000, decimate=1000) == 1000
    assert proxy_target(5000, decimate=9000) is None  # not below the mesh: plan on the full mesh
    with pytest.raises(MocppError, match="at least"):
        proxy_target(5000, decimate=10)


def test_decimation_keeps_the_triangle_budget(sphere):
    for target in (600, 300, 150):
        proxy = decimate(sphere, target)
        assert 0.8 * target <= proxy.triangles <= target
        assert proxy.face_areas.min() > 0 and proxy.faces.max() < len(proxy.vertices)
        assert abs(proxy.area - sphere.area) < 0.05 * sphere.area  # the same surface, coarser
        assert proxy.sha256 == sphere.sha256
    assert decimate(sphere, 5000) is sphere


def test_proxy_rescoring_equals_evaluate_on_the_full_mesh(sphere):
    """Plans found on the proxy, scored with score_on_full (and rescore_result), carry exactly the
    scores `problem.evaluate` gives on the full mesh; the report holds the per-plan difference."""
    from mocpp_app.planners.base import PlannerResult, PlanRecord
    from mocpp_app.planners.rescore import rescore_result

    settings = ModelSettings(resolution=64)
    proxy, note = planning_proxy(sphere, 300)
    assert proxy is not None and "proxy of" in note
    with (
        InspectionProblem(sphere, settings, proxy=proxy) as planning,
        InspectionProblem(sphere, settings) as full,
    ):
        assert planning.grid.count == full.grid.count  # grid and collisions: the full mesh
        rng = np.random.default_rng(0)
        plans = [rng.choice(planning.grid.count, size=6, replace=False) for _ in range(4)]
        on_proxy = planning.evaluate_many(plans)
        assert len(on_proxy[0].covered) == proxy.triangles
        scores, report = planning.score_on_full(plans)
        for plan, got in zip(plans, scores):
            want = full.evaluate(plan)
            assert got.coverage_score == want.coverage_score and got.energy == want.energy
            assert got.collisions == want.collisions and len(got.covered) == sphere.triangles
            assert np.array_equal(got.covered, want.covered)
        diff = report["coverage_score_full_minus_proxy"]
        assert diff == [round(g.coverage_score - p.coverage_score, 6) for g, p in zip(scores, on_proxy)]
        assert report["worst_abs_difference"] == max(abs(d) for d in diff) < 0.1
        assert report["proxy_triangles"] == proxy.triangles
        records = [
            PlanRecord(planning.grid.points[p], tuple(int(i) for i in p), *e.objectives, e.collisions)
            for p, e in zip(plans, on_proxy)
        ]
        result = rescore_result(planning, PlannerResult("x", {}, 0, records, [], 4, 1.0))
        assert [r.coverage_score for r in result.plans] == [full.evaluate(p).coverage_score for p in plans]
        assert result.extra["proxy"]["worst_plan"] == report["worst_plan"]
        assert full.score_on_full(plans)[1] == {}  # no proxy: nothing to report


def test_proxy_scores_are_fractions_of_the_full_mesh_area():
    """On the proxy, each triangle weighs the full-mesh area nearest it: the total is the full mesh's
    area, and a region's weight follows the full mesh's area there, not the proxy's (a noisy patch
    has more area than the smooth proxy that replaces it)."""
    from conftest import plane_mesh

    from mocpp_app.geometry.proxy import area_weights

    smooth = plane_mesh(0.0, 10.0, 40)
    rough = plane_mesh(0.0, 10.0, 40, centre=(12.0, 0.0))
    rng = np.random.default_rng(0)
    rough.vertices[:, 0] += 0.08 * rng.standard_normal(len(rough.vertices))  # crumpled: more area
    s = mesh_structure(trimesh.util.concatenate([smooth, rough]))
    proxy = decimate(s, 400)
    w = area_weights(s, proxy)
    assert w.shape == (proxy.triangles,) and w.min() >= 0
    assert w.sum() == pytest.approx(s.area, rel=1e-9)
    half = len(smooth.faces)
    rough_full = s.face_areas[half:].sum()
    on_rough = proxy.vertices[proxy.faces].mean(axis=1)[:, 1] > 6.0
    assert w[on_rough].sum() == pytest.approx(rough_full, rel=0.02)
    assert proxy.face_areas[on_rough].sum() < 0.95 * rough_full  # what unweighted scores would use
    with InspectionProblem(s, ModelSettings(resolution=32), proxy=proxy) as problem:
        assert np.array_equal(problem.face_areas, w)
        assert problem.evaluate([0, 1]).total_area == pytest.approx(s.area, rel=1e-9)


def test_calibrated_proxy_scores_estimate_the_full_mesh_better():
    """A noisy open relief planned on a 10x smaller proxy: a proxy triangle seen at all counts
    whole, so plain proxy scores promise more coverage than the full mesh gives; calibrate_proxy
    (fitted on random edges rendered on both) brings held-out plans' scores closer to the full mesh's,
    and the rescoring report carries the fit."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "assets"))
    import make_structures

    mesh = make_structures.finish([make_structures.relief_dome(96, 60, 1.1, 3.2, 1.0)])
    mesh.vertices += 0.004 * np.random.default_rng(0).standard_normal(mesh.vertices.shape)
    s = mesh_structure(mesh)
    proxy = decimate(s, s.triangles // 10)
    settings = ModelSettings(resolution=96)
    with InspectionProblem(s, settings, proxy=proxy) as planning:
        rng = np.random.default_rng(5)
        plans = [rng.choice(planning.grid.count, size=5, replace=False) for _ in range(6)]
        plain = [e.coverage_score for e in planning.evaluate_many(plans)]
        model = planning.calibrate_proxy(edges=16, seed=1)
        assert model is not None and 0.0 < model["beta"] < model["alpha"] <= 1.5
        assert model["rms_score_error"] < model["rms_score_error_uncalibrated"]
        fitted = [e.coverage_score for e in planning.evaluate_many(plans)]
        scores, report = planning.score_on_full(plans)
        truth = np.array([e.coverage_score for e in scores])
        assert report["model"] == model
        assert np.abs(truth - fitted).mean() < 0.5 * np.abs(truth - plain).mean()
        assert report["worst_abs_difference"] == pytest.approx(np.abs(truth - fitted).max(), abs=1e-6)
