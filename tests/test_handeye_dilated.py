"""Pyramids of the true translation turned once per motion (handeye/dilated.py): valid by sampling, and they prune."""

import numpy as np
import pytest

from colmap_autocal.handeye.algorithms import FeasibilityProblem
from colmap_autocal.handeye.baselines import solution_residual
from colmap_autocal.handeye.dilated import dilated_rows
from colmap_autocal.handeye.first_order import pyramid_axis, pyramid_faces
from colmap_autocal.handeye.geometry import rotation_from_vector, vector_from_rotation
from colmap_autocal.testing.handeye_cases import narrow_ball_case, planar_case


def _random_pyramid(rng):
    """Unit edges (4, 3), cyclic, of a pyramid around a random axis (half-angles 0.01-0.6 rad, skewed)."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    f1 = np.cross(axis, rng.normal(size=3))
    f1 /= np.linalg.norm(f1)
    f2 = np.cross(axis, f1)
    a, b = 10 ** rng.uniform(-2, np.log10(0.6), 2)
    edges = np.array([axis + np.tan(a) * x * f1 + np.tan(b) * y * f2 for x, y in ((1, 1), (1, -1), (-1, -1), (-1, 1))])
    return edges / np.linalg.norm(edges, axis=1, keepdims=True)


def _rows(edges, turn):
    """dilated_rows of a pyramid: its axis and cone (first_order.pyramid_axis), its own unit faces."""
    axis, cos_rho = pyramid_axis(edges)
    faces = pyramid_faces(edges)
    return dilated_rows(axis, cos_rho, faces / np.linalg.norm(faces, axis=1, keepdims=True), turn)


def _turn(rng, angle):
    axis = rng.normal(size=3)
    return rotation_from_vector(axis / np.linalg.norm(axis) * angle)


def test_rows_hold_for_every_turned_direction_of_the_pyramid():
    """x = Q t with t in the pyramid (its edges and random mixtures) and Q a rotation of angle <= turn meets every
    row; the rows bind (some come within 1e-3 of 0), and a turn understated by 30 % is caught."""
    rng = np.random.default_rng(0)
    tightest, caught = np.inf, 0
    for _ in range(300):
        edges = _random_pyramid(rng)
        turn = 10 ** rng.uniform(-3, np.log10(0.5))
        rows, valid = _rows(edges, turn)
        if not valid:
            continue
        inside = np.vstack([edges, rng.dirichlet(np.full(4, 0.3), 20) @ edges])
        inside /= np.linalg.norm(inside, axis=1, keepdims=True)
        turned = np.array([_turn(rng, turn * rng.choice([1.0, rng.uniform()])) @ t for t in inside])
        slack = turned @ rows.T
        assert np.min(slack) >= -1e-12
        tightest = min(tightest, float(np.min(slack)))
        short, _ = _rows(edges, 0.7 * turn)
        caught += np.min(turned @ short.T) < -1e-9
    assert tightest < 1e-3 and caught > 100


def test_rows_need_an_axis_and_room_for_the_turn():
    edges = _random_pyramid(np.random.default_rng(1))
    rows, valid = _rows(edges, np.pi / 2)
    assert not valid and np.all(rows == 0)
    axis, _ = pyramid_axis(edges)
    rows, valid = dilated_rows(axis, -1.0, np.zeros((4, 3)), 0.1)
    assert not valid and np.all(rows == 0)


@pytest.mark.parametrize("common_turn", [False, True])
@pytest.mark.parametrize("case", [planar_case, narrow_ball_case])
def test_search_test_keeps_coarse_cubes_holding_a_point_at_its_residual(case, common_turn):
    """With the turned pyramids, the cube test never rejects a cube (half-side 0.1 to 0.003) holding a chiral
    (R, t') at eps = its own residual, with and without the common turn (common_turn.py) after them."""
    data, truth = case()
    problem = FeasibilityProblem(data, common_turn=common_turn)
    rng = np.random.default_rng(4)
    alpha = vector_from_rotation(truth[:3, :3])
    t_true = -truth[:3, :3].T @ truth[:3, 3] / problem.unit
    tested = 0
    for sigma in (0.1, 0.05, 0.02, 0.01, 0.003):
        for _ in range(6):
            point = alpha + rng.normal(0, sigma, 3)
            t_prime = t_true + rng.normal(0, 0.2 * sigma, 3)  # near the optimum: tight bands probe the cones
            eps, chiral = problem.residuals(rotation_from_vector(point), t_prime)
            if not chiral or eps > 0.3:
                continue
            center = point + sigma * rng.choice([-1.0, 1.0], 3) * rng.uniform(0.9, 1.0, 3)  # the point near a corner
            assert problem.test(center, sigma, eps * (1 + 1e-9)).feasible, (sigma, eps)
            tested += 1
    assert tested >= 15


def test_turned_pyramids_prune_coarse_cubes_problem_5_keeps():
    """On the planar target, at the true X's residual, cubes of half-side 0.1 centred 2.5 rad from the truth are all
    kept by Problem 5 and most are rejected with the turned pyramids (nearer ones, 0.8 rad off, are not yet)."""
    data, truth = planar_case()
    eps = solution_residual(data, truth)[0]
    alpha = vector_from_rotation(truth[:3, :3])
    rng = np.random.default_rng(2)
    directions = rng.normal(size=(24, 3))
    centers = alpha + 2.5 * directions / np.linalg.norm(directions, axis=1, keepdims=True)
    alone = FeasibilityProblem(data, first_order=False, dilated=False).test_batch(centers, 0.1, eps)
    both = FeasibilityProblem(data, first_order=False).test_batch(centers, 0.1, eps)
    assert all(o.feasible for o in alone)
    assert sum(not o.feasible for o in both) >= 12
