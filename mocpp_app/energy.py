"""Energy of a path: w_trans per metre plus w_rot * (1 - cos turn) at every interior waypoint."""

from __future__ import annotations

import numpy as np


def edge_vectors(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(edge vectors, edge lengths) of a path (m, 3) or a batch of paths (..., m, 3). The lengths are
    np.linalg.norm's to the last bit: the published experiment runs were made with it, and a 1-ulp
    change flips dominance ties between plans of equal energy (tests/test_problem.py)."""
    d = np.diff(np.asarray(points, dtype=np.float64), axis=-2)
    return d, np.linalg.norm(d, axis=-1)


def edge_lengths(points: np.ndarray) -> np.ndarray:
    """Lengths of the edges of a path (m, 3), or of a batch of paths (..., m, 3)."""
    return edge_vectors(points)[1]


def turn_cosines(points: np.ndarray) -> np.ndarray:
    """cos of the angle between consecutive edges (1 where an edge has zero length); like
    edge_lengths, for one path or a batch."""
    return turn_cosines_of(*edge_vectors(points))


def turn_cosines_of(d: np.ndarray, n: np.ndarray) -> np.ndarray:
    """turn_cosines from edge_vectors' (vectors, lengths)."""
    dots = np.einsum("...ij,...ij->...i", d[..., :-1, :], d[..., 1:, :])
    denom = n[..., :-1] * n[..., 1:]
    return np.where(denom > 0, dots / np.where(denom > 0, denom, 1.0), 1.0).clip(-1.0, 1.0)


def path_energy(points: np.ndarray, w_trans: float, w_rot: float) -> float:
    """Translation plus rotation energy; the first edge has no turn term. No collision penalty."""
    if len(points) < 2:
        return 0.0
    return float(path_energies(points, w_trans, w_rot))


def path_energies(points: np.ndarray, w_trans: float, w_rot: float) -> np.ndarray:
    """path_energy of each path in a batch (..., m, 3) of equally long paths, m >= 1."""
    return energies_of_edges(*edge_vectors(points), w_trans, w_rot)


def energies_of_edges(d: np.ndarray, n: np.ndarray, w_trans: float, w_rot: float) -> np.ndarray:
    """path_energies from edge_vectors' (vectors, lengths), for callers that need the lengths too."""
    return w_trans * n.sum(axis=-1) + w_rot * (1.0 - turn_cosines_of(d, n)).sum(axis=-1)
