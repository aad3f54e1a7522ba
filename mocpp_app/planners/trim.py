"""Front trimming: every prefix and suffix of a run's front plans, added where it joins the front.

A plan's ends are often what an evolved front lacks: NSGA-II's mutations delete one waypoint at a
time, so between a long plan and the next shorter one on the front there are gaps that a plan with
its last few waypoints cut off would fill. Every edge of a prefix or suffix was scored with its plan
(the edge memo has it: no rendering), so the whole family costs a few numpy passes: their objectives
are estimated from the memo's visible sets (the areas added edge by edge), those that would join the
front are scored exactly (`InspectionProblem.evaluate_many`), and those that then do are added.
Adding plans cannot lower a front's hypervolume. Measured offline on the final fronts of five default
SSIV runs (seeds 0-4): hypervolume +0.10 to +0.30. Deterministic.
"""

from __future__ import annotations

import time
from typing import Any

import moocore
import numpy as np

from mocpp_app.coverage.cache import edge_keys
from mocpp_app.energy import edge_vectors, turn_cosines_of
from mocpp_app.planners.base import PlanRecord

MAX_EXACT = 4000  # sub-paths scored exactly when the estimate cannot be trusted (a proxy's areas)


def trimmed_front(problem, plans: list[PlanRecord]) -> tuple[list[PlanRecord], dict[str, Any]]:
    """plans with the prefixes and suffixes of their front plans that join the front appended, and
    what it did: candidates, scored, added, seconds, and per added plan its index, the index of the
    plan it was cut from and the waypoints kept ([lo, hi): waypoints lo..hi-1)."""
    started = time.monotonic()
    obj = np.array([r.objectives for r in plans], dtype=float).reshape(-1, 2)
    info: dict[str, Any] = {"candidates": 0, "scored": 0, "added": 0}
    if not len(obj):
        return plans, {**info, "seconds": 0.0}
    front = np.flatnonzero(np.asarray(moocore.is_nondominated(obj), dtype=bool))
    subs: list[tuple[int, int, int]] = []  # (plan, lo, hi): waypoints lo..hi-1
    est: list[np.ndarray] = []
    for i in front.tolist():
        pts = np.asarray(plans[i].waypoints, dtype=float)
        n = len(pts)
        if n < 3:
            continue
        found = _estimates(problem, pts)
        if found is None:
            continue
        pre, suf = found  # (n - 2, 2) each: prefixes [0, j) for j = 2..n-1, suffixes [i, n) for i = 1..n-2
        subs += [(i, 0, j) for j in range(2, n)] + [(i, k, n) for k in range(1, n - 1)]
        est += [pre, suf]
    info["candidates"] = len(subs)
    if not subs:
        return plans, {**info, "seconds": round(time.monotonic() - started, 3)}
    if problem.proxy is None:  # the estimate is the score up to summation order: keep what may join
        guess = np.concatenate(est)
        both = np.vstack([obj[front], guess])
        keep = np.asarray(moocore.is_nondominated(both), dtype=bool)[len(front) :]
        chosen = [subs[k] for k in np.flatnonzero(keep)]
    else:  # a proxy weighs covered area its own way: score them all (up to a cap)
        chosen = subs[:MAX_EXACT]
    info["scored"] = len(chosen)
    paths = [np.asarray(plans[i].waypoints, dtype=float)[lo:hi] for i, lo, hi in chosen]
    evs = problem.evaluate_many(paths) if paths else []
    new = [
        PlanRecord(
            p,
            None if plans[i].waypoint_ids is None else tuple(plans[i].waypoint_ids[lo:hi]),
            ev.coverage_score,
            ev.energy,
            ev.collisions,
        )
        for (i, lo, hi), p, ev in zip(chosen, paths, evs)
    ]
    added: list[tuple[PlanRecord, tuple[int, int, int]]] = []
    if new:
        both = np.vstack([obj, [r.objectives for r in new]])
        joins = np.asarray(moocore.is_nondominated(both), dtype=bool)[len(obj) :]
        added = _distinct([(r, c) for r, c, ok in zip(new, chosen, joins) if ok])
    info["added"] = len(added)
    info["plans"] = [
        {"plan": len(plans) + k, "trimmed_from": i, "waypoints": [lo, hi]}
        for k, (_, (i, lo, hi)) in enumerate(added)
    ]
    info["seconds"] = round(time.monotonic() - started, 3)
    return list(plans) + [r for r, _ in added], info


def _estimates(problem, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """(coverage score, energy) of every prefix and suffix of the path with at least two waypoints
    and at least one dropped, from the memo's edge records (None if the path has no edges)."""
    keys = edge_keys(pts[:-1], pts[1:])
    records = [problem.cache.get(k) for k in keys]  # each was scored with its plan
    if any(r is None for r in records):  # evicted from the memo: score the plan again (recomputes)
        problem.evaluate(pts)
        records = [problem.cache.get(k) for k in keys]
    if not records or any(r is None for r in records):
        return None
    s = problem.settings
    areas = np.asarray(problem.face_areas, dtype=float)
    total = float(areas.sum())
    d, length = edge_vectors(pts)
    turn = s.w_rot * (1.0 - turn_cosines_of(d, length))  # at waypoints 1..n-2
    collides = np.array([r.collides for r in records], dtype=bool)
    cost = s.w_trans * length + collides * problem.collision_penalty  # per edge
    # prefix [0, j): edges 0..j-2, turns at waypoints 1..j-2
    pre_e = np.cumsum(cost)[:-1] + np.r_[0.0, np.cumsum(turn)][: len(cost) - 1]
    # suffix [k, n): edges k..n-2, turns at waypoints k+1..n-2
    suf_e = np.cumsum(cost[::-1])[::-1][1:] + np.r_[np.cumsum(turn[::-1])[::-1], 0.0][1:]
    pre_a = _growing_area(records, areas)[:-1]
    suf_a = _growing_area(records[::-1], areas)[::-1][1:]
    return (np.c_[1.0 - pre_a / total, pre_e], np.c_[1.0 - suf_a / total, suf_e])


def _growing_area(records: list, areas: np.ndarray) -> np.ndarray:
    """(E,) area covered by the first 1, 2, ..., E edges of `records` (colliding edges see nothing)."""
    covered = np.zeros(len(areas), dtype=bool)
    out = np.empty(len(records))
    area = 0.0
    for k, rec in enumerate(records):
        if not rec.collides and len(rec.visible):
            new = rec.visible[~covered[rec.visible]]
            covered[new] = True
            area += float(areas[new].sum())
        out[k] = area
    return out


def _distinct(items: list[tuple[PlanRecord, Any]]) -> list[tuple[PlanRecord, Any]]:
    """Each objective pair once (a prefix of one plan can equal a suffix of another)."""
    seen: set[tuple[float, float]] = set()
    out = []
    for r, where in items:
        if r.objectives not in seen:
            seen.add(r.objectives)
            out.append((r, where))
    return out
