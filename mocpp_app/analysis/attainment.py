"""Empirical attainment functions (EAF) of repeated runs, and EAF differences, via moocore.

A run's outcome is a front; over 20 runs the EAF says, for every point of objective space, in how many
runs it was attained (weakly dominated). The best / median / worst attainment surfaces (attained by at
least one run / half the runs / every run) summarise a treatment's spread of outcomes better than any
single indicator; the EAF difference of two treatments shows *where* in objective space one is better.
Both objectives are minimised (coverage_score, energy).
"""

from __future__ import annotations

from collections.abc import Sequence

import moocore
import numpy as np

# moocore.eaf percentiles: 0 gives the lowest level (attained by one run), 100 the highest (all runs).
SURFACES: dict[str, float] = {"best": 0.0, "median": 50.0, "worst": 100.0}


def _stack(fronts: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """All points of all runs with their 1-based run ids (empty runs attain nothing and are left out)."""
    pts, ids = [], []
    for i, f in enumerate(fronts):
        f = np.asarray(f, dtype=float).reshape(-1, 2)
        f = f[np.isfinite(f).all(axis=1)]
        if len(f):
            pts.append(f)
            ids.append(np.full(len(f), i + 1))
    if not pts:
        return np.zeros((0, 2)), np.zeros(0, dtype=int)
    return np.vstack(pts), np.concatenate(ids)


def attainment_surfaces(
    fronts: Sequence[np.ndarray], surfaces: dict[str, float] | None = None
) -> dict[str, np.ndarray]:
    """The named attainment surfaces (default best, median, worst) of runs' fronts, each (k, 2) sorted.

    Each surface is the non-dominated set of points attained by at least the given percentage of runs;
    dominated points in a front do not matter, so a run's whole population may be passed.
    """
    surfaces = dict(SURFACES if surfaces is None else surfaces)
    points, sets = _stack(fronts)
    if len(points) == 0:
        return {name: np.zeros((0, 2)) for name in surfaces}
    levels = sorted(set(surfaces.values()))
    eaf = np.asarray(moocore.eaf(points, sets, percentiles=levels), dtype=float).reshape(-1, 3)
    out = {}
    for name, pct in surfaces.items():
        surf = eaf[np.isclose(eaf[:, 2], pct), :2]
        out[name] = surf[np.lexsort((surf[:, 1], surf[:, 0]))]
    return out


def staircase(surface: np.ndarray, ref: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    """x, y of the attainment surface drawn as a step line, closed at the reference point's edges."""
    s = np.asarray(surface, dtype=float).reshape(-1, 2)
    if len(s) == 0:
        return np.zeros(0), np.zeros(0)
    s = s[np.argsort(s[:, 0], kind="stable")]
    xs, ys = [s[0, 0]], [float(ref[1])]
    for i, (x, y) in enumerate(s):
        xs += [x, x] if i else [x]
        ys += [ys[-1], y] if i else [y]
    xs.append(float(ref[0]))
    ys.append(ys[-1])
    return np.asarray(xs), np.asarray(ys)


def eaf_difference(fronts_a: Sequence[np.ndarray], fronts_b: Sequence[np.ndarray]) -> tuple[np.ndarray, int]:
    """Rectangles (x0, y0, x1, y1, d) where the EAFs differ, d = fraction of runs of A minus of B.

    d > 0: A attains that region more often. Corners may be infinite (open towards worse values).
    With unequal run counts the first min(n_a, n_b) runs of each are compared (a fraction of runs must
    mean the same on both sides). Returns the rectangles and the number of runs compared per side.
    """
    n = min(len(fronts_a), len(fronts_b))
    if n == 0:
        return np.zeros((0, 5)), 0
    pa, sa = _stack(list(fronts_a)[:n])
    pb, sb = _stack(list(fronts_b)[:n])
    if len(pa) == 0 or len(pb) == 0:
        return np.zeros((0, 5)), n
    x = np.column_stack([pa, sa])
    y = np.column_stack([pb, sb])
    rect = np.asarray(moocore.eafdiff(x, y, rectangles=True), dtype=float).reshape(-1, 5)
    rect = rect[rect[:, 4] != 0]
    rect[:, 4] /= n
    return rect, n
