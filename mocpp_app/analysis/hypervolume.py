"""Front indicators for the analysis: the hypervolume, the near-complete energy and the structure's
fixed reference point, gathered from where they are defined (mocpp_app/indicators.py and
mocpp_app/planners/reference.py) so reports and experiments import them from one place."""

from __future__ import annotations

from mocpp_app.indicators import NEAR_COMPLETE_SCORE, hypervolume, near_complete_energy
from mocpp_app.planners.reference import REF_COVERAGE, REF_ENERGY_FACTOR, reference_point

__all__ = [
    "NEAR_COMPLETE_SCORE",
    "REF_COVERAGE",
    "REF_ENERGY_FACTOR",
    "hypervolume",
    "near_complete_energy",
    "reference_point",
]
