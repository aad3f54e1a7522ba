"""Energy of a path: w_trans per metre plus w_rot * (1 - cos turn) at every interior waypoint."""

from __future__ import annotations

import numpy as np


def edge_lengths(points: np.ndarray) -> np.ndarray:
    return np.linalg.norm(np.diff(np.asarray(points, dtype=np.float64), axis=0), axis=1)


def turn_cosines(points: np.ndarray) -> np.ndarray:
    """cos of the angle between consecutive edges (1 where an edge has zero length)."""
    d = np.diff(np.asarray(points, dtype=np.float64), axis=0)
    if len(d) < 2:
        return np.zeros(0)
    n = np.linalg.norm(d, axis=1)
    dots = np.einsum("ij,ij->i", d[:-1], d[1:])
    denom = n[:-1] * n[1:]
    return np.where(denom > 0, dots / np.where(denom > 0, denom, 1.0), 1.0).clip(-1.0, 1.0)


def path_energy(points: np.ndarray, w_trans: float, w_rot: float) -> float:
    """Translation plus rotation energy; the first edge has no turn term. No collision penalty."""
    if len(points) < 2:
        return 0.0
    return float(w_trans * edge_lengths(points).sum() + w_rot * (1.0 - turn_cosines(points)).sum())
