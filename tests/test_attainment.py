"""EAF surfaces and differences (moocore) and hypervolume on tiny hand-computed fronts."""

from __future__ import annotations

import moocore
import numpy as np
import pytest

from mocpp_app.analysis.attainment import attainment_surfaces, eaf_difference, staircase

# three runs: A = {(1,3), (3,1)}, B = {(2,2)}, C = {(2,2.5)}
RUNS = [np.array([[1, 3], [3, 1]], float), np.array([[2, 2]], float), np.array([[2, 2.5]], float)]


def test_surfaces_by_hand() -> None:
    s = attainment_surfaces(RUNS)
    # best: attained by at least one run = non-dominated union
    assert s["best"].tolist() == [[1, 3], [2, 2], [3, 1]]
    # median (2 of 3): (2,2.5) by B and C; (3,2) by A's (3,1) and B
    assert s["median"].tolist() == [[2, 2.5], [3, 2]]
    # worst (all 3): (2,3) needs A's (1,3), B, C; (3,2.5) needs A's (3,1), B, C
    assert s["worst"].tolist() == [[2, 3], [3, 2.5]]


def test_surfaces_ignore_dominated_points_and_empty_input() -> None:
    with_dominated = [np.vstack([RUNS[0], [[5, 5]]]), RUNS[1], RUNS[2]]
    s = attainment_surfaces(with_dominated)
    assert s["worst"].tolist() == [[2, 3], [3, 2.5]]
    assert attainment_surfaces([])["median"].shape == (0, 2)


def test_staircase_closes_at_reference() -> None:
    x, y = staircase(np.array([[1, 3], [2, 2]]), ref=(4, 5))
    assert x.tolist() == [1, 1, 2, 2, 4]
    assert y.tolist() == [5, 3, 3, 2, 2]


def test_eaf_difference_by_hand() -> None:
    # A attains (1,1) in both runs; B attains (2,2) in both: A is better on [1,2) x [1,inf) etc.
    a = [np.array([[1, 1]], float), np.array([[1, 1]], float)]
    b = [np.array([[2, 2]], float), np.array([[2, 2]], float)]
    rect, n = eaf_difference(a, b)
    assert n == 2
    assert (rect[:, 4] == 1.0).all()  # every difference favours A, by all runs
    # the region where they differ is the L-shape between the two points
    area_in_box = 0.0
    for x0, y0, x1, y1, _ in rect:
        area_in_box += (min(x1, 3) - x0) * (min(y1, 3) - y0)
    assert area_in_box == pytest.approx(4 - 1)  # [1,3]^2 minus [2,3]^2
    # reversed: all differences favour the second argument
    rect_r, _ = eaf_difference(b, a)
    assert (rect_r[:, 4] == -1.0).all()


def test_eaf_difference_half_runs() -> None:
    a = [np.array([[1, 1]], float), np.array([[3, 3]], float)]
    b = [np.array([[3, 3]], float), np.array([[3, 3]], float)]
    rect, n = eaf_difference(a, b)
    assert n == 2 and np.allclose(rect[:, 4], 0.5)
    assert eaf_difference(a, [])[1] == 0


def test_hypervolume_by_hand() -> None:
    # two points against ref (1, 1): 0.5*0.5 + (1-0.8)*(0.5-0.1)... union of boxes by hand
    front = np.array([[0.5, 0.5], [0.8, 0.1]])
    # box1 [0.5,1]x[0.5,1] = 0.25; box2 [0.8,1]x[0.1,1] = 0.18; overlap [0.8,1]x[0.5,1] = 0.1
    assert moocore.hypervolume(front, ref=[1, 1]) == pytest.approx(0.25 + 0.18 - 0.1)


def test_project_hypervolume_by_hand() -> None:
    from mocpp_app.analysis.hypervolume import hypervolume

    front = np.array([[0.5, 0.5], [0.8, 0.1], [2.0, 0.0], [0.9, 0.9]])  # (2, 0) is outside the box
    assert hypervolume(front, (1.0, 1.0)) == pytest.approx(0.25 + 0.18 - 0.1)
    assert hypervolume(np.zeros((0, 2)), (1.0, 1.0)) == 0.0
    # a single plan with full coverage at energy 30 against (1.01, 100): 1.01 x 70
    assert hypervolume([[0.0, 30.0]], (1.01, 100.0)) == pytest.approx(70.7)
