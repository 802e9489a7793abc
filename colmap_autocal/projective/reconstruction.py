"""Projective re-expression of a COLMAP model or of a database's projective SfM.

The first stage of the stratified upgrade of Chandraker et al. (IJCV 2010): image
coordinates normalized per image (x_n = T x_pix, :mod:`colmap_autocal.projective.normalization`),
the start P_i = T_i K_i [R_i|t_i] of the model (or the SfM's cameras), a projective
bundle adjustment (:mod:`colmap_autocal.projective.bundle`), then the change of frame
to the paper's P_1 = [I|0] (eq. (3)-(4)).  Homogeneous points are conditioned by the
projective analogue of Hartley's normalization (H&Z 4.4.4, :func:`whitening`).

Outlier observations are found and dropped first (:mod:`colmap_autocal.projective.outliers`).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np

from colmap_autocal.errors import AutocalError
from colmap_autocal.io.model import Observations
from colmap_autocal.projective.bundle import BundleResult, reprojection_residuals, rms
from colmap_autocal.projective.multiview import whitening
from colmap_autocal.projective.normalization import image_normalization
from colmap_autocal.projective.outliers import OutlierRejection, pixel_scales, reindexed, robust_fit

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class ProjectiveReconstruction:
    """Cameras and points that reproject the normalized observations.

    ``cameras[0] == [I|0]`` exactly (Frobenius norm sqrt 3); every other camera is
    scaled to unit Frobenius norm (the modulus residual is homogeneous in that
    scale), points to unit norm; all scalings are positive, so projective depths
    keep the signs of the input model (positive for a COLMAP model).  x_norm =
    T_i x_pix with ``normalization[i] = T_i``.  A metric reconstruction differs by
    H of eq. (4): P_i = P_i^metric H^-1, X = H X^metric.  A plane of the input
    model's frame maps as pi_input = from_input^T pi_proj.  ``from_input`` is the
    change of frame only (normalization N, then H0 with P_1 H0 = [I|0]); the BA
    moves cameras and points inside the frame (its gauge is fixed, so the frame
    does not drift), hence X_proj ~ from_input X_input exactly only where the
    input was already optimal.  In this frame the input model's plane at
    infinity is (0, 0, 0, 1) (p = 0).  RMS values are over image coordinates
    (sqrt of the mean of squared x and y residuals).
    """

    cameras: np.ndarray  # (m, 3, 4)
    points: np.ndarray  # (n, 4) homogeneous, unit norm
    normalization: np.ndarray  # (m, 3, 3) pixel -> normalized image coordinates
    rms_normalized: float  # reprojection RMS after projective BA, normalized units
    rms_pixels: float  # the same in pixels
    input_rms_pixels: float  # reprojection RMS of the input model, pixels
    from_input: np.ndarray  # (4, 4) X_proj = from_input @ X_input (homogeneous points)
    seconds: float
    input_rms_normalized: float  # reprojection RMS of the input model, normalized units
    obs_image: np.ndarray  # (k,) image index of each observation
    obs_point: np.ndarray  # (k,) point index of each observation
    obs_normalized: np.ndarray  # (k, 2) observations in normalized image coordinates
    ba_iterations: int = 0  # Levenberg-Marquardt iterations of the projective BA
    ba_seconds: float = 0.0  # time in the projective BA alone
    # False when the start was not a model (a database's projective SfM): from_input is then
    # the identity, the "input" RMS is the SfM's, and no input frame exists (no quasi-affine
    # plane (0, 0, 0, 1) to fix delta, planes are reported in this projective frame).
    has_input_frame: bool = True
    # None: every input observation kept (no outlier test ran, e.g. a hand-built reconstruction).
    outliers: OutlierRejection | None = None

    @property
    def num_images(self) -> int:
        return len(self.cameras)

    @property
    def num_points(self) -> int:
        return len(self.points)

    def residuals(self) -> np.ndarray:
        """(k, 2) reprojection residuals, normalized units."""
        return reprojection_residuals(self.cameras, self.points, self.obs_image, self.obs_point, self.obs_normalized)


def normalize_observations(observations: Observations) -> tuple[np.ndarray, np.ndarray]:
    """Per-image T_i (m, 3, 3) and the observations in normalized coordinates (k, 2)."""
    T = np.array([image_normalization(float(w), float(h)) for w, h in observations.image_sizes])
    Ti = T[observations.obs_image]
    xy = np.einsum("kij,kj->ki", Ti[:, :2, :2], observations.obs_xy) + Ti[:, :2, 2]
    return T, xy


def similarity_normalization(points_xyz: np.ndarray) -> np.ndarray:
    """4x4 similarity taking the points' centroid to 0 and their RMS distance to sqrt(3).

    Only for conditioning of the BA's homogeneous coordinates (Hartley & Zisserman's
    normalization, in 3D).
    """
    centroid = points_xyz.mean(axis=0)
    spread = np.sqrt(np.mean(np.sum((points_xyz - centroid) ** 2, axis=1)))
    if not np.isfinite(spread) or spread <= 0.0:
        raise AutocalError("the model's 3D points all coincide")
    scale = np.sqrt(3.0) / spread
    N = np.eye(4)
    N[:3, :3] *= scale
    N[:3, 3] = -scale * centroid
    return N


def first_camera_frame(P0: np.ndarray, plane: np.ndarray) -> np.ndarray:
    """H0 with P0 H0 = [I|0]: the inverse of P0 stacked on ``plane``.

    The last row fixes the 4-dof gauge that P0 H0 = [I|0] leaves: X_proj[3] =
    plane^T X, so ``plane`` goes to (0, 0, 0, 1). Given the input model's plane at
    infinity, the projective frame starts out affine-equivalent to the input
    (p = 0 for it). [P0; plane^T] is singular only if camera 0's centre lies on
    the plane (a camera at infinity); then its centre c0 is used (P0 c0 = 0 makes
    [P0; c0^T] invertible).
    """
    M = np.vstack([P0, plane / np.linalg.norm(plane) * np.linalg.norm(P0)])
    if np.linalg.cond(M) > 1e10:
        logger.warning("camera 1's centre lies on the input's plane at infinity; the frame uses its centre instead")
        M[3] = np.linalg.svd(P0)[2][-1] * np.linalg.norm(P0)
    return np.linalg.inv(M)


def point_homography(X_from: np.ndarray, X_to: np.ndarray) -> np.ndarray:
    """H (4, 4) with X_to ~ H X_from (homogeneous points, rows), by the DLT.

    Each point gives the 6 equations X_to[a] (H X)[b] - X_to[b] (H X)[a] = 0.
    Both sets are whitened first (unit rows, then second moment to the identity),
    the projective analogue of Hartley's normalization. Used to compare a
    projective reconstruction with a known scene (eq. 3).
    """
    N_from, N_to = whitening(X_from), whitening(X_to)
    A_pts, B_pts = X_from @ N_from.T, X_to @ N_to.T
    A_pts = A_pts / np.linalg.norm(A_pts, axis=1, keepdims=True)
    B_pts = B_pts / np.linalg.norm(B_pts, axis=1, keepdims=True)
    equations = []
    for a in range(4):
        for b in range(a + 1, 4):
            row = np.zeros((len(A_pts), 4, 4))
            row[:, b, :] += B_pts[:, a, None] * A_pts
            row[:, a, :] -= B_pts[:, b, None] * A_pts
            equations.append(row.reshape(len(A_pts), 16))
    H = np.linalg.svd(np.vstack(equations), full_matrices=False)[2][-1].reshape(4, 4)
    return np.linalg.inv(N_to) @ H @ N_from


def projective_reconstruction(
    observations: Observations,
    *,
    max_iterations: int = 200,
    initial: tuple[np.ndarray, np.ndarray] | None = None,
) -> ProjectiveReconstruction:
    """Normalize, start from P_i = T_i K_i [R_i|t_i], projective BA, frame P_1 = [I|0].

    The input intrinsics may be wrong: they only make the start. Returns cameras
    and points in the frame of eq. (3)-(4) (first camera [I|0]), with the RMS
    before and after in normalized units and pixels.

    ``initial`` = (cameras (m, 3, 4), points (n, 4)) in normalized coordinates, any
    projective frame, replaces the model as the start (default:
    ``observations.projective_start``, set for a database input); the result then
    has ``has_input_frame=False`` and ``from_input`` the identity.
    """
    start = time.perf_counter()
    m, n = observations.num_images, observations.num_points
    if m < 2 or n == 0:
        raise AutocalError(f"a projective reconstruction needs 2 images and some points, got {m} and {n}",
                           observations.source)
    if initial is None:
        initial = observations.projective_start
    if initial is not None:
        return _from_initial(observations, initial, max_iterations, start)
    T, xy = normalize_observations(observations)

    P_input = np.einsum("mij,mjk,mkl->mil", T, observations.K, observations.cam_from_world)
    X_input = np.hstack([observations.points_xyz, np.ones((n, 1))])
    input_residuals = reprojection_residuals(P_input, X_input, observations.obs_image, observations.obs_point, xy)
    if not np.all(np.isfinite(input_residuals)):
        raise AutocalError("the model has a 3D point on a camera's principal plane", observations.source)

    N = similarity_normalization(observations.points_xyz)
    ba, rejection = robust_fit(P_input @ np.linalg.inv(N), X_input @ N.T, observations, xy, max_iterations)

    # The input's plane at infinity in the BA frame: N is affine, so it stays (0, 0, 0, 1).
    H0 = first_camera_frame(ba.cameras[0], np.linalg.solve(N.T, [0.0, 0.0, 0.0, 1.0]))
    from_input = np.linalg.inv(H0) @ N
    from_input /= np.linalg.norm(from_input)
    result = _in_first_camera_frame(
        observations, ba, H0, T, xy, input_residuals, rejection,
        from_input=from_input, has_input_frame=True, start=start,
    )
    logger.info(
        "projective reconstruction: %d images, %d points; reprojection RMS %.3f px (input model) -> %.3f px",
        result.num_images, result.num_points, result.input_rms_pixels, result.rms_pixels,
    )
    return result


def _from_initial(
    observations: Observations, initial: tuple[np.ndarray, np.ndarray], max_iterations: int, start: float
) -> ProjectiveReconstruction:
    """:func:`projective_reconstruction` from given projective cameras and points (no input frame)."""
    m, n = observations.num_images, observations.num_points
    cameras, points = (np.asarray(a, float) for a in initial)
    if cameras.shape != (m, 3, 4) or points.shape != (n, 4):
        raise ValueError(f"initial must be cameras ({m},3,4) and points ({n},4), got {cameras.shape}, {points.shape}")
    T, xy = normalize_observations(observations)
    input_residuals = reprojection_residuals(cameras, points, observations.obs_image, observations.obs_point, xy)
    if not np.all(np.isfinite(input_residuals)):
        raise AutocalError("the initial reconstruction has a point on a camera's principal plane", observations.source)

    # Condition the homogeneous coordinates for the BA (second moment of the unit points to I).
    W = whitening(points)
    ba, rejection = robust_fit(cameras @ np.linalg.inv(W), points @ W.T, observations, xy, max_iterations)
    # No input plane at infinity: any plane off camera 1's centre fixes the gauge row.
    H0 = first_camera_frame(ba.cameras[0], np.array([0.0, 0.0, 0.0, 1.0]))
    result = _in_first_camera_frame(
        observations, ba, H0, T, xy, input_residuals, rejection,
        from_input=np.eye(4), has_input_frame=False, start=start,
    )
    logger.info(
        "projective reconstruction from a given start (no input model frame): %d images, %d points; "
        "reprojection RMS %.3f px -> %.3f px",
        result.num_images, result.num_points, result.input_rms_pixels, result.rms_pixels,
    )
    return result


def _in_first_camera_frame(
    observations: Observations,
    ba: BundleResult,
    H0: np.ndarray,
    T: np.ndarray,
    xy: np.ndarray,
    input_residuals: np.ndarray,
    rejection: OutlierRejection,
    *,
    from_input: np.ndarray,
    has_input_frame: bool,
    start: float,
) -> ProjectiveReconstruction:
    """The bundle-adjusted reconstruction in the frame P_1 = [I|0], cameras and points at unit norm.

    ``ba`` covers the images, points and observations ``rejection`` kept; the input RMS
    is over every input observation.
    """
    cameras = ba.cameras @ H0
    points = ba.points @ np.linalg.inv(H0).T
    if not np.allclose(cameras[0], np.eye(3, 4), atol=1e-9):
        raise AutocalError("the first camera cannot be brought to [I|0] (degenerate camera)", observations.source)
    cameras[1:] /= np.linalg.norm(cameras[1:], axis=(1, 2), keepdims=True)
    cameras[0] = np.eye(3, 4)
    points /= np.linalg.norm(points, axis=1, keepdims=True)
    scale_px = pixel_scales(observations)
    kept = rejection.kept_observations
    obs_image = reindexed(observations.obs_image[kept], rejection.kept_images, observations.num_images)
    obs_point = reindexed(observations.obs_point[kept], rejection.kept_points, observations.num_points)
    residuals = reprojection_residuals(cameras, points, obs_image, obs_point, xy[kept])
    return ProjectiveReconstruction(
        cameras=cameras,
        points=points,
        normalization=T[rejection.kept_images],
        rms_normalized=rms(residuals),
        rms_pixels=rms(residuals * scale_px[kept, None]),
        input_rms_pixels=rms(input_residuals * scale_px[:, None]),
        from_input=from_input,
        seconds=time.perf_counter() - start,
        input_rms_normalized=rms(input_residuals),
        obs_image=obs_image,
        obs_point=obs_point,
        obs_normalized=xy[kept],
        ba_iterations=ba.iterations,
        ba_seconds=ba.seconds,
        has_input_frame=has_input_frame,
        outliers=rejection,
    )
