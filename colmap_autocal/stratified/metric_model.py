"""From the plane at infinity and the DIAC to a metric reconstruction (eq. 4)."""

from __future__ import annotations

import numpy as np


def infinite_homographies(cameras: np.ndarray, p: np.ndarray) -> np.ndarray:
    """H_inf^i = A_i - a_i p^T for P_i = [A_i | a_i] (Sect. 2.1, eq. 5)."""
    return cameras[:, :, :3] - cameras[:, :, 3:4] * np.asarray(p, dtype=float)[None, None, :]


def metric_upgrade_transform(K: np.ndarray, p: np.ndarray) -> np.ndarray:
    """H = [[K, 0], [-p^T K, 1]] of eq. (4): X_proj = H X_metric, P_proj = P_metric H^-1."""
    H = np.zeros((4, 4))
    H[:3, :3] = K
    H[3, :3] = -np.asarray(p, dtype=float) @ K
    H[3, 3] = 1.0
    return H


def nearest_rotation(M: np.ndarray) -> np.ndarray:
    """The rotation closest to M in the Frobenius norm (polar decomposition)."""
    U, _, Vt = np.linalg.svd(M)
    R = U @ Vt
    if np.linalg.det(R) < 0:
        U[:, -1] *= -1
        R = U @ Vt
    return R


def metric_poses(cameras: np.ndarray, H: np.ndarray, K: np.ndarray) -> np.ndarray:
    """cam_from_world [R_i | t_i] with P_i H ~ K [R_i | t_i] (eq. 3), in the metric frame.

    The scale of each projective camera is fixed by det(K^-1 P_i H)[:3,:3] = s^3, whose
    real cube root keeps R_i a proper rotation whatever the sign of P_i.
    """
    K_inv = np.linalg.inv(K)
    poses = np.empty((len(cameras), 3, 4))
    for i, P in enumerate(cameras):
        M = K_inv @ P @ H
        s = np.cbrt(np.linalg.det(M[:, :3]))
        poses[i, :, :3] = nearest_rotation(M[:, :3] / s)
        poses[i, :, 3] = M[:, 3] / s
    return poses


def metric_points(points: np.ndarray, H: np.ndarray) -> np.ndarray:
    """Euclidean points X_metric = H^-1 X_proj, dehomogenized (eq. 3)."""
    X = np.linalg.solve(H, np.asarray(points, dtype=float).T).T
    return X[:, :3] / X[:, 3:4]


def observation_depths(poses: np.ndarray, points: np.ndarray, obs_image: np.ndarray, obs_point: np.ndarray) -> np.ndarray:
    """(k,) depth of each observed point in the camera that observes it: z of R_i X_j + t_i.

    Per observation, never the (m, n) table of every point in every camera (640 MB at 1000
    images and 80,000 points, 4 s of the metric model's 5 s there).
    """
    return np.einsum("kj,kj->k", poses[obs_image, 2, :3], points[obs_point]) + poses[obs_image, 2, 3]


def orient_in_front(
    poses: np.ndarray, points: np.ndarray, obs_image: np.ndarray, obs_point: np.ndarray
) -> tuple[np.ndarray, np.ndarray, int]:
    """The sign of the metric frame (X -> -X, t -> -t) with most observations in front.

    Returns (poses, points, number of observations still at non-positive depth).
    """
    d = observation_depths(poses, points, obs_image, obs_point)
    if np.sum(d > 0) < np.sum(d < 0):
        poses = poses.copy()
        poses[:, :, 3] *= -1.0
        points = -points
        d = -d
    return poses, points, int(np.sum(d <= 0))
