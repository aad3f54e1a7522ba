"""Statistics for comparing treatments: bootstrapped median CIs, Mann-Whitney U and Vargha-Delaney A12.

The paper reports medians of 20 runs with bootstrapped 95% confidence intervals and Mann-Whitney U
for significance; A12 adds an effect size that, unlike a p-value, does not shrink with more runs.
All numerics come from scipy (bootstrap with BCa, mannwhitneyu); this module only handles the
small-sample corner cases (one run, identical values) so a report never shows a traceback.
"""

from __future__ import annotations

import itertools
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from scipy import stats

BOOTSTRAP_SEED = 12345  # fixed so the same runs always give the same report
N_RESAMPLES = 9999


@dataclass(frozen=True)
class MedianCI:
    """A sample's median with a bootstrapped confidence interval (and how it was obtained)."""

    median: float
    low: float
    high: float
    n: int
    method: str  # "BCa", "percentile" (BCa degenerate, e.g. many ties) or "degenerate" (n < 2 or constant)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def median_ci(
    values: Sequence[float] | np.ndarray,
    confidence: float = 0.95,
    n_resamples: int = N_RESAMPLES,
    seed: int = BOOTSTRAP_SEED,
) -> MedianCI:
    """Median with a BCa bootstrap CI (scipy.stats.bootstrap, fixed seed for reproducible reports).

    BCa is undefined when the jackknife medians are all equal (constant samples, heavy ties); then the
    percentile interval is used instead, and for fewer than two values the interval is the point.
    """
    x = np.asarray(values, dtype=float).ravel()
    x = x[np.isfinite(x)]
    if x.size == 0:
        return MedianCI(float("nan"), float("nan"), float("nan"), 0, "degenerate")
    med = float(np.median(x))
    if x.size < 2 or np.all(x == x[0]):
        return MedianCI(med, med, med, int(x.size), "degenerate")
    for method in ("BCa", "percentile"):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            res = stats.bootstrap(
                (x,),
                np.median,
                n_resamples=n_resamples,
                confidence_level=confidence,
                method=method,
                rng=np.random.default_rng(seed),
            )
        lo, hi = float(res.confidence_interval.low), float(res.confidence_interval.high)
        if np.isfinite(lo) and np.isfinite(hi):
            return MedianCI(med, min(lo, med), max(hi, med), int(x.size), method)
    return MedianCI(med, float(x.min()), float(x.max()), int(x.size), "degenerate")


def _median_diff(x: np.ndarray, y: np.ndarray, axis: int = -1) -> np.ndarray:
    return np.median(x, axis=axis) - np.median(y, axis=axis)


def median_difference_ci(
    a: Sequence[float] | np.ndarray,
    b: Sequence[float] | np.ndarray,
    confidence: float = 0.95,
    n_resamples: int = N_RESAMPLES,
    seed: int = BOOTSTRAP_SEED,
) -> MedianCI:
    """median(a) - median(b) with a bootstrap CI (independent resampling of both samples), so a
    difference like NSGA-II vs MOEA/D is reported with its uncertainty, not only a p-value."""
    x = np.asarray(a, dtype=float).ravel()
    y = np.asarray(b, dtype=float).ravel()
    x, y = x[np.isfinite(x)], y[np.isfinite(y)]
    if x.size == 0 or y.size == 0:
        return MedianCI(float("nan"), float("nan"), float("nan"), 0, "degenerate")
    diff = float(np.median(x) - np.median(y))
    n = int(min(x.size, y.size))
    if x.size < 2 or y.size < 2 or (np.all(x == x[0]) and np.all(y == y[0])):
        return MedianCI(diff, diff, diff, n, "degenerate")
    for method in ("BCa", "percentile"):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            res = stats.bootstrap(
                (x, y),
                _median_diff,
                n_resamples=n_resamples,
                confidence_level=confidence,
                method=method,
                vectorized=True,
                rng=np.random.default_rng(seed),
            )
        lo, hi = float(res.confidence_interval.low), float(res.confidence_interval.high)
        if np.isfinite(lo) and np.isfinite(hi):
            return MedianCI(diff, min(lo, diff), max(hi, diff), n, method)
    return MedianCI(diff, diff, diff, n, "degenerate")


def mann_whitney(a: Sequence[float] | np.ndarray, b: Sequence[float] | np.ndarray) -> tuple[float, float]:
    """Two-sided Mann-Whitney U test of a vs b: (U statistic of a, p-value); NaNs when a side is empty."""
    x = np.asarray(a, dtype=float).ravel()
    y = np.asarray(b, dtype=float).ravel()
    if x.size == 0 or y.size == 0:
        return float("nan"), float("nan")
    res = stats.mannwhitneyu(x, y, alternative="two-sided")
    return float(res.statistic), float(res.pvalue)


def a12(a: Sequence[float] | np.ndarray, b: Sequence[float] | np.ndarray) -> float:
    """Vargha-Delaney A12: P(X > Y) + P(X = Y) / 2 for X from a, Y from b (0.5 = no difference).

    It equals U_a / (n_a n_b), with U from scipy's Mann-Whitney (ties count one half).
    """
    x = np.asarray(a, dtype=float).ravel()
    y = np.asarray(b, dtype=float).ravel()
    if x.size == 0 or y.size == 0:
        return float("nan")
    u, _ = mann_whitney(x, y)
    return u / (x.size * y.size)


def a12_magnitude(value: float) -> str:
    """Vargha and Delaney's (2000) verbal scale of |A12 - 0.5|: negligible, small, medium, large."""
    if not np.isfinite(value):
        return "n/a"
    d = abs(value - 0.5)
    if d < 0.06:
        return "negligible"
    if d < 0.14:
        return "small"
    if d < 0.21:
        return "medium"
    return "large"


def pairwise_tests(samples: Mapping[str, Sequence[float] | np.ndarray]) -> list[dict[str, Any]]:
    """Every unordered pair of treatments: U, two-sided p, A12 (of the first over the second) and the
    difference of medians with its bootstrap CI."""
    out = []
    for name_a, name_b in itertools.combinations(samples, 2):
        a, b = samples[name_a], samples[name_b]
        u, p = mann_whitney(a, b)
        eff = a12(a, b)
        diff = median_difference_ci(a, b)
        out.append(
            {
                "a": name_a,
                "b": name_b,
                "n_a": len(a),
                "n_b": len(b),
                "u": u,
                "p_value": p,
                "a12": eff,
                "magnitude": a12_magnitude(eff),
                "median_diff": diff.median,
                "median_diff_ci": [diff.low, diff.high],
            }
        )
    return out
