"""The structure's fixed hypervolume reference point, derived from its circling sweeps.

The reference point is (1.01, 1.01 x the largest energy of any circling plan of the structure): a
coverage score never exceeds 1, and no sensible plan costs more than the densest sweep. It depends
only on geometry and settings (energies need no coverage), so every run of a structure with the same
settings uses the same point and their hypervolumes are comparable. It lives with the planners
because circling defines it; the indicators themselves (mocpp_app/indicators.py) know no planner.
"""

from __future__ import annotations

import weakref

REF_COVERAGE = 1.01
REF_ENERGY_FACTOR = 1.01

_REFS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def reference_point(problem) -> tuple[float, float]:
    """(1.01, 1.01 * max circling energy); memoised per problem. Falls back to 1.01 x one collision
    penalty when a structure has no circling plan at all."""
    ref = _REFS.get(problem)
    if ref is None:
        from mocpp_app.planners.sweeps import circling_plans, plan_energies

        energies = plan_energies(problem, circling_plans(problem))
        worst = float(energies.max()) if len(energies) else float(problem.collision_penalty)
        ref = (REF_COVERAGE, REF_ENERGY_FACTOR * worst)
        _REFS[problem] = ref
    return ref
