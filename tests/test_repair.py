"""Repair (planners/repair.py): a plan made to see a patch it misses, on the real coverage engine
(the sphere at 64 px). The repaired plan sees strictly more, adds no collision, says what the engine
says, targets only the triangles it is told are visible, and is deterministic."""

from __future__ import annotations

import numpy as np
import pytest

from mocpp_app.planners import repair as rp
from mocpp_app.planners.circling import level_plans


def test_patches_are_the_connected_sets_of_missed_triangles():
    # two fans of two triangles each (sharing vertices within a fan), and a lone triangle
    faces = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7], [8, 9, 10]])
    missed = np.array([True, True, True, False, True])
    got = sorted(sorted(int(t) for t in p) for p in rp.patches(faces, missed))
    assert got == [[0, 1], [2], [4]]
    assert rp.patches(faces, np.zeros(5, dtype=bool)) == []


@pytest.fixture(scope="module")
def loop(sphere_problem):
    """The circling loop one level below the highest: it misses part of the sphere's top cap, which
    the down camera sees from above (a viewpoint there is a short, clear detour)."""
    points = sphere_problem.grid.points
    levels = sorted(level_plans(sphere_problem), key=lambda ids: points[ids][:, 2].mean())
    return points[levels[-2]]


def test_repair_sees_more_without_a_collision_and_is_deterministic(sphere_problem, loop):
    start = sphere_problem.evaluate(loop)
    assert start.collisions == 0 and start.coverage_score > 0.05
    known = np.ones(len(start.covered), dtype=bool)
    res = rp.cover_missed(sphere_problem, loop, known, max_evaluations=60)
    assert res.coverage_score < start.coverage_score - 1e-3 and res.inserted >= 1
    assert res.collisions == 0 and res.evaluations <= 60
    pts = res.waypoints
    buffer = sphere_problem.settings.safety_buffer
    assert sphere_problem.distance.segments_clear(pts[:-1], pts[1:], buffer).all()
    assert pts[:, 2].min() >= sphere_problem.structure.vertices[:, 2].min()
    again = sphere_problem.evaluate(pts)  # what the result says is what the engine says
    assert (again.coverage_score, again.energy) == pytest.approx((res.coverage_score, res.energy), abs=1e-9)
    twice = rp.cover_missed(sphere_problem, loop, known, max_evaluations=60)
    assert np.array_equal(twice.waypoints, res.waypoints)


def test_repair_targets_only_triangles_known_to_be_visible(sphere_problem, loop):
    start = sphere_problem.evaluate(loop)
    nothing = rp.cover_missed(sphere_problem, loop, start.covered.copy(), max_evaluations=60)
    assert nothing.evaluations == 0 and nothing.inserted == 0
    assert np.array_equal(nothing.waypoints, loop) and nothing.coverage_score == start.coverage_score
    # a known patch on the top cap only: what repair gains lies there
    centroids = sphere_problem.structure.vertices[sphere_problem.structure.faces].mean(axis=1)
    top = centroids[:, 2] > centroids[:, 2].max() - 1.5
    assert not start.covered[top].all()
    res = rp.cover_missed(sphere_problem, loop, top, max_evaluations=60)
    assert res.coverage_score < start.coverage_score
    assert sphere_problem.evaluate(res.waypoints).covered[top].sum() > start.covered[top].sum()


def test_viewpoints_face_the_patch_with_the_cameras_that_can(sphere_problem):
    centroids = sphere_problem.structure.vertices[sphere_problem.structure.faces].mean(axis=1)
    top = np.flatnonzero(centroids[:, 2] > centroids[:, 2].max() - 0.5)
    views = rp.viewpoints(sphere_problem, top)
    # the top cap faces up: only the down camera can face it, once per standoff, right above a
    # triangle of it (the one nearest the cap's centre)
    assert len(views) == len(rp.STANDOFFS)
    for eye, along in views:
        assert eye[2] > centroids[:, 2].max() + sphere_problem.settings.safety_buffer
        assert np.hypot(*(eye[:2] - centroids[top, :2]).T).min() < 0.5  # above a triangle of it
        assert abs(along[2]) < 1e-12 and np.linalg.norm(along) == pytest.approx(1.0)


def test_insertions_are_priced_at_every_position_ends_included():
    # a straight run along x; a viewpoint past its end is cheapest appended (one leg, no turn back)
    from mocpp_app.energy import path_energy

    points = np.c_[np.arange(6.0) * 2.0, np.zeros(6), np.full(6, 5.0)]
    idx = rp.inserted_at(len(points), 2)
    assert idx.shape == (7, 8)
    assert list(idx[0]) == [6, 7, 0, 1, 2, 3, 4, 5] and list(idx[6]) == [0, 1, 2, 3, 4, 5, 6, 7]
    assert list(idx[3]) == [0, 1, 2, 6, 7, 3, 4, 5]
    for eye in (np.array([13.0, 0.0, 5.0]), np.array([5.0, 3.0, 5.0]), np.array([-1.0, -1.0, 6.0])):
        along = np.array([1.0, 0.0, 0.0])
        got = rp.insertions(points, eye, along, 0.1, 1.0)
        energies = [path_energy(p, 0.1, 1.0) for _, p in got]
        assert energies == sorted(energies) and len(got) == 3 * rp.INSERT_POSITIONS
        assert energies == pytest.approx([e for e, _ in got], abs=1e-12)  # the prices are the paths'
        # brute force: every form at every position
        step = rp.PASS_HALF_LENGTH * along
        every = [
            np.concatenate([points[:i], ins, points[i:]])
            for ins in (eye[None], np.array([eye - step, eye + step]), np.array([eye + step, eye - step]))
            for i in range(len(points) + 1)
        ]
        assert energies[0] == pytest.approx(min(path_energy(p, 0.1, 1.0) for p in every), abs=1e-12)
    got = rp.insertions(points, np.array([13.0, 0.0, 5.0]), np.array([1.0, 0.0, 0.0]), 0.1, 1.0)
    assert np.array_equal(got[0][1][:-1], points)  # appended after the last waypoint


def test_a_step_scores_cheapest_first_and_stops_when_none_left_can_beat_the_best(sphere_problem, loop):
    # known: the top cap. The step's choice is the best rate of all its candidates, found sooner
    start = sphere_problem.evaluate(loop)
    areas = np.asarray(sphere_problem.face_areas, dtype=float)
    centroids = sphere_problem.structure.vertices[sphere_problem.structure.faces].mean(axis=1)
    missed = ~start.covered & (centroids[:, 2] > centroids[:, 2].max() - 1.5)
    todo = sorted(rp.patches(sphere_problem.structure.faces, missed), key=lambda p: -areas[p].sum())
    cands = rp.candidates(sphere_problem, loop, todo[: rp.PATCHES_PER_STEP])
    assert len(cands) >= 3 * 2 and [e for e, _ in cands] == sorted(e for e, _ in cands)
    most_gain = min(start.coverage_score, areas[missed].sum() / areas.sum())
    best, scored = rp.best_insertion(sphere_problem, start, cands, most_gain, 10_000, batch=2)
    rates = []
    for e in sphere_problem.evaluate_many([p for _, p in cands]):
        gain = start.coverage_score - e.coverage_score
        if gain > 1e-12 and e.collisions <= start.collisions:
            rates.append((e.energy - start.energy) / gain)
    assert best is not None and best[0] == pytest.approx(min(rates), rel=1e-12)
    assert scored < len(cands) and scored % 2 == 0
    capped, n = rp.best_insertion(sphere_problem, start, cands, most_gain, 3)
    assert n == 3  # the budget caps the candidates scored
