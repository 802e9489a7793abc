"""The spread of the fitted intrinsics when images are left out: the ranges' 1-sigma on real photos.

The covariance of the bundle adjustment (stratified/uncertainty.py) is the spread of K under
independent Gaussian image noise at the noise its residuals show.  On real photos what moves
K is elsewhere: a few images whose poses the tracks hold weakly, errors of single images.
Measured on the castle photos (docs/design.md 5.10, ``bench/bench_ranges_jackknife.py``): on
the 19 full photos the covariance's 1-sigma is 3.4-5.9 times smaller than a jackknife's over
the images, and the fitted cx is 15.5 of its sigma from the measured one; cut to a 21 degree
field of view (8 images), the covariance's 99 % range of cx is [296, 327] px while the truth
is 248, and one image left out moves cx by 74 px.

The delete-a-group jackknife over images measures that spread from the data (Efron & Stein
1981; Shao & Wu 1989 for groups): the registered frames are dealt round-robin into G groups,
the fit is run again without each group (pycolmap's bundle adjustment from the full fit's
poses and points, the same camera model; COLMAP drops the points left in fewer than two
images), and per intrinsic

    std_j = sqrt((G - 1) / G * sum_g (theta_g - mean_g theta)^2).

With one group per image it is the classical jackknife, which for a mean gives exactly the
standard error; under the noise the covariance assumes it estimates the same 1-sigma.  Its
cheaper forms fall short (design 5.10): the sandwich covariance with the images as clusters
(each image's first-order move of K) gave no more than the covariance; Gauss-Newton refits of
1-20 steps from the fit (stratified/least_squares.py's linearization) gave 0.5-0.85 of these
figures on the castle and down to 0.02 on the 21 degree crop's principal point.  What an image
left out changes there is the conditioning, and the refit's valley is long: pycolmap's trust
region gets down it.

Cost: G adjustments started at the fit (4.7 s for the castle's 19 images, 40,000
observations; 3.3-12.9 s at 50-200 images of bench/bench_scale.py, 1.4-2.3 times pycolmap's own
adjustment of those models, which takes the whole upgrade from 1.3-1.5 to 2.4-3.6 times it).
So by default ("auto") it runs on models of at most MAX_AUTO_IMAGES images, where the refits
take seconds and a few images can decide K; "on" runs it at any size, "off" never.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np
import pycolmap

from colmap_autocal.projective.linked_views import MIN_PART_IMAGES
from colmap_autocal.stratified.camera_model import (
    adjust_in_canonical_gauge,
    bundle_adjustment_options,
    set_camera_model,
)

logger = logging.getLogger(__name__)

JACKKNIFE_MODES = ("auto", "on", "off")
# Groups: each costs one adjustment, and the variance estimate has G - 1 degrees of freedom (its
# 1-sigma is known to about 1 / sqrt(2 (G - 1)) = 24 % of itself at 10).
MAX_GROUPS = 10
# "auto" runs the jackknife up to this many registered images (module docstring, Cost): it keeps
# the whole upgrade within issue 16's twice pycolmap's adjustment from 50 images up.
MAX_AUTO_IMAGES = 40
# Ceres' relative cost change at which a refit stops: measured on the castle and its 21 degree crop,
# every 1-sigma within 6 % of the refits run to the ranges' chi^2 resolution, in 0.8x the time
# (1e-4 lost up to 80 % on cy).
REFIT_FUNCTION_TOLERANCE = 1e-6


@dataclass(frozen=True)
class ImageJackknife:
    """The delete-a-group jackknife of every camera's fx, fy, cx, cy over the model's images."""

    num_groups: int  # 0: not run (``reason`` says why)
    std: dict[int, np.ndarray]  # camera_id -> (4,) pixels; NaN where fewer than 3 refits gave the camera's K
    seconds: float
    reason: str = ""  # why it did not run ('' when it did)


def frame_groups(frame_ids: list[int], max_groups: int = MAX_GROUPS) -> list[list[int]]:
    """``frame_ids`` dealt round-robin into min(len, ``max_groups``) groups, in sorted order (spread over the
    capture)."""
    ids = sorted(frame_ids)
    count = min(len(ids), max_groups)
    return [ids[g::count] for g in range(count)]


def jackknife_std(estimates: np.ndarray) -> np.ndarray:
    """(G, k) estimates, one group left out each -> (k,) jackknife 1-sigma (module docstring).

    Rows with a NaN are left out (a refit that lost the camera or failed); fewer than 3 rows give NaN.
    """
    estimates = np.asarray(estimates, float)
    rows = estimates[np.all(np.isfinite(estimates), axis=1)]
    count = len(rows)
    if count < 3:
        return np.full(estimates.shape[1], np.nan)
    return np.sqrt((count - 1) / count * np.sum((rows - rows.mean(axis=0)) ** 2, axis=0))


def skipped(mode: str, num_images: int) -> str:
    """Why the jackknife of ``mode`` does not run on a model of ``num_images`` images ('' when it runs)."""
    if mode == "off":
        return "off (--jackknife off)"
    if mode == "auto" and num_images > MAX_AUTO_IMAGES:
        return f"not run by default above {MAX_AUTO_IMAGES} images ({num_images}; --jackknife on runs it)"
    return ""


def image_jackknife(
    reconstruction: pycolmap.Reconstruction, model_name: str, refine_distortion: bool, mode: str = "auto",
    max_groups: int = MAX_GROUPS,
) -> ImageJackknife:
    """The jackknife of the intrinsics of ``reconstruction``, a fitted metric model (left as it is).

    Each refit is a copy without one group of frames, its cameras in the fit's pycolmap model
    ``model_name``, adjusted as the fit was: poses, points, focal lengths and principal points,
    and the distortion with ``refine_distortion``.  Not run (``num_groups`` 0, every std NaN,
    ``reason``) for ``mode`` "off", above MAX_AUTO_IMAGES for "auto", or when a refit would keep
    fewer than linked_views.MIN_PART_IMAGES images.
    """
    start = time.perf_counter()
    camera_ids = sorted(reconstruction.cameras)
    groups = frame_groups([int(f) for f in reconstruction.reg_frame_ids()], max_groups)
    images = reconstruction.num_reg_images()
    reason = skipped(mode, images)
    largest = max((sum(len(reconstruction.frame(f).image_ids) for f in g) for g in groups), default=images)
    if not reason and images - largest < MIN_PART_IMAGES:  # fewer views than fix a plane at infinity: K is not fixed
        reason = f"too few images ({images}): a refit would keep fewer than {MIN_PART_IMAGES}"
    if reason:
        return ImageJackknife(0, {c: np.full(4, np.nan) for c in camera_ids}, time.perf_counter() - start, reason)
    options = bundle_adjustment_options(True, refine_distortion)
    options.ceres.solver_options.function_tolerance = REFIT_FUNCTION_TOLERANCE
    estimates = {c: np.full((len(groups), 4), np.nan) for c in camera_ids}
    for g, group in enumerate(groups):
        refit = pycolmap.Reconstruction(reconstruction)
        set_camera_model(refit, model_name)
        for frame_id in group:
            refit.deregister_frame(frame_id)
        seen = {refit.image(i).camera_id for i in refit.reg_image_ids()}
        adjust_in_canonical_gauge(refit, options)
        for c in seen:
            K = refit.camera(c).calibration_matrix()
            estimates[c][g] = [K[0, 0], K[1, 1], K[0, 2], K[1, 2]]
    std = {c: jackknife_std(estimates[c]) for c in camera_ids}
    seconds = time.perf_counter() - start
    logger.info("jackknife over %d groups of images (%.1f s): 1-sigma %s", len(groups), seconds,
                "; ".join(f"camera {c}: " + ", ".join(f"{v:.3g}" for v in std[c]) for c in camera_ids))
    return ImageJackknife(len(groups), std, seconds)
