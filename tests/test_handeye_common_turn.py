"""The common-turn rows of a cube (handeye/common_turn.py): valid at sampled rotations, and the remainder binds."""

import numpy as np
import pytest

from colmap_autocal.handeye.algorithms import FeasibilityProblem
from colmap_autocal.handeye.common_turn import common_turn_rows, expansion_norms, second_order, third_order_bound
from colmap_autocal.handeye.geometry import plane_angles, rotation_from_vector, vector_from_rotation
from colmap_autocal.handeye.motions import build_handeye_data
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


@pytest.mark.parametrize("case", [_planar, _narrow_ball])
def test_rows_hold_at_sampled_rotations_of_coarse_cubes(case):
    """At (R, t') with R at a corner of a cube (half-side 1e-3 to 0.1) and z = (t', d, d t'^T), every row holds at
    eps = its correspondence's own residual, the cones holding each true t_A; some rows come within 1e-3 of
    binding, and without the remainder terms some fail (the sampling probes the bound)."""
    data, truth = case()
    problem = FeasibilityProblem(data)
    rng = np.random.default_rng(7)
    alpha = vector_from_rotation(truth[:3, :3])
    t_true = -truth[:3, :3].T @ truth[:3, 3] / problem.unit
    tightest, broken = np.inf, 0
    for _ in range(30):
        sigma = 10 ** rng.uniform(-3, -1)
        center = alpha + rng.normal(0, 0.05, 3)
        rotation = rotation_from_vector(center + sigma * rng.choice([-1.0, 1.0], 3))
        r_c = rotation_from_vector(center)
        t_prime = t_true + rng.normal(0, 0.05, 3)
        residuals = plane_angles(problem.terms(rotation, t_prime))
        r_a = r_c @ problem.rotation_b @ r_c.T
        g, h = r_c @ (problem.rotation_b - np.eye(3)), problem.t_b @ r_c.T
        x = np.einsum("nij,j->ni", g, t_prime) + h
        d = vector_from_rotation(rotation @ r_c.T)
        t_a = x @ rotation_from_vector(d).T
        # A cone around each true t_A: its axis off by up to 0.8 rho.
        rho = 10 ** rng.uniform(-2, -0.4, len(x))
        off = np.cross(t_a, rng.normal(size=(len(x), 3)))
        off /= np.linalg.norm(off, axis=1, keepdims=True)
        axis = t_a / np.linalg.norm(t_a, axis=1, keepdims=True) + np.tan(0.8 * rho * rng.uniform(0, 1, len(x)))[:, None] * off
        axis /= np.linalg.norm(axis, axis=1, keepdims=True)
        w = np.einsum("kab,kb->ka", r_a[problem.motion], problem.u)
        rows, rhs = common_turn_rows(r_a, g, h, problem.v, w, problem.motion, axis, np.cos(rho), residuals,
                                     np.sqrt(3) * sigma)
        z = np.concatenate([t_prime, d, np.outer(d, t_prime).ravel()])
        slack = (rows @ z - rhs) / np.linalg.norm(rows, axis=1)
        assert np.min(slack) >= -1e-12
        tightest = min(tightest, float(np.min(slack[: 2 * len(residuals)])))
        zero_turn_rows, zero_rhs = common_turn_rows(r_a, g, h, problem.v, w, problem.motion, axis, np.cos(rho),
                                                    residuals, 0.0)
        broken += np.min(zero_turn_rows[: 2 * len(residuals)] @ z - zero_rhs[: 2 * len(residuals)]) < -1e-12
    assert tightest < 1e-3 and broken >= 10


def test_expansion_bounds_hold_on_the_sphere_of_turns():
    """F(d) = (Q^T v) x R (Q^T u), Q = exp([d]), |d| = r: its first- and second-order terms and the bounds of
    common_turn.py (||F1|| r, h2 r^2, the third-order tail) hold, and the second-order bound comes within 2x of
    the largest sampled value (it is not loose by orders)."""
    rng = np.random.default_rng(3)
    worst_ratio = 0.0
    for _ in range(60):
        v = rng.normal(size=3)
        v /= np.linalg.norm(v)
        rot = rotation_from_vector(rng.normal(size=3) * rng.uniform(0.05, 1.5))
        w = rotation_from_vector(rng.normal(size=3) * 0.1) @ v  # a bearing near v, as with small parallax
        u = rot.T @ w
        r = 10 ** rng.uniform(-3, np.log10(0.3))
        first, second = expansion_norms(v[None], w[None], rot[None])
        c = np.cross(v, w)
        for _ in range(40):
            d = rng.normal(size=3)
            d *= r / np.linalg.norm(d)
            q = rotation_from_vector(d)
            f = np.cross(q.T @ v, rot @ (q.T @ u))
            f1 = -np.cross(np.cross(d, v), w) - np.cross(v, np.cross(rot @ d, w))
            h2 = second_order(d[None], v[None], w[None], rot[None])[0]
            assert np.linalg.norm(f1) <= first[0] * r * (1 + 1e-9)
            assert np.linalg.norm(h2) <= second[0] * r**2 * (1 + 1e-9)
            assert np.linalg.norm(f - c - f1 - h2) <= third_order_bound(r) + 1e-15
            worst_ratio = max(worst_ratio, np.linalg.norm(h2) / (second[0] * r**2))
    assert worst_ratio > 0.5
