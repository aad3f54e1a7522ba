"""Reachable coverage: what both cameras can see from the candidate waypoints at any heading."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from mocpp_app.coverage.reachable import heading_offsets, reachable_coverage, waypoint_views
from mocpp_app.problem import InspectionProblem
from mocpp_app.settings import ModelSettings
from tests.conftest import mesh_structure


def box_with_hidden_triangle():
    """A 4 m box on the ground (its bottom face can never be seen from above the base) and a
    triangle sealed inside it."""
    box = trimesh.creation.box((4, 4, 4))
    box.apply_translation((0, 0, 2))
    box = box.subdivide().subdivide()
    hidden = trimesh.Trimesh([[-1, -1, 2], [1, -1, 2], [0, 1, 2]], [[0, 1, 2]], process=False)
    return mesh_structure(trimesh.util.concatenate([box, hidden]), "box")


@pytest.fixture(scope="module")
def box_problem():
    problem = InspectionProblem(
        box_with_hidden_triangle(), ModelSettings(resolution=32, volume_scaling=100), engine="raster"
    )
    yield problem
    problem.close()


def test_headings_face_the_centre_half_circle():
    off = np.degrees(heading_offsets(8))
    assert len(off) == 8 and off.min() > -90 and off.max() < 90
    assert np.allclose(off, -off[::-1])


def test_views_per_point_horizontal_every_heading_down_modulo_90(box_problem):
    views = waypoint_views(box_problem, box_problem.grid.points[:3], headings=8)
    horizontal, down = views
    assert len(horizontal) == 3 * 8 and len(down) == 3 * 4
    assert np.allclose(horizontal.forward[:, 2], 0.0) and np.allclose(down.forward, [0, 0, -1])


def test_bottom_face_and_sealed_triangle_are_unreachable(box_problem, monkeypatch):
    monkeypatch.setenv("MOCPP_CACHE_DIR", "off")
    fraction, mask = reachable_coverage(box_problem)
    s = box_problem.structure
    tri = s.vertices[s.faces]
    bottom = np.all(np.abs(tri[:, :, 2]) < 1e-9, axis=1)
    assert not mask[bottom].any() and not mask[-1]
    assert mask[~bottom][:-1].all()
    assert fraction == pytest.approx((98.0 - 16.0 - 2.0) / 98.0)
    assert reachable_coverage(box_problem)[1] is mask  # memoised on the problem


def test_disk_cache_round_trip(box_problem, tmp_path, monkeypatch):
    monkeypatch.setenv("MOCPP_CACHE_DIR", str(tmp_path))
    fraction, mask = reachable_coverage(box_problem, headings=4)
    assert len(list(tmp_path.glob("reachable-*.npz"))) == 1
    fresh = InspectionProblem(box_problem.structure, box_problem.settings, engine="raster")
    again, mask2 = reachable_coverage(fresh, headings=4)
    assert again == fraction and np.array_equal(mask, mask2)
    assert fresh.visibility._local is None  # loaded, not rendered
    fresh.close()


def test_cache_is_atomic_npz_with_witnesses_and_a_settings_change_invalidates_it(
    box_problem, tmp_path, monkeypatch
):
    from mocpp_app.coverage.reachable import cache_path, reachable

    monkeypatch.setenv("MOCPP_CACHE_DIR", str(tmp_path))
    first = reachable(box_problem, headings=2)
    path = cache_path(box_problem, headings=2)
    assert path.is_file() and not list(tmp_path.glob(".*tmp*"))  # written by rename, no leftovers
    # every witness of a reachable triangle sees it: one grid point's views at 2 headings
    tri = int(np.flatnonzero(first.mask)[0])
    wit = first.witnesses[tri]
    assert (wit >= 0).all() and not (first.witnesses[~first.mask] >= 0).any()
    fresh = InspectionProblem(box_problem.structure, box_problem.settings, engine="raster")
    loaded = reachable(fresh, headings=2)
    assert np.array_equal(loaded.mask, first.mask) and np.array_equal(loaded.witnesses, first.witnesses)
    assert fresh.visibility._local is None and "loaded_from" in loaded.stats
    fresh.close()
    # another model (far plane 4 m): another key, computed again, and it sees less
    other = InspectionProblem(box_problem.structure, box_problem.settings.replace(far=4.0), engine="raster")
    assert cache_path(other, headings=2) != path
    changed = reachable(other, headings=2)
    assert other.visibility.frames_rendered > 0 and "loaded_from" not in changed.stats
    assert len(list(tmp_path.glob("reachable-*.npz"))) == 2
    other.close()
    # a damaged file is recomputed, not trusted
    path.write_bytes(b"not an npz")
    again = InspectionProblem(box_problem.structure, box_problem.settings, engine="raster")
    assert np.array_equal(reachable(again, headings=2).mask, first.mask)
    assert again.visibility.frames_rendered > 0
    again.close()


def test_the_same_file_read_in_other_units_has_another_cache_key(tmp_path, monkeypatch):
    from mocpp_app.coverage.reachable import cache_path
    from mocpp_app.geometry.structure import structure_from_bytes

    monkeypatch.setenv("MOCPP_CACHE_DIR", str(tmp_path))
    box = trimesh.creation.box((4000, 4000, 4000))
    box.apply_translation((0, 0, 2000))
    data = box.export(file_type="stl")
    in_mm = structure_from_bytes(data, "box.stl", units="mm")
    in_cm = structure_from_bytes(data, "box.stl", units="cm")
    assert in_mm.sha256 == in_cm.sha256  # the file's hash, whatever the reading
    settings = ModelSettings(resolution=32, volume_scaling=100)
    paths = {cache_path(InspectionProblem(s, settings, engine="raster")) for s in (in_mm, in_cm)}
    assert len(paths) == 2


def box_with_a_tiny_tile():
    """The 4 m box with one top triangle split around a 3 mm triangle at its centre (joined to the
    corners by six ring triangles): between the 256 px pixels, visible at full resolution."""
    box = trimesh.creation.box((4, 4, 4))
    box.apply_translation((0, 0, 2))
    box = box.subdivide().subdivide()
    v, f = np.asarray(box.vertices, float), np.asarray(box.faces)
    top = np.flatnonzero(np.all(np.abs(v[f][:, :, 2] - 4.0) < 1e-9, axis=1))[5]
    a, b, c = f[top]
    g = v[[a, b, c]].mean(axis=0)
    small = g + 0.002 * (v[[a, b, c]] - g)
    p, q, r = len(v), len(v) + 1, len(v) + 2
    ring = [[a, b, q], [a, q, p], [b, c, r], [b, r, q], [c, a, p], [c, p, r], [p, q, r]]
    faces = np.vstack([np.delete(f, top, axis=0), ring])
    return mesh_structure(trimesh.Trimesh(np.vstack([v, small]), faces, process=False), "tiny")


def test_two_pass_agrees_with_full_resolution_and_finds_the_tiny_triangle(monkeypatch):
    """The default computation (every frame at 256 px, frames in doubt again at full resolution) sees
    what every frame at full resolution sees, the 3 mm triangle included; progress reaches its total."""
    from mocpp_app.coverage.reachable import reachable

    monkeypatch.setenv("MOCPP_CACHE_DIR", "off")
    problem = InspectionProblem(
        box_with_a_tiny_tile(), ModelSettings(resolution=1024, volume_scaling=100), engine="raster"
    )
    try:
        calls = []
        fast = reachable(problem, headings=2, progress=lambda d, n: calls.append((d, n)))
        exact = reachable(problem, headings=2, exact=True)
        tiny = int(np.argmin(problem.face_areas))
        coarse = reachable(problem, headings=2, resolution=256)
        assert exact.mask[tiny] and fast.mask[tiny] and not coarse.mask[tiny]  # the second pass found it
        assert fast.stats["method"] == "two pass" and exact.stats["method"] == "exact"
        assert 0 < fast.stats["full_frames"] < fast.stats["coarse_frames"]
        assert abs(fast.fraction - exact.fraction) < 1e-4
        fractions = [d / n for d, n in calls]
        assert fractions == sorted(fractions) or all(b >= a - 0.35 for a, b in zip(fractions, fractions[1:]))
        assert calls[-1][0] == calls[-1][1]
        assert (fast.witnesses[fast.mask] >= 0).all()
    finally:
        problem.close()


def test_cancel_stops_the_computation_between_batches_and_keeps_nothing(monkeypatch):
    """`cancel` set during the computation (here by the first progress report) raises
    ReachableCancelled at the next batch: far fewer frames than the whole computation, and nothing is
    memoised, so a later call computes it in full. The sampling planner then stops with no plans."""
    import threading

    from mocpp_app.coverage.reachable import ReachableCancelled, reachable
    from mocpp_app.planners.base import Termination
    from mocpp_app.planners.sampling import SamplingPlanner

    monkeypatch.setenv("MOCPP_CACHE_DIR", "off")
    problem = InspectionProblem(
        box_with_hidden_triangle(), ModelSettings(resolution=64, volume_scaling=100), engine="raster"
    )
    try:
        cancel = threading.Event()
        before = problem.visibility.frames_rendered
        with pytest.raises(ReachableCancelled):
            reachable(problem, headings=4, progress=lambda d, n: cancel.set(), cancel=cancel)
        partial = problem.visibility.frames_rendered - before
        full = reachable(problem, headings=4)  # not memoised: computed in full now
        assert 0 < partial < full.stats["frames"] / 4
        stopped = Termination()
        stopped.cancel.set()
        problem2 = InspectionProblem(
            box_with_hidden_triangle(), ModelSettings(resolution=64, volume_scaling=100), engine="raster"
        )
        try:
            planner = SamplingPlanner()
            result = planner.solve(problem2, planner.resolve_params({"starts": 1}), 0, stopped)
        finally:
            problem2.close()
        assert result.cancelled and result.plans == [] and "reachable" in result.extra["stopped"]
    finally:
        problem.close()


def test_two_pass_witnesses_see_their_triangles(monkeypatch):
    """Every witness of the two-pass computation sees its triangle from its own views at full
    resolution (frames are camera-major: a waypoint's frames of the second pass are gathered by
    waypoint before they are rendered and credited to it)."""
    from mocpp_app.coverage.reachable import _per_point_groups, reachable

    monkeypatch.setenv("MOCPP_CACHE_DIR", "off")
    problem = InspectionProblem(
        box_with_a_tiny_tile(), ModelSettings(resolution=1024, volume_scaling=100), engine="raster"
    )
    try:
        fast = reachable(problem, headings=2)
        assert fast.stats["full_frames"] > 0
        points = problem.grid.points
        rows = problem.visibility.visible_sets(
            _per_point_groups(waypoint_views(problem, points, 2), len(points))
        )
        sees = np.zeros((len(points), problem.structure.triangles), dtype=bool)
        for p, r in enumerate(rows):
            sees[p, r] = True
        tri, k = np.nonzero(fast.witnesses >= 0)
        ok = sees[fast.witnesses[tri, k], tri]
        # a first-pass witness saw it through a 256 px ray, which no full-resolution ray repeats: a
        # few edge-on or sliver triangles are seen by one and not the other (1 % here; 14 % when the
        # second pass credited frames to the wrong waypoints)
        assert ok.mean() >= 0.97, f"{(~ok).sum()} of {len(ok)} witnesses do not see their triangle"
        tiny = int(np.argmin(problem.face_areas))
        assert ok[tri == tiny].all()  # found by the second pass only: credited to a waypoint that sees it
    finally:
        problem.close()
