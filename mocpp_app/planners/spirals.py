"""Spiral sweeps: the circling level loops joined into a descending helix (extra seeds, not a baseline).

A circling plan flies whole loops and steps down between them, so its coverage comes in bands; a
spiral descends one lattice level per 1/pitch of a turn, taking from each level's loop only the
waypoints in that level's sector (angles about the structure's centre). On the sphere the pitch-3
spiral from the top level scores (0.0198, 34.5) against circling dz=3's (0.027, 36.6), and the
pitch-2.5 one (0.0044, 40.0) where circling needs 62.7 for full coverage, so seeding with them puts
plans where the front is hardest to reach: near-complete coverage. Fractional pitches and 8 start
angles matter: with pitches 2-6 in whole levels and 4 start angles, the best spiral with coverage
score <= 0.005 cost 47.0.
"""

from __future__ import annotations

import numpy as np

from mocpp_app.planners.operators import dedupe
from mocpp_app.planners.sweeps import colliding_edges, level_plans

PITCHES = (2, 2.25, 2.5, 2.75, 3, 3.5, 4, 5, 6)  # levels descended per turn
PHASES = 8  # start angles per pitch, evenly spaced


def spiral_plans(problem, pitches: tuple[float, ...] = PITCHES, phases: int = PHASES) -> list[list[int]]:
    """Descending spirals through the level loops, top level first, one per (pitch, start angle);
    those with an edge inside the safety buffer are dropped (a seed that collides is only a penalty:
    on a level with several parts, a sector may jump from one part to another through the structure)."""
    return [plan for plan in _spirals(problem, pitches, phases) if colliding_edges(problem, plan) == 0]


def _spirals(problem, pitches: tuple[float, ...], phases: int) -> list[list[int]]:
    levels = [_open(loop) for loop in reversed(level_plans(problem))]
    if not levels:
        return []
    points = problem.grid.points
    centre = np.asarray(problem.structure.centre, dtype=float)
    angles = [np.arctan2(points[loop, 1] - centre[1], points[loop, 0] - centre[0]) for loop in levels]
    plans = []
    for pitch in pitches:
        sector = 2 * np.pi / pitch
        for start in np.arange(phases) * (2 * np.pi / phases):
            parts = []
            for n, (loop, ang) in enumerate(zip(levels, angles)):
                rel = np.mod(ang - (start + n * sector), 2 * np.pi)
                take = np.flatnonzero(rel < sector)
                parts.append(loop[take[np.argsort(rel[take], kind="stable")]])
            plan = dedupe(np.concatenate(parts))
            if len(plan) >= 2:
                plans.append(plan)
    return plans


def _open(loop: list[int]) -> np.ndarray:
    """A closed loop's IDs without the closing repeat of its first waypoint."""
    ids = np.asarray(loop, dtype=np.int64)
    return ids[:-1] if len(ids) > 2 and ids[0] == ids[-1] else ids
