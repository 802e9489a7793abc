"""The top-level API on in-memory pycolmap objects: no files read or written."""

from __future__ import annotations

import numpy as np
import pycolmap
import pytest

import colmap_autocal
from colmap_autocal.io.model import build_reconstruction
from colmap_autocal.testing.handeye_scenes import ball_scene, distorted_model

# .ci/run runs these again at the lowest supported pycolmap
pytestmark = pytest.mark.pycolmap_api

TRUE_PARAMS = [520.0, 520.0, 338.0, 228.0]  # fx, fy, cx, cy of a 640 x 480 camera, 18 px / 12 px off centre


def uncalibrated_reconstruction(noise_px: float, seed: int = 3) -> pycolmap.Reconstruction:
    """pycolmap's synthetic model of a true camera, written with COLMAP's guess (f = 1.2 x 640, centre)."""
    options = pycolmap.SyntheticDatasetOptions()
    options.num_rigs, options.num_cameras_per_rig, options.num_frames_per_rig = 1, 1, 10
    options.num_points3D = 200
    options.camera_width, options.camera_height = 640, 480
    options.camera_model_id = pycolmap.CameraModelId.PINHOLE
    options.camera_params = TRUE_PARAMS
    pycolmap.set_random_seed(seed)
    reconstruction = pycolmap.synthesize_dataset(options)
    if noise_px > 0:
        noise = pycolmap.SyntheticNoiseOptions()
        noise.point2D_stddev = noise_px
        pycolmap.synthesize_noise(noise, reconstruction)
    for camera in reconstruction.cameras.values():
        camera.params = [768.0, 768.0, 320.0, 240.0]
    return reconstruction


@pytest.mark.parametrize("noise_px, focal_tol, pp_tol_px", [(0.0, 1e-6, 1e-4), (0.5, 0.01, 6.0)])
def test_upgrade_of_an_in_memory_reconstruction_finds_the_true_K(noise_px, focal_tol, pp_tol_px):
    reconstruction = uncalibrated_reconstruction(noise_px)
    keypoints_before = {i: np.array([p.xy for p in im.points2D]) for i, im in reconstruction.images.items()}
    result = colmap_autocal.upgrade(reconstruction)
    fx, fy, cx, cy = TRUE_PARAMS
    assert result.affine.certified and result.metric.certified
    assert abs(result.K[0, 0] / fx - 1) < focal_tol and abs(result.K[1, 1] / fy - 1) < focal_tol
    assert np.hypot(result.K[0, 2] - cx, result.K[1, 2] - cy) < pp_tol_px
    assert isinstance(result.reconstruction, pycolmap.Reconstruction)
    camera = next(iter(result.reconstruction.cameras.values()))
    assert np.allclose(camera.calibration_matrix(), result.K)
    assert result.reconstruction.num_reg_images() == 10
    # the user's reconstruction is left as it was
    assert list(next(iter(reconstruction.cameras.values())).params) == [768.0, 768.0, 320.0, 240.0]
    for i, im in reconstruction.images.items():
        assert np.array_equal(np.array([p.xy for p in im.points2D]), keypoints_before[i])


def test_calibrate_hand_eye_of_an_in_memory_reconstruction_and_pose_mapping():
    scene = ball_scene(0, 0.0, n_points=40, n_poses=6, seed=51)
    observations = scene.observations()
    reconstruction = build_reconstruction(observations, scene.K[0], scene.cam_from_world, scene.points_model)
    poses = dict(zip(scene.names, scene.base_from_gripper))
    result = colmap_autocal.calibrate_hand_eye(reconstruction, poses, workers=1, sigma_min=0.3)
    assert result.certified
    assert np.allclose(result.cam_from_gripper[:3, :3], scene.cam_from_gripper[:3, :3], atol=1e-6)
    assert np.allclose(result.cam_from_gripper[:3, 3], scene.cam_from_gripper[:3, 3], atol=1e-3)


def test_calibrate_hand_eye_undistorts_through_the_model_camera():
    """A model whose COLMAP camera has distortion (OPENCV, as a calibrated real lens): its keypoints are the pinhole
    ones moved by it, and X is found as exactly as from the pinhole model (distortion as measured moves them by px)."""
    scene = ball_scene(0, 0.0, n_points=40, n_poses=6, seed=51)
    reconstruction = distorted_model(scene, "OPENCV", [-0.12, 0.03, 5e-4, -3e-4])
    distorted = np.array([p.xy for im in reconstruction.images.values() for p in im.points2D])
    pinhole = np.concatenate([scene.obs_xy[scene.obs_pose == k] for k in range(len(scene.names))])
    assert np.max(np.abs(distorted - pinhole)) > 3.0
    poses = dict(zip(scene.names, scene.base_from_gripper))
    result = colmap_autocal.calibrate_hand_eye(reconstruction, poses, workers=1, sigma_min=0.3)
    assert result.certified
    assert np.allclose(result.cam_from_gripper[:3, :3], scene.cam_from_gripper[:3, :3], atol=1e-6)
    assert np.allclose(result.cam_from_gripper[:3, 3], scene.cam_from_gripper[:3, 3], atol=1e-3)


def test_the_public_names_are_at_the_top():
    for name in colmap_autocal.__all__:
        assert hasattr(colmap_autocal, name), name
