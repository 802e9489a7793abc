"""Projective re-expression of a COLMAP model or of a database's projective SfM.

The first stage of the stratified upgrade of Chandraker et al. (IJCV 2010): image
coordinates normalized per image (x_n = T x_pix, :mod:`colmap_autocal.projective.normalization`),
the start P_i = T_i K_i [R_i|t_i] of the model (or the SfM's cameras), a projective
bundle adjustment (:mod:`colmap_autocal.projective.bundle`), then the change of frame
to the paper's P_1 = [I|0] (eq. (3)-(4)).  Homogeneous points are conditioned by the
projective analogue of Hartley's normalization (H&Z 4.4.4, :func:`whitening`).

Outliers (:func:`robust_fit`).  Observations the start misses by more than the image's
diagonal are outliers before any fit.  The least-squares BA runs first; when its residuals hold
no outlier by a test on a Weibull tail fitted to them (real keypoints' tails are heavier
than the Gaussian, :func:`colmap_autocal.projective.bundle.tail_threshold`) and that tail
is one of keypoint noise (its threshold inside the image's diagonal), it is the result
(clean data: exactly the plain BA).  Otherwise Cauchy's loss (scale from the robust
sigma) is minimized from the same start in two passes, and observations failing a
chi-square 2-dof test at family-wise level OUTLIER_ALPHA, or whose projective depth has
the sign of a point behind its camera (against its track's majority,
:mod:`colmap_autocal.projective.signs`), are rejected, tracks left with fewer than 2
views and images with fewer than 6 observations (an 11-dof camera) are dropped, and the
least-squares BA is re-run on what is left.  Everything is counted in
:class:`OutlierRejection`.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, replace

import numpy as np

from colmap_autocal.errors import AutocalError
from colmap_autocal.io.model import MIN_IMAGES, MIN_TRACK_LENGTH, Observations
from colmap_autocal.projective.bundle import (
    CAUCHY_EFFICIENCY_SCALE,
    BundleResult,
    inlier_threshold,
    projective_bundle_adjustment,
    reprojection_residuals,
    rms,
    robust_sigma,
    tail_threshold,
)
from colmap_autocal.projective.multiview import whitening
from colmap_autocal.projective.normalization import image_normalization
from colmap_autocal.projective.signs import projective_depths, wrong_side

logger = logging.getLogger(__name__)

# Family-wise level of the inlier test: a clean model loses any observation with at most
# this probability (Bonferroni over its observations, :func:`inlier_threshold`).
OUTLIER_ALPHA = 0.01
# A projective camera has 11 dof and each point gives 2 equations: fewer than 6 inlier
# observations cannot fix an image.
MIN_IMAGE_OBSERVATIONS = 6
# Noise floor of the inlier test: keypoints are float32 in COLMAP's database, so pixel
# coordinates are rounded to float32's resolution (eps * size, rounding std eps * size /
# sqrt 12); a noise-free model's residuals are below it and must not all become outliers.
FLOAT32_ROUNDING = float(np.finfo(np.float32).eps) / np.sqrt(12.0)
# Re-fits on the inliers at most: each one's sigma loses some of the outliers' inflation,
# and the test settles after one or two.
MAX_REJECTION_ROUNDS = 5


@dataclass(frozen=True)
class OutlierRejection:
    """What the robust projective BA rejected (:func:`robust_fit`); indices into the input.

    ``num_dropped_observations`` counts the outliers plus the inlier observations of the
    tracks and images dropped with them.  ``sigma_pixels`` is the robust noise estimate
    per image coordinate, of the final inliers' residuals (below the noise by the BA's
    share of the dof, sqrt(1 - dof / 2k)); observations farther than
    ``threshold_pixels`` are outliers.
    """

    num_observations: int
    num_outliers: int
    num_dropped_observations: int
    num_points_dropped: int
    num_images_dropped: int
    sigma_pixels: float
    threshold_pixels: float
    kept_images: np.ndarray  # (m',) image indices of the input
    kept_points: np.ndarray  # (n',) point indices of the input
    kept_observations: np.ndarray  # (k',) observation indices of the input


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


def pixel_scales(observations: Observations) -> np.ndarray:
    """(k,) pixels per normalized unit of each observation (half the larger image side)."""
    return 0.5 * np.max(observations.image_sizes, axis=1).astype(float)[observations.obs_image]


def consistent_subset(
    inliers: np.ndarray, obs_image: np.ndarray, obs_point: np.ndarray, num_images: int, num_points: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(kept images, kept points, kept observations) indices left by the ``inliers`` mask (k,).

    A track needs MIN_TRACK_LENGTH inlier views, an image MIN_IMAGE_OBSERVATIONS inlier
    observations; dropping one can starve the other, so both are repeated to a fixed point.
    """
    keep = np.asarray(inliers, bool).copy()
    while True:
        track = np.bincount(obs_point[keep], minlength=num_points)
        seen = np.bincount(obs_image[keep], minlength=num_images)
        starved = keep & ((track[obs_point] < MIN_TRACK_LENGTH) | (seen[obs_image] < MIN_IMAGE_OBSERVATIONS))
        if not starved.any():
            return np.flatnonzero(seen > 0), np.flatnonzero(track > 0), np.flatnonzero(keep)
        keep &= ~starved


