"""Circling sweeps: Moore tracing on synthetic lattices, and the sphere's sweeps as waypoint IDs."""

from __future__ import annotations

import numpy as np

from mocpp_app.planners import sweeps as cl


def _ring(outline):
    """Outline as a set of cells plus its consecutive steps (all 8-neighbour moves)."""
    cells = np.array(outline)
    steps = np.abs(np.diff(np.vstack([cells, cells[:1]]), axis=0)).max(axis=1)
    return {tuple(c) for c in outline}, steps


def test_hollow_square_is_traced_once_around_its_outside_clockwise():
    m = np.zeros((8, 8), dtype=bool)
    m[1:7, 1:7] = True
    m[3:5, 3:5] = False  # the hole is not traced
    outline = cl.trace_outline(m)
    cells, steps = _ring(outline)
    border = {(r, c) for r in range(1, 7) for c in range(1, 7) if r in (1, 6) or c in (1, 6)}
    assert cells == border and len(outline) == len(border)  # each border cell once
    assert np.all(steps == 1)
    assert outline[0] == (1, 1) and outline[1] == (1, 2)  # clockwise from the top-left cell
    pruned = cl.prune_collinear(np.array(outline))
    assert {tuple(p) for p in pruned} == {(1, 1), (1, 6), (6, 6), (6, 1)}


def test_two_separate_blobs_are_each_traced():
    m = np.zeros((10, 12), dtype=bool)
    m[1:4, 1:4] = True  # square
    m[5:9, 6:11] = True  # rectangle
    m[6:8, 8] = False  # with a hole
    outlines = cl.blob_outlines(m)
    assert len(outlines) == 2
    first, second = ({tuple(c) for c in o} for o in outlines)
    assert first == {(r, c) for r in range(1, 4) for c in range(1, 4)} - {(2, 2)}
    assert second == {(r, c) for r in range(5, 9) for c in range(6, 11) if r in (5, 8) or c in (6, 10)}


def test_concave_and_thin_shapes_terminate_and_stay_on_the_blob():
    m = np.zeros((7, 7), dtype=bool)
    m[1:6, 1] = m[5, 1:6] = m[1:6, 5] = True  # a U
    m2 = np.eye(5, dtype=bool)  # a diagonal line
    for mask in (m, m2):
        outline = cl.trace_outline(mask)
        assert {tuple(c) for c in outline} == {tuple(c) for c in np.argwhere(mask)}
    assert cl.trace_outline(np.zeros((3, 3), bool)) == []
    single = np.zeros((3, 3), bool)
    single[1, 1] = True
    assert cl.trace_outline(single) == [(1, 1)]


def test_trace_touching_the_array_edge():
    m = np.ones((3, 4), dtype=bool)
    outline = cl.trace_outline(m)
    assert len(outline) == 10 and outline[0] == (0, 0)


def test_sphere_sweeps_are_closed_loops_of_grid_ids_one_per_level(sphere_problem):
    p = sphere_problem
    blocked = cl.blocked_cells(p)
    ids = p.grid.index_of_cells()
    assert not (blocked & (ids >= 0)).any()  # blocked cells are never grid points
    lattice = p.grid.lattice_positions()
    assert p.distance.points_clear(lattice[~blocked & (ids < 0)], p.settings.buffer).all()
    levels = cl.level_plans(p)
    nz_blocked = int(blocked.any(axis=(0, 1)).sum())
    assert len(levels) == nz_blocked >= 5
    centre = p.structure.centre
    for loop in levels:
        assert loop[0] == loop[-1] and all(0 <= v < p.grid.count for v in loop)
        cells = p.grid.cells[loop]
        assert len(set(cells[:, 2])) == 1  # one level
        pts = p.grid.points[loop][:, :2] - centre[:2]
        angle = np.unwrap(np.arctan2(pts[:, 1], pts[:, 0]))
        assert abs(abs(angle[-1] - angle[0]) - 2 * np.pi) < 1e-6  # goes once around the sphere
    plans = cl.circling_plans(p)
    assert len(plans) == len(levels)
    assert sum(len(x) for x in levels) - len(plans[0]) < len(levels)  # dz=1: every level
    n_levels = [len({tuple(c) for c in p.grid.cells[pl][:, 2:]}) for pl in plans]
    assert n_levels == [-(-len(levels) // dz) for dz in range(1, len(levels) + 1)]
    # centred vertically: the chosen levels' middle is the middle of all levels
    z_all = p.grid.cells[[lv[0] for lv in levels], 2]
    for pl in plans:
        z = np.unique(p.grid.cells[pl, 2])
        assert abs((z.min() + z.max()) / 2 - (z_all.min() + z_all.max()) / 2) <= 0.5


def test_circling_planner_scores_equal_evaluate(sphere_problem):
    from mocpp_app.planners.base import Termination
    from mocpp_app.planners.circling import CirclingPlanner

    result = CirclingPlanner().solve(sphere_problem, {}, 0, Termination())
    assert len(result.plans) == len(cl.circling_plans(sphere_problem))
    dense = result.plans[0]
    ev = sphere_problem.evaluate(list(dense.waypoint_ids))
    assert (ev.coverage_score, ev.energy) == (dense.coverage_score, dense.energy)
    assert dense.coverage_score < 0.05  # the densest sweep sees nearly everything
    energies = cl.plan_energies(sphere_problem, cl.circling_plans(sphere_problem))
    assert np.allclose(energies, [r.energy for r in result.plans])


def test_spirals_descend_through_every_level_one_sector_each(sphere_problem):
    from mocpp_app.planners import spirals as sp

    p = sphere_problem
    levels = cl.level_plans(p)
    every = sp._spirals(p, sp.PITCHES, sp.PHASES)
    assert len(every) == len(sp.PITCHES) * sp.PHASES
    level_of = {v: k for k, loop in enumerate(levels) for v in loop}
    centre = p.structure.centre
    for plan, pitch in zip(every, np.repeat(sp.PITCHES, sp.PHASES)):
        assert all(a != b for a, b in zip(plan, plan[1:]))
        k = [level_of[v] for v in plan]  # only circling-loop waypoints, top level down
        assert k == sorted(k, reverse=True)
        # a narrow sector of a small loop (the top one, say) may hold no waypoint: at most 2 skipped
        assert len(set(k)) >= len(levels) - 2
        xy = p.grid.points[plan][:, :2] - centre[:2]
        turn = np.unwrap(np.arctan2(xy[:, 1], xy[:, 0]))
        # one sector of 2 pi / pitch per level, always turning the same way: from somewhere in the
        # first visited level's sector to somewhere in the last one's
        sector = 2 * np.pi / pitch
        sectors = k[0] - k[-1]  # how many sectors lie between them
        assert np.all(np.diff(turn) > -1e-9)
        assert (sectors - 1) * sector - 1e-9 <= turn[-1] - turn[0] <= (sectors + 1) * sector + 1e-9
    kept = sp.spiral_plans(p)
    ev = p.evaluate_many(every)
    assert kept == [plan for plan, e in zip(every, ev) if e.collisions == 0]  # colliding ones dropped
    assert 0 < len(kept) < len(every)
    circling = p.evaluate_many(cl.circling_plans(p))

    def best(evs):  # cheapest plan with near-complete coverage
        return min(e.energy for e in evs if e.coverage_score <= 0.02)

    assert best(p.evaluate_many(kept)) < best(circling)  # why they are seeds
