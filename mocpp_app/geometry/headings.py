"""Robot orientation along an edge: yaw only; the horizontal camera looks perpendicular to the
edge, on the side facing the structure's centre (on a vertical edge, straight at the centre)."""

from __future__ import annotations

import numpy as np


def look_directions(a: np.ndarray, b: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """Unit horizontal look direction (E, 3) for edges a -> b; the same for b -> a."""
    a = np.asarray(a, dtype=np.float64).reshape(-1, 3)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 3)
    mid = 0.5 * (a + b)
    to_centre = np.asarray(centre, dtype=np.float64)[None, :] - mid
    to_centre[:, 2] = 0.0
    d = b - a
    perp = np.stack([-d[:, 1], d[:, 0], np.zeros(len(d))], axis=1)
    norm = np.linalg.norm(perp, axis=1)
    vertical = norm < 1e-9 * np.maximum(1.0, np.linalg.norm(d, axis=1))
    perp = np.where(vertical[:, None], to_centre, perp)
    flip = np.einsum("ij,ij->i", perp, to_centre) < 0
    perp[flip] *= -1.0
    norm = np.linalg.norm(perp, axis=1)
    # At the centre itself any heading is as good: look along +x.
    perp[norm < 1e-12] = (1.0, 0.0, 0.0)
    return perp / np.linalg.norm(perp, axis=1, keepdims=True)


def yaw_degrees(look: np.ndarray) -> np.ndarray:
    """Heading of the horizontal camera, degrees counter-clockwise from +x."""
    return np.degrees(np.arctan2(look[:, 1], look[:, 0]))
