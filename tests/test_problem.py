"""InspectionProblem: edge cache, energy, collisions, grid, plan evaluation."""

from __future__ import annotations

import numpy as np
import trimesh

from mocpp_app.energy import path_energy
from mocpp_app.geometry.distance import MeshDistance


def test_edge_both_ways_gives_one_set_and_hits_the_cache(sphere_problem):
    p = sphere_problem
    a, b = np.array([[14.0, 1.0, 9.0]]), np.array([[13.0, 7.0, 12.0]])
    (first,) = p.edge_records(a, b)
    computed, hits = p.visibility.edges_computed, p.cache.hits
    (again,) = p.edge_records(b, a)
    assert again is first
    assert p.visibility.edges_computed == computed and p.cache.hits == hits + 1
    assert len(first.visible) > 0 and not first.collides
    assert first.visible.dtype == np.uint32 and np.all(np.diff(first.visible.astype(np.int64)) > 0)


def test_energy_of_a_polyline_with_turns_by_hand():
    pts = np.array([[0, 0, 0], [2, 0, 0], [2, 3, 0], [2, 3, 4], [0, 3, 4]], dtype=float)
    # lengths 2 + 3 + 4 + 2 = 11; turns of 90, 90 and 90 degrees cost 1 each
    assert np.isclose(path_energy(pts, 0.1, 1.0), 0.1 * 11 + 3.0)
    # a 180 degree reversal costs 2, a straight continuation 0
    assert np.isclose(path_energy(np.array([[0, 0, 0], [1, 0, 0], [0, 0, 0.0]]), 0.1, 1.0), 0.2 + 2.0)
    assert np.isclose(path_energy(np.array([[0, 0, 0], [1, 0, 0], [3, 0, 0.0]]), 0.5, 1.0), 1.5)


def test_edge_through_the_sphere_collides_and_one_two_metres_outside_does_not(sphere, sphere_problem):
    d = sphere_problem.distance
    c = sphere.centre
    through = d.segments_clear(c + [-15, 0, 0], c + [15, 0, 0], 1.5)
    outside = d.segments_clear(c + [12.0, -6, 0], c + [12.0, 6, 0], 1.5)
    grazing = d.segments_clear(c + [11.0, -6, 0], c + [11.0, 6, 0], 1.5)  # 1 m from the surface
    assert not through[0] and outside[0] and not grazing[0]


def test_distance_bounds_agree_with_trimesh_exactly(sphere):
    d = MeshDistance(sphere)
    pts = np.random.default_rng(0).uniform(-16, 16, size=(400, 3)) + sphere.centre
    _, exact, _ = trimesh.proximity.closest_point(sphere.mesh, pts)
    for thr in (0.5, 1.5, 2.0):
        assert np.array_equal(d.points_clear(pts, thr), exact > thr)


def test_collision_penalty_and_discarded_observations(sphere, sphere_problem):
    p = sphere_problem
    c = sphere.centre
    clear = np.array([c + [14, -4, 0], c + [14, 4, 0]])
    colliding = np.array([c + [14, -4, 0], c + [14, 4, 0], c + [-14, 4, 0]])  # second edge cuts through
    e1, e2 = p.evaluate(clear), p.evaluate(colliding)
    assert e1.collisions == 0 and e2.collisions == 1
    assert np.array_equal(e1.covered, e2.covered)  # what the colliding edge saw does not count
    expected = path_energy(colliding, 0.1, 1.0) + 2 * sphere.longest_side
    assert np.isclose(e2.energy, expected)


def test_grid_is_above_the_base_and_outside_the_buffer(sphere, sphere_problem):
    g = sphere_problem.grid
    assert g.count > 500
    assert g.points[:, 2].min() >= sphere.base_z
    _, dist, _ = trimesh.proximity.closest_point(sphere.mesh, g.points)
    assert dist.min() > sphere_problem.settings.buffer
    inside = np.linalg.norm(g.points - sphere.centre, axis=1) < 10
    assert not inside.any()
    assert np.isclose(g.spacing, np.cbrt(28 * 28 * 24 / 1000))


def test_ring_plan_scores(sphere, sphere_problem):
    t = np.linspace(0, 2 * np.pi, 13)
    ring = np.stack([14 * np.cos(t), 14 * np.sin(t), np.full_like(t, 10.0)], axis=1)
    ev = sphere_problem.evaluate(ring)
    chord = 2 * 14 * np.sin(np.pi / 12)
    assert np.isclose(ev.energy, 0.1 * 12 * chord + 11 * (1 - np.cos(np.pi / 6)))
    assert ev.collisions == 0
    assert 0.3 < ev.coverage_score < 0.8  # a ring at the equator sees a band, not everything
    ids = [0, 1, 1, 2]
    assert sphere_problem.positions(ids)[0].shape == (3, 3)  # consecutive duplicate dropped


def test_default_workers_follow_where_the_rendering_runs():
    import os

    from mocpp_app.coverage.raster import software_gl
    from mocpp_app.coverage.service import default_workers

    cores = max(1, min(os.cpu_count() or 1, 8))
    # On GL in software (llvmpipe, as in CI) one single-threaded worker per core; on a GPU one.
    expected = cores if software_gl() else 1
    assert default_workers("raster") == expected
    assert default_workers("auto") == expected  # GL exists here (CI checks it)
    assert default_workers("embree") == cores


