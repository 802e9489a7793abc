"""Generic best-first branch and bound: optimum, certificate, limits, pruning, progress."""

import math

import numpy as np
import pytest

from colmap_autocal.bnb.search import NodeBound, branch_and_bound, split_longest_edge, within_tolerance

CURVATURE = 30.0  # bounds the spectral norm of the Hessian of ``wiggly`` everywhere


def wiggly(x: np.ndarray) -> float:
    """Many local minima on [-2, 2]^2."""
    return float(np.sum(x**2) + np.sin(3.0 * x[0]) * np.cos(2.0 * x[1]) + 0.5 * np.sin(5.0 * x[1]))


def gradient(x: np.ndarray) -> np.ndarray:
    return np.array(
        [
            2 * x[0] + 3 * np.cos(3 * x[0]) * np.cos(2 * x[1]),
            2 * x[1] - 2 * np.sin(3 * x[0]) * np.sin(2 * x[1]) + 2.5 * np.cos(5 * x[1]),
        ]
    )


def lipschitz_bound(lower, upper):
    """Taylor bound f(c) - |grad f(c)| r - CURVATURE r^2 / 2 over the ball of radius r around the centre."""
    centre = 0.5 * (lower + upper)
    value = wiggly(centre)
    r = 0.5 * np.linalg.norm(upper - lower)
    return NodeBound(value - np.linalg.norm(gradient(centre)) * r - 0.5 * CURVATURE * r**2, centre, value, 1e-6)


def grid_minimum():
    g = np.linspace(-2.0, 2.0, 801)
    X, Y = np.meshgrid(g, g)
    values = X**2 + Y**2 + np.sin(3 * X) * np.cos(2 * Y) + 0.5 * np.sin(5 * Y)
    k = np.argmin(values)
    return float(values.flat[k]), np.array([X.flat[k], Y.flat[k]])


def test_finds_the_global_minimum_with_a_certificate():
    true_min, true_x = grid_minimum()
    result = branch_and_bound(lipschitz_bound, -2 * np.ones(2), 2 * np.ones(2), abs_gap=1e-4)
    assert result.certified and result.stop_reason == "gap"
    assert result.lower_bound <= true_min + 1e-9
    assert result.upper_bound <= true_min + 1e-4
    assert result.upper_bound - result.lower_bound <= 1e-4
    assert np.linalg.norm(result.x - true_x) < 0.02
    assert result.solver_seconds == pytest.approx(1e-6 * result.nodes)
    assert result.lower_bound < result.upper_bound  # the certificate's lower bound is not the incumbent


def test_relative_gap_stops_earlier():
    absolute = branch_and_bound(lipschitz_bound, -2 * np.ones(2), 2 * np.ones(2), abs_gap=1e-5)
    relative = branch_and_bound(lipschitz_bound, -2 * np.ones(2), 2 * np.ones(2), abs_gap=0.0, rel_gap=1e-2)
    assert relative.certified
    assert relative.nodes < absolute.nodes
    assert relative.gap <= 1e-2 * abs(relative.upper_bound) + 1e-12


def test_node_limit_reports_the_gap_uncertified():
    result = branch_and_bound(lipschitz_bound, -2 * np.ones(2), 2 * np.ones(2), abs_gap=1e-9, max_nodes=50)
    assert not result.certified
    assert result.stop_reason == "node_limit"
    assert 50 <= result.nodes <= 52
    assert result.gap > 1e-9
    assert result.lower_bound <= grid_minimum()[0] + 1e-9


def test_time_limit():
    result = branch_and_bound(lipschitz_bound, -2 * np.ones(2), 2 * np.ones(2), abs_gap=1e-12, max_seconds=0.0)
    assert result.stop_reason == "time_limit" and not result.certified


