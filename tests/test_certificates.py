"""Certificates that claim no more than they prove: a K inside the ranges the metric certificate is for,
and a hand-eye result certified only when its lower bound meets its residual."""

import numpy as np
import pytest
from test_api import TRUE_PARAMS, uncalibrated_reconstruction

import colmap_autocal
from colmap_autocal.handeye.calibrate import calibrate_hand_eye, report
from colmap_autocal.handeye.motions import build_handeye_data
from colmap_autocal.handeye.search import GAP_ABS_TOL, certificate_verdict
from colmap_autocal.testing.handeye_scenes import ball_scene

RTOL = 1e-9  # rounding of K_pix = T^-1 K_n


def _inside(value, interval):
    lo, hi = interval
    return lo * (1 - RTOL) <= value <= hi * (1 + RTOL)


def test_focal_range_far_from_the_truth_returns_a_K_inside_the_ranges():
    """True fx ~ 520 px, --focal-range 2000 3000: the DIAC box's optimum (fy 1991, skew 0.02) is no K of the
    ranges; the K returned is, its value is the upper bound, and the gap the node limit left is reported."""
    bounds = colmap_autocal.IntrinsicsBounds(fx=(2000, 3000), fy=(2000, 3000))
    options = colmap_autocal.UpgradeOptions(bounds=bounds, metric_max_nodes=200)
    result = colmap_autocal.upgrade(uncalibrated_reconstruction(0.5), options)
    metric = result.metric
    K = metric.K
    assert TRUE_PARAMS[0] < 600  # the truth lies far below the ranges
    assert _inside(K[0, 0], bounds.fx) and _inside(K[1, 1], bounds.fy)
    assert abs(K[0, 1] / K[0, 0]) <= 0.01 * (1 + RTOL)  # the default skew range, +-1 %
    resolved = bounds.resolved((640, 480))
    assert _inside(K[0, 2], resolved.cx) and _inside(K[1, 2], resolved.cy)
    np.testing.assert_allclose(result.K_certified, K)
    assert metric.lower_bound <= metric.upper_bound
    assert not metric.certified and metric.stop_reason == "node_limit"
    assert "fy" in metric.message and "not certified" in metric.message
    assert "square-pixel" in metric.scope and "f [2000, 3000]" in metric.scope  # the default camera model


def _data(scene, shuffle=False):
    poses = scene.base_from_gripper[::-1] if shuffle else scene.base_from_gripper  # robot log against the wrong images
    return build_handeye_data(
        poses, scene.cam_from_world, scene.K, scene.obs_pose, scene.obs_point, scene.obs_xy, consecutive=True
    )


def test_hand_eye_at_a_coarse_sigma_min_is_not_certified():
    """sigma_min 1 rad: the search 'reaches its resolution' after two levels, but cubes of half-side pi/2
    refute nothing: lower bound 0 against a residual of ~7e-3 rad."""
    scene = ball_scene(0, 5e-4, n_points=30, n_poses=5, seed=31)
    data = _data(scene)
    result = calibrate_hand_eye(data, sigma_min=1.0, workers=1, refine=False)
    assert result.stopped_by == "sigma_min"
    assert result.residual_linf_rad > 1e-3 and result.lower_bound_rad == 0.0
    assert not result.certified
    assert "resolution reached" in result.stop_reason and "gap not closed" in result.stop_reason
    out = report(result, data)
    assert out["certified"] is False and out["gap_rad"] > out["gap_tolerance_rad"]
    assert "gap not closed" in out["stop_reason"]


def test_hand_eye_with_a_shuffled_robot_log_is_not_certified():
    scene = ball_scene(0, 0.0, n_points=30, n_poses=5, seed=33)
    result = calibrate_hand_eye(_data(scene, shuffle=True), sigma_min=0.3, workers=1, refine=False)
    assert result.residual_linf_rad > 1e-2
    assert not result.certified and result.gap_rad > result.gap_tolerance_rad


def test_noise_free_ball_scene_is_still_certified():
    scene = ball_scene(0, 0.0, n_points=30, n_poses=5, seed=31)
    result = calibrate_hand_eye(_data(scene), sigma_min=0.3, workers=1, refine=False)
    assert result.certified and result.stopped_by == "sigma_min"
    assert result.gap_rad <= GAP_ABS_TOL and "gap closed" in result.stop_reason
    truth = scene.cam_from_gripper
    cos = (np.trace(result.cam_from_gripper[:3, :3].T @ truth[:3, :3]) - 1) / 2
    assert np.degrees(np.arccos(np.clip(cos, -1, 1))) < 1e-5
    assert np.linalg.norm(result.cam_from_gripper[:3, 3] - truth[:3, 3]) < 1e-6 * np.linalg.norm(truth[:3, 3]) + 1e-9


@pytest.mark.parametrize(
    "stopped_by, residual, lower, certified",
    [
        ("sigma_min", 1e-2, 0.995e-2, True),  # within 1 %
        ("sigma_min", 1e-2, 0.98e-2, False),
        ("sigma_min", 5e-7, 0.0, True),  # the absolute floor
        ("no_cube_left", 1e-2, 1e-2, True),
        ("node_limit", 1e-2, 1e-2, False),  # a limit proves nothing, whatever the figures
        ("time_limit", 0.0, 0.0, False),
    ],
)
def test_certificate_verdict(stopped_by, residual, lower, certified):
    verdict, reason = certificate_verdict(stopped_by, residual, lower)
    assert verdict is certified
    assert stopped_by in reason and "gap" in reason
