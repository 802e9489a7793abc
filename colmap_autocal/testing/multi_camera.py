"""Lab models of several physical cameras, written as COLMAP writes them: one starting guess for all."""

from __future__ import annotations

import numpy as np
import pycolmap

from colmap_autocal.io.model import Observations, build_reconstruction
from colmap_autocal.stratified.upgrade import bundle_adjustment_options
from colmap_autocal.testing.render import look_at
from colmap_autocal.testing.synthetic import CUBE_SIDE, nominal_distance, project


def _up(z: np.ndarray) -> np.ndarray:
    return np.eye(3)[int(np.argmin(np.abs(z)))]


def multi_camera_model(
    K_true: list[np.ndarray],
    views_per_camera: int,
    noise_pixels: float,
    seed: int,
    K_start: np.ndarray,
    image_size: tuple[int, int] | list[tuple[int, int]] = (1024, 768),
    num_points: int = 100,
    written_cameras: str = "physical",
) -> pycolmap.Reconstruction:
    """Views of a random cube of points by len(K_true) cameras, ``views_per_camera`` each.

    Images are named ``cam<g>/image<i>.png`` (g = 1..G); ``image_size`` is one size or one
    per camera.  ``written_cameras`` says which COLMAP cameras the model has: "physical"
    (ids 1..G, the truth), "image" (one id per image, COLMAP's reader without shared
    cameras) or "one" (a single id for all, one image size only).
    Every COLMAP camera is written with the same ``K_start`` (pixels), and the model is
    bundle-adjusted by pycolmap with the intrinsics held fixed, as a user's COLMAP model
    of several folders of one image size is.  Cameras look at the cube's centre from
    random directions at a distance where every camera sees every point; noise is
    Gaussian, ``noise_pixels`` per coordinate.
    """
    sizes = [tuple(image_size)] * len(K_true) if np.ndim(image_size) == 1 else [tuple(s) for s in image_size]
    rng = np.random.default_rng(seed)
    points = rng.uniform(-0.5 * CUBE_SIDE, 0.5 * CUBE_SIDE, size=(num_points, 3))
    radius = float(np.max(np.linalg.norm(points, axis=1)))
    distance = max(nominal_distance(np.asarray(K, float), size, radius) for K, size in zip(K_true, sizes))
    poses, xy, image_camera = [], [], []
    for g, K in enumerate(K_true):
        for _ in range(views_per_camera):
            d = rng.normal(size=3)
            centre = distance * rng.uniform(0.95, 1.05) * d / np.linalg.norm(d)
            pose = look_at(centre, rng.normal(0.0, 1.0, 3), _up, rng.uniform(0.0, 2.0 * np.pi))
            pixels, _ = project(np.asarray(K, float), pose, points)
            poses.append(pose)
            xy.append(pixels + rng.normal(0.0, noise_pixels, pixels.shape))
            image_camera.append(g)
    m, n = len(poses), num_points
    image_camera = np.array(image_camera)
    written = {"physical": image_camera, "image": np.arange(m), "one": np.zeros(m, np.int64)}[written_cameras]
    observations = Observations(
        image_ids=np.arange(1, m + 1, dtype=np.int64),
        image_names=tuple(f"cam{g + 1}/image{i:03d}.png" for i, g in enumerate(image_camera)),
        camera_ids=written + 1,
        image_sizes=np.array([sizes[g] for g in image_camera], dtype=np.int64),
        point_ids=np.arange(1, n + 1, dtype=np.int64),
        obs_image=np.repeat(np.arange(m), n),
        obs_point=np.tile(np.arange(n), m),
        obs_xy=np.concatenate(xy),
        cam_from_world=np.array(poses),
        K=np.tile(np.asarray(K_start, float), (m, 1, 1)),
        points_xyz=points,
    )
    model = build_reconstruction(
        observations, np.tile(np.asarray(K_start, float), (int(written.max()) + 1, 1, 1)), observations.cam_from_world,
        points, image_camera=written,
    )
    pycolmap.bundle_adjustment(model, bundle_adjustment_options(refine_intrinsics=False))
    return model