def test_progress_callback_sees_the_gap_close():
    seen = []
    result = branch_and_bound(lipschitz_bound, -2 * np.ones(2), 2 * np.ones(2), abs_gap=1e-3, progress=seen.append)
    assert len(seen) >= 2
    uppers = [p.upper_bound for p in seen]
    assert all(b <= a for a, b in zip(uppers, uppers[1:]))
    assert all(p.lower_bound <= p.upper_bound for p in seen)
    assert seen[-1].upper_bound - seen[-1].lower_bound <= 1e-3
    assert result.history[-1].nodes == result.nodes


def test_incumbent_prunes():
    """With bounds that never offer a point, only the given incumbent can close boxes."""
    true_min, true_x = grid_minimum()

    def bound_only(lower, upper):
        return NodeBound(lipschitz_bound(lower, upper).lower_bound)

    blind = branch_and_bound(bound_only, -2 * np.ones(2), 2 * np.ones(2), abs_gap=1e-3, max_nodes=500)
    assert blind.stop_reason == "node_limit" and blind.x is None and not blind.certified
    warm = branch_and_bound(
        bound_only, -2 * np.ones(2), 2 * np.ones(2), abs_gap=1e-3, incumbent=(true_x, wiggly(true_x)), max_nodes=5000
    )
    assert warm.certified and np.all(warm.x == true_x)
    assert warm.lower_bound <= true_min + 1e-9


def test_infeasible_everywhere():
    result = branch_and_bound(lambda lo, hi: NodeBound(math.inf), np.zeros(3), np.ones(3))
    assert result.stop_reason == "infeasible" and result.x is None and not result.certified


def test_nan_bounds_never_close_a_box():
    calls = []

    def bound(lower, upper):
        calls.append(1)
        return NodeBound(math.nan, 0.5 * (lower + upper), 1.0)

    result = branch_and_bound(bound, np.zeros(1), np.ones(1), max_nodes=9)
    assert not result.certified and result.lower_bound == -math.inf


def test_split_longest_edge():
    (l1, u1), (l2, u2) = split_longest_edge(np.array([0.0, 0.0, 0.0]), np.array([1.0, 3.0, 2.0]))
    assert u1[1] == 1.5 and l2[1] == 1.5 and np.all(u1[[0, 2]] == [1.0, 2.0])


def test_within_tolerance():
    assert within_tolerance(1.0, 1.0 + 1e-8, 1e-7, 0.0)
    assert not within_tolerance(1.0, 1.1, 1e-7, 0.05)
    assert within_tolerance(1.0, 1.04, 0.0, 0.05)
    assert not within_tolerance(0.0, math.inf, 1.0, 1.0)


def test_tightened_boxes_are_searched_instead_of_the_given_ones():
    """wiggly >= |x|^2 - 1.5, so {wiggly <= U} lies in the square of half-side sqrt(U + 1.5)."""
    true_min, true_x = grid_minimum()
    best = [math.inf]
    seen = []

    def tightening_bound(lower, upper):
        seen.append((lower.copy(), upper.copy()))
        node = lipschitz_bound(lower, upper)
        best[0] = min(best[0], node.value)
        half = math.sqrt(best[0] + 1.5)
        return NodeBound(node.lower_bound, node.point, node.value, node.solver_seconds,
                         box_lower=np.maximum(lower, -half), box_upper=np.minimum(upper, half))

    plain = branch_and_bound(lipschitz_bound, -2 * np.ones(2), 2 * np.ones(2), abs_gap=1e-4)
    result = branch_and_bound(tightening_bound, -2 * np.ones(2), 2 * np.ones(2), abs_gap=1e-4)
    assert result.certified
    assert result.upper_bound == pytest.approx(true_min, abs=1e-3)
    assert np.allclose(result.x, true_x, atol=0.02)
    assert result.lower_bound <= true_min + 1e-9
    root_half = math.sqrt(wiggly(np.zeros(2)) + 1.5)  # the root's centre is its point
    assert root_half < 2.0
    for lower, upper in seen[1:]:  # children of the tightened root stay inside it
        assert np.all(lower >= -root_half - 1e-12) and np.all(upper <= root_half + 1e-12)
    assert result.nodes < plain.nodes
