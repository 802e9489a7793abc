"""Seeded scenes whose tracks fix K weakly or whose (24) is a poor guide, with their truth.

* :func:`near_orbit`: cameras orbiting about one axis, tilted a little off it.
  Rotations all about one axis are a critical motion of self-calibration (the focal
  lengths and principal point are free along a family); a small tilt of each camera
  out of the orbit's plane makes the motion nearly critical, so noisy tracks fix K
  only loosely.
* :func:`pycolmap_scene`: pycolmap's synthetic dataset with heavy noise, few views or
  few points (issue 15's cases).

The ground truth is fx = fy = 500, principal point at the centre of 640 x 480.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pycolmap

from colmap_autocal.io.model import Observations, observations_from_reconstruction
from colmap_autocal.testing.render import look_at

F_TRUE = 500.0
IMAGE_SIZE = (640, 480)
RADIUS = 40.0  # orbit radius, scene units; the points fill a cube of side 10 at the centre
HEIGHT = 15.0  # mean camera height above the orbit's centre


def true_K() -> np.ndarray:
    (w, h) = IMAGE_SIZE
    return np.array([[F_TRUE, 0.0, w / 2], [0.0, F_TRUE, h / 2], [0.0, 0.0, 1.0]])


def near_orbit(num_views: int = 8, tilt: float = 0.05, noise_px: float = 1.5, seed: int = 0,
               num_points: int = 60) -> tuple[Observations, np.ndarray]:
    """(observations, true K): ``num_views`` cameras on a quarter circle about z looking at the centre.

    Each camera's elevation angle is jittered uniformly by +-``tilt`` radians and its
    aim by 0.5 units, so the relative rotations are nearly, not exactly, about z;
    Gaussian pixel noise ``noise_px``.  Every point is seen by every camera.
    """
    rng = np.random.default_rng(seed)
    points = rng.uniform(-5.0, 5.0, (num_points, 3))
    angles = np.linspace(0.0, np.pi / 2, num_views)
    heights = HEIGHT + RADIUS * np.tan(rng.uniform(-tilt, tilt, num_views))
    poses = np.array([
        look_at((RADIUS * np.cos(a), RADIUS * np.sin(a), z), rng.normal(0.0, 0.5, 3), up=(0.0, 0.0, 1.0))
        for a, z in zip(angles, heights)
    ])
    return seen_by_every_camera(poses, points, noise_px, rng), true_K()


def seen_by_every_camera(
    poses: np.ndarray, points: np.ndarray, noise_px: float, rng: np.random.Generator
) -> Observations:
    """Every point (n, 3) seen by every camera ``poses`` (m, 3, 4) with :func:`true_K`, Gaussian pixel noise."""
    K = true_K()
    m, n = len(poses), len(points)
    in_camera = np.einsum("mij,nj->mni", poses[:, :, :3], points) + poses[:, None, :, 3]
    uvw = in_camera @ K.T
    xy = (uvw[..., :2] / uvw[..., 2:]).reshape(-1, 2) + rng.normal(0.0, noise_px, (m * n, 2))
    return Observations(
        image_ids=np.arange(1, m + 1), image_names=tuple(f"image{i:03d}.png" for i in range(m)),
        camera_ids=np.ones(m, dtype=np.int64), image_sizes=np.tile(IMAGE_SIZE, (m, 1)),
        point_ids=np.arange(1, n + 1), obs_image=np.repeat(np.arange(m), n), obs_point=np.tile(np.arange(n), m),
        obs_xy=xy, cam_from_world=poses, K=np.tile(K, (m, 1, 1)), points_xyz=points,
    )


def pycolmap_scene(noise_px: float, seed: int, views: int = 10, points: int = 80) -> Observations:
    """pycolmap's synthetic scene (one PINHOLE camera, the true K) with Gaussian pixel noise ``noise_px``."""
    options = pycolmap.SyntheticDatasetOptions()
    options.num_rigs, options.num_cameras_per_rig, options.num_frames_per_rig = 1, 1, views
    options.num_points3D = points
    options.camera_width, options.camera_height = IMAGE_SIZE
    options.camera_model_id = pycolmap.CameraModelId.PINHOLE
    options.camera_params = [F_TRUE, F_TRUE, IMAGE_SIZE[0] / 2, IMAGE_SIZE[1] / 2]
    pycolmap.set_random_seed(seed)
    observations = observations_from_reconstruction(pycolmap.synthesize_dataset(options))
    noise = np.random.default_rng(seed).normal(0.0, noise_px, observations.obs_xy.shape)
    return dataclasses.replace(observations, obs_xy=observations.obs_xy + noise)
