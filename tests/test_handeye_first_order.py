"""The first-order relaxation of the hand-eye search (handeye/first_order.py): valid by sampling, and it prunes."""

import numpy as np
import pytest

from colmap_autocal.handeye.algorithms import FeasibilityProblem
from colmap_autocal.handeye.baselines import solution_residual
from colmap_autocal.handeye.first_order import first_order_rows, pyramid_axis, pyramid_faces
from colmap_autocal.handeye.geometry import plane_angles, rotation_from_vector, vector_from_rotation
from colmap_autocal.testing.handeye_cases import narrow_ball_case, planar_case, pyramid_around


@pytest.mark.parametrize("case", [planar_case, narrow_ball_case])
def test_rows_hold_at_every_sampled_rotation_of_the_cube(case):
    """At (R, t') in a cube (R at a corner: the largest |d|), with z_i = |s_i| d, the two rows of a
    correspondence hold at eps = its own residual, where they are tightest."""
    data, truth = case()
    problem = FeasibilityProblem(data)
    rng = np.random.default_rng(5)
    alpha = vector_from_rotation(truth[:3, :3])
    t_true = -truth[:3, :3].T @ truth[:3, 3] / problem.unit
    checked, tightest = 0, np.inf
    for _ in range(40):
        sigma = 10 ** rng.uniform(-4, -1.3)
        center = alpha + rng.normal(0, 0.01, 3)
        rotation = rotation_from_vector(center + sigma * rng.choice([-1.0, 1.0], 3))
        r_c = rotation_from_vector(center)
        t_prime = t_true + rng.normal(0, 0.05, 3)
        residuals = plane_angles(problem.terms(rotation, t_prime))
        r_a = r_c @ problem.rotation_b @ r_c.T
        g, h = r_c @ (problem.rotation_b - np.eye(3)), problem.t_b @ r_c.T
        s = np.einsum("nij,j->ni", g, t_prime) + h
        edges = np.array([pyramid_around(x / np.linalg.norm(x), 10 ** rng.uniform(-3, -0.5), rng) for x in s])
        assert np.all(np.einsum("nfc,nc->nf", pyramid_faces(edges), s) >= 0)  # s lies in its pyramid
        w = np.einsum("kab,kb->ka", r_a[problem.motion], problem.u)
        d = r_c @ vector_from_rotation(r_c.T @ rotation)  # R = R_c exp([d]), d in the centre's camera frame
        x = np.concatenate([t_prime] + [np.linalg.norm(s_i) * d for s_i in s])
        for j in np.r_[np.argmax(residuals), rng.choice(len(residuals), 4, replace=False)]:
            found = first_order_rows(r_a, g, h, problem.v, w, problem.motion, edges, float(residuals[j]), sigma)
            rows = [found.pair[j], found.pair[j] + len(found.rhs) // 2]
            slack = found.slacks(x)[rows] / found.norms()[rows]
            dense = found.dense(np.array(rows)) @ x - found.rhs[rows]
            assert np.allclose(dense / found.norms()[rows], slack)
            assert np.min(slack) >= -1e-12 and np.min(found.fixed @ x - found.fixed_rhs) >= -1e-12
            tightest = min(tightest, float(np.min(slack)))
            checked += 1
    assert checked == 200 and tightest < 1e-3  # some rows come close: the sampling probes the bound
def test_pyramid_axis_bounds_every_direction_of_the_pyramid():
    rng = np.random.default_rng(0)
    edges = pyramid_around(np.array([0.0, 0.0, 1.0]), 0.2, rng)
    axis, cos_rho = pyramid_axis(edges)
    weights = rng.uniform(0, 1, (500, 4))
    inside = weights @ edges
    inside /= np.linalg.norm(inside, axis=1, keepdims=True)
    assert np.all(inside @ axis >= cos_rho - 1e-12)
    assert np.all(inside @ pyramid_faces(edges).T >= -1e-12)


@pytest.mark.parametrize("case", [planar_case, narrow_ball_case])
def test_search_test_keeps_cubes_holding_a_point_at_its_residual(case):
    """Problem 5 with the first-order LP never rejects a cube that holds (R, t') at eps = its residual."""
    data, truth = case()
    problem = FeasibilityProblem(data, coupled=False)  # the first-order LP runs without the coupled one
    rng = np.random.default_rng(9)
    alpha = vector_from_rotation(truth[:3, :3])
    t_true = -truth[:3, :3].T @ truth[:3, 3] / problem.unit
    decided = 0
    for sigma in (3e-3, 1e-3, 3e-4):
        for _ in range(6):
            point = alpha + rng.normal(0, 2 * sigma, 3)
            t_prime = t_true + rng.normal(0, 1e-3, 3)
            eps, chiral = problem.residuals(rotation_from_vector(point), t_prime)
            if not chiral:
                continue
            center = point + rng.uniform(-sigma, sigma, 3)
            outcome = problem.test(center, sigma, eps * (1 + 1e-9))
            assert outcome.feasible, (sigma, eps)
            decided += outcome.first_order_lps > 0
    assert decided >= 6  # the first-order LP ran, not only Problem 5


def test_first_order_prunes_where_problem_5_cannot():
    """On the planar target, at half the true X's residual, cubes of half-side 3e-3 holding the true rotation are
    all kept by Problem 5 alone and all rejected with the first-order LP (the bound such cubes prove is above it)."""
    data, truth = planar_case()
    eps = 0.5 * solution_residual(data, truth)[0]
    alpha = vector_from_rotation(truth[:3, :3])
    centers = alpha + np.random.default_rng(1).uniform(-3e-3, 3e-3, (8, 3))
    alone = FeasibilityProblem(data, first_order=False, dilated=False).test_batch(centers, 3e-3, eps)
    both = FeasibilityProblem(data, coupled=False).test_batch(centers, 3e-3, eps)
    assert all(o.feasible for o in alone)
    assert not any(o.feasible for o in both)
