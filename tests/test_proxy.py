"""The proxy's area model refitted on the plans the search ranks (planners/proxy_fit.py), on a noisy
open relief planned on a 10x smaller proxy (where a proxy triangle seen at all counts whole, so
plain proxy scores promise more than the full mesh gives)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import mesh_structure

from mocpp_app.geometry.proxy import decimate
from mocpp_app.planners import proxy_fit
from mocpp_app.planners.base import Termination
from mocpp_app.planners.proxy_fit import ProxyRefit
from mocpp_app.planners.runner import execute
from mocpp_app.problem import InspectionProblem
from mocpp_app.settings import ModelSettings


@pytest.fixture(scope="module")
def relief():
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "assets"))
    import make_structures

    mesh = make_structures.finish([make_structures.relief_dome(96, 60, 1.1, 3.2, 1.0)])
    mesh.vertices += 0.004 * np.random.default_rng(0).standard_normal(mesh.vertices.shape)
    s = mesh_structure(mesh)
    return s, decimate(s, s.triangles // 10)


def _errors(planning, plans) -> np.ndarray:
    truth = np.array([e.coverage_score for e in planning.full().evaluate_many(plans)])
    return truth - np.array([e.coverage_score for e in planning.evaluate_many(plans)])


def test_refit_on_plans_fits_them_and_reuses_their_full_mesh_scores(relief):
    """A refit on plans makes the proxy's scores of those plans closer to the full mesh's (least
    squares: the previous model is one of the candidates), is recorded in the model, renders only
    edges the full mesh has not seen, and a second refit on the same plans changes nothing."""
    s, proxy = relief
    with InspectionProblem(s, ModelSettings(resolution=96), proxy=proxy) as planning:
        planning.calibrate_proxy(edges=8, seed=1)  # on random edges: the pre-search fit
        rng = np.random.default_rng(3)
        plans = [list(rng.choice(planning.grid.count, size=8, replace=False)) for _ in range(8)]
        before = _errors(planning, plans)
        refit = ProxyRefit(planning, every=1)
        assert refit.due(0) and refit.due(7)
        assert refit.refit(0, plans)
        after = _errors(planning, plans)
        assert np.sum(after**2) <= np.sum(before**2) + 1e-12
        model = planning.proxy_model
        entry = model["refits"][-1]
        assert (entry["alpha"], entry["beta"]) == (model["alpha"], model["beta"])
        assert entry["plans"] == len(plans)
        assert entry["new_full_edges"] == 0  # _errors rendered them: the full mesh's cache is used
        assert entry["worst_abs_error_after"] == pytest.approx(np.abs(after).max(), abs=2e-6)
        assert not refit.refit(1, plans)  # same plans, same fit
        assert planning.proxy_model["refits"][-1]["new_full_edges"] == 0
        assert not ProxyRefit(planning, every=0).due(0)  # refits off
    with InspectionProblem(s, ModelSettings(resolution=96)) as plain:
        assert not ProxyRefit(plain).active  # no proxy: nothing to refit


def test_refits_back_off_while_the_model_already_fits_the_front(relief, monkeypatch):
    """A refit whose model in use was already within SETTLED_ERROR on the front doubles the wait
    for the next one; one that was not (or had too few plans to fit) goes back to every."""
    s, proxy = relief
    with InspectionProblem(s, ModelSettings(resolution=64), proxy=proxy) as planning:
        planning.calibrate_proxy(edges=6, seed=1)
        rng = np.random.default_rng(5)
        plans = [list(rng.choice(planning.grid.count, size=6, replace=False)) for _ in range(6)]
        refit = ProxyRefit(planning, every=10)
        monkeypatch.setattr(proxy_fit, "SETTLED_ERROR", 1.0)  # every model counts as settled
        refit.refit(0, plans)
        assert (refit.interval, refit.next_generation) == (20, 20)
        assert not refit.due(19) and refit.due(20)
        refit.refit(20, plans)
        assert (refit.interval, refit.next_generation) == (40, 60)
        assert planning.proxy_model["refits"][-1]["next_generation"] == 60
        monkeypatch.setattr(proxy_fit, "SETTLED_ERROR", -1.0)  # none does
        refit.refit(60, plans)
        assert (refit.interval, refit.next_generation) == (10, 70)
        refit.refit(70, plans[:2])  # too few plans to fit: no back-off either
        assert (refit.interval, refit.next_generation) == (10, 80)


def test_nsga2_refits_during_the_run_and_reports_the_final_models_scores(relief, monkeypatch):
    """NSGA-II on the proxy refits at generation 0 and every RECALIBRATE_EVERY, never at its last
    generation (a fit on the final front itself would flatter the reported difference); the
    difference reported is the full-mesh score minus the proxy score under the model in use at the
    end, i.e. what the search ranked with."""
    monkeypatch.setattr(proxy_fit, "RECALIBRATE_EVERY", 2)
    s, proxy = relief
    with InspectionProblem(s, ModelSettings(resolution=64), proxy=proxy) as planning:
        params = {"generations": 4, "pop_size": 12, "refine": False}
        result, _ = execute(planning, "nsga2", params, 0, Termination(max_generations=4))
        report = result.extra["proxy"]
        refits = report["model"]["refits"]
        assert refits and {r["generation"] for r in refits} <= {0, 2}
        plans = [p.waypoint_ids for p in result.plans]
        on_proxy = np.array([e.coverage_score for e in planning.evaluate_many(plans)])
        full = np.array([p.coverage_score for p in result.plans])
        assert np.allclose(report["coverage_score_full_minus_proxy"], full - on_proxy, atol=2e-6)
        # the search's own records (its last front) hold the final model's scores: re-scored at refits
        last = result.history[-1].plans
        now = [e.coverage_score for e in planning.evaluate_many([r.waypoint_ids for r in last])]
        assert np.allclose([r.coverage_score for r in last], now, atol=1e-12)
