"""NSGA-II and MOEA/D on the small sphere: reproducible, real evaluation counts, seeding, cancel,
MOEA/D mating with real neighbours, and the runner's session file."""

from __future__ import annotations

import random

import numpy as np
import pytest

from mocpp_app.planners.base import Termination
from mocpp_app.planners.circling import circling_plans, level_plans
from mocpp_app.planners.moead import MoeadPlanner
from mocpp_app.planners.nsga2 import Nsga2Planner
from mocpp_app.planners.spirals import spiral_plans


@pytest.fixture
def counted(sphere_problem, monkeypatch):
    """The sphere problem with evaluate_many wrapped to count the plans actually passed to it."""
    calls: list[int] = []
    original = sphere_problem.evaluate_many

    def evaluate_many(plans):
        calls.append(len(plans))
        return original(plans)

    monkeypatch.setattr(sphere_problem, "evaluate_many", evaluate_many)
    return sphere_problem, calls


def _signature(result):
    return [(r.waypoint_ids, r.coverage_score, r.energy) for r in result.plans], [
        (h.generation, h.evaluations, h.hypervolume) for h in result.history
    ]


def test_nsga2_same_seed_same_result_and_other_seed_differs(sphere_problem):
    params = {"generations": 6, "pop_size": 16}
    a = Nsga2Planner().solve(sphere_problem, params, 7, Termination())
    b = Nsga2Planner().solve(sphere_problem, params, 7, Termination())
    c = Nsga2Planner().solve(sphere_problem, params, 8, Termination())
    assert _signature(a) == _signature(b)
    assert _signature(a) != _signature(c)
    evolved = [h for h in a.history if "refined" not in h.message]  # the default refinement adds one
    assert len(evolved) == 7 and len(a.history) <= 8 and a.history[-1].generation == 6


def test_nsga2_counts_real_evaluations_one_batch_per_generation(counted):
    problem, calls = counted
    gens = 8
    res = Nsga2Planner().solve(
        problem, {"generations": gens, "pop_size": 20, "refine": False, "trim": False}, 1, Termination()
    )
    assert res.evaluations == sum(calls)
    assert len(calls) <= gens + 1  # initial population + at most one batch per generation
    assert calls[0] == 20
    assert res.evaluations < 20 * (gens + 1)  # unchanged clones are not re-evaluated
    assert [h.evaluations for h in res.history][-1] == res.evaluations
    for rec in res.plans:  # reported scores are true scores
        ev = problem.evaluate(list(rec.waypoint_ids))
        assert (ev.coverage_score, ev.energy) == (rec.coverage_score, rec.energy)


def test_seeded_population_starts_from_circling_plans(sphere_problem):
    circling = {tuple(p) for p in circling_plans(sphere_problem)}
    pool = circling | {tuple(p) for p in spiral_plans(sphere_problem)}
    seeded = Nsga2Planner().solve(
        sphere_problem,
        {"generations": 0, "pop_size": 40, "p_seeded": 1.0, "refine": False, "trim": False},
        0,
        Termination(),
    )
    assert {r.waypoint_ids for r in seeded.plans} <= circling  # the published pool by default
    assert seeded.extra["seeded_initial"] == 40
    with_spirals = Nsga2Planner().solve(
        sphere_problem,
        {
            "generations": 0,
            "pop_size": 40,
            "p_seeded": 1.0,
            "seed_spirals": True,
            "refine": False,
            "trim": False,
        },
        0,
        Termination(),
    )
    initial = {r.waypoint_ids for r in with_spirals.plans}
    assert initial <= pool and initial - circling
    unseeded = Nsga2Planner().solve(
        sphere_problem, {"generations": 0, "pop_size": 40, "seeded": False, "refine": False}, 0, Termination()
    )
    assert unseeded.extra["seeded_initial"] == 0
    assert not {r.waypoint_ids for r in unseeded.plans} & pool
    assert all(2 <= len(r.waypoint_ids) <= 15 for r in unseeded.plans)


def test_cancelled_run_returns_its_partial_front(sphere_problem):
    term = Termination()
    seen = []

    def cb(progress):
        seen.append(progress)
        if progress.generation == 3:
            term.cancel.set()

    res = Nsga2Planner().solve(sphere_problem, {"generations": 400, "pop_size": 16}, 0, term, cb)
    assert res.cancelled and res.history[-1].generation == 3 and len(seen) == 4
    front = res.objectives()[res.nondominated()]
    assert len(front) > 0
    assert {tuple(p) for p in front} == {tuple(p) for p in seen[-1].front}


