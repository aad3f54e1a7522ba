"""Statistics against hand-computed cases: A12 and Mann-Whitney on known samples, bootstrap CIs."""

from __future__ import annotations

import numpy as np
import pytest

from mocpp_app.analysis.stats import (
    a12,
    a12_magnitude,
    mann_whitney,
    median_ci,
    median_difference_ci,
    pairwise_tests,
)


def test_a12_known_samples() -> None:
    # every x beats every y
    assert a12([4, 5, 6], [1, 2, 3]) == 1.0
    assert a12([1, 2, 3], [4, 5, 6]) == 0.0
    # identical samples: no difference
    assert a12([1, 2, 3], [1, 2, 3]) == 0.5
    # by hand: pairs (x, y) over x in {1, 3}, y in {2, 3}: 1<2, 1<3, 3>2, 3=3 -> (1 + 0.5) / 4
    assert a12([1, 3], [2, 3]) == pytest.approx(0.375)
    assert a12([], [1]) != a12([], [1])  # NaN


def test_a12_magnitude_scale() -> None:
    assert a12_magnitude(0.5) == "negligible"
    assert a12_magnitude(0.6) == "small"
    assert a12_magnitude(0.3) == "medium"
    assert a12_magnitude(0.0) == "large"


def test_mann_whitney_separated_and_identical() -> None:
    rng = np.random.default_rng(0)
    a = rng.normal(10, 1, 20)
    b = rng.normal(20, 1, 20)
    u, p = mann_whitney(a, b)
    assert u == 0.0 and p < 0.05
    _, p_same = mann_whitney(a, a)
    assert p_same > 0.9


def test_median_ci_contains_median_and_is_reproducible() -> None:
    rng = np.random.default_rng(1)
    x = rng.normal(100, 5, 20)
    ci = median_ci(x)
    assert ci.method == "BCa"
    assert ci.low <= ci.median <= ci.high
    assert ci.median == pytest.approx(np.median(x))
    assert ci.high - ci.low < 10  # narrow-ish for sd 5, n 20
    assert median_ci(x) == ci  # fixed random state


def test_median_ci_degenerate_cases() -> None:
    one = {"median": 3.0, "low": 3.0, "high": 3.0, "n": 1, "method": "degenerate"}
    assert median_ci([3.0]).to_dict() == one
    c = median_ci([2.0, 2.0, 2.0])
    assert (c.low, c.high, c.method) == (2.0, 2.0, "degenerate")
    tied = median_ci([1.0, 1.0, 1.0, 2.0])  # BCa undefined (jackknife medians equal)
    assert tied.method == "percentile" and tied.low <= tied.median <= tied.high
    assert median_ci([]).n == 0


def test_pairwise_tests_every_pair() -> None:
    res = pairwise_tests({"x": [1, 2, 3], "y": [4, 5, 6], "z": [1, 2, 3]})
    assert [(r["a"], r["b"]) for r in res] == [("x", "y"), ("x", "z"), ("y", "z")]
    assert res[0]["a12"] == 0.0 and res[2]["a12"] == 1.0 and res[1]["a12"] == 0.5
    assert {"n_a", "n_b", "u", "p_value", "magnitude"} <= set(res[0])


def test_median_difference_ci() -> None:
    rng = np.random.default_rng(2)
    a = rng.normal(110, 2, 20)
    b = rng.normal(100, 2, 20)
    d = median_difference_ci(a, b)
    assert d.median == pytest.approx(np.median(a) - np.median(b))
    assert 5 < d.low <= d.median <= d.high < 15  # excludes 0: a clear difference
    same = median_difference_ci(a, a + 0.0)
    assert same.low <= 0 <= same.high
    assert median_difference_ci([1.0], [2.0]).to_dict()["median"] == -1.0
