"""Reprojection errors: one convention for the whole project.

The residual of an observation is the 2-vector ``projected - observed``.  Two summaries
are derived from it, and only these: the per-observation *distance* |r| (pixels; its
mean and median describe a model, as COLMAP's ``mean_reprojection_error`` does), and
the per-coordinate *RMS* sqrt(mean(r_x^2, r_y^2)), under which pure noise of standard
deviation sigma per coordinate gives sigma (the projective BA's convention).
"""

from __future__ import annotations

import numpy as np
import pycolmap


def residuals(
    cameras: np.ndarray, points: np.ndarray, obs_image: np.ndarray, obs_point: np.ndarray, obs_xy: np.ndarray
) -> np.ndarray:
    """(k, 2) residuals ``projected - observed`` of projection matrices.

    ``cameras`` (m, 3, 4) are any projection matrices (K[R|t] for pixels, normalized or
    projective ones for normalized coordinates); ``points`` (n, 3) or homogeneous (n, 4);
    in the units of ``obs_xy`` (k, 2).
    """
    points = np.asarray(points, float)
    X = np.hstack([points, np.ones((len(points), 1))]) if points.shape[1] == 3 else points
    uvw = np.einsum("kij,kj->ki", np.asarray(cameras, float)[obs_image], X[obs_point])
    return uvw[:, :2] / uvw[:, 2:] - obs_xy


def rms(residual: np.ndarray) -> float:
    """Per-coordinate RMS of (k, 2) residuals (NaN when there are none)."""
    residual = np.asarray(residual, float)
    return float(np.sqrt(np.mean(residual**2))) if residual.size else float("nan")


def reprojection_rms(
    cameras: np.ndarray, points: np.ndarray, obs_image: np.ndarray, obs_point: np.ndarray, obs_xy: np.ndarray
) -> float:
    """:func:`rms` of :func:`residuals`."""
    return rms(residuals(cameras, points, obs_image, obs_point, obs_xy))


def model_residuals(reconstruction: pycolmap.Reconstruction) -> np.ndarray:
    """(k, 2) pixel residuals of every observation of a pycolmap model, through its camera models.

    Distortion included; observations of points behind their camera (which the camera
    model cannot project) are left out.  Images in pycolmap's order, each image's
    observations in its keypoint order.  The points are read once into one array and
    only the keypoints that observe a point are visited, each once (pycolmap's objects
    cost about 1.5 us each: 0.33 -> 0.15 s on the 88,000 observations of
    bench/bench_scale.py's 200-image orbit).
    """
    points = reconstruction.points3D
    point_ids = np.fromiter(points.keys(), np.int64, len(points))
    xyz = np.array([p.xyz for p in points.values()], float).reshape(-1, 3)
    order = np.argsort(point_ids)
    point_ids, xyz = point_ids[order], xyz[order]
    rows = []
    for image in reconstruction.images.values():
        if not image.has_pose:
            continue
        observed = image.get_observation_points2D()
        if not len(observed):
            continue
        xy, ids = zip(*[(p.xy, p.point3D_id) for p in observed])  # one pass over pycolmap's objects
        xy, ids = np.array(xy, float).reshape(-1, 2), np.array(ids, np.int64)
        pose = image.cam_from_world().matrix()
        in_camera = xyz[np.searchsorted(point_ids, ids)] @ pose[:, :3].T + pose[:, 3]
        in_front = in_camera[:, 2] > 0
        if not in_front.any():
            continue
        projected = np.asarray(image.camera.img_from_cam(in_camera[in_front]), float)
        rows.append(projected - xy[in_front])
    return np.vstack(rows) if rows else np.zeros((0, 2))


def model_reprojection_errors(reconstruction: pycolmap.Reconstruction) -> np.ndarray:
    """(k,) per-observation pixel distances of a pycolmap model (:func:`model_residuals`)."""
    return np.linalg.norm(model_residuals(reconstruction), axis=1)


def model_reprojection_rms(reconstruction: pycolmap.Reconstruction) -> float:
    """Per-coordinate RMS (pixels) of a pycolmap model (:func:`model_residuals`)."""
    return rms(model_residuals(reconstruction))
