"""Multi-view primitives of projective structure from motion (Hartley & Zisserman,
"Multiple View Geometry", 2nd ed.): no calibration is assumed anywhere.

- :func:`canonical_cameras`: P = [I|0], P' = [[e']_x F | e'] from F (H&Z Result 9.14),
  the frame P_1 = [I|0] in which Chandraker et al. (IJCV 2010) state the upgrade;
- :func:`epipolar_inliers`: F by RANSAC (H&Z Algorithm 11.4) and the homography test
  against planes and pure rotations (H&Z Algorithm 4.6), through OpenCV;
- :func:`triangulate`: linear triangulation, all points at once (H&Z 12.2);
- :func:`resection_dlt`, :func:`robust_resection`: camera resection by the DLT (H&Z
  7.1, Algorithm 7.1) inside RANSAC, refined by Levenberg-Marquardt;
- :func:`whitening`: the homogeneous analogue of Hartley's normalization (H&Z 4.4.4),
  which conditions every DLT here and in :mod:`colmap_autocal.projective.reconstruction`.

Image coordinates are normalized (:func:`~colmap_autocal.projective.normalization.image_normalization`)
unless a name says pixels.
"""

from __future__ import annotations

import cv2
import numpy as np
import scipy.optimize

MIN_RESECTION_SAMPLE = 6  # DLT resection: 11 dof, two equations per correspondence
RANSAC_BATCH = 64  # hypotheses scored at once