def test_split_frames_hands_every_frame_out_once():
    from mocpp_app.coverage.service import split_frames
    from mocpp_app.coverage.views import edge_views
    from mocpp_app.settings import ModelSettings

    cams = ModelSettings().cameras()
    ends = [([0.0, 0, 0], [9.0, 0, 0]), ([0.0, 5, 0], [0.0, 5, 1]), ([3.0, 3, 3], [3.0, 30, 3])]
    groups = [edge_views(np.array(a), np.array(b), cams, np.zeros(3), 2.0) for a, b in ends]
    sizes = [sum(len(v) for v in g) for g in groups]
    for n in (1, 2, 3, 8, 100):
        pieces = split_frames(groups, n)
        lengths = [sum(len(v) for _, g in p for v in g) for p in pieces]
        assert sum(lengths) == sum(sizes) and max(lengths) - min(lengths[:-1] or lengths) <= 1
        assert len(pieces) <= n
        for i, group in enumerate(groups):  # each group's eyes come back complete and in order
            got = [v.eyes for p in pieces for j, g in p if j == i for v in g]
            assert np.array_equal(np.concatenate(got), np.concatenate([v.eyes for v in group]))


def test_worker_processes_give_the_same_sets_as_in_process(sphere):
    from mocpp_app.problem import InspectionProblem
    from mocpp_app.settings import ModelSettings

    a = np.array([[14.0, 1.0, 9.0], [13.0, -6.0, 14.0], [-14.0, 2.0, 5.0], [3.0, 14.0, 16.0]])
    b = np.array([[13.0, 7.0, 12.0], [9.0, -12.0, 17.0], [-12.0, -6.0, 8.0], [-5.0, 13.0, 15.0]])
    sets = {}
    for workers in (1, 2):
        with InspectionProblem(sphere, ModelSettings(resolution=64), engine="raster", workers=workers) as p:
            sets[workers] = p.visibility.compute(list(zip(a, b)))
    assert all(np.array_equal(x, y) for x, y in zip(sets[1], sets[2]))
    assert all(len(x) > 0 for x in sets[1])


def test_an_edge_inside_the_structure_collides(sphere_problem):
    # Both ends 4 m from the centre of the r = 10 sphere: far from its wall, but inside the body.
    ev = sphere_problem.evaluate(np.array([[0.0, -4.0, 10.0], [0.0, 4.0, 10.0]]))
    assert ev.collisions == 1 and ev.covered.sum() == 0
    outside = sphere_problem.evaluate(np.array([[14.0, -4.0, 10.0], [14.0, 4.0, 10.0]]))
    assert outside.collisions == 0 and outside.covered.sum() > 0


def test_energy_rounds_as_the_recorded_experiments_did():
    """The published experiment runs (docs/experiments) were made with lengths from np.linalg.norm
    and the turn terms below; a last-bit change (e.g. lengths from an einsum) flips dominance ties
    between equal-energy plans and the runs no longer reproduce (manifold seed 9: 2842 -> 2779
    evaluations). So the energy must equal this formula exactly, not just closely."""
    from mocpp_app.energy import path_energies

    rng = np.random.default_rng(5)
    pts = rng.normal(scale=7.0, size=(400, 9, 3))
    d = np.diff(pts, axis=-2)
    n = np.linalg.norm(d, axis=-1)
    cos = np.einsum("...ij,...ij->...i", d[:, :-1], d[:, 1:]) / (n[:, :-1] * n[:, 1:])
    expected = 0.1 * n.sum(axis=-1) + 1.0 * (1.0 - cos.clip(-1.0, 1.0)).sum(axis=-1)
    got = path_energies(pts, 0.1, 1.0)
    assert np.array_equal(got, expected)
    assert all(path_energy(p, 0.1, 1.0) == e for p, e in zip(pts[:20], expected[:20]))


def test_a_coarse_copy_renders_smaller_images_on_the_same_workers(sphere):
    """InspectionProblem.coarse: the same model through smaller images, no second engine, its own
    memo; its renders are counted apart and its scores are close to the full ones."""
    from mocpp_app.planners.circling import level_plans
    from mocpp_app.problem import InspectionProblem
    from mocpp_app.settings import ModelSettings

    with InspectionProblem(sphere, ModelSettings(resolution=256), engine="raster") as p:
        coarse = p.coarse(64)
        assert coarse is p.coarse(64) and p.coarse(200) is None  # 256 // 200 < 2: nothing to gain
        assert coarse.settings.resolution == 64 and coarse.visibility.service is p.visibility
        assert coarse.grid is p.grid and coarse.cache is not p.cache
        plan = p.grid.points[level_plans(p)[2]]
        full = p.evaluate(plan)
        frames = p.visibility.frames_rendered
        rough = coarse.evaluate(plan)
        assert p.visibility.frames_rendered == frames and p.visibility.screen_frames > 0
        assert p.visibility.screen_edges == len(plan) - 1
        assert rough.energy == full.energy and rough.collisions == full.collisions
        assert full.covered_area > 0 and abs(rough.coverage_score - full.coverage_score) < 0.03


def test_edge_keys_are_the_same_both_ways_and_round_to_a_micrometre():
    from mocpp_app.coverage.cache import edge_keys

    rng = np.random.default_rng(3)
    a, b = rng.normal(size=(200, 3)) * 10, rng.normal(size=(200, 3)) * 10
    b[:50, 0] = a[:50, 0]  # ties on the first coordinate: the second decides
    b[50:60] = a[50:60]  # zero-length
    keys = edge_keys(a, b)
    assert keys == edge_keys(b, a)
    for (p, q), k in zip(zip(a, b), keys):
        lo, hi = sorted([tuple(np.round(p, 6)), tuple(np.round(q, 6))])
        assert k == (*lo, *hi)
    assert edge_keys(np.array([[-0.0, 1, 2]]), np.array([[0.0, 1, 2]])) == [(0.0, 1.0, 2.0) * 2]
    assert edge_keys(np.zeros((0, 3)), np.zeros((0, 3))) == []