def test_a_stop_during_the_final_refinement_marks_the_run_cancelled(sphere_problem, monkeypatch):
    from mocpp_app.planners import refine

    term = Termination()
    real = refine.refine_plan

    def stopped_midway(*args, **kwargs):  # the stop signal arrives while the first plan is refined
        term.cancel.set()
        return real(*args, **kwargs)

    monkeypatch.setattr(refine, "refine_plan", stopped_midway)
    res = Nsga2Planner().solve(sphere_problem, {"generations": 2, "pop_size": 16}, 0, term)
    assert res.cancelled  # a half-refined run is not a finished one (an experiment reruns it)
    done = res.extra.get("refined", [])  # a plan refined or repaired before the stop was seen is kept
    assert all(i["stopped"] == "cancelled" for i in done)  # ... and says it was not finished


def test_termination_limits_stop_nsga2(sphere_problem):
    res = Nsga2Planner().solve(sphere_problem, {"pop_size": 16}, 0, Termination(max_evaluations=30))
    assert 30 <= res.evaluations < 30 + 16
    res = Nsga2Planner().solve(sphere_problem, {"pop_size": 16}, 0, Termination(max_generations=2))
    assert res.history[-1].generation == 2


def test_moead_mates_with_real_neighbours_and_stops_on_real_evaluations(counted):
    problem, calls = counted
    res = MoeadPlanner().solve(
        problem, {"evaluations": 120, "pop_size": 20, "refine": False, "trim": False}, 3, Termination()
    )
    assert res.evaluations == sum(calls) == 120  # exactly the budget, counted by us
    assert res.extra["platypus_nfe"] > res.evaluations  # Platypus' own counter overcounts
    assert res.extra["self_matings"] == 0
    m, nb = res.extra["matings"], res.extra["neighbour_matings"]
    # partner from the neighbourhood with p delta (0.8), else from the whole population
    assert m > 60 and 0.65 < nb / m < 0.97
    assert len(calls) == len(res.history)  # one batch per generation


def test_moead_partner_is_never_itself_and_comes_from_the_neighbourhood():
    import random

    from platypus import Problem

    from mocpp_app.planners.moead import BatchedMOEAD

    algo = BatchedMOEAD(Problem(1, 2), random.Random(0), None, None, population_size=20, delta=1.0)
    algo.weights = [[i / 19, 1 - i / 19] for i in range(20)]
    algo.neighborhoods = [sorted(range(20), key=lambda j, i=i: abs(i - j))[:10] for i in range(20)]
    assert all(algo.neighborhoods[i][0] == i for i in range(20))  # Platypus' order: itself first
    for i in range(20):
        for _ in range(50):
            mating = algo._get_mating_indices(i)
            assert mating[0] != i and mating[0] in algo.neighborhoods[i]
            assert sorted(mating) == sorted(algo.neighborhoods[i])


def test_moead_same_seed_same_result(sphere_problem):
    params = {"evaluations": 60, "pop_size": 12}
    a = MoeadPlanner().solve(sphere_problem, params, 5, Termination())
    b = MoeadPlanner().solve(sphere_problem, params, 5, Termination())
    assert _signature(a) == _signature(b)


def test_runner_writes_valid_session_files_during_and_after_the_run(sphere_problem, tmp_path, monkeypatch):
    from mocpp_app.planners import runner
    from mocpp_app.runs import RUN_FORMAT, SessionStore

    monkeypatch.setattr(runner, "SESSION_WRITE_INTERVAL_S", 0.0)
    store = SessionStore(tmp_path)
    sid = store.new_id("nsga2")
    snapshots = []

    def cb(progress):
        if progress.generation >= 1:
            snapshots.append(store.load(sid))

    result, run = runner.execute(
        sphere_problem, "nsga2", {"generations": 3, "pop_size": 12}, 0, Termination(), cb, (store, sid)
    )
    assert "refined" in result.extra  # the default final refinement reports one more snapshot
    assert len(snapshots) == 4
    for snap in snapshots:
        assert snap["format"] == RUN_FORMAT and snap["plans"] and snap["extra"]["running"]
        assert all(p["nondominated"] for p in snap["plans"])
    final = store.load(sid)
    assert final == run and final["evaluations"] == result.evaluations
    assert final["reference_point"][0] == pytest.approx(1.01)
    hv = [h["hypervolume"] for h in final["history"]]
    assert np.all(np.diff(hv) >= -1e-9)  # the archive's front never loses hypervolume
    assert final["hypervolume"] == pytest.approx(hv[-1], abs=1e-5)


