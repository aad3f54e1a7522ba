"""Front indicators (both objectives minimised): the hypervolume against a given reference point,
and the energy of the cheapest near-complete plan. Pure functions of (coverage score, energy)
arrays, so the planners (progress), the runner (run files) and the analysis share one definition."""

from __future__ import annotations

import moocore
import numpy as np

# A plan "covers the structure" for the near-complete indicator when its coverage score (the
# uncovered share of the area) is at most this: on the sphere, 0.5 % is the bottom cap's rim.
NEAR_COMPLETE_SCORE = 0.005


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
