"""Refinement (planners/refine.py, `mocpp refine`): real coverage engine on the sphere at 64 px.

Never a worse coverage score, never a colliding edge, strictly cheaper on a plan with a detour,
deterministic; the CLI writes a valid run file recording where each refined plan came from.
"""

from __future__ import annotations

import json
import random
import subprocess
import sys

import numpy as np
import pytest

from mocpp_app.cli import main
from mocpp_app.planners import refine as rf
from mocpp_app.planners.base import PlannerResult, PlanRecord
from mocpp_app.planners.circling import level_plans
from mocpp_app.runs import read_run_file, run_to_dict, write_json_atomic


def _all_clear(problem, points: np.ndarray) -> bool:
    """Every edge farther than the safety buffer from the sphere (the exact-for-segments test)."""
    return bool(
        problem.distance.segments_clear(points[:-1], points[1:], problem.settings.safety_buffer).all()
    )


@pytest.fixture(scope="module")
def detour(sphere_problem):
    """Six waypoints of a mid-level circling loop with a spike 2 m straight out between the 3rd and 4th."""
    levels = level_plans(sphere_problem)
    pts = sphere_problem.grid.points[levels[len(levels) // 2][:6]]
    radial = pts[3] - sphere_problem.structure.centre
    radial[2] = 0.0
    spike = pts[3] + 2.0 * radial / np.linalg.norm(radial)
    return np.vstack([pts[:3], spike, pts[3:]]), spike


def test_candidate_moves_are_valid_paths_and_reorders_are_permutations():
    rng = np.random.default_rng(0)
    points = rng.normal(size=(9, 3)) * 5
    cands = rf.candidate_moves(points)
    kinds = {k for k, _ in cands.groups}
    assert kinds == set(rf.MOVE_KINDS)
    n = len(points)
    for kind, idx in cands.groups:
        assert idx.min() >= 0 and idx.max() < len(cands.table)
        if kind in ("two_opt", "or_opt"):  # same waypoints, another order, never the same order
            assert (np.sort(idx, axis=1) == np.arange(n)).all()
            assert not (idx == np.arange(n)).all(axis=1).any()
        if kind in ("drop", "shortcut"):  # a strictly increasing subsequence, shorter
            assert idx.shape[1] < n and (np.diff(idx, axis=1) > 0).all()
    assert {k for k, _ in rf.candidate_moves(points, ("drop",)).groups} == {"drop"}


def test_round_moves_spread_a_corner_over_k_points_inside_it():
    corner = np.array([[0.0, 0.0, 5.0], [4.0, 0.0, 5.0], [4.0, 4.0, 5.0], [8.0, 4.0, 5.0]])
    cands = rf.candidate_moves(corner, ("round",))
    rounds = [idx for kind, idx in cands.groups if kind == "round"]
    assert {idx.shape[1] - len(corner) + 1 for idx in rounds} == set(rf.ROUND_POINTS)
    base = rf.path_energy(corner, 0.1, 1.0)
    for idx in rounds:
        paths = cands.table[idx]
        at_first = idx[:, 1] >= len(corner)  # rounding waypoint 1 (the other rows round waypoint 2)
        for path in paths[at_first]:
            k = len(path) - len(corner) + 1
            arc = path[1 : 1 + k]
            assert arc[0][1] == 0.0 and arc[-1][0] == 4.0  # starts on the incoming, ends on the outgoing edge
            assert (arc[:, 0] <= 4.0 + 1e-9).all() and (arc[:, 1] >= -1e-9).all()  # inside the corner
            assert np.allclose(path[1 + k :], corner[2:]) and np.allclose(path[0], corner[0])
            assert rf.path_energy(path, 0.1, 1.0) < base


def test_coverage_view_lost_area_is_what_the_rest_of_the_path_does_not_see(sphere_problem):
    levels = level_plans(sphere_problem)
    pts = sphere_problem.grid.points[levels[len(levels) // 2]]
    ev = sphere_problem.evaluate(pts)
    areas = sphere_problem.face_areas
    view = rf.CoverageView(sphere_problem, pts, areas)
    recs = sphere_problem.edge_records(pts[:-1], pts[1:])
    n_edges = len(pts) - 1
    pairs = [(0, 1), (2, 4), (n_edges - 2, n_edges), (1, n_edges - 1), (2, 4), (0, n_edges)]
    expected = []
    for r0, r1 in pairs:
        rest = np.zeros(len(areas), dtype=bool)
        for e, rec in enumerate(recs):
            if not (r0 <= e < r1) and not rec.collides:
                rest[rec.visible] = True
        expected.append(float(areas[ev.covered & ~rest].sum()))
    got = view.lost_areas(*np.array(pairs).T)  # a pair given twice: computed once, answered twice
    assert got == pytest.approx(expected, abs=1e-9)
    assert got[-1] == pytest.approx(ev.covered_area)


def test_detour_is_removed_energy_strictly_lower_coverage_no_worse(sphere_problem, detour):
    plan, spike = detour
    start = sphere_problem.evaluate(plan)
    assert start.collisions == 0
    res = rf.refine_plan(sphere_problem, plan, max_seconds=None, max_evaluations=150)
    assert res.energy < start.energy - 1.0  # the spike alone costs > 0.4 m of travel and two sharp turns
    assert res.coverage_score <= start.coverage_score
    assert not np.any(np.all(np.abs(res.waypoints - spike) < 1e-3, axis=1))  # the spike is gone
    assert res.collisions == 0 and _all_clear(sphere_problem, res.waypoints)
    again = sphere_problem.evaluate(res.waypoints)  # what the result says is what the engine says
    assert (again.coverage_score, again.energy) == pytest.approx((res.coverage_score, res.energy), abs=1e-9)
    assert res.start_energy == pytest.approx(start.energy)


def test_refinement_never_worsens_coverage_nor_adds_a_collision(sphere_problem):
    rng = random.Random(4)
    grid = sphere_problem.grid
    tried = 0
    while tried < 3:
        ids = [rng.randrange(grid.count) for _ in range(6)]
        start = sphere_problem.evaluate(ids)
        if start.collisions:
            continue
        tried += 1
        res = rf.refine_plan(sphere_problem, ids, max_seconds=None, max_evaluations=60)
        assert res.coverage_score <= start.coverage_score
        assert res.energy <= start.energy
        assert res.collisions == 0 and _all_clear(sphere_problem, res.waypoints)
        assert np.isfinite(res.waypoints).all()
        lengths = np.linalg.norm(np.diff(res.waypoints, axis=0), axis=1)
        assert lengths.min() > 0.0


def test_refinement_is_deterministic(sphere_problem, detour):
    plan, _ = detour
    a = rf.refine_plan(sphere_problem, plan, max_seconds=None, max_evaluations=40)
    b = rf.refine_plan(sphere_problem, plan, max_seconds=None, max_evaluations=40)  # edges now memoised
    assert np.array_equal(a.waypoints, b.waypoints)
    assert (a.energy, a.coverage_score, a.moves) == (b.energy, b.coverage_score, b.moves)
    assert a.evaluations == b.evaluations <= 40


def test_bad_arguments_are_refused(sphere_problem, detour):
    with pytest.raises(Exception, match="moves must be some of"):
        rf.refine_plan(sphere_problem, detour[0], kinds=("teleport",))
    with pytest.raises(Exception, match="at least two"):
        rf.refine_plan(sphere_problem, detour[0][:1])


@pytest.fixture(scope="module")
def run_file(sphere_problem, detour, tmp_path_factory):
    """A mocpp-run/1 file at 64 px: plan 0 the detour (positions), plan 1 a circling level (grid IDs)."""
    levels = level_plans(sphere_problem)
    ids = levels[len(levels) // 2]
    records = []
    for plan in (detour[0], np.asarray(ids)):
        ev = sphere_problem.evaluate(plan)
        pts, pids = sphere_problem.positions(plan)
        records.append(
            PlanRecord(
                pts, None if pids is None else tuple(pids), ev.coverage_score, ev.energy, ev.collisions
            )
        )
    result = PlannerResult("circling", {}, 0, records, [], 2, 0.1)
    path = tmp_path_factory.mktemp("refine") / "run.json"
    write_json_atomic(path, run_to_dict(sphere_problem, result, (1.01, 121.0), 0.0))
    return path


def test_a_run_file_gives_back_the_exact_positions_it_scored(sphere_problem, detour, tmp_path):
    """A refined plan mixes grid points with new ones; the run file must hold every position exactly,
    so scoring it again (mocpp evaluate, the workbench's selection) gives the recorded scores. At 0.1 mm
    a grazing view moved a SSIV plan's coverage score by 0.005."""
    from mocpp_app.runs import plan_file, plan_points, waypoints_from_json

    res = rf.refine_plan(sphere_problem, detour[0], max_seconds=None, max_evaluations=40)
    free = np.vstack([res.waypoints, sphere_problem.grid.points[:1] + np.pi * 1e-5])  # no 0.1 mm value
    levels = level_plans(sphere_problem)
    grid = np.asarray(levels[len(levels) // 2])
    records = []
    for plan in (free, grid):
        ev = sphere_problem.evaluate(plan)
        pts, pids = sphere_problem.positions(plan)
        ids = None if pids is None else tuple(pids)
        records.append(PlanRecord(pts, ids, ev.coverage_score, ev.energy, ev.collisions))
    result = PlannerResult("refine", {}, 0, records, [], 2, 0.1)
    path = tmp_path / "run.json"
    write_json_atomic(path, run_to_dict(sphere_problem, result, (1.01, 121.0), 0.0))
    doc = read_run_file(path)
    for rec, plan in zip(records, doc["plans"]):
        assert np.array_equal(np.asarray(plan["waypoints"]), rec.waypoints)  # no rounding at all
        assert np.array_equal(plan_points(sphere_problem, plan), rec.waypoints)
        exported = waypoints_from_json(plan_file(doc, plan, "refine"))
        assert np.array_equal(exported, rec.waypoints)  # the plan file a vehicle export starts from
    old = dict(doc["plans"][1], waypoints=np.round(records[1].waypoints, 4).tolist())
    assert np.array_equal(plan_points(sphere_problem, old), records[1].waypoints)  # older files


def _mocpp(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "mocpp_app", *args], capture_output=True, text=True, timeout=240
    )


def test_cli_writes_a_run_file_with_refined_from(run_file, tmp_path):
    src = read_run_file(run_file)
    out = tmp_path / "refined.json"
    common = ("--max-evaluations", "30", "--engine", "raster", "--workers", "1", "--quiet")
    proc = _mocpp("refine", str(run_file), "--plan-id", "1", *common, "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.count("\n") == 1 and proc.stdout.startswith("refined plan 1 of run.json: energy")
    doc = read_run_file(out)
    assert doc["planner"]["name"] == "refine" and doc["planner"]["params"]["plan_ids"] == [1]
    (plan,) = doc["plans"]
    assert plan["refined_from"] == 1 and plan["nondominated"]
    source = src["plans"][1]
    assert plan["coverage_score"] <= source["coverage_score"] and plan["energy"] <= source["energy"]
    assert doc["settings"]["resolution"] == 64 and doc["structure"]["sha256"] == src["structure"]["sha256"]
    json.loads(out.read_text())  # plain JSON

    front = tmp_path / "front.json"
    proc = _mocpp("refine", str(run_file), "--all-front", *common, "--out", str(front))
    assert proc.returncode == 0, proc.stderr
    doc = read_run_file(front)
    assert sorted(p["refined_from"] for p in doc["plans"]) == sorted(
        p["id"] for p in src["plans"] if p["nondominated"]
    )


def test_cli_bad_plan_id_or_file_is_one_line(run_file, tmp_path, capsys):
    out = str(tmp_path / "x.json")
    assert main(["refine", str(run_file), "--plan-id", "99", "--out", out]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no plan with id 99 (ids 0..1)" in err[0] and err[0].startswith("mocpp: error:")

    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    assert main(["refine", str(bad), "--plan-id", "0", "--out", out]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("mocpp: error:")

    assert main(["refine", str(run_file), "--out", out]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--plan-id" in err[0]
    assert not (tmp_path / "x.json").exists()


def _changed_span(cur: np.ndarray, new: np.ndarray) -> tuple[int, int]:
    """(lo, hi): new replaces cur[lo:hi], by coordinates (longest common prefix, then suffix)."""
    m = min(len(cur), len(new))
    same = np.all(cur[:m] == new[:m], axis=1)
    pre = m if same.all() else int(np.argmin(same))
    same_end = np.all(cur[len(cur) - m :][::-1] == new[len(new) - m :][::-1], axis=1)
    suf = min(m if same_end.all() else int(np.argmin(same_end)), m - pre)
    return pre, len(cur) - suf


@pytest.mark.parametrize("n", [2, 3, 5, 40])
def test_incremental_pricing_equals_whole_path_energies(n):
    """priced() takes each candidate's energy from the window around its change; it must give every
    candidate kind the energy and the edge filter that the whole candidate path gives."""
    from mocpp_app.energy import edge_lengths, path_energies

    rng = np.random.default_rng(n)
    points = np.round(np.cumsum(rng.normal(size=(n, 3)) * 3.0, axis=0), 4)
    if n > 3:  # a path that passes a point twice: spans compare coordinates, not table rows
        points[n // 2] = points[1]
    cands = rf.candidate_moves(points)
    assert cands.size == n and {k for k, _ in cands.groups} >= ({"drop", "two_opt"} if n > 3 else set())
    floor = 0.8
    labels, paths, energies, spans = rf.priced(cands, 0.1, 1.0, floor, np.inf)
    for row, (lo, hi) in zip(paths, spans):
        assert (lo, hi) == _changed_span(points, cands.table[row])
    want = {}
    for kind, idx in cands.groups:
        if idx.shape[1] < 2:
            continue
        pts = cands.table[idx]
        e = path_energies(pts, 0.1, 1.0)
        keep = edge_lengths(pts).min(axis=1) >= floor
        for row, ok, energy in zip(idx, keep, e):
            if ok:
                want.setdefault((kind, row.tobytes()), []).append(energy)
    got = {}
    for kind, row, energy in zip(labels, paths, energies):
        got.setdefault((kind, row.tobytes()), []).append(energy)
    assert got.keys() == want.keys() and len(paths) == sum(map(len, want.values()))
    for key, values in want.items():
        assert np.allclose(sorted(got[key]), sorted(values), rtol=0, atol=1e-9)
    assert list(energies) == sorted(energies)
    below = float(np.median(energies)) if len(energies) else 0.0
    assert all(e < below for e in rf.priced(cands, 0.1, 1.0, floor, below)[2])


def test_a_continued_refinement_does_not_score_again_what_failed(sphere_problem, monkeypatch):
    """Calls sharing a RefineMemory continue one search: the second does not score again the
    candidates the first found wanting, where a fresh call on the same plan does."""
    levels = level_plans(sphere_problem)
    plan = sphere_problem.grid.points[levels[len(levels) // 2]]
    scored: list[set[bytes]] = []
    real = sphere_problem.evaluate_many

    def recording(plans):
        scored[-1].update(np.asarray(p, dtype=float).tobytes() for p in plans)
        return real(plans)

    monkeypatch.setattr(sphere_problem, "evaluate_many", recording)

    def run(points, memory):
        scored.append(set())
        res = rf.refine_plan(sphere_problem, points, max_seconds=None, max_evaluations=24, memory=memory)
        return res, scored[-1] - {np.asarray(points, dtype=float).tobytes()}

    memory = rf.RefineMemory()
    first, a = run(plan, memory)
    assert memory.failed and memory.cap == pytest.approx(first.start_coverage_score, abs=1e-9)
    _, continued = run(first.waypoints, memory)
    _, fresh = run(first.waypoints, None)
    assert len(a & continued) < len(a & fresh)


def test_the_coarse_screen_renders_fewer_edges_and_every_accepted_move_is_scored_in_full(sphere, monkeypatch):
    """A refinement screened through 64 px images of a 256 px problem: once its trial is passed it
    turns candidates down without rendering them at 256 px, yet its result is what the 256 px engine
    says of it (no worse coverage, cheaper), as a refinement without the screen."""
    from mocpp_app.problem import InspectionProblem
    from mocpp_app.settings import ModelSettings

    monkeypatch.setattr(rf, "SCREEN_TRIAL", 6)  # a short trial, so that this short search uses it ...
    monkeypatch.setattr(rf, "SCREEN_MIN_GAIN", 0.0)  # ... though the trial's first coarse path dominates

    def problem():
        return InspectionProblem(sphere, ModelSettings(resolution=256), engine="raster")

    with problem() as p:
        levels = level_plans(p)
        plan = p.grid.points[np.concatenate([levels[len(levels) // 2], levels[len(levels) // 2 + 1]])]
        plain = rf.refine_plan(p, plan, max_seconds=None, max_evaluations=48, screen_pixels=None)
        assert plain.screened == 0
    with problem() as p:
        res = rf.refine_plan(p, plan, max_seconds=None, max_evaluations=48, screen_pixels=64)
        assert p.visibility.screen_frames > 0
        trial = p.coarse(64).screen_trial
        assert len(trial["verdicts"]) == 6 and rf.CoarseScreen(p, p.coarse(64)).trusted
        assert trial["spent"] > 0 and trial["saved"] > 0
    assert res.screened > 0 and res.evaluations == plain.evaluations == 48
    assert res.new_edges < plain.new_edges  # renders at 256 px
    assert res.energy < res.start_energy - 0.5 and res.coverage_score <= res.start_coverage_score
    with problem() as fresh:
        again = fresh.evaluate(res.waypoints)
    assert (again.coverage_score, again.energy) == pytest.approx((res.coverage_score, res.energy), abs=1e-9)
    assert res.to_dict()["screened"] == res.screened


def test_the_coarse_screen_is_applied_only_after_a_trial_it_passes():
    """CoarseScreen.trusted: on trial until SCREEN_TRIAL verdicts; then applied only if it turned down
    no good candidate and would have saved SCREEN_MIN_GAIN times the render time it cost (the full
    frames it saves at the problem's measured time per frame); decided once."""
    from types import SimpleNamespace

    problem = SimpleNamespace(visibility=SimpleNamespace(seconds=10.0, frames_rendered=1000))  # 10 ms
    n = rf.SCREEN_TRIAL
    enough = int(np.ceil(rf.SCREEN_MIN_GAIN * 100)) + 1  # frames saved, against 1 s spent
    good = [(True, False)] * 10 + [(False, True)] * (n - 10)
    cases = [
        ([(True, False)] * (n - 1), enough, None),  # still on trial
        (good, enough, True),
        (good, enough - 2, False),  # saves too little
        ([(True, True)] + [(True, False)] * (n - 1), enough, False),  # turned a good one down
    ]
    for verdicts, saved, expected in cases:
        coarse = SimpleNamespace(screen_trial={"verdicts": list(verdicts), "saved": saved, "spent_s": 1.0})
        screen = rf.CoarseScreen(problem, coarse)
        assert screen.trusted is expected
        problem.visibility.seconds = 1e-6  # full frames now nearly free: the verdict taken stands
        assert screen.trusted is expected
        problem.visibility.seconds = 10.0
    coarse = SimpleNamespace(screen_trial={})
    screen = rf.CoarseScreen(problem, coarse)
    for _ in range(n + 5):
        screen.record(True, False)
    assert len(coarse.screen_trial["verdicts"]) == n  # the trial's verdicts only