def test_seed_all_starts_from_every_pool_plan_and_published_draws_are_the_reference_codes() -> None:
    """Without seed_all the draws are the reference code's, with replacement, from the same random
    stream; seed_all keeps them and only swaps copies of repeated plans for the plans they missed."""
    from mocpp_app.planners.evolution import initial_genomes
    from mocpp_app.planners.operators import random_plan

    pool = [[1000 + i, 2000 + i] for i in range(9)]  # IDs no random plan of 100 candidates has
    rng, want = random.Random(0), []
    for _ in range(40):
        want.append(list(pool[rng.randrange(9)]) if rng.random() < 0.35 else random_plan(rng, 100))
    got, seeded = initial_genomes(random.Random(0), 40, 100, pool, 0.35)
    assert got == want and seeded == sum(g in pool for g in want)
    missed = [p for p in pool if p not in want]
    assert missed and seeded >= len(pool)  # the case seed_all is for (3 of 9 missed in 13 draws)
    filled, seeded_all = initial_genomes(random.Random(0), 40, 100, pool, 0.35, seed_all=True)
    assert seeded_all == seeded and all(p in filled for p in pool)
    changed = [i for i, (a, b) in enumerate(zip(filled, want)) if a != b]
    assert len(changed) == len(missed)  # one slot per missed plan, each a repeated plan's copy
    assert all(want[i] in pool and want.count(want[i]) > 1 for i in changed)
    for seed in range(50):  # draws that hold every plan already are left as they are
        plain, _ = initial_genomes(random.Random(seed), 40, 100, pool[:3], 0.5)
        if all(p in plain for p in pool[:3]):
            assert initial_genomes(random.Random(seed), 40, 100, pool[:3], 0.5, seed_all=True)[0] == plain
    few, _ = initial_genomes(random.Random(1), 40, 100, pool, 0.1, seed_all=True)  # fewer copies than plans
    copies = [g for g in few if g in pool]
    assert len({tuple(g) for g in copies}) == len(copies)  # every copy a different plan


def test_operators_published_is_the_papers_operators_whatever_the_other_params_say(sphere_problem):
    base = {"generations": 4, "pop_size": 16}
    plain = Nsga2Planner().solve(
        sphere_problem,
        {**base, "mutation": "reference", "seed_all": False, "refine": False, "trim": False},
        3,
        Termination(),
    )
    opted = {"mutation": "smooth", "seed_spirals": True, "refine": True, "operators": "published"}
    preset = Nsga2Planner().solve(sphere_problem, {**base, **opted}, 3, Termination())
    assert _signature(preset) == _signature(plain)
    assert (preset.params["mutation"], preset.params["seed_spirals"], preset.params["refine"]) == (
        "reference",
        False,
        False,
    )
    assert "refined" not in preset.extra
    moead = MoeadPlanner().solve(
        sphere_problem, {"evaluations": 60, "pop_size": 12, **opted}, 3, Termination()
    )
    assert moead.params["mutation"] == "reference" and "refined" not in moead.extra


def test_repair_stage_adds_copies_that_see_more_and_keeps_their_sources(sphere_problem):
    base = {"generations": 3, "pop_size": 16, "refine_evaluations": 40, "refine_plans": 3, "trim": False}
    plain = Nsga2Planner().solve(sphere_problem, {**base, "repair": False}, 5, Termination())
    params = {**base, "repair_evaluations": 90}
    repaired = Nsga2Planner().solve(sphere_problem, params, 5, Termination())  # repair is the default
    assert repaired.params["repair"] is True
    info = [i for i in repaired.extra["refined"] if "repaired_from" in i]
    assert info, "no front plan was repaired"
    n = len(plain.plans)
    assert len(repaired.plans) == n + len(info)  # copies are added, their sources stay
    for old, new in zip(plain.plans, repaired.plans[:n]):  # the refinement before it is unchanged
        assert (old.coverage_score, old.energy) == (new.coverage_score, new.energy)
    assert sum(i["evaluations"] for i in info) <= 90
    for item in info:
        new, src = repaired.plans[item["plan"]], repaired.plans[item["repaired_from"]]
        assert item["plan"] >= n and new.waypoint_ids is None
        assert new.coverage_score < src.coverage_score and new.collisions == 0
        assert item["start"] == [round(src.coverage_score, 6), round(src.energy, 6)]
        assert item["viewpoints_inserted"] >= 1
        assert new.coverage_score <= item["repaired"][0] + 1e-6 and new.energy <= item["repaired"][1] + 1e-6
        ev = sphere_problem.evaluate(new.waypoints)
        assert (ev.coverage_score, ev.energy) == pytest.approx((new.coverage_score, new.energy), abs=1e-9)
    again = Nsga2Planner().solve(sphere_problem, params, 5, Termination())
    assert _signature(again) == _signature(repaired)  # an evaluation budget: deterministic
    published = Nsga2Planner().solve(sphere_problem, {**params, "operators": "published"}, 5, Termination())
    assert published.params["repair"] is False and "refined" not in published.extra


