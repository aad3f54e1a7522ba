"""Objectives of run-file plans (front marks, hypervolume, nearest plan), shared by the state's parts."""

from __future__ import annotations

from typing import Any

import numpy as np


def plan_objectives(plans: list[dict[str, Any]]) -> tuple[np.ndarray, np.ndarray]:
    """(n, 2) objectives and the non-dominated mask of validated plans."""
    obj = np.array([[p["coverage_score"], p["energy"]] for p in plans], float).reshape(-1, 2)
    nd = np.array([bool(p.get("nondominated")) for p in plans], bool)
    return obj, nd


def mark_front(plans: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Copies of the plans with `nondominated` recomputed (minimising coverage score and energy)."""
    obj = np.array([[p["coverage_score"], p["energy"]] for p in plans], float).reshape(-1, 2)
    le = (obj[:, None, :] <= obj[None, :, :]).all(axis=2)
    lt = (obj[:, None, :] < obj[None, :, :]).any(axis=2)
    dominated = (le & lt).any(axis=0)
    return [{**p, "nondominated": bool(not d)} for p, d in zip(plans, dominated)]


def run_hypervolume(run: dict[str, Any], fallback: float) -> float:
    """The run's hypervolume at its own reference point (after a plan was added)."""
    import moocore

    ref = run.get("reference_point")
    if not (isinstance(ref, list) and len(ref) == 2):
        return fallback
    ref_a = np.asarray(ref, float)
    obj, nd = plan_objectives(run["plans"])
    front = obj[nd]
    inside = front[(front < ref_a).all(axis=1)]
    return float(moocore.hypervolume(inside, ref=ref_a)) if len(inside) else 0.0


def nearest(obj: np.ndarray, target: np.ndarray) -> int:
    """Index of the row of `obj` nearest `target`, each objective scaled by its range."""
    scale = np.maximum(np.ptp(obj, axis=0), 1e-9)
    return int(np.argmin(np.linalg.norm((obj - target) / scale, axis=1)))
