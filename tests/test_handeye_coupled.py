"""The coupled first-order relaxation of the hand-eye search (handeye/coupled.py): valid by sampling, and it prunes."""

import numpy as np
import pytest

from colmap_autocal.handeye.algorithms import FeasibilityProblem
from colmap_autocal.handeye.baselines import solution_residual
from colmap_autocal.handeye.coupled import coupled_rows, mccormick_rows, t_prime_box
from colmap_autocal.handeye.geometry import (
    cube_rotation_radius,
    plane_angles,
    rotation_from_vector,
    vector_from_rotation,
)
from colmap_autocal.handeye.lp import quiet_highs
from colmap_autocal.handeye.motions import build_handeye_data
from colmap_autocal.handeye.outcome import hint_of, no_hints
from colmap_autocal.handeye.search import _polish
from colmap_autocal.testing.handeye_scenes import ball_scene, eye_in_hand_scene


def _planar():
    scene = eye_in_hand_scene(10, seed=0)
    data = build_handeye_data(scene.base_from_gripper, scene.cam_from_world, scene.K, scene.obs_pose,
                              scene.obs_point, scene.obs_xy)
    return data, scene.cam_from_gripper


def _narrow_ball():
    scene = ball_scene(6, 5e-4, n_points=40, n_poses=8, seed=3)  # 24 degrees
    data = build_handeye_data(scene.base_from_gripper, scene.cam_from_world, scene.K, scene.obs_pose,
                              scene.obs_point, scene.obs_xy, consecutive=True)
    return data, scene.cam_from_gripper


def _wide_ball():
    scene = ball_scene(0, 1e-3, n_points=60, n_poses=6, seed=7)  # 119 degrees, the timing task's lens
    data = build_handeye_data(scene.base_from_gripper, scene.cam_from_world, scene.K, scene.obs_pose,
                              scene.obs_point, scene.obs_xy, consecutive=True)
    return data, scene.cam_from_gripper


def _pyramid_around(direction, rho, rng):
    """Unit edges (4, 3) of a square pyramid of half-angle rho whose axis is off ``direction`` by up to rho/2."""
    e1 = np.cross(direction, rng.normal(size=3))
    e1 /= np.linalg.norm(e1)
    axis = direction + np.tan(rho / 2) * rng.uniform(-1, 1) * e1
    axis /= np.linalg.norm(axis)
    f1 = np.cross(axis, e1)
    f1 /= np.linalg.norm(f1)
    f2 = np.cross(axis, f1)
    return np.array([np.cos(rho) * axis + np.sin(rho) * (a * f1 + b * f2) / np.sqrt(2)
                     for a, b in ((1, 1), (1, -1), (-1, -1), (-1, 1))])


@pytest.mark.parametrize("case", [_planar, _narrow_ball, _wide_ball])
def test_rows_hold_at_every_sampled_rotation_of_the_cube(case):
    """At (R, t') in a cube (R at a corner: the largest |d|), with the one d of R and Y = d t'^T, the two rows
    of a correspondence hold at eps = its own residual, where they are tightest, and so does the envelope."""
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
        edges = np.array([_pyramid_around(x / np.linalg.norm(x), 10 ** rng.uniform(-3, -0.5), rng) for x in s])
        w = np.einsum("kab,kb->ka", r_a[problem.motion], problem.u)
        d = r_c @ vector_from_rotation(r_c.T @ rotation)  # R = R_c exp([e]) = exp([d]) R_c, |d| <= sqrt(3) sigma
        assert np.linalg.norm(d) <= cube_rotation_radius(sigma) * (1 + 1e-12)
        x = np.concatenate([t_prime, d, np.outer(d, t_prime).ravel()])
        half = rng.uniform(0, 0.1, 3)
        envelope, envelope_rhs = mccormick_rows(t_prime - half * rng.uniform(0, 1, 3),
                                                t_prime + half * rng.uniform(0, 1, 3), cube_rotation_radius(sigma))
        assert np.min(envelope @ x - envelope_rhs) >= -1e-12
        m = len(problem.motion)
        for j in np.r_[np.argmax(residuals), rng.choice(m, 4, replace=False)]:
            found = coupled_rows(r_a, g, h, problem.v, w, problem.motion, edges, float(residuals[j]), sigma)
            assert len(found.rhs) == 2 * m  # every motion has a pyramid here
            slack = found.rows[[j, m + j]] @ x - found.rhs[[j, m + j]]
            assert np.min(slack) >= -1e-12
            assert np.min(found.t_rows @ t_prime - found.t_rhs) >= -1e-12  # s in its pyramid
            tightest = min(tightest, float(np.min(slack)))
            checked += 1
    assert checked == 200 and tightest < 1e-3  # some rows come close: the sampling probes the bound


