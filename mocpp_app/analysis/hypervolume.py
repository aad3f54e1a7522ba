"""Front indicators (both objectives minimised): the hypervolume against a fixed per-structure
reference point, and the energy of the cheapest near-complete plan.

The reference point is (1.01, 1.01 x the largest energy of any circling plan of the structure): a
coverage score never exceeds 1, and no sensible plan costs more than the densest sweep. It depends
only on geometry and settings (energies need no coverage), so every run of a structure with the same
settings uses the same point and their hypervolumes are comparable.
"""

from __future__ import annotations

import weakref

import moocore
import numpy as np

REF_COVERAGE = 1.01
REF_ENERGY_FACTOR = 1.01
# A plan "covers the structure" for the near-complete indicator when its coverage score (the
# uncovered share of the area) is at most this: on the sphere, 0.5 % is the bottom cap's rim.
NEAR_COMPLETE_SCORE = 0.005

_REFS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def reference_point(problem) -> tuple[float, float]:
    """(1.01, 1.01 * max circling energy); memoised per problem. Falls back to 1.01 x one collision
    penalty when a structure has no circling plan at all."""
    ref = _REFS.get(problem)
    if ref is None:
        from mocpp_app.planners.circling import circling_plans, plan_energies

        energies = plan_energies(problem, circling_plans(problem))
        worst = float(energies.max()) if len(energies) else float(problem.collision_penalty)
        ref = (REF_COVERAGE, REF_ENERGY_FACTOR * worst)
        _REFS[problem] = ref
    return ref


def hypervolume(front, ref: tuple[float, float] | np.ndarray) -> float:
    """Area dominated by `front` (n, 2) and bounded by `ref`; points not better than ref count 0."""
    pts = np.asarray(front, dtype=float).reshape(-1, 2)
    ref = np.asarray(ref, dtype=float)
    pts = pts[np.all(pts < ref, axis=1)]
    if len(pts) == 0:
        return 0.0
    return float(moocore.hypervolume(pts, ref=ref))


def near_complete_energy(objectives, score: float = NEAR_COMPLETE_SCORE) -> float:
    """The lowest energy among plans (n, 2: coverage score, energy) whose coverage score is at most
    `score`; NaN when there is none. Hypervolume weighs the whole front; this is the one plan an
    operator wanting the whole structure inspected would fly."""
    obj = np.asarray(objectives, dtype=float).reshape(-1, 2)
    energies = obj[obj[:, 0] <= score, 1]
    return float(energies.min()) if len(energies) else float("nan")
