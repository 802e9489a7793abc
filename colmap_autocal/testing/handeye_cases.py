"""The hand-eye search data the relaxation tests sample on: a planar target, a narrow and a wide lens.

Each case returns (HandEyeData, cam_from_gripper (4, 4)) with the truth; :func:`pyramid_around`
gives a random pyramid holding a direction, as Sect. 5.2 of Heller, Havlena, Pajdla (PAMI 2016)
builds them.
"""

from __future__ import annotations

import numpy as np

from colmap_autocal.handeye.motions import HandEyeData, build_handeye_data
from colmap_autocal.testing.handeye_scenes import ball_scene, eye_in_hand_scene


def planar_case() -> tuple[HandEyeData, np.ndarray]:
    """10 poses of a 9x6 grid, 640x480, f 600 (the bench's eye-in-hand capture)."""
    scene = eye_in_hand_scene(10, seed=0)
    data = build_handeye_data(scene.base_from_gripper, scene.cam_from_world, scene.K, scene.obs_pose,
                              scene.obs_point, scene.obs_xy)
    return data, scene.cam_from_gripper


def narrow_ball_case() -> tuple[HandEyeData, np.ndarray]:
    """A ball of points seen through a 24 degree field of view, 8 poses."""
    scene = ball_scene(6, 5e-4, n_points=40, n_poses=8, seed=3)
    data = build_handeye_data(scene.base_from_gripper, scene.cam_from_world, scene.K, scene.obs_pose,
                              scene.obs_point, scene.obs_xy, consecutive=True)
    return data, scene.cam_from_gripper


def wide_ball_case() -> tuple[HandEyeData, np.ndarray]:
    """A ball of points seen through a 119 degree field of view (the timing task's lens), 6 poses."""
    scene = ball_scene(0, 1e-3, n_points=60, n_poses=6, seed=7)
    data = build_handeye_data(scene.base_from_gripper, scene.cam_from_world, scene.K, scene.obs_pose,
                              scene.obs_point, scene.obs_xy, consecutive=True)
    return data, scene.cam_from_gripper


def pyramid_around(direction: np.ndarray, rho: float, rng: np.random.Generator) -> np.ndarray:
    """Unit edges (4, 3) of a square pyramid of half-angle rho whose axis is off ``direction`` (3,) by up to rho/2."""
    e1 = np.cross(direction, rng.normal(size=3))
    e1 /= np.linalg.norm(e1)
    axis = direction + np.tan(rho / 2) * rng.uniform(-1, 1) * e1
    axis /= np.linalg.norm(axis)
    f1 = np.cross(axis, e1)
    f1 /= np.linalg.norm(f1)
    f2 = np.cross(axis, f1)
    return np.array([np.cos(rho) * axis + np.sin(rho) * (a * f1 + b * f2) / np.sqrt(2)
                     for a, b in ((1, 1), (1, -1), (-1, -1), (-1, 1))])
