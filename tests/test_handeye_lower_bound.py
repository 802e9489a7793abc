"""The certificate's lower bound (handeye/lower_bound.py): target schedule and validity against the truth."""

import numpy as np
import pytest

from colmap_autocal.handeye.baselines import solution_residual
from colmap_autocal.handeye.geometry import vector_from_rotation
from colmap_autocal.handeye.lower_bound import next_target
from colmap_autocal.handeye.motions import build_handeye_data
from colmap_autocal.handeye.search import solve_branch_and_bound
from colmap_autocal.testing.handeye_scenes import ball_scene, eye_in_hand_scene


def test_targets_are_half_the_residual_then_the_tolerance():
    assert next_target(0.0, 1.0, 0.01) == pytest.approx(0.5)
    assert next_target(0.5, 1.0, 0.01) == pytest.approx(0.99)
    assert 1.0 - next_target(0.5, 1.0, 0.01) <= 0.01  # inside the tolerance despite rounding
    assert next_target(0.0, 1.0, 0.6) == pytest.approx(0.4)  # never above residual - tolerance


@pytest.mark.parametrize("fov_level", [0, 5])  # 119 and 31 degrees
def test_subdivided_lower_bound_stays_below_the_truth(fov_level):
    """Whatever the subdivision past sigma_min proves, it is below the residual found and the true X's."""
    scene = ball_scene(fov_level, 5e-4, n_points=30, n_poses=8, seed=61)
    data = build_handeye_data(scene.base_from_gripper, scene.cam_from_world, scene.K, scene.obs_pose,
                              scene.obs_point, scene.obs_xy, consecutive=True)
    truth = scene.cam_from_gripper
    true_residual, _ = solution_residual(data, truth)
    result = solve_branch_and_bound(data, initial=truth, sigma_min=0.002, workers=1,
                                    root_center=vector_from_rotation(truth[:3, :3]) + 0.01, root_half_side=0.03)
    assert 0.0 <= result.lower_bound_rad <= result.residual_linf_rad <= true_residual + 1e-12
    assert result.certified == (result.gap_rad <= result.gap_tolerance_rad)
    assert np.isfinite(result.lower_bound_seconds) and result.lower_bound_seconds < 15


def test_lower_bound_is_a_real_fraction_of_the_residual_on_a_planar_target():
    """Planar 9x6 grid, 640x480, f 600 (issue 10's capture), a prior cube around the truth: the first-order
    relaxation proves at least half the residual within the bound's 5 s, and never more than the optimum."""
    scene = eye_in_hand_scene(8, seed=2)
    data = build_handeye_data(scene.base_from_gripper, scene.cam_from_world, scene.K, scene.obs_pose,
                              scene.obs_point, scene.obs_xy)
    truth = scene.cam_from_gripper
    true_residual, _ = solution_residual(data, truth)
    # sigma_min at the root's children: the search's own LPs empty this queue at half-side 0.002 (no_cube_left),
    # and the lower bound's subdivision is what this tests.
    result = solve_branch_and_bound(data, initial=truth, sigma_min=2e-3, workers=1,
                                    root_center=vector_from_rotation(truth[:3, :3]) + 0.001, root_half_side=0.004)
    assert result.stopped_by == "sigma_min"
    assert 0.5 * result.residual_linf_rad <= result.lower_bound_rad <= result.residual_linf_rad <= true_residual + 1e-12
