"""Robot pose errors (handeye/pose_refine.py): the robot check and the bundle that corrects the robot's poses,
against the ground truth of the planar eye-in-hand scene."""

import numpy as np

from colmap_autocal.handeye.calibrate import calibrate_hand_eye, report, tracks_from_observations
from colmap_autocal.handeye.geometry import rotation_angle
from colmap_autocal.handeye.motions import build_handeye_data
from colmap_autocal.handeye.pose_refine import bundle_with_robot_errors, pose_refine_hand_eye, robot_consistency
from colmap_autocal.handeye.refine import bundle_refine_hand_eye
from colmap_autocal.testing.handeye_scenes import eye_in_hand_scene


def _scene(n_poses=7, **options):
    scene = eye_in_hand_scene(n_poses, **options)
    data = build_handeye_data(scene.base_from_gripper, scene.cam_from_world, scene.K, scene.obs_pose, scene.obs_point,
                              scene.obs_xy)
    return scene, data, tracks_from_observations(scene.K, scene.obs_pose, scene.obs_point, scene.obs_xy)


def _errors(x, truth):
    return float(np.degrees(rotation_angle(x[:3, :3].T @ truth[:3, :3]))), float(np.linalg.norm(x[:3, 3] - truth[:3, 3]))


def test_robot_check_passes_an_exact_log_and_fails_one_with_pose_errors():
    for robot_error, consistent in ((0.0, True), (0.5, False)):
        scene, data, tracks = _scene(robot_error_deg=robot_error, robot_error_mm=10 * robot_error, seed=4)
        bundle = bundle_refine_hand_eye(data, tracks, scene.cam_from_gripper)
        check = robot_consistency(data, tracks, bundle.cam_from_gripper)
        assert check.consistent is consistent
        assert check.rms_tied_rad >= check.rms_free_rad * (1.0 if robot_error else 0.9)


def test_absolute_pose_fit_recovers_exact_data():
    scene, data, _ = _scene(pixel_noise=0.0, seed=5)
    fit = pose_refine_hand_eye(data, scene.cam_from_gripper @ np.diag([1, 1, 1, 1.0]), 137.0 * 1.01)
    rotation, translation = _errors(fit.refined.cam_from_gripper, scene.cam_from_gripper)
    assert rotation < 1e-6 and translation < 1e-5
    assert abs(fit.model_scale - 137.0) < 1e-6


def test_bundle_correcting_the_robot_poses_beats_the_tied_bundle_on_a_log_with_pose_errors():
    scene, data, tracks = _scene(robot_error_deg=0.5, robot_error_mm=5.0, seed=2)
    tied = bundle_refine_hand_eye(data, tracks, scene.cam_from_gripper)
    check = robot_consistency(data, tracks, tied.cam_from_gripper)
    corrected, rotation_noise, translation_noise = bundle_with_robot_errors(
        data, tracks, tied.cam_from_gripper, check.rms_free_rad, np.radians(0.1), 1.0)
    tied_errors = _errors(tied.cam_from_gripper, scene.cam_from_gripper)
    corrected_errors = _errors(corrected.cam_from_gripper, scene.cam_from_gripper)
    assert corrected_errors[0] < tied_errors[0] and corrected_errors[1] < tied_errors[1]
    # Measured on this seed (7 poses): tied 2.8 deg / 19 mm, corrected 0.57 deg / 10 mm.
    assert tied_errors[0] > 2.0 and corrected_errors[0] < 1.0 and corrected_errors[1] < 0.7 * tied_errors[1]
    # The estimated robot noise is of the order of the errors put in (up to 0.35 deg / 3.5 mm per pose).
    assert 0.01 < np.degrees(rotation_noise) < 0.4 and 0.1 < translation_noise < 4.0


def test_calibration_reports_the_motion_certificate_and_the_robot_check():
    """A log with pose errors through calibrate_hand_eye (search cut short by max_nodes): the report names the second
    certificate's objective with its bounds, and the robot check that replaced the tied bundle."""
    scene, data, tracks = _scene(robot_error_deg=0.5, robot_error_mm=5.0, seed=2)
    result = calibrate_hand_eye(data, workers=1, max_nodes=50, tracks=tracks)
    out = report(result, data)
    motion = out["motion_certificate"]
    assert motion["certified"] and motion["lower_bound_rad"] >= 0.99 * motion["residual_rad"]
    assert motion["objective"].startswith("rotation_linf")
    assert not out["certified"]  # the paper's search was cut short: its certificate stands on its own
    assert out["robot_check"]["consistent"] is False
    assert out["refined"]["residual"] == "bundle_robot_errors"
    assert out["robot_check"]["objectives_disagree"]["rotation_deg"] > 0.5
    recommended = _errors(result.refined.cam_from_gripper, scene.cam_from_gripper)
    tied = _errors(result.refined_tied.cam_from_gripper, scene.cam_from_gripper)
    assert recommended[0] < tied[0] and recommended[1] < tied[1]