def test_t_prime_box_holds_every_point_of_the_polytope_and_is_tight():
    """A simplex {t : t >= -1, sum t <= 1} among redundant rows: box [-1, 3] per axis, and every sampled point inside."""
    rng = np.random.default_rng(4)
    rows = np.vstack([np.eye(3), -np.ones((1, 3)) / np.sqrt(3)])
    rhs = np.r_[-np.ones(3), -1 / np.sqrt(3)]
    extra = rng.normal(size=(40, 3))
    extra /= np.linalg.norm(extra, axis=1, keepdims=True)
    # redundant rows: each at least 0.1 below its minimum over the simplex (the minimum of a linear form is at a vertex)
    vertices = np.array([[-1, -1, -1], [3, -1, -1], [-1, 3, -1], [-1, -1, 3]], float)
    rows, rhs = np.vstack([rows, extra]), np.r_[rhs, (extra @ vertices.T).min(axis=1) - 0.1]
    status, lower, upper, lps, _ = t_prime_box(quiet_highs(), rows, rhs)
    assert status == "bounded" and lps == 6
    assert np.allclose(lower, -1, atol=1e-9) and np.allclose(upper, 3, atol=1e-9)
    points = rng.dirichlet(np.ones(4), 500) @ vertices
    assert np.all(points >= lower) and np.all(points <= upper)


def test_envelope_fails_outside_its_box():
    """The envelope is what makes Y = d t'^T: a t' outside the box violates it (the box must hold every t')."""
    rng = np.random.default_rng(2)
    r, t_prime, d = 0.01, rng.normal(size=3), np.array([0.01, -0.01, 0.01]) / np.sqrt(3) * 1.7
    x = np.concatenate([t_prime, d, np.outer(d, t_prime).ravel()])
    inside = mccormick_rows(t_prime - 0.1, t_prime + 0.1, r)
    outside = mccormick_rows(t_prime + 0.1, t_prime + 0.2, r)
    assert np.min(inside[0] @ x - inside[1]) >= -1e-12
    assert np.min(outside[0] @ x - outside[1]) < -1e-6


@pytest.mark.parametrize("case", [_planar, _narrow_ball, _wide_ball])
def test_search_test_keeps_cubes_holding_a_point_at_its_residual(case):
    """Problem 5 with both first-order LPs never rejects a cube that holds (R, t') at eps = its residual."""
    data, truth = case()
    problem = FeasibilityProblem(data)
    rng = np.random.default_rng(9)
    alpha = vector_from_rotation(truth[:3, :3])
    t_true = -truth[:3, :3].T @ truth[:3, 3] / problem.unit
    ran = boxed = 0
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
            ran += outcome.coupled_lps > 0
            # Its child holding the point, with the box the parent leaves it (outcome.hint_of), at eps.
            child = center + sigma / 2 * np.where(point >= center, 1.0, -1.0)
            hint = hint_of(outcome, no_hints(1)[0])
            boxed += outcome.box is not None
            assert problem.test(child, sigma / 2, eps * (1 + 1e-9), hint).feasible, (sigma, eps)
    assert ran >= 6 and boxed >= 6  # the coupled LP ran, and left boxes to the children


def test_coupled_proves_near_the_optimum_where_first_order_alone_cannot():
    """The wide ball at 0.98 of its best known residual (the true X polished by the search's L-inf descent):
    cubes of half-side 5e-4 around that rotation are all kept by Problem 5 with first_order.py's LP (each
    motion its own rotation) and all rejected with the coupled one (one rotation for all motions)."""
    data, truth = _wide_ball()
    problem = FeasibilityProblem(data)
    t_true = -truth[:3, :3].T @ truth[:3, 3] / problem.unit
    rotation, _, residual = _polish(problem, truth[:3, :3], t_true, solution_residual(data, truth)[0])
    centers = vector_from_rotation(rotation) + np.random.default_rng(1).uniform(-5e-4, 5e-4, (6, 3))
    alone = FeasibilityProblem(data, coupled=False).test_batch(centers, 5e-4, 0.98 * residual)
    both = problem.test_batch(centers, 5e-4, 0.98 * residual)
    assert all(o.feasible for o in alone)
    assert not any(o.feasible for o in both) and all(o.coupled_lps > 0 for o in both)
