"""The motions' L-inf certificate (handeye/motion_certificate.py): the rotation bound by sampling, the search and
the translation against the ground truth of the planar eye-in-hand scene (narrow field of view, flat target)."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from colmap_autocal.handeye.geometry import rotation_angle, rotation_from_vector
from colmap_autocal.handeye.motion_certificate import (
    certify_motions,
    certify_rotation,
    cube_decrease,
    rotation_residuals,
)
from colmap_autocal.handeye.motions import build_handeye_data
from colmap_autocal.handeye.search import certificate_tolerance
from colmap_autocal.testing.handeye_scenes import eye_in_hand_scene


def _data(**options):
    scene = eye_in_hand_scene(8, **options)
    data = build_handeye_data(scene.base_from_gripper, scene.cam_from_world, scene.K, scene.obs_pose, scene.obs_point,
                              scene.obs_xy)
    return scene, data


def _angle_deg(a, b):
    return float(np.degrees(rotation_angle(a[:3, :3].T @ b[:3, :3])))


@pytest.mark.parametrize("sigma", [0.3, 0.03, 1e-3])
def test_cube_bound_holds_by_sampling(sigma):
    """No rotation of a cube has a motion residual below its centre's minus cube_decrease (random motions)."""
    rng = np.random.default_rng(int(sigma * 1e4))
    angles = np.radians(rng.uniform(5, 60, size=6))
    axes = rng.normal(size=(6, 3))
    rotation_a = Rotation.from_rotvec(axes / np.linalg.norm(axes, axis=1, keepdims=True) * angles[:, None]).as_matrix()
    rotation_b = rotation_a @ Rotation.from_rotvec(rng.normal(scale=0.01, size=(6, 3))).as_matrix()
    for _ in range(20):
        center = rng.uniform(-2, 2, size=3)
        inside = center + rng.uniform(-sigma, sigma, size=(500, 3))
        inside[:8] = center + sigma * np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)])
        f_center = rotation_residuals(rotation_from_vector(center), rotation_a, rotation_b)[0]
        f_inside = rotation_residuals(np.array([rotation_from_vector(v) for v in inside]), rotation_a, rotation_b)
        decrease = cube_decrease(rotation_angle(rotation_a), sigma)
        assert np.all(f_inside >= f_center - decrease - 1e-12)
        # Not vacuous: the conjugated rotations R^T R_A R it bounds come within a factor 2 of it.
        rc = rotation_from_vector(center)
        turn = [[rotation_angle((rc.T @ a @ rc).T @ r.T @ a @ r) for a in rotation_a]
                for r in (rotation_from_vector(v) for v in inside[:8])]
        assert np.all(np.max(turn, axis=0) <= decrease + 1e-12)
        assert np.all(np.max(turn, axis=0) >= decrease / 2)


def test_exact_data_give_the_true_hand_eye():
    scene, data = _data(pixel_noise=0.0, seed=3)
    certificate = certify_motions(data, certificate_tolerance)
    assert certificate.certified and certificate.rotation.residual_rad < 1e-6
    assert _angle_deg(certificate.cam_from_gripper, scene.cam_from_gripper) < 1e-4
    assert np.linalg.norm(certificate.cam_from_gripper[:3, 3] - scene.cam_from_gripper[:3, 3]) < 1e-3  # mm
    assert certificate.model_scale == pytest.approx(137.0, rel=1e-6)


@pytest.mark.parametrize("robot_error", [0.0, 0.5])
def test_noisy_certificate_is_a_true_lower_bound(robot_error):
    """Certified to 1 %, the lower bound below the truth's residual and below every sampled rotation's."""
    scene, data = _data(robot_error_deg=robot_error, robot_error_mm=10 * robot_error, seed=1)
    result = certify_rotation(data.rotation_a, data.rotation_b, certificate_tolerance)
    assert result.certified
    assert result.lower_bound_rad >= 0.99 * result.residual_rad > 0
    truth = rotation_residuals(scene.cam_from_gripper[:3, :3], data.rotation_a, data.rotation_b).max()
    assert result.lower_bound_rad <= truth
    rng = np.random.default_rng(0)
    near = [rotation_from_vector(rng.normal(scale=s, size=3)) @ result.rotation_x for s in (1e-4, 1e-3, 1e-2) for _ in range(300)]
    samples = np.concatenate([Rotation.random(3000, random_state=1).as_matrix(), np.array(near)])
    assert rotation_residuals(samples, data.rotation_a, data.rotation_b).max(axis=1).min() >= result.lower_bound_rad
    assert _angle_deg(result.rotation_x, scene.cam_from_gripper) < 1.0


def test_the_angle_difference_bounds_every_motion_residual_by_sampling():
    """d(R_A R_X, R_X R_B) >= |theta_A - theta_B| for every X (the angle is invariant under conjugation): the
    proof behind unexplained_motions, checked on random rotations and random X."""
    rng = np.random.default_rng(3)
    rotation_a, rotation_b = Rotation.random(50, random_state=4).as_matrix(), Rotation.random(50, random_state=5).as_matrix()
    gap = np.abs(rotation_angle(rotation_a) - rotation_angle(rotation_b))
    for x in Rotation.random(200, random_state=int(rng.integers(1 << 30))).as_matrix():
        assert np.all(rotation_residuals(x, rotation_a, rotation_b)[0] >= gap - 1e-12)


def test_a_shuffled_robot_log_is_flagged_and_a_matched_one_with_pose_errors_is_not():
    from colmap_autocal.checks import handeye_log_flags
    from colmap_autocal.handeye.motion_certificate import unexplained_motions

    angles = np.radians([10.0, 10.0, 10.0])
    axis = np.array([0.0, 0.0, 1.0])
    rotation_a = Rotation.from_rotvec(angles[:, None] * axis).as_matrix()
    rotation_b = Rotation.from_rotvec(np.radians([10.5, 19.9, 20.0])[:, None] * axis).as_matrix()
    assert unexplained_motions(rotation_a, rotation_b).tolist() == [False, False, True]

    class Result:
        def __init__(self, motion):
            self.motion_certificate = motion

    scene = eye_in_hand_scene(10, seed=3)
    shuffled = scene.base_from_gripper[np.random.default_rng(1).permutation(10)]
    data = build_handeye_data(shuffled, scene.cam_from_world, scene.K, scene.obs_pose, scene.obs_point, scene.obs_xy)
    flags = handeye_log_flags(Result(certify_motions(data, certificate_tolerance)))
    assert [f.code for f in flags] == ["handeye_log"] and "does not describe" in flags[0].message
    for seed in range(3):
        _, matched = _data(robot_error_deg=0.5, robot_error_mm=5.0, seed=seed)
        motion = certify_motions(matched, certificate_tolerance)
        assert motion.unexplained == () and not motion.bound_exceeds_motions
        assert handeye_log_flags(Result(motion)) == ()