def skew(v: np.ndarray) -> np.ndarray:
    """[v]_x with [v]_x w = v x w."""
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def canonical_cameras(F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """P = [I|0], P' = [[e']_x F | e'] for x'^T F x = 0 (H&Z Result 9.14), e' with F^T e' = 0."""
    e2 = np.linalg.svd(F.T)[2][-1]
    return np.eye(3, 4), np.hstack([skew(e2) @ F, e2[:, None]])


def triangulate(
    cameras: np.ndarray, obs_camera: np.ndarray, obs_point: np.ndarray, xy: np.ndarray, n: int
) -> np.ndarray:
    """(n, 4) unit points by the linear DLT (H&Z 12.2), all points at once.

    Observation k gives the rows x P^3 - P^1, y P^3 - P^2 of point obs_point[k]
    in camera cameras[obs_camera[k]]; each pair of rows is scaled to unit norm so
    that no view dominates, and X is the least eigenvector of the 4x4 sum A^T A.
    """
    P = cameras[obs_camera] / np.linalg.norm(cameras[obs_camera], axis=(1, 2), keepdims=True)
    rows = np.stack([xy[:, :1] * P[:, 2] - P[:, 0], xy[:, 1:] * P[:, 2] - P[:, 1]], axis=1)  # (k, 2, 4)
    rows /= np.linalg.norm(rows, axis=(1, 2), keepdims=True)
    normal = np.zeros((n, 4, 4))
    np.add.at(normal, obs_point, np.einsum("kai,kaj->kij", rows, rows))
    return np.linalg.eigh(normal)[1][:, :, 0]


def whitening(X: np.ndarray) -> np.ndarray:
    """4x4 W making the unit rows of X W^T have second moment I (homogeneous Hartley normalization)."""
    X = X / np.linalg.norm(X, axis=1, keepdims=True)
    values, vectors = np.linalg.eigh(X.T @ X / len(X))
    return (vectors / np.sqrt(np.maximum(values, 1e-12 * values[-1]))) @ vectors.T


def _dlt_rows(X: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """The 2k x 12 DLT system of x ~ P X (H&Z (7.2)), for X (..., k, 4) and x (..., k, 2)."""
    zeros = np.zeros_like(X)
    return np.concatenate(
        [
            np.concatenate([zeros, -X, xy[..., 1:] * X], axis=-1),
            np.concatenate([X, zeros, -xy[..., :1] * X], axis=-1),
        ],
        axis=-2,
    )


def resection_dlt(X: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """P (3, 4) with x ~ P X by the DLT (H&Z 7.1, Algorithm 7.1), X whitened first."""
    W = whitening(X)
    Xw = X @ W.T
    Xw /= np.linalg.norm(Xw, axis=1, keepdims=True)
    P = np.linalg.svd(_dlt_rows(Xw, xy), full_matrices=False)[2][-1].reshape(3, 4) @ W
    return P / np.linalg.norm(P)


def camera_errors(P: np.ndarray, X: np.ndarray, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Reprojection error norms (k,) and projective depths (k,) of points X (k, 4) in P."""
    y = X @ P.T
    with np.errstate(divide="ignore", invalid="ignore"):
        errors = np.linalg.norm(y[:, :2] / y[:, 2:] - xy, axis=1)
    return np.where(np.isfinite(errors), errors, np.inf), y[:, 2]


def _ransac_iterations(inlier_ratio: float, sample: int, confidence: float, cap: int) -> int:
    if inlier_ratio <= 0:
        return cap
    if inlier_ratio >= 1:
        return 1
    return int(min(cap, np.ceil(np.log(1.0 - confidence) / np.log(1.0 - inlier_ratio**sample))))


def refine_camera(P: np.ndarray, X: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """P minimizing the reprojection error of fixed points (Levenberg-Marquardt on the 12 entries)."""
    def residuals(p):
        y = X @ p.reshape(3, 4).T
        return (y[:, :2] / y[:, 2:] - xy).ravel()

    def jacobian(p):
        y = X @ p.reshape(3, 4).T
        J = np.zeros((len(X), 2, 3, 4))
        J[:, 0, 0] = J[:, 1, 1] = X / y[:, 2:]
        J[:, :, 2] = -(y[:, :2] / y[:, 2:] ** 2)[:, :, None] * X[:, None, :]
        return J.reshape(2 * len(X), 12)

    result = scipy.optimize.least_squares(residuals, P.ravel(), jac=jacobian, method="lm", max_nfev=100)
    refined = result.x.reshape(3, 4)
    return refined / np.linalg.norm(refined)


def robust_resection(
    X: np.ndarray,
    xy: np.ndarray,
    threshold: np.ndarray,
    rng: np.random.Generator,
    *,
    min_inliers: int,
    confidence: float,
    max_iterations: int,
) -> tuple[np.ndarray, np.ndarray] | None:
    """RANSAC over 6-point DLT resections (in batches), then DLT and LM on the inliers.

    X (k, 4) points, xy (k, 2) their images, ``threshold`` (k,) per correspondence.
    Inliers reproject within ``threshold`` with a positive depth once P is signed by
    the majority; fewer than ``min_inliers`` fail.  The number of hypotheses adapts
    to the inlier ratio at ``confidence`` (at most ``max_iterations``).  Returns
    (P (3, 4) signed, inlier mask (k,)) or None.
    """
    k = len(X)
    if k < max(MIN_RESECTION_SAMPLE, min_inliers):
        return None
    W = whitening(X)  # one conditioning for every hypothesis
    Xw = X @ W.T
    Xw /= np.linalg.norm(Xw, axis=1, keepdims=True)
    best, best_count, iterations, done = None, 0, max_iterations, 0
    while done < iterations:
        batch = min(RANSAC_BATCH, iterations - done)
        done += batch
        samples = np.argsort(rng.random((batch, k)), axis=1)[:, :MIN_RESECTION_SAMPLE]
        P = np.linalg.svd(_dlt_rows(Xw[samples], xy[samples]))[2][:, -1].reshape(batch, 3, 4)
        y = np.einsum("bij,kj->bki", P, Xw)
        with np.errstate(divide="ignore", invalid="ignore"):
            errors = np.linalg.norm(y[:, :, :2] / y[:, :, 2:] - xy, axis=2)
        good = errors < threshold
        positive = np.sum(good & (y[:, :, 2] > 0), axis=1)
        negative = np.sum(good & (y[:, :, 2] < 0), axis=1)
        sign = np.where(positive >= negative, 1.0, -1.0)
        inliers = good & (sign[:, None] * y[:, :, 2] > 0)
        counts = inliers.sum(axis=1)
        b = int(np.argmax(counts))
        if counts[b] > best_count:
            best, best_count = inliers[b], int(counts[b])
            iterations = _ransac_iterations(best_count / k, MIN_RESECTION_SAMPLE, confidence, max_iterations)
    if best_count < min_inliers:
        return None
    inliers = best
    for _ in range(2):  # re-estimate on the inliers, then re-select them once
        P = refine_camera(resection_dlt(X[inliers], xy[inliers]), X[inliers], xy[inliers])
        errors, depths = camera_errors(P, X, xy)
        sign = 1.0 if np.sum(depths[inliers] > 0) >= np.sum(depths[inliers] < 0) else -1.0
        P = sign * P
        inliers = (errors < threshold) & (sign * depths > 0)
        if inliers.sum() < min_inliers:
            return None
    return P, inliers


def epipolar_inliers(
    x1: np.ndarray, x2: np.ndarray, threshold_px: float, *, confidence: float, max_iterations: int
) -> tuple[np.ndarray | None, np.ndarray | None, int]:
    """(F (3, 3) in pixels, F inlier mask (k,), number of homography inliers) by OpenCV's RANSAC.

    x1, x2 (k, 2) matching pixels with x2^T F x1 = 0 (H&Z 11.6, Algorithm 11.4); the
    homography's inliers (H&Z 4.8, Algorithm 4.6) tell a plane or a pure rotation,
    where F is not determined.  (None, None, 0) when no F is found.
    """
    F, mask = cv2.findFundamentalMat(x1, x2, cv2.FM_RANSAC, threshold_px, confidence, max_iterations)
    if F is None or F.shape != (3, 3):
        return None, None, 0
    H, h_mask = cv2.findHomography(x1, x2, cv2.RANSAC, threshold_px, maxIters=max_iterations, confidence=confidence)
    return F, mask.ravel().astype(bool), 0 if H is None else int(h_mask.sum())
