"""The circling planner: every circling sweep of the structure (planners/sweeps.py), scored; the
reference model's baseline front."""

from __future__ import annotations

import time
from typing import Any

from mocpp_app.planners.base import (
    Planner,
    PlannerResult,
    Progress,
    ProgressCallback,
    Termination,
)
from mocpp_app.planners.evolution import plan_record
from mocpp_app.planners.sweeps import circling_plans, colliding_edges, level_plans, plan_energies

__all__ = ["CirclingPlanner", "circling_plans", "colliding_edges", "level_plans", "plan_energies"]


class CirclingPlanner(Planner):
    """Every circling sweep of the structure, scored (the baseline front)."""

    name = "circling"
    label = "Circling sweeps"
    params = ()
    progress_properties = ("evaluations", "hypervolume")

    def solve(
        self,
        problem,
        params: dict[str, Any],
        seed: int,
        termination: Termination,
        callback: ProgressCallback | None = None,
    ) -> PlannerResult:
        """Score all circling plans in one batch; one Progress at the end."""
        from mocpp_app.indicators import hypervolume
        from mocpp_app.planners.reference import reference_point

        t0 = time.monotonic()
        plans = circling_plans(problem)
        if termination.cancel.is_set() or not plans:
            return PlannerResult(self.name, dict(params), seed, [], [], 0, time.monotonic() - t0, True)
        evals = problem.evaluate_many(plans)
        records = [plan_record(problem, plan, ev) for plan, ev in zip(plans, evals)]
        result = PlannerResult(self.name, dict(params), seed, records, [], len(plans), 0.0)
        obj = result.objectives()
        front = obj[result.nondominated()]
        progress = Progress(
            generation=0,
            evaluations=len(plans),
            elapsed_s=time.monotonic() - t0,
            population=obj,
            front=front,
            hypervolume=hypervolume(front, reference_point(problem)),
            fraction=1.0,
            message=f"{len(plans)} circling plans",
            plans=tuple(r for r, nd in zip(records, result.nondominated()) if nd),
        )
        if callback is not None:
            callback(progress)
        result.history.append(progress)
        result.runtime_s = time.monotonic() - t0
        result.extra = {"levels": len(level_plans(problem))}
        return result
