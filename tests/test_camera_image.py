"""Camera images (coverage/camera_image.py) and a plan's snapshot track (coverage/snapshots.py)
against the coverage engines: at full resolution the triangles an image shows are those the engine
counts for that snapshot; the track holds exactly the engine's poses, in flight order."""

from __future__ import annotations

import numpy as np
import pytest

from mocpp_app.coverage.camera_image import CameraImager, coloured, reduced, shaded
from mocpp_app.coverage.embree_engine import EmbreeEngine
from mocpp_app.coverage.snapshots import plan_track
from mocpp_app.coverage.views import edge_views
from mocpp_app.problem import InspectionProblem
from mocpp_app.settings import ModelSettings


@pytest.fixture(scope="module")
def problem(sphere):
    prob = InspectionProblem(sphere, ModelSettings(resolution=128), engine="raster")
    yield prob
    prob.close()


def a_plan(problem, n: int = 5) -> np.ndarray:
    """n grid waypoints around the sphere (a real path the engine scores)."""
    pts = problem.grid.points
    angle = np.arctan2(*(pts[:, :2] - problem.structure.centre[:2]).T[::-1])
    order = np.argsort(angle)
    return pts[order[:: max(1, len(order) // n)][:n]]


def test_track_holds_the_engines_poses_in_flight_order(problem):
    s = problem.settings
    points = a_plan(problem)
    track = plan_track(points, s.cameras(), problem.structure.centre, s.snapshot_spacing, s.limits)
    per_edge = [
        edge_views(a, b, s.cameras(), problem.structure.centre, s.snapshot_spacing, s.limits)
        for a, b in zip(points[:-1], points[1:])
    ]
    assert len(track) == sum(len(g[0]) for g in per_edge)
    assert np.all(np.diff(track.arc) >= -1e-9), "poses follow the flight"
    assert track.arc[0] == 0 and track.arc[-1] == pytest.approx(track.length)
    # every pose is one of the engine's (same eye, same axes per camera)
    for i in range(len(track)):
        g = per_edge[track.edge[i]]
        k = int(np.argmin(np.linalg.norm(g[0].eyes - track.eyes[i], axis=1)))
        assert np.allclose(g[0].eyes[k], track.eyes[i])
        for c, v in enumerate(g):
            assert np.allclose(v.forward[k], track.forward[i, c]) and np.allclose(v.up[k], track.up[i, c])
    mid = 0.5 * track.length
    assert track.arc[track.index_at(mid)] <= mid < track.arc[min(track.index_at(mid) + 1, len(track) - 1)]
    assert np.allclose(track.position_at(0.0), points[0]) and np.allclose(track.position_at(1e9), points[-1])


def test_full_resolution_image_sees_what_the_engines_count(problem):
    """Per snapshot and camera: exactly the embree engine's visible set (same rays); the raster
    engine's within a few triangles (rasterisation and ray casting differ at triangle edges)."""
    s = problem.settings
    structure = problem.structure
    imager = CameraImager(structure.vertices, structure.faces)
    embree = EmbreeEngine(structure.vertices, structure.faces)
    raster = problem.visibility.engine
    points = a_plan(problem)
    track = plan_track(points, s.cameras(), structure.centre, s.snapshot_spacing, s.limits)
    checked = 0
    for i in range(0, len(track), max(1, len(track) // 6)):
        for views in track.views(i):
            image = imager.render(views, max_side=None)
            assert image.ids.shape == (views.camera.size[1], views.camera.size[0])
            mine = set(image.seen().tolist())
            assert mine == set(embree.visible([views]).tolist())
            theirs = set(raster.visible([views]).tolist())
            union = mine | theirs
            if union:
                assert len(mine ^ theirs) <= max(3, 0.05 * len(union)), (i, mine ^ theirs)
                checked += 1
    assert checked >= 3


def test_limits_and_reduced_images(problem):
    """The quality rule per pixel as the engine applies it; a reduced image keeps FOV and aspect and
    renders something non-uniform."""
    s = problem.settings.replace(max_incidence_deg=40.0)
    structure = problem.structure
    imager = CameraImager(structure.vertices, structure.faces)
    embree = EmbreeEngine(structure.vertices, structure.faces)
    track = plan_track(a_plan(problem), s.cameras(), structure.centre, s.snapshot_spacing, s.limits)
    views = next(v for i in range(len(track)) for v in track.views(i) if len(imager.render(v).seen()) > 5)
    full = imager.render(views, max_side=None)
    assert set(full.seen().tolist()) == set(embree.visible([views]).tolist())
    assert 0 < full.counts.sum() < (full.ids >= 0).sum(), "the limit removes the oblique pixels"
    small = imager.render(views, max_side=64)
    assert small.ids.shape == (64, 64)
    cam = reduced(views.camera.__class__("x", 0.0, fov_deg=70, resolution=4000, resolution_y=3000), 256)
    assert cam.size == (256, 192) and cam.fov_deg == 70
    assert imager.render(views, max_side=96, upscale=True).ids.shape == (96, 96)
    img = shaded(small)
    assert img.shape == (64, 64, 3) and img.dtype == np.uint8 and img.std() > 5
    colours = np.zeros((structure.triangles, 3), np.uint8)
    colours[:, 1] = 200
    cov = coloured(small, colours)
    hit = small.ids >= 0
    assert (cov[hit][:, 1] > cov[hit][:, 0]).all() and (cov[~hit] == shaded(small)[~hit]).all()


def test_best_gsd_colouring_of_a_real_plan(problem):
    """The workbench's GSD colouring (app/colouring.py) of a real plan's best GSD: every covered
    triangle in a bin, no other; bins ordered fine to coarse, the last from the area-weighted 95th
    percentile; the face colours as the 3D view gives them."""
    from mocpp_app.app.colouring import bin_colours, face_colours, gsd_legend, gsd_scale
    from mocpp_app.app.scene import COVERED, UNCOVERED, UNREACHABLE

    points = a_plan(problem)
    ev = problem.evaluate(points)
    gsd, engine = problem.best_gsd(points)
    assert (np.isfinite(gsd) == ev.covered).all()
    scale = gsd_scale(gsd, ev.covered, problem.face_areas)
    assert ((scale.index >= 0) == ev.covered).all() and scale.bins == 6
    assert np.all(np.diff(scale.edges) > 0) and scale.edges[0] == gsd[ev.covered].min()
    assert scale.edges[-1] == gsd[ev.covered].max()
    for b in range(scale.bins):  # each triangle's GSD lies in its bin
        g = gsd[scale.index == b]
        assert g.size == 0 or (g.min() >= scale.edges[b] - 1e-9 and g.max() <= scale.edges[b + 1] + 1e-9)
    areas = problem.face_areas
    coarse = scale.index == scale.bins - 1
    assert 0.02 <= areas[coarse].sum() / areas[ev.covered].sum() <= 0.1
    reachable = np.ones(len(gsd), bool)
    missed = np.flatnonzero(~ev.covered)
    reachable[missed[:5]] = False
    plain = face_colours(len(gsd), ev.covered, reachable)
    assert (plain[ev.covered] == COVERED).all() and (plain[missed[:5]] == UNREACHABLE).all()
    assert (plain[missed[5:]] == UNCOVERED).all()
    by_gsd = face_colours(len(gsd), ev.covered, reachable, scale)
    first = scale.index == 0
    assert (by_gsd[first] == bin_colours(scale)[0]).all() and (by_gsd[missed[5:]] == UNCOVERED).all()
    legend = gsd_legend(scale, engine)
    assert f"{scale.edges[0]:.3g}–{scale.edges[1]:.3g}" in legend and "mm/px" in legend
