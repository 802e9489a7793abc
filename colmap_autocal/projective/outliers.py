"""Outlier observations of a projective re-expression: found, counted and dropped.

The robust projective bundle adjustment (:func:`robust_fit`).  Observations the start
misses by more than the image's diagonal are outliers before any fit.  The least-squares
BA runs first; it is the result (clean data: exactly the plain BA) when its residuals
hold no outlier by a test on a Weibull tail fitted to them (real keypoints' tails are
heavier than the Gaussian, :func:`colmap_autocal.projective.bundle.tail_threshold`), that
tail is one of keypoint noise (its threshold inside the image's diagonal) and every
track's depths have one sign.  Otherwise Cauchy's loss (scale from the robust sigma) is
minimized from the same start in two passes, and observations failing a chi-square 2-dof
test at family-wise level OUTLIER_ALPHA, or whose projective depth has the sign of a
point behind its camera (against its track's majority,
:mod:`colmap_autocal.projective.signs`), are rejected, tracks left with fewer than 2
views and images with fewer than 6 observations (an 11-dof camera) are dropped, and the
least-squares BA is re-run on what is left.
Everything is counted in :class:`OutlierRejection`.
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
    chi2_ftol,
    inlier_threshold,
    projective_bundle_adjustment,
    reprojection_residuals,
    robust_sigma,
    tail_threshold,
)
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


def pixel_scales(observations: Observations) -> np.ndarray:
    """(k,) pixels per normalized unit of each observation (half the larger image side)."""
    return 0.5 * np.max(observations.image_sizes, axis=1).astype(float)[observations.obs_image]


def consistent_subset(
    inliers: np.ndarray, obs_image: np.ndarray, obs_point: np.ndarray, num_images: int, num_points: int,
    min_track_length: int = MIN_TRACK_LENGTH,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(kept images, kept points, kept observations) indices left by the ``inliers`` mask (k,).

    A track needs ``min_track_length`` inlier views, an image MIN_IMAGE_OBSERVATIONS inlier
    observations; dropping one can starve the other, so both are repeated to a fixed point.
    """
    keep = np.asarray(inliers, bool).copy()
    while True:
        track = np.bincount(obs_point[keep], minlength=num_points)
        seen = np.bincount(obs_image[keep], minlength=num_images)
        starved = keep & ((track[obs_point] < min_track_length) | (seen[obs_image] < MIN_IMAGE_OBSERVATIONS))
        if not starved.any():
            return np.flatnonzero(seen > 0), np.flatnonzero(track > 0), np.flatnonzero(keep)
        keep &= ~starved


def reindexed(index: np.ndarray, kept: np.ndarray, count: int) -> np.ndarray:
    """``index`` (into 0..count-1) renumbered into the ``kept`` subset (all of index in it)."""
    new = np.full(count, -1, dtype=np.int64)
    new[kept] = np.arange(len(kept))
    return new[index]


def _kept_indices(
    observations: Observations, images: np.ndarray, points: np.ndarray, kept: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(image, point) indices (k',) of the ``kept`` observations, renumbered into the kept images and points."""
    return (
        reindexed(observations.obs_image[kept], images, observations.num_images),
        reindexed(observations.obs_point[kept], points, observations.num_points),
    )


def restrict_observations(observations: Observations, rejection: OutlierRejection | None) -> Observations:
    """The input's tracks without what ``rejection`` dropped, images and points renumbered."""
    if rejection is None or rejection.num_dropped_observations == 0:
        return observations
    return subset_observations(observations, rejection.kept_images, rejection.kept_points, rejection.kept_observations)


def subset_observations(observations: Observations, images: np.ndarray, points: np.ndarray, kept: np.ndarray
                        ) -> Observations:
    """The ``kept`` observations (k',) of the ``images`` (m',) and ``points`` (n',), renumbered."""
    start = observations.projective_start
    return Observations(
        image_ids=observations.image_ids[images],
        image_names=tuple(observations.image_names[i] for i in images),
        camera_ids=observations.camera_ids[images],
        image_sizes=observations.image_sizes[images],
        point_ids=observations.point_ids[points],
        obs_image=reindexed(observations.obs_image[kept], images, observations.num_images),
        obs_point=reindexed(observations.obs_point[kept], points, observations.num_points),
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
        cameras, points, obs_image, obs_point, xy, max_iterations=max_iterations, ftol=chi2_ftol(k)
    )
    norms, sigma, threshold = _pixel_noise(least_squares.cameras, least_squares.points, observations, xy, every)
    # Whether outliers are there at all: against the heavy tail of real keypoints, so a clean
    # COLMAP model keeps every observation.  The rejection below stays Gaussian (it drops some
    # of that tail): a tail fitted to contaminated residuals let outliers through on corner at
    # 10-20 % (points left with depths of both signs).  A tail whose threshold exceeds the
    # image's diagonal describes no keypoint noise but a fit that explains nothing: with 20 %
    # outliers on corner, least squares drifts to a robust sigma of 36 px and its tail to 1,100 px.
    # Nor is a fit clean that explains an observation from behind its camera.
    tail = tail_threshold(norms, k, OUTLIER_ALPHA, FLOAT32_ROUNDING * float(np.max(observations.image_sizes)))
    depths = projective_depths(least_squares.cameras, least_squares.points, obs_image, obs_point)
    if (
        tail < _smallest_diagonal(observations)
        and np.all(norms <= max(threshold, tail))
        and not wrong_side(depths, obs_image, obs_point, m, n).any()
    ):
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
            max_iterations=max_iterations, ftol=chi2_ftol(len(kept)),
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