def _reindexed(index: np.ndarray, kept: np.ndarray, count: int) -> np.ndarray:
    """``index`` (into 0..count-1) renumbered into the ``kept`` subset (all of index in it)."""
    new = np.full(count, -1, dtype=np.int64)
    new[kept] = np.arange(len(kept))
    return new[index]


def _kept_indices(
    observations: Observations, images: np.ndarray, points: np.ndarray, kept: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(image, point) indices (k',) of the ``kept`` observations, renumbered into the kept images and points."""
    return (
        _reindexed(observations.obs_image[kept], images, observations.num_images),
        _reindexed(observations.obs_point[kept], points, observations.num_points),
    )


def restrict_observations(observations: Observations, rejection: OutlierRejection | None) -> Observations:
    """The input's tracks without what ``rejection`` dropped, images and points renumbered."""
    if rejection is None or rejection.num_dropped_observations == 0:
        return observations
    images, points, kept = rejection.kept_images, rejection.kept_points, rejection.kept_observations
    start = observations.projective_start
    return Observations(
        image_ids=observations.image_ids[images],
        image_names=tuple(observations.image_names[i] for i in images),
        camera_ids=observations.camera_ids[images],
        image_sizes=observations.image_sizes[images],
        point_ids=observations.point_ids[points],
        obs_image=_reindexed(observations.obs_image[kept], images, observations.num_images),
        obs_point=_reindexed(observations.obs_point[kept], points, observations.num_points),
        obs_xy=observations.obs_xy[kept],
        cam_from_world=observations.cam_from_world[images],
        K=observations.K[images],
        points_xyz=observations.points_xyz[points],
        source=observations.source,
        model_frame=observations.model_frame,
        projective_start=None if start is None else (start[0][images], start[1][points]),
    )


def _pixel_noise(
    cameras: np.ndarray, points: np.ndarray, observations: Observations, xy: np.ndarray, kept: np.ndarray
) -> tuple[np.ndarray, float, float]:
    """Residual norms (k',) in pixels of the ``kept`` observations, their robust sigma, its Gaussian threshold.

    The sigma is floored at float32's rounding of the pixel coordinates (FLOAT32_ROUNDING);
    the threshold is :func:`inlier_threshold`'s over all k observations of the input.
    """
    image, point = observations.obs_image[kept], observations.obs_point[kept]
    residuals = reprojection_residuals(cameras, points, image, point, xy[kept])
    norms = np.linalg.norm(residuals, axis=1) * pixel_scales(observations)[kept]
    floor = FLOAT32_ROUNDING * float(np.max(observations.image_sizes))
    sigma = max(robust_sigma(norms), floor)
    return norms, sigma, float(inlier_threshold(sigma, len(observations.obs_image), OUTLIER_ALPHA))


def _smallest_diagonal(observations: Observations) -> float:
    """The smallest image diagonal, pixels: no residual of a fit that explains an observation exceeds it."""
    return float(np.min(np.linalg.norm(observations.image_sizes, axis=1)))


def _without(
    rejected: np.ndarray, cameras: np.ndarray, points: np.ndarray, observations: Observations, xy: np.ndarray,
    max_iterations: int,
) -> tuple[BundleResult, OutlierRejection]:
    """:func:`robust_fit` of the tracks left when the ``rejected`` observations (k,) are outliers from the start."""
    m, n, k = observations.num_images, observations.num_points, len(observations.obs_image)
    images, kept_points, kept = consistent_subset(~rejected, observations.obs_image, observations.obs_point, m, n)
    if len(images) < MIN_IMAGES:
        raise AutocalError(
            f"only {len(images)} image(s) keep {MIN_IMAGE_OBSERVATIONS} or more observations that the model "
            f"reprojects within the image; self-calibration needs {MIN_IMAGES}", observations.source,
        )
    subset = OutlierRejection(k, int(rejected.sum()), k - len(kept), n - len(kept_points), m - len(images),
                              np.nan, np.nan, images, kept_points, kept)
    fit, inner = robust_fit(
        cameras[images], points[kept_points], restrict_observations(observations, subset), xy[kept], max_iterations
    )
    final_images, final_points = images[inner.kept_images], kept_points[inner.kept_points]
    final = kept[inner.kept_observations]
    return fit, OutlierRejection(
        num_observations=k,
        num_outliers=int(rejected.sum()) + inner.num_outliers,
        num_dropped_observations=k - len(final),
        num_points_dropped=n - len(final_points),
        num_images_dropped=m - len(final_images),
        sigma_pixels=inner.sigma_pixels,
        threshold_pixels=inner.threshold_pixels,
        kept_images=final_images,
        kept_points=final_points,
        kept_observations=final,
    )


def robust_fit(
    cameras: np.ndarray,
    points: np.ndarray,
    observations: Observations,
    xy: np.ndarray,
    max_iterations: int,
) -> tuple[BundleResult, OutlierRejection]:
    """Projective BA robust to outlier observations (see the module's docstring).

    ``cameras`` (m, 3, 4), ``points`` (n, 4) start the BA, ``xy`` (k, 2) the normalized
    observations.  Returns the final least-squares BA, on the kept images and points
    only, and what was dropped.
    """
    start = time.perf_counter()
    obs_image, obs_point = observations.obs_image, observations.obs_point
    m, n, k = observations.num_images, observations.num_points, len(obs_image)
    every = np.arange(k)
    # An observation the start misses by more than the image's diagonal (a point next to a
    # camera's principal plane, left there by a mapper's BA of gross outliers) is no image of
    # its point near the start; it would dominate least squares, or overflow in another frame.
    start_norms = np.linalg.norm(reprojection_residuals(cameras, points, obs_image, obs_point, xy), axis=1)
    unexplained = ~(start_norms * pixel_scales(observations) <= _smallest_diagonal(observations))
    if unexplained.any():
        return _without(unexplained, cameras, points, observations, xy, max_iterations)
    least_squares = projective_bundle_adjustment(
        cameras, points, obs_image, obs_point, xy, max_iterations=max_iterations
    )
    norms, sigma, threshold = _pixel_noise(least_squares.cameras, least_squares.points, observations, xy, every)
    # Whether outliers are there at all: against the heavy tail of real keypoints, so a clean
    # COLMAP model keeps every observation.  The rejection below stays Gaussian (it drops some
    # of that tail): a tail fitted to contaminated residuals let outliers through on corner at
    # 10-20 % (points left with depths of both signs).  A tail whose threshold exceeds the
    # image's diagonal describes no keypoint noise but a fit that explains nothing: with 20 %
    # outliers on corner, least squares drifts to a robust sigma of 36 px and its tail to 1,100 px.
    tail = tail_threshold(norms, k, OUTLIER_ALPHA, FLOAT32_ROUNDING * float(np.max(observations.image_sizes)))
    if tail < _smallest_diagonal(observations) and np.all(norms <= max(threshold, tail)):
        everything = OutlierRejection(k, 0, 0, 0, 0, sigma, threshold, np.arange(m), np.arange(n), every)
        return least_squares, everything

    # Outliers inflate the least-squares sigma; Cauchy's fit from the start gives the
    # inliers back their own residuals, and a second pass at its sigma settles the scale.
    # Converged passes: stopped early (relative decrease 1e-3, graduated scales) they left
    # outliers that split points' depth signs on corner at 20 %.
    # Not from the least-squares optimum: with 20 % outliers the projective fit drifts far
    # from the model (sigma 62 px on tests/test_outliers.py's scene) and Cauchy's stays there.
    scale_px = pixel_scales(observations)
    iterations = least_squares.iterations
    for _ in range(2):
        fit = projective_bundle_adjustment(
            cameras, points, obs_image, obs_point, xy, max_iterations=max_iterations,
            robust_scale=CAUCHY_EFFICIENCY_SCALE * sigma / scale_px,
        )
        cameras, points, iterations = fit.cameras.copy(), fit.points.copy(), iterations + fit.iterations
        norms, sigma, threshold = _pixel_noise(cameras, points, observations, xy, every)
    inliers = norms <= threshold
    # Least squares on the inliers; their own sigma is below the robust fit's (which the
    # outliers still inflate), so the test is repeated until it rejects nothing new.
    for _ in range(MAX_REJECTION_ROUNDS):
        images, kept_points, kept = consistent_subset(inliers, obs_image, obs_point, m, n)
        if len(images) < MIN_IMAGES:
            raise AutocalError(
                f"only {len(images)} image(s) keep {MIN_IMAGE_OBSERVATIONS} or more inlier observations after "
                f"outlier rejection (robust noise {sigma:.3g} px); self-calibration needs {MIN_IMAGES}",
                observations.source,
            )
        refit = projective_bundle_adjustment(
            cameras[images], points[kept_points], *_kept_indices(observations, images, kept_points, kept), xy[kept],
            max_iterations=max_iterations,
        )
        iterations += refit.iterations
        cameras[images], points[kept_points] = refit.cameras, refit.points
        norms, sigma, threshold = _pixel_noise(cameras, points, observations, xy, kept)
        # Reprojection cannot tell a point behind a camera from one in front: an outlier the
        # fit explains from behind is found by its depth sign against its track's majority.
        kept_image, kept_point = _kept_indices(observations, images, kept_points, kept)
        depths = projective_depths(refit.cameras, refit.points, kept_image, kept_point)
        behind = wrong_side(depths, kept_image, kept_point, len(images), len(kept_points))
        rejected = (norms > threshold) | behind
        if not rejected.any():
            break
        inliers[kept[rejected]] = False
    rejection = OutlierRejection(
        num_observations=k,
        num_outliers=int(np.sum(~inliers)),
        num_dropped_observations=k - len(kept),
        num_points_dropped=n - len(kept_points),
        num_images_dropped=m - len(images),
        sigma_pixels=sigma,
        threshold_pixels=threshold,
        kept_images=images,
        kept_points=kept_points,
        kept_observations=kept,
    )
    logger.warning(
        "projective BA: %d of %d observations are outliers (robust noise %.3g px, threshold %.3g px); dropped "
        "%d observations, %d points and %d images with them",
        rejection.num_outliers, k, sigma, threshold, rejection.num_dropped_observations,
        rejection.num_points_dropped, rejection.num_images_dropped,
    )
    seconds = time.perf_counter() - start
    return replace(refit, iterations=iterations, seconds=seconds), rejection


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
    obs_image = _reindexed(observations.obs_image[kept], rejection.kept_images, observations.num_images)
    obs_point = _reindexed(observations.obs_point[kept], rejection.kept_points, observations.num_points)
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