def test_refine_stage_replaces_front_plans_by_cheaper_ones_deterministically(sphere_problem):
    from mocpp_app.analysis.hypervolume import hypervolume

    base = {"generations": 3, "pop_size": 16, "repair": False, "trim": False}
    plain = Nsga2Planner().solve(sphere_problem, {**base, "refine": False}, 5, Termination())
    params = {**base, "refine_evaluations": 40, "refine_plans": 2}
    refined = Nsga2Planner().solve(sphere_problem, params, 5, Termination())  # refine is the default
    again = Nsga2Planner().solve(sphere_problem, params, 5, Termination())  # edges now memoised
    assert refined.params["refine"] is True
    assert _signature(refined) == _signature(again)  # an evaluation budget: the same result
    assert _signature(refined)[1][:-1] == _signature(plain)[1]  # the evolution itself is unchanged
    info = refined.extra["refined"]
    assert 1 <= len(info) <= 2 and len(refined.plans) == len(plain.plans)
    assert sum(i["evaluations"] for i in info) <= 40
    for item in info:
        new, src = refined.plans[item["plan"]], plain.plans[item["refined_from"]]
        assert new.waypoint_ids is None and src.waypoint_ids is not None
        assert new.coverage_score <= src.coverage_score and new.energy < src.energy
        assert item["start"] == [round(src.coverage_score, 6), round(src.energy, 6)]
        assert new.collisions == 0
        ev = sphere_problem.evaluate(new.waypoints)
        assert (ev.coverage_score, ev.energy) == pytest.approx((new.coverage_score, new.energy), abs=1e-9)
    ref = (1.01, 121.35)
    obj = refined.objectives()
    front = obj[refined.nondominated()]
    assert len(front) == len(np.unique(front, axis=0))
    assert not any(  # the front stays non-dominated
        np.all(q <= p) and np.any(q < p) for p in front for q in obj
    )
    assert hypervolume(front, ref) > hypervolume(plain.objectives()[plain.nondominated()], ref)
    from mocpp_app.planners.reference import reference_point

    last = refined.history[-1]  # the history ends at the refined front (at the run's reference point)
    assert "refined" in last.message
    assert last.hypervolume == pytest.approx(hypervolume(front, reference_point(sphere_problem)))


def test_repair_refines_the_cheapest_copy_first_in_rounds(sphere_problem):
    """FrontRepair's refinement rounds go to the cheapest repaired copy until it converges; the
    copies' evaluations stay within the budget and each says how many rounds it had."""
    import threading
    import types

    from mocpp_app.planners.base import PlanRecord
    from mocpp_app.planners.circling import level_plans
    from mocpp_app.planners.evolution import REPAIR_ROUND, FrontRepair

    points = sphere_problem.grid.points
    levels = sorted(level_plans(sphere_problem), key=lambda ids: points[ids][:, 2].mean())
    plans = []
    for ids in levels[-3:-1]:  # two loops below the top: each misses part of the cap
        ev = sphere_problem.evaluate(points[ids])
        plans.append(PlanRecord(points[ids], None, ev.coverage_score, ev.energy, ev.collisions))
    top = points[levels[-1]]  # the run "knows" the cap: the top loop sees it
    ev = sphere_problem.evaluate(top)
    plans.append(PlanRecord(top, None, ev.coverage_score, ev.energy, ev.collisions))
    stop = types.SimpleNamespace(cancel=threading.Event())
    budget = 3 * REPAIR_ROUND
    repair = FrontRepair.start(sphere_problem, plans, [0, 1], {"repair_evaluations": budget}, stop)
    for i in repair.todo:
        repair.make(i, plans[i], 600.0)
    out, info = repair.finish(plans, 600.0)
    assert len(info) == 2 and len(out) == len(plans) + 2
    assert sum(i["evaluations"] for i in info) <= budget
    cheap, dear = sorted(info, key=lambda i: i["repaired"][1])
    assert cheap["refine_rounds"] >= 1
    assert dear["refine_rounds"] == 0 or cheap["stopped"] == "converged"
    for item in info:
        new = out[item["plan"]]
        assert new.coverage_score <= item["repaired"][0] + 1e-6 and new.energy <= item["repaired"][1] + 1e-6
        assert new.coverage_score < plans[item["repaired_from"]].coverage_score


