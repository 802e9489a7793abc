"""Appendix A envelopes: validity on 10,000 random points (L1), shrinking gap (L2), rows == evaluators."""

import numpy as np
import pytest
from scipy.optimize import linprog

from colmap_autocal.bnb import envelopes as E

N = 10_000
TOL = 1e-10

X_BOXES = [(0.5, 2.0), (0.0, 1.3), (-3.0, -0.2), (-1.1, 0.0), (-1.0, 2.0), (-5.0, 0.3), (-0.2, 4.0), (-2.0, 2.0)]
Y_BOXES = [(-1.5, 2.5), (0.2, 3.0), (-3.0, -0.1)]


def _samples(rng, lo, hi):
    return rng.uniform(lo, hi, N)


@pytest.mark.parametrize("x_box", X_BOXES)
@pytest.mark.parametrize("y_box", Y_BOXES)
def test_mccormick_valid(x_box, y_box):
    rng = np.random.default_rng(1)
    x, y = _samples(rng, *x_box), _samples(rng, *y_box)
    f = x * y
    assert np.all(E.mccormick_under(x, y, *x_box, *y_box) <= f + TOL)
    assert np.all(E.mccormick_over(x, y, *x_box, *y_box) >= f - TOL)
    # tight at the corners
    for cx in x_box:
        for cy in y_box:
            assert E.mccormick_under(cx, cy, *x_box, *y_box) == pytest.approx(cx * cy)


@pytest.mark.parametrize("x_box", X_BOXES)
def test_power_8_3_over_valid(x_box):
    x = _samples(np.random.default_rng(2), *x_box)
    assert np.all(E.power_8_3_over(x, *x_box) >= np.abs(x) ** (8 / 3) - TOL)


@pytest.mark.parametrize("x_box", X_BOXES)
def test_cbrt_estimators_valid(x_box):
    x = _samples(np.random.default_rng(3), *x_box)
    t = np.cbrt(x)
    assert np.all(E.cbrt_under(x, *x_box) <= t + TOL)
    assert np.all(E.cbrt_over(x, *x_box) >= t - TOL)


def test_cbrt_across_zero_uses_both_pieces():
    # -x_l/8 < x_u: (A.9) and (A.8) differ; -x_l/8 >= x_u: the chord twice
    slopes, _ = E.cbrt_over_lines(-1.0, 2.0)
    assert slopes[0] != pytest.approx(slopes[1])
    slopes, _ = E.cbrt_over_lines(-8.0, 0.5)
    assert slopes[0] == pytest.approx(slopes[1])
    # (A.8) is the tangent at x_u
    assert E.cbrt_over(2.0, -1.0, 2.0) == pytest.approx(np.cbrt(2.0))


@pytest.mark.parametrize("exact_halves", [True, False])
@pytest.mark.parametrize("x_box", X_BOXES)
@pytest.mark.parametrize("y_box", Y_BOXES)
def test_cbrt_times_valid(x_box, y_box, exact_halves):
    rng = np.random.default_rng(4)
    x, y = _samples(rng, *x_box), _samples(rng, *y_box)
    f = np.cbrt(x) * y
    assert np.all(E.cbrt_times_under(x, y, *x_box, *y_box, exact_halves) <= f + TOL)
    assert np.all(E.cbrt_times_over(x, y, *x_box, *y_box, exact_halves) >= f - TOL)


def test_tawarmalani_halves_need_one_sign_of_y():
    """(A.6) as printed is invalid when y < 0 (f is then convex in x): only used for y >= 0."""
    rng = np.random.default_rng(5)
    x, y = rng.uniform(0.5, 2.0, N), rng.uniform(-2.0, -0.5, N)
    a6 = E._tawarmalani_value(x, y, 0.5, 2.0, -2.0, -0.5, convex=True)
    assert np.max(a6 - np.cbrt(x) * y) > 1e-2
    assert E.tawarmalani_kind(0.5, 2.0, -2.0, 2.0) == 0
    assert E.tawarmalani_kind(0.5, 2.0, 0.1, 2.0) == 1
    assert E.tawarmalani_kind(0.5, 2.0, -2.0, -0.1) == 2
    assert E.tawarmalani_kind(-2.0, -0.5, 0.1, 2.0) == 2


