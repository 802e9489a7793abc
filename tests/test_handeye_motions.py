"""Motions and correspondences: A X = X B with the model's scale unknown; degenerate motion sets are refused."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from colmap_autocal.errors import AutocalError
from colmap_autocal.handeye.baselines import opencv_baselines, solution_residual
from colmap_autocal.handeye.geometry import transform_from
from colmap_autocal.handeye.motions import build_handeye_data
from colmap_autocal.testing.handeye_scenes import ball_scene


def _data(scene, **options):
    return build_handeye_data(
        scene.base_from_gripper, scene.cam_from_world, scene.K, scene.obs_pose, scene.obs_point, scene.obs_xy, **options
    )


def test_motions_satisfy_ax_xb_and_the_true_x_has_zero_residual():
    scene = ball_scene(0, 0.0, n_points=40, n_poses=6, seed=3)
    data = _data(scene)
    assert data.num_motions == 5
    x = scene.cam_from_gripper
    scale = None
    for r_a, t_a, r_b, t_b in zip(data.rotation_a, data.t_a, data.rotation_b, data.t_b):
        a_metric = x @ transform_from(r_b, t_b) @ np.linalg.inv(x)
        assert np.allclose(a_metric[:3, :3], r_a, atol=1e-9)
        ratio = np.linalg.norm(a_metric[:3, 3]) / np.linalg.norm(t_a)  # the model's scale is unknown but one
        scale = ratio if scale is None else scale
        assert ratio == pytest.approx(scale, rel=1e-9)
        assert np.allclose(a_metric[:3, 3] / ratio, t_a, atol=1e-9)
    residual, chiral = solution_residual(data, x)
    assert residual < 1e-9 and chiral
    # The classical methods, with the scale solved, recover X on exact data.
    for result in opencv_baselines(data):
        assert np.allclose(result.cam_from_gripper, x, atol=1e-6), result.method


def test_motion_selection_prefers_separated_axes_and_caps_correspondences():
    scene = ball_scene(0, 0.0, n_points=60, n_poses=8, seed=4)
    data = _data(scene, max_motions=3, max_correspondences=25)
    assert data.num_motions == 3
    assert np.all(np.bincount(data.motion) <= 25)
    axes = Rotation.from_matrix(data.rotation_b).as_rotvec()
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    separation = np.degrees(np.arccos(np.abs(np.clip(axes @ axes.T, -1, 1))))
    assert separation[np.triu_indices(3, 1)].min() > 10.0


def _parallel_axis_scene(rotation_deg):
    """Gripper poses rotating about one axis only (and a fixed camera-to-gripper X)."""
    scene = ball_scene(0, 0.0, n_points=40, n_poses=5, seed=5)
    x = scene.cam_from_gripper
    base = np.array(
        [transform_from(Rotation.from_rotvec([0, 0, np.radians(a)]).as_matrix(), [100.0 * k, 0, 50.0 * k])
         for k, a in enumerate(rotation_deg)]
    )
    cams = np.array([np.linalg.inv(b @ np.linalg.inv(x))[:3] for b in base])
    return base, cams, scene


def test_parallel_rotation_axes_are_refused():
    base, cams, scene = _parallel_axis_scene([0, 20, 45, 70, 95])
    with pytest.raises(AutocalError, match="parallel axes"):
        build_handeye_data(base, cams, scene.K, scene.obs_pose, scene.obs_point, scene.obs_xy, min_parallax_deg=0.0)


def test_near_zero_rotations_are_dropped():
    base, cams, scene = _parallel_axis_scene([0, 0.5, 1.0, 1.5, 1.9])
    with pytest.raises(AutocalError, match="no motion has a rotation between 2 and 178 degrees"):
        build_handeye_data(base, cams, scene.K, scene.obs_pose, scene.obs_point, scene.obs_xy, min_parallax_deg=0.0)


def test_too_few_poses():
    scene = ball_scene(0, 0.0, n_points=20, n_poses=3, seed=6)
    rows = scene.obs_pose < 2
    with pytest.raises(AutocalError, match="at least 3 are needed"):
        build_handeye_data(
            scene.base_from_gripper[:2], scene.cam_from_world[:2], scene.K[:2],
            scene.obs_pose[rows], scene.obs_point[rows], scene.obs_xy[rows],
        )
