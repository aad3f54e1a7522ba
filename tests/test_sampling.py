"""The sampling planner: roadmap, coverage guarantee, closed walk from q0, unreachable f, determinism."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading

import numpy as np
import pytest

from mocpp_app.planners.base import Termination
from mocpp_app.planners.sampling import Roadmap, SamplingPlanner, random_start, sweep_values, valid_positions
from mocpp_app.planners.tour_ip import euler_tour, solve_tour
from mocpp_app.problem import InspectionProblem
from mocpp_app.settings import ModelSettings
from tests.test_reachable import box_with_hidden_triangle

REACHABLE = (98.0 - 16.0 - 2.0) / 98.0  # the box's bottom face and the sealed triangle are never seen


@pytest.fixture(scope="module")
def box_problem():
    problem = InspectionProblem(box_with_hidden_triangle(), ModelSettings(resolution=32), engine="raster")
    yield problem
    problem.close()


def run(problem, seed=0, callback=None, termination=None, **params):
    planner = SamplingPlanner()
    resolved = planner.resolve_params({"starts": 1, **params})
    return planner.solve(problem, resolved, seed, termination or Termination(), callback)


def test_sweep_values_are_the_published_eleven():
    assert sweep_values(1.0) == tuple(round(v, 6) for v in np.linspace(0.1, 1.0, 11))
    assert SamplingPlanner.resolve_params({"f": "0.2,0.5"})["f"] == (0.2, 0.5)


def test_random_start_is_outside_the_box_within_ten_metres(box_problem):
    rng = np.random.default_rng(0)
    lo, hi = box_problem.structure.bounds
    for _ in range(5):
        q = random_start(box_problem, rng)
        gap = np.linalg.norm(np.maximum(np.maximum(lo - q, q - hi), 0.0))
        assert 0 < gap <= 10.0 and valid_positions(box_problem, q[None])[0]


def test_roadmap_walk_is_closed_from_q0_and_sees_all_the_roadmap_sees(box_problem):
    q0 = random_start(box_problem, np.random.default_rng(1))
    roadmap = Roadmap(box_problem, q0, seed=5, k=6)
    report = roadmap.grow(0.6, epsilon=0.05, attempts=40)
    assert report.reached and roadmap.coverage() >= 0.6
    assert valid_positions(box_problem, roadmap.points).all()
    graph, keep = roadmap.tour_graph(0.1, 1.0, 0.5)
    assert keep[graph.root] == 0
    sol = solve_tour(graph, time_limit=20)
    seq = euler_tour(graph.positions, graph.edges, sol.counts, graph.root)
    assert seq[0] == seq[-1] == graph.root
    pts = graph.positions[seq]
    assert np.allclose(pts[0], q0) and np.allclose(pts[-1], q0)
    ev = box_problem.evaluate(pts)
    assert ev.collisions == 0
    assert not (roadmap.observed() & ~ev.covered).any()  # every triangle the roadmap sees, the walk sees
    assert 1.0 - ev.coverage_score >= 0.6


def test_planner_guarantees_each_f_and_reports_per_f(box_problem):
    seen = []
    result = run(box_problem, f="0.3,0.6", callback=seen.append)
    assert len(result.plans) == 2 and len(seen) == 2
    assert [p.generation for p in seen] == [1, 2] and seen[-1].fraction == 1.0
    for plan, rep in zip(result.plans, result.extra["per_f"]):
        assert rep["reachable"] and 1.0 - plan.coverage_score >= rep["f"]
        assert rep["achieved_coverage"] >= rep["roadmap_coverage"] - 1e-9
        assert plan.collisions == 0 and np.allclose(plan.waypoints[0], plan.waypoints[-1])
        assert np.allclose(plan.waypoints[0], rep["q0"], atol=1e-3)
        for key in ("roadmap_vertices", "roadmap_edges", "ip_variables", "ip_constraints", "solve_s"):
            assert rep[key] >= 0
    assert result.extra["unreachable"] == []


def test_unreachable_f_ends_with_a_clear_message(box_problem):
    result = run(box_problem, f="0.95", missing_attempts=12, epsilon=0.4)
    (rep,) = result.extra["per_f"]
    assert not rep["reachable"]
    assert "unreachable" in rep["message"] and "0.95" in rep["message"]
    assert result.extra["unreachable"] == [rep["message"]]
    # the sealed triangle is never seen; the bottom face only at a few rasterised silhouette pixels
    assert rep["roadmap_coverage"] < REACHABLE + 0.1 < 0.95
    assert len(result.plans) == 1  # still the best walk over what the roadmap sees


def test_same_seed_same_plans_other_seed_other_plans(box_problem):
    a = run(box_problem, seed=3, f="0.5")
    b = run(box_problem, seed=3, f="0.5")
    c = run(box_problem, seed=4, f="0.5")
    assert np.array_equal(a.plans[0].waypoints, b.plans[0].waypoints)
    assert a.plans[0].energy == b.plans[0].energy
    assert not np.array_equal(a.plans[0].waypoints[0], c.plans[0].waypoints[0])


def test_cancel_between_plans(box_problem):
    term = Termination(cancel=threading.Event())
    result = run(box_problem, f="0.2,0.4,0.6", termination=term, callback=lambda p: term.cancel.set())
    assert len(result.plans) == 1 and result.cancelled


def test_given_start_is_used_and_an_invalid_one_rejected(box_problem):
    from mocpp_app.errors import MocppError

    result = run(box_problem, f="0.3", start="6,0,2")
    assert np.allclose(result.plans[0].waypoints[0], [6, 0, 2])
    with pytest.raises(MocppError):
        run(box_problem, f="0.3", start="0,0,2")  # inside the box


def test_mocpp_plan_sampling_end_to_end(tmp_path):
    out = tmp_path / "run.json"
    cmd = [
        sys.executable,
        "-m",
        "mocpp_app",
        "plan",
        "--structure",
        "sphere",
        "--planner",
        "sampling",
        "--f",
        "0.2,0.4",
        "--starts",
        "1",
        "--resolution",
        "32",
        "--workers",
        "1",
        "--quiet",
        "--out",
        str(out),
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    run_doc = json.loads(out.read_text())
    assert run_doc["planner"]["name"] == "sampling" and len(run_doc["plans"]) == 2
    assert any(p["nondominated"] for p in run_doc["plans"])
    assert [r["f"] for r in run_doc["extra"]["per_f"]] == [0.2, 0.4]
    for plan, rep in zip(run_doc["plans"], run_doc["extra"]["per_f"]):
        assert 1.0 - plan["coverage_score"] >= rep["f"]


def test_shortcut_drops_only_redundant_waypoints(box_problem):
    from mocpp_app.planners.sampling import shortcut_walk
    from mocpp_app.planners.tour_ip import TourGraph

    # root 0 -> 1 -> 2 -> 1 -> 0 around the box's +x side; 1-2 sees nothing (a useless spur),
    # 0-1 sees triangle 5 (traversed twice, so each traversal alone is redundant but not both).
    pos = np.array([[6.0, -3.0, 2.0], [6.0, 3.0, 2.0], [6.0, 3.0, 6.0]])
    edges = np.array([[0, 1], [1, 2]])
    vis = [np.array([5]), np.zeros(0, dtype=np.int64)]
    graph = TourGraph(pos, edges, np.ones(2), vis, root=0)
    out = shortcut_walk(box_problem, graph, [0, 1, 2, 1, 0])
    assert np.allclose(out, pos[[0, 1, 0]])  # the spur is gone, triangle 5 still seen on 0-1


@pytest.fixture(scope="module")
def sphere64(tmp_path_factory):
    from mocpp_app.geometry.structure import load_structure

    mp = pytest.MonkeyPatch()
    mp.setenv("MOCPP_CACHE_DIR", str(tmp_path_factory.mktemp("cache")))
    problem = InspectionProblem(load_structure("sphere"), ModelSettings(resolution=64), engine="raster")
    yield problem
    problem.close()
    mp.undo()


def test_sphere_full_coverage_from_one_start_is_reached(sphere64):
    """The whole sphere is reachable: f = 1.0 must be reached, not given up on."""
    result = run(sphere64, seed=0, f="0.5,1.0", ip_max_nodes=100)
    assert result.extra["reachable_coverage"] == 1.0
    for plan, rep in zip(result.plans, result.extra["per_f"]):
        assert rep["reachable"], rep["message"]
        assert 1.0 - plan.coverage_score >= rep["f"] and plan.collisions == 0
        for key in ("frames", "new_edge_evaluations", "ip_cbc_s", "sobol_samples"):
            assert rep[key] >= 0


def test_unreachable_only_above_the_reachable_coverage(box_problem):
    """On the box (reachable REACHABLE), f below it is reached, f above it reported unreachable."""
    result = run(box_problem, f=f"{REACHABLE - 0.05:.4f},0.95", ip_max_nodes=100)
    low, high = result.extra["per_f"]
    reach = result.extra["reachable_coverage"]
    assert REACHABLE - 0.01 <= reach < 0.95  # the bottom face shows at a few silhouette pixels at 32 px
    assert low["reachable"] and low["achieved_coverage"] >= low["f"]
    assert not high["reachable"] and "above the reachable coverage" in high["message"]
    assert high["ip_reused"]  # nothing to grow for it: the last IP's walk is kept
    for rep in result.extra["per_f"]:
        assert rep["reachable"] or rep["f"] > rep["achieved_coverage"]


def test_parallel_starts_give_the_same_plans_as_serial(sphere64):
    serial = run(sphere64, seed=7, f="0.3,0.6", starts=2, parallel=1, ip_max_nodes=200)
    parallel = run(sphere64, seed=7, f="0.3,0.6", starts=2, parallel=2, ip_max_nodes=200)
    assert parallel.extra["parallel"] == 2 and serial.extra["parallel"] == 1
    assert len(serial.plans) == len(parallel.plans) == 4
    assert [r["start"] for r in parallel.extra["per_f"]] == [0, 0, 1, 1]
    for a, b in zip(serial.plans, parallel.plans):
        assert np.array_equal(a.waypoints, b.waypoints) and a.energy == b.energy
    assert len(parallel.history) == 4  # one progress report per plan, from the workers
    # deterministic by construction (one CBC thread, node limit), not by luck: no wall-time stop
    assert not any(r["ip_time_limited"] for r in serial.extra["per_f"] + parallel.extra["per_f"])


def test_dask_starts_give_the_same_plans_as_serial(sphere64):
    """Starts as tasks on a real Dask LocalCluster (two worker processes): the same plans as one
    start after another, every plan reported through the one progress callback."""
    distributed = pytest.importorskip("dask.distributed")
    from mocpp_app.planners.sampling_dask import use_dask

    serial = run(sphere64, seed=3, f="0.4", starts=2, parallel=1, ip_max_nodes=200)
    seen = []
    with (
        distributed.LocalCluster(
            n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None
        ) as cluster,
        use_dask(cluster.scheduler_address),
    ):
        remote = run(sphere64, seed=3, f="0.4", starts=2, ip_max_nodes=200, callback=seen.append)
    assert remote.extra["executor"] == "dask" and serial.extra["executor"] == "in turn"
    assert [r["start"] for r in remote.extra["per_f"]] == [0, 1]
    for a, b in zip(serial.plans, remote.plans, strict=True):
        assert np.array_equal(a.waypoints, b.waypoints) and a.energy == b.energy
    assert len(seen) == 2 and seen[-1].fraction == 1.0


def test_plan_dask_refuses_an_unreachable_scheduler_in_one_line(tmp_path):
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "mocpp_app",
            "plan",
            "--structure",
            "sphere",
            "--planner",
            "sampling",
            "--resolution",
            "64",
            "--starts",
            "2",
            "--f",
            "0.3",
            "--dask",
            "tcp://127.0.0.1:9",
            "--out",
            str(tmp_path / "run.json"),
            "--quiet",
        ],
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "MOCPP_CACHE_DIR": str(tmp_path), "MOCPP_DASK_TIMEOUT": "2s"},
    )
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert "cannot connect to the Dask scheduler at tcp://127.0.0.1:9" in out.stderr


def test_refinement_keeps_the_walk_closed_at_q0_and_its_coverage(box_problem):
    """Each plan is its IP tour refined: still a closed walk from q0, coverage no worse, energy no
    higher, and the refinement is recorded per plan; without `refine` the plan is the tour."""
    result = run(box_problem, seed=2, f="0.6", refine_evaluations=60)
    (plan,), (rep,) = result.plans, result.extra["per_f"]
    assert result.params["refine"] and result.params["refine_evaluations"] == 60
    assert np.allclose(plan.waypoints[[0, -1]], [rep["q0"], rep["q0"]], atol=1e-3)
    assert plan.energy <= rep["tour_energy"] and rep["achieved_coverage"] >= rep["tour_coverage"] >= 0.6
    assert plan.collisions == 0 and 0 < rep["refine"]["evaluations"] <= 60
    assert result.extra["refined"] == [{"plan": 0, **rep["refine"]}]
    ev = box_problem.evaluate(plan.waypoints)
    assert ev.energy == pytest.approx(plan.energy) and ev.coverage_score == pytest.approx(plan.coverage_score)
    plain = run(box_problem, seed=2, f="0.6", refine=False)
    (prep,) = plain.extra["per_f"]
    assert prep["refine"] is None and "refined" not in plain.extra
    assert prep["tour_energy"] == rep["tour_energy"] == pytest.approx(plain.plans[0].energy, abs=1e-6)


def test_closed_view_scores_the_interior_with_q0_at_both_ends(box_problem):
    from mocpp_app.planners.sampling import ClosedAt

    q0 = np.array([6.0, -3.0, 2.0])
    inner = np.array([[6.0, 3.0, 2.0], [6.0, 3.0, 6.0]])
    view = ClosedAt(box_problem, q0)
    walk = view.close(inner)
    assert np.allclose(walk, [q0, inner[0], inner[1], q0])
    a, b = view.evaluate_many([inner])[0], box_problem.evaluate(walk)
    assert a.energy == b.energy and a.coverage_score == b.coverage_score
    assert view.settings is box_problem.settings


@pytest.mark.parametrize("stall", [False, True])
def test_samples_computed_ahead_do_not_change_the_roadmap(box_problem, monkeypatch, stall):
    """How many Sobol samples are computed together is only a speed knob (a pool of workers gets
    batches, a parallel start one sample at a time): the same vertices, edges and stall point."""
    q0 = random_start(box_problem, np.random.default_rng(3))
    grown = []
    for ahead in (1, 7):
        monkeypatch.setattr(Roadmap, "_ahead", lambda self, n=ahead: n)
        roadmap = Roadmap(box_problem, q0, seed=11, k=5)
        # the box's reachable coverage is about 0.82: a 0.99 target stalls
        target, kw = (0.99, {"stall_samples": 6, "stall_gain": 0.02}) if stall else (0.7, {})
        state = roadmap.grow_sobol(target, **kw)
        grown.append((state, roadmap.points, roadmap.edges, roadmap.sobol_used, roadmap._pending))
    (s1, p1, e1, u1, pend1), (s7, p7, e7, u7, pend7) = grown
    assert s1 == s7 == ("stalled" if stall else "reached")
    assert np.array_equal(p1, p7) and e1 == e7 and u1 == u7
    assert pend1 == [] and len(pend7) < 7  # the rest of the last batch waits for the next target