def _row_extremes(G, h, x, y):
    """min and max of z subject to the rows at fixed (x, y): a tiny LP over (z, aux)."""
    A = G[:, 2:]
    b = h - G[:, 0] * x - G[:, 1] * y
    free = [(None, None)] * A.shape[1]
    c = np.zeros(A.shape[1])
    c[0] = 1.0
    low = linprog(c, A_ub=A, b_ub=b, bounds=free, method="highs")
    high = linprog(-c, A_ub=A, b_ub=b, bounds=free, method="highs")
    assert low.status == 0 and high.status == 0
    return low.fun, -high.fun


@pytest.mark.parametrize("exact_halves", [True, False])
def test_cbrt_times_rows_match_evaluators(exact_halves):
    rng = np.random.default_rng(6)
    for x_box in X_BOXES:
        for y_box in Y_BOXES:
            G, h = E.cbrt_times_rows(*x_box, *y_box, exact_halves)
            for _ in range(6):
                x, y = rng.uniform(*x_box), rng.uniform(*y_box)
                low, high = _row_extremes(G, h, x, y)
                assert low == pytest.approx(float(E.cbrt_times_under(x, y, *x_box, *y_box, exact_halves)), abs=1e-9)
                assert high == pytest.approx(float(E.cbrt_times_over(x, y, *x_box, *y_box, exact_halves)), abs=1e-9)


def test_mccormick_and_power_rows_match_evaluators():
    rng = np.random.default_rng(7)
    G, h = E.mccormick_rows(-1.0, 2.0, 0.5, 3.0)
    for _ in range(20):
        x, y = rng.uniform(-1.0, 2.0), rng.uniform(0.5, 3.0)
        low, high = _row_extremes(G, h, x, y)
        assert low == pytest.approx(E.mccormick_under(x, y, -1.0, 2.0, 0.5, 3.0))
        assert high == pytest.approx(E.mccormick_over(x, y, -1.0, 2.0, 0.5, 3.0))
    G, h = E.power_8_3_over_rows(0.3, 1.7)
    x = 1.1
    assert (h[0] - G[0, 0] * x) / G[0, 1] == pytest.approx(E.power_8_3_over(x, 0.3, 1.7))


def _max_gap(kind, centre, half, rng):
    (cx, cy), (hx, hy) = centre, half
    x_box, y_box = (cx - hx, cx + hx), (cy - hy, cy + hy)
    x, y = rng.uniform(*x_box, N), rng.uniform(*y_box, N)
    if kind == "mccormick":
        f = x * y
        return max(np.max(f - E.mccormick_under(x, y, *x_box, *y_box)), np.max(E.mccormick_over(x, y, *x_box, *y_box) - f))
    if kind == "cbrt":
        t = np.cbrt(x)
        return max(np.max(t - E.cbrt_under(x, *x_box)), np.max(E.cbrt_over(x, *x_box) - t))
    if kind == "power":
        return float(np.max(E.power_8_3_over(x, *x_box) - np.abs(x) ** (8 / 3)))
    f = np.cbrt(x) * y
    return max(
        np.max(f - E.cbrt_times_under(x, y, *x_box, *y_box)), np.max(E.cbrt_times_over(x, y, *x_box, *y_box) - f)
    )


@pytest.mark.parametrize("kind", ["mccormick", "cbrt", "power", "cbrt_times"])
@pytest.mark.parametrize("centre", [(0.7, 1.2), (-0.4, -0.9), (0.05, 0.3)])
def test_gap_shrinks_with_the_box(kind, centre):
    """(L2): the worst relaxation gap decreases monotonically as the box shrinks around a point."""
    rng = np.random.default_rng(8)
    gaps = [_max_gap(kind, centre, (2.0 * 0.5**k, 1.5 * 0.5**k), rng) for k in range(10)]
    assert all(b <= a * 1.02 + 1e-12 for a, b in zip(gaps, gaps[1:])), gaps
    assert gaps[-1] <= 0.05 * gaps[0], gaps
