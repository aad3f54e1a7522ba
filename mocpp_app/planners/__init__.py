"""Planners: every planner receives the same InspectionProblem and returns one PlannerResult.

`PLANNERS` maps a planner's name to its class; modules register themselves on import.
"""

from __future__ import annotations

import importlib

from mocpp_app.errors import MocppError
from mocpp_app.planners.base import PLANNERS, Planner

PLANNER_MODULES = ("circling", "nsga2", "moead", "sampling")


def load_planners() -> dict[str, type[Planner]]:
    """Import every planner module that exists so each registers itself."""
    for mod in PLANNER_MODULES:
        try:
            importlib.import_module(f"mocpp_app.planners.{mod}")
        except ModuleNotFoundError as exc:
            if exc.name != f"mocpp_app.planners.{mod}":
                raise
    return PLANNERS


def get_planner(name: str) -> type[Planner]:
    planners = load_planners()
    if name not in planners:
        raise MocppError(f"unknown planner {name!r}; use one of {', '.join(planners)}")
    return planners[name]