def test_eye_in_hand_scene_is_the_capture_of_the_issue():
    """All corners inside the 640x480 image, consecutive poses 10-40 degrees apart, robot pose errors of the stated
    size (each pose up to 1/sqrt(2) of the motion budget)."""
    scene = eye_in_hand_scene(12, robot_error_deg=0.5, robot_error_mm=5.0, seed=6)
    assert scene.obs_xy.min() > 0 and np.all(scene.obs_xy.max(axis=0) < [640, 480])
    rotations = scene.true_cam_from_world[:, :, :3]
    turns = np.degrees(rotation_angle(np.einsum("kij,klj->kil", rotations[1:], rotations[:-1])))
    assert np.all((turns >= 10) & (turns <= 40))
    true_g = np.array([np.linalg.inv(np.vstack([c, [0, 0, 0, 1]])) @ scene.cam_from_gripper for c in scene.true_cam_from_world])
    errors = [np.linalg.solve(scene.base_from_gripper[k], true_g[k]) for k in range(12)]  # per pose, gripper frame
    pose_deg = np.degrees(rotation_angle(np.array([e[:3, :3] for e in errors])))
    pose_mm = np.linalg.norm([e[:3, 3] for e in errors], axis=1)
    assert 0 < pose_deg.max() <= 0.5 / np.sqrt(2) + 1e-9 and 0 < pose_mm.max() <= 5.0 / np.sqrt(2) + 1e-9


def test_every_start_is_refined_and_the_recommendation_names_the_certificate_it_rests_on():
    """A start 60 degrees and 30 mm off and the motion certificate's X reach one recommended X, close to the truth,
    with the model's scale of its bundle; the recommendation rests on the motion certificate (the only certificate)."""
    from scipy.spatial.transform import Rotation

    from colmap_autocal.handeye.motion_certificate import certify_motions
    from colmap_autocal.handeye.recommend import recommend
    from colmap_autocal.handeye.search import certificate_tolerance

    scene, data, tracks = _scene(seed=2)
    motion = certify_motions(data, certificate_tolerance)
    far = motion.cam_from_gripper.copy()
    far[:3, :3] = Rotation.from_rotvec(np.radians(60) * np.array([0, 0.6, 0.8])).as_matrix() @ far[:3, :3]
    far[:3, 3] += 30.0
    result = recommend(data, [("far", far), ("motion certificate", motion.cam_from_gripper)], tracks)
    assert [s.name for s in result.starts] == ["far", "motion certificate"] and all(s.reached for s in result.starts)
    assert result.rests_on == ("motion certificate",) and result.refined.residual == "bundle"
    rotation, translation = _errors(result.refined.cam_from_gripper, scene.cam_from_gripper)
    assert rotation < 0.1 and translation < 2.0  # measured 0.02 deg / 0.17 mm (7 poses, exact log)
    assert abs(result.refined.model_scale / 137.0 - 1) < 0.005  # measured 136.90


def test_the_bundle_scale_is_the_models_on_exact_data():
    scene, data, tracks = _scene(pixel_noise=0.0, seed=5)
    bundle = bundle_refine_hand_eye(data, tracks, scene.cam_from_gripper)
    assert abs(bundle.model_scale - 137.0) < 1e-6


def test_opencv_methods_take_the_recommended_bundles_scale_and_the_run_budget_applies():
    """With robot pose errors: the baselines are rerun with the recommended bundle's model scale (the report says
    so), and a budget for the paper's search when the motion certificate holds stops it early, reported as such."""
    scene, data, tracks = _scene(robot_error_deg=0.5, robot_error_mm=5.0, seed=2)
    result = calibrate_hand_eye(data, workers=1, baselines=True, tracks=tracks, max_seconds=300,
                                budget_if_motions_certified=0.5)
    assert result.motion_certificate.certified and result.search_budget_seconds == 0.5
    assert result.stopped_by == "time_limit" and result.seconds < 10
    assert result.refined.residual == "bundle_robot_errors" and "motion certificate" in result.rests_on
    assert {b.model_scale for b in result.baselines} == {result.refined.model_scale}
    out = report(result, data)
    assert out["search_budget_seconds"] == 0.5 and "recommended bundle" in out["baselines_scale_source"]
    assert out["recommendation"]["rests_on"] == list(result.rests_on)
    optima = out["recommendation"]["certified_optima"]
    assert set(optima) == {"search", "motion certificate"}
    # The epipolar objective takes the robot's motions as exact: its optimum lies many sigma away (measured 6.4).
    assert optima["search"]["rotation_sigmas"] > 3
