"""Plans found on a planning proxy (geometry/proxy.py), scored again on the full mesh.

The search may run on a decimated mesh; what a run file records must be the full mesh's scores
(docs: interfaces.md). `rescore_result` replaces every plan's scores by the full mesh's and says in
`extra["proxy"]` how far the proxy was off, per plan and at worst, and how long re-scoring took.
"""

from __future__ import annotations

import dataclasses
import time

from mocpp_app.planners.base import PlannerResult


def rescore_result(problem, result: PlannerResult) -> PlannerResult:
    """`result` with full-mesh scores (unchanged without a proxy); the front follows from them."""
    if getattr(problem, "proxy", None) is None or not result.plans:
        return result
    plans = [p.waypoint_ids if p.waypoint_ids is not None else p.waypoints for p in result.plans]
    t0 = time.perf_counter()
    scores, report = problem.score_on_full(plans)
    report = {**report, "rescore_s": round(time.perf_counter() - t0, 3)}
    rescored = [
        dataclasses.replace(p, coverage_score=e.coverage_score, energy=e.energy, collisions=e.collisions)
        for p, e in zip(result.plans, scores)
    ]
    extra = {**result.extra, "proxy": report}
    return dataclasses.replace(result, plans=rescored, extra=extra)