def test_a_front_plan_a_repaired_copy_dominates_is_not_refined(sphere_problem):
    """The loop just below the top, refined and repaired, sees more than that loop and the top one
    flown together, for less energy; the pair has nothing to repair (the run knows nothing it
    misses), so it comes last and is not refined (its share is saved, not passed on)."""
    import threading
    import types

    from mocpp_app.planners.base import PlanRecord
    from mocpp_app.planners.circling import level_plans
    from mocpp_app.planners.evolution import refine_front

    points = sphere_problem.grid.points
    levels = [
        points[ids] for ids in sorted(level_plans(sphere_problem), key=lambda ids: points[ids][:, 2].mean())
    ]

    def record(p):
        ev = sphere_problem.evaluate(p)
        return PlanRecord(p, None, ev.coverage_score, ev.energy, ev.collisions)

    loop, pair = record(levels[-2]), record(np.concatenate([levels[-1], levels[-2]]))
    assert pair.coverage_score < loop.coverage_score and pair.energy > loop.energy  # both on the front
    params = {
        "refine_plans": 2,
        "refine_evaluations": 40,
        "refine_seconds": 600.0,
        "repair": True,
        "repair_evaluations": 120,
    }
    stop = types.SimpleNamespace(cancel=threading.Event())
    out, info = refine_front(sphere_problem, [loop, pair], params, stop)
    refined = [i for i in info if "refined_from" in i]
    assert [i["refined_from"] for i in refined] == [0]
    assert refined[0]["evaluations"] <= 20  # its own share: the pair's was saved
    assert out[1] is pair
    copies = [i for i in info if "repaired_from" in i]
    assert [i["repaired_from"] for i in copies] == [0]
    copy = out[copies[0]["plan"]]
    assert copy.coverage_score <= pair.coverage_score and copy.energy <= pair.energy


def test_trim_estimates_equal_the_scores_of_every_prefix_and_suffix(sphere_problem):
    """The trim stage picks sub-paths by estimates from the memo; they must be the exact scores (up to
    summation order), colliding edges (penalty, nothing seen) included."""
    from mocpp_app.planners.trim import _estimates

    levels = level_plans(sphere_problem)
    ring = sphere_problem.grid.points[levels[len(levels) // 2][:5]]
    through = sphere_problem.structure.centre + np.array([0.0, 0.0, 0.3])  # inside the sphere: collides
    pts = np.vstack([ring[:3], through, ring[3:]])
    sphere_problem.evaluate(pts)
    pre, suf = _estimates(sphere_problem, pts)
    n = len(pts)
    exact = sphere_problem.evaluate_many([pts[:j] for j in range(2, n)] + [pts[k:] for k in range(1, n - 1)])
    got = np.vstack([pre, suf])
    assert any(e.collisions for e in exact) and any(not e.collisions for e in exact)
    want = np.array([(e.coverage_score, e.energy) for e in exact])
    assert np.allclose(got, want, rtol=0, atol=1e-9)


def test_trim_stage_adds_prefixes_and_suffixes_that_join_the_front(sphere_problem):
    from mocpp_app.analysis.hypervolume import hypervolume

    base = {"generations": 4, "pop_size": 16, "refine": False, "repair": False}
    plain = Nsga2Planner().solve(sphere_problem, {**base, "trim": False}, 5, Termination())
    trimmed = Nsga2Planner().solve(sphere_problem, base, 5, Termination())  # trim is the default
    assert trimmed.params["trim"] is True and "trimmed" not in plain.extra
    info, n = trimmed.extra["trimmed"], len(plain.plans)
    added = trimmed.plans[n:]
    assert [(r.coverage_score, r.energy) for r in trimmed.plans[:n]] == [
        (r.coverage_score, r.energy) for r in plain.plans
    ]
    assert added and info["added"] == len(added) and info["candidates"] >= info["scored"] >= len(added)
    front = trimmed.nondominated()
    sources = [r.waypoints for r, keep in zip(plain.plans, plain.nondominated()) if keep]
    for k, new in enumerate(added):
        m = len(new.waypoints)
        assert front[n + k]  # each joins the front
        ends = [(src[:m], src[-m:]) for src in sources if len(src) > m]
        assert any(np.array_equal(a, new.waypoints) or np.array_equal(b, new.waypoints) for a, b in ends)
        ev = sphere_problem.evaluate(new.waypoints)
        assert (ev.coverage_score, ev.energy) == pytest.approx((new.coverage_score, new.energy), abs=1e-9)
    ref = (1.01, 121.35)
    assert hypervolume(trimmed.objectives(), ref) > hypervolume(plain.objectives(), ref)
    again = Nsga2Planner().solve(sphere_problem, base, 5, Termination())
    assert _signature(again) == _signature(trimmed)
