"""The ranges of fx, fy, cx, cy that the tracks allow, and whether they fix the calibration.

What the ranges are.  The maximum-likelihood fit of the tracks (pycolmap bundle
adjustment with the intrinsics of the metric stage's camera model free, from the certified K) has, under Gaussian image
noise, the 4x4 covariance C of (fx, fy, cx, cy) (:mod:`colmap_autocal.stratified.uncertainty`:
pycolmap's Schur-complement covariance scaled by the unbiased noise variance).  The 99 %
confidence ellipsoid
{dK : dK^T C^-1 dK <= chi2_4(0.99)} projects on each axis to K_i +- sqrt(chi2_4(0.99) C_ii)
(3.64 sigma): every K of the ellipsoid lies in the four ranges at once, so they are
simultaneous 99 % ranges, not one-at-a-time ones.  They are first order (the
linearisation at the optimum) and hold for the minimum the bundle adjustment reached.
Each 1-sigma is widened to the jackknife's over the images where that is larger
(:mod:`colmap_autocal.stratified.jackknife`): on real photos the covariance's is several
times too small, because what moves K there is not independent image noise but a few
weakly held poses and errors of single images (docs/design.md 5.10).

Why not the search's regions.  The alternative the branch and bound offers, the DIACs
whose objective (24) is within a statistical tolerance of the optimum (bound
tightening with that cap gives a proven outer box), is a statement about an algebraic
objective: measured on 13 near-critical or noisy synthetic scenes (bench/bench_ranges.py),
it left the true K out on 4 and 5 of two runs (3 views: fx range [106, 449] px for a true
500; 10 points: cx [258, 295] for 320), because the error of (24) is biased and compounds
from the plane at infinity.  The bundle adjustment's ranges, about the image error the data are made of,
held it on 12 under the default camera model, 11 with the free one (the misses: orbits
whose plane at infinity leaves observations behind a camera in every fit, flagged by
checks.py; docs/design.md 5.10).  Being first order, the ranges of a
weak calibration are indicative only.

Weak calibration.  When the focal range is wider than +-MAX_FOCAL_UNCERTAINTY of the
focal length (or the covariance is singular: no finite range), the tracks do not fix
K; the upgrade writes its best model with these ranges and a warning
(``UpgradeOptions.strict``: an error instead).

The fit itself (:func:`least_squares_ranges`): the written model's bundle adjustment when
it ran, else one of a copy, held then free, or the better fit of a restart.  The free fit of
the copy goes on from the held one by Gauss-Newton, whose factorization also gives the
covariance (:mod:`colmap_autocal.stratified.least_squares`; pycolmap's adjustment and
covariance estimator where those steps fail).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pycolmap
import scipy.stats

from colmap_autocal.errors import AutocalError
from colmap_autocal.io.model import Observations
from colmap_autocal.stratified.camera_model import (
    BundleAdjustment,
    adjust_in_canonical_gauge,
    bundle_adjust_model,
    bundle_adjustment_options,
    set_camera_model,
    with_uncertainty,
)
from colmap_autocal.stratified.intrinsics import IntrinsicsBounds
from colmap_autocal.stratified.jackknife import ImageJackknife, image_jackknife
from colmap_autocal.stratified.least_squares import continued_free_fit
from colmap_autocal.stratified.restarts import Restart, best_fit, fit_rms, inside_bounds

# Confidence of the ranges, jointly for the four intrinsics.
RANGE_LEVEL = 0.99
# Half-width of the focal range, relative to the focal length, beyond which the tracks do
# not fix the calibration in practice (the 10 % of the metric stage's former rule, now on
# a 99 % range of the image-error fit instead of a 1-sigma figure of (24)).
MAX_FOCAL_UNCERTAINTY = 0.1
NAMES = ("fx", "fy", "cx", "cy")
# Relative cost change at which a bundle adjustment run for its RSS only stops (Ceres'
# function_tolerance; pycolmap's default 0 runs on to its gradient tolerance): the held fit
# here and the fit test's copy (checks.py).  The F-tests need the RSS to far better than
# their resolution: a flag needs an excess of a quarter of the RSS (checks.MATERIAL_MISFIT^2),
# significance about 1e-3 of it with 10^4-10^5 residuals.  Measured on the 100-image orbit of
# bench/bench_scale.py: the RMS moved by 3e-7 relative, the adjustment took 17 % less.
FIT_BA_FUNCTION_TOLERANCE = 1e-6
# The free fit of the ranges (of a copy: the written model's own bundle adjustment runs to
# pycolmap's defaults) stops once a step changes chi^2, the cost in units of the noise variance,
# by less than this: its parameters are then within about sqrt(2 x 1e-3) = 0.045 sigma of where
# the steps lead along the last one, far inside the ranges' 3.64 sigma.  Measured on the
# 200-image orbit of bench/bench_scale.py (88,000 observations, tolerance 5.7e-9): K within 2e-4
# sigma of the fit run to pycolmap's gradient tolerance, in 0.8x the time.  The Gauss-Newton
# free fit (stratified/least_squares.py) stops when the next step's predicted chi^2 decrease is
# below it: on the 50-image orbit K within 1e-4 sigma of pycolmap's fit to its gradient tolerance.
FIT_CHI2_RESOLUTION = 1e-3


@dataclass(frozen=True)
class CameraRanges:
    """The ranges of one camera: centre (the least-squares K), 1-sigma and [low, high] per intrinsic, pixels."""

    camera_id: int
    centre: np.ndarray  # (4,) fx, fy, cx, cy of the least-squares fit
    std: np.ndarray  # (4,) 1-sigma of the ranges: the larger of the two below (NaN: the covariance is unknown)
    low: np.ndarray  # (4,) centre - half-width (NaN when unknown)
    high: np.ndarray  # (4,)
    std_covariance: np.ndarray  # (4,) the bundle adjustment's (stratified/uncertainty.py)
    std_jackknife: np.ndarray  # (4,) the jackknife's over images (stratified/jackknife.py; NaN when not run)

    @property
    def focal_uncertainty(self) -> float:
        """Largest half-width of the fx, fy ranges relative to the focal length (inf when unknown)."""
        half = (self.high[:2] - self.low[:2]) / 2 / np.abs(self.centre[:2])
        return float(np.max(half)) if np.all(np.isfinite(half)) else math.inf

    @property
    def weak(self) -> bool:
        return not self.focal_uncertainty <= MAX_FOCAL_UNCERTAINTY

    def contains(self, K: np.ndarray) -> np.ndarray:
        """(4,) bool: fx, fy, cx, cy of the 3x3 ``K`` inside their ranges (False where unknown)."""
        values = np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2]])
        return (values >= self.low) & (values <= self.high)

    def text(self) -> str:
        return ", ".join(f"{name} [{lo:.1f}, {hi:.1f}]" for name, lo, hi in zip(NAMES, self.low, self.high))


@dataclass(frozen=True)
class IntrinsicsRanges:
    """Ranges per camera of the written model, from the least-squares fit described by ``fit``."""

    cameras: tuple[CameraRanges, ...]
    level: float
    fit: str  # which least-squares fit they come from (the written model's, or a copy's)
    jackknife: ImageJackknife | None = None  # the jackknife over images that widened them (None: not asked)

    @property
    def weak(self) -> bool:
        return any(c.weak for c in self.cameras)

    def message(self) -> str:
        """One line naming each camera whose tracks do not fix K, with its ranges ('' when none)."""
        parts = []
        several = len(self.cameras) > 1
        for c in self.cameras:
            if not c.weak:
                continue
            label = f"camera {c.camera_id}: " if several else ""
            if math.isfinite(c.focal_uncertainty):
                parts.append(
                    f"{label}the tracks barely fix the calibration: focal length uncertain by +-"
                    f"{100 * c.focal_uncertainty:.0f} % ({100 * self.level:.0f} % ranges {c.text()})"
                )
            else:
                parts.append(f"{label}the tracks may not fix the calibration: pycolmap could not estimate the "
                             "covariance of the bundle adjustment (rank deficient), so no range is finite")
        if not parts:
            return ""
        return "; ".join(parts) + " (a motion close to critical, nearly pure translation or rotations nearly " \
            "about one axis, or heavy noise)"


def widened_std(std_covariance: np.ndarray, std_jackknife: np.ndarray) -> np.ndarray:
    """(4,) the larger of the covariance's and the jackknife's 1-sigma; the covariance's where the jackknife's is
    unknown, NaN where the covariance's is (a direction the tracks do not fix stays unfixed: refits started at the
    fit need not explore it)."""
    std_covariance = np.asarray(std_covariance, float)
    return np.where(np.isnan(std_covariance), np.nan, np.fmax(std_covariance, np.asarray(std_jackknife, float)))


def camera_ranges(
    camera_id: int, K: np.ndarray, std: np.ndarray, level: float = RANGE_LEVEL, std_jackknife: np.ndarray | None = None,
) -> CameraRanges:
    """Simultaneous ``level`` ranges of fx, fy, cx, cy: K +- sqrt(chi2_4(level)) sigma (module docstring), sigma the
    covariance's 1-sigma ``std`` widened to the jackknife's ``std_jackknife`` where that is larger."""
    centre = np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2]], float)
    std_covariance = np.asarray(std, float)
    std_jackknife = np.full(4, np.nan) if std_jackknife is None else np.asarray(std_jackknife, float)
    sigma = widened_std(std_covariance, std_jackknife)
    half = math.sqrt(scipy.stats.chi2.ppf(level, len(NAMES))) * sigma
    return CameraRanges(camera_id, centre, sigma, centre - half, centre + half, std_covariance, std_jackknife)


def intrinsics_ranges(
    bundle: BundleAdjustment, fit: str, level: float = RANGE_LEVEL, jackknife: ImageJackknife | None = None,
) -> IntrinsicsRanges:
    """The ranges of every camera of a bundle adjustment (``bundle.cameras``: K and its 1-sigma).

    The 1-sigma are the covariance scaled by the unbiased noise variance
    (:mod:`colmap_autocal.stratified.uncertainty`), widened to the ``jackknife``'s where that is
    larger; ``fit`` says which fit it is, for the report.
    """
    cameras = tuple(camera_ranges(c.camera_id, c.K_after, c.K_std, level,
                                  None if jackknife is None else jackknife.std.get(c.camera_id))
                    for c in bundle.cameras)
    return IntrinsicsRanges(cameras, level, fit, jackknife)


def fit_function_tolerance(num_observations: int) -> float:
    """Ceres' function tolerance (relative cost change) worth FIT_CHI2_RESOLUTION of chi^2 for ``num_observations``.

    The cost is half the sum of squares of 2 coordinates per observation, about
    num_observations sigma^2 at the optimum, and chi^2 = 2 cost / sigma^2.
    """
    return FIT_CHI2_RESOLUTION / (2.0 * max(num_observations, 1))


def held_fit(reconstruction: pycolmap.Reconstruction) -> None:
    """The tracks fitted with the intrinsics held: poses and points only, in place.

    The smaller of the two nested fits of the ``intrinsics`` check (checks.py: the written K
    against fx, fy, cx, cy free), for its RSS only (FIT_BA_FUNCTION_TOLERANCE).  The upgrade
    starts the free fit of the ranges from it: the free fit then converges from poses and
    points already fitted to the certified K (measured on the 200-image orbit of
    bench/bench_scale.py, under load, the same minimum to 1e-6 px: the held fit 1.85 s, the free fit from
    it 2.2 s against 3.5 s from the metric model).
    """
    options = bundle_adjustment_options(refine_intrinsics=False)
    options.ceres.solver_options.function_tolerance = FIT_BA_FUNCTION_TOLERANCE
    adjust_in_canonical_gauge(reconstruction, options)


def ranges_warnings(
    ranges: IntrinsicsRanges, written: pycolmap.Reconstruction, adjusted: bool, strict: bool, source: Path | None,
) -> list[str]:
    """The warnings the ranges give about the ``written`` model (``adjusted``: its K is the bundle-adjusted one).

    Tracks that barely fix K: a warning, or with ``strict`` an AutocalError naming
    ``source`` (nothing is written then).  A certified K written without adjustment that
    lies outside the ranges: a warning (the check ``intrinsics`` of checks.py decides
    whether the misfit is material).
    """
    lines = []
    if ranges.weak:
        if strict:
            raise AutocalError(f"metric upgrade: {ranges.message()} (strict: nothing written)", source)
        lines.append(f"{ranges.message()}; the best model is written, with these ranges in the report")
    outside = [c for c in ranges.cameras if not np.all(c.contains(written.camera(c.camera_id).calibration_matrix()))]
    if outside and not adjusted:
        lines.append(
            "the written K (the certified optimum of (24)) lies outside the ranges its tracks allow ("
            + "; ".join(c.text() for c in outside) + "): --bundle-adjust writes the fitted K"
        )
    return lines


def fitted_start(held: pycolmap.Reconstruction, fit: BundleAdjustment) -> pycolmap.Reconstruction:
    """A copy of ``held`` with every camera in ``fit``'s model and K (poses and points as they are)."""
    start = pycolmap.Reconstruction(held)
    for camera in fit.cameras:
        K = camera.K_after
        target = start.cameras[camera.camera_id]
        target.model = pycolmap.CameraModelId.PINHOLE
        target.params = [K[0, 0], K[1, 1], K[0, 2], K[1, 2]]
    set_camera_model(start, fit.camera_model)
    return start


def least_squares_ranges(
    reconstruction: pycolmap.Reconstruction, bundle: BundleAdjustment | None, model: str,
    bounds: IntrinsicsBounds | None, first_camera_id: int,
    restarts: Callable[[], list[tuple[str, pycolmap.Reconstruction]]], sizes: dict[int, tuple[int, int]],
    observations: Observations | None = None, jackknife: str = "auto",
) -> tuple[BundleAdjustment, IntrinsicsRanges, Restart | None, float | None]:
    """The metric least-squares fit of the tracks, the ranges of the intrinsics it allows, the restart it came
    from, and the RMS of the fit with the written K held (None with ``bundle``).

    The written model's own bundle adjustment when it ran (``bundle``), else one of a copy
    started from the written (certified) K in the metric stage's camera ``model`` ("square" or
    "free"), kept inside ``bounds`` (the search region, IntrinsicsBounds), or the
    better fit of a restart's model (stratified/restarts.py; ``restarts`` gives them, with
    their start fx); ``reconstruction`` is left as it is then.  The copy is first fitted with
    its K held (:func:`held_fit`, which the intrinsics check
    needs anyway), and the free fit goes on from there, to a chi^2 resolution: by Gauss-Newton
    with its covariance (stratified/least_squares.py) when ``reconstruction`` is the model of
    ``observations``' tracks, else (or when those steps fail) by pycolmap's bundle adjustment
    (:func:`fit_function_tolerance`) and covariance.  The ranges are widened by the jackknife over
    the fit's images (stratified/jackknife.py) in its mode ``jackknife`` ("auto", "on", "off").
    """
    if bundle is not None:
        spread = image_jackknife(reconstruction, bundle.camera_model, bool(bundle.distortion), jackknife)
        return bundle, intrinsics_ranges(bundle, "the written model's bundle adjustment", jackknife=spread), None, None
    tolerance = fit_function_tolerance(reconstruction.compute_num_observations())

    def fitted(copy: pycolmap.Reconstruction) -> tuple[pycolmap.Reconstruction, BundleAdjustment]:
        return copy, bundle_adjust_model(
            copy, False, model, first_camera_id=first_camera_id, covariance=False, function_tolerance=tolerance)

    held = pycolmap.Reconstruction(reconstruction)
    held_fit(held)
    continued = None if observations is None else continued_free_fit(
        held, observations, model, first_camera_id, FIT_CHI2_RESOLUTION)
    # The continued fit leaves ``held`` at the held fit: every observation is in front there (fit_rms).
    first = (held, continued) if continued is not None else fitted(held)
    rms_held = first[1].rms_before  # the free fit starts at the held fit
    (copy, fit), restart = best_fit(
        first, lambda: [(f, fitted(m)) for f, m in restarts()],
        lambda fit: fit_rms(*fit), lambda fit: inside_bounds(fit[1], bounds, sizes), lambda fit: fit[1].K_after)
    if fit is not continued:
        fit = with_uncertainty(copy, fit, False, first_camera_id)  # only the kept fit's covariance
    start = "from its K" if restart is None else f"from the restart at {restart.start}"
    how = "K held, then free by Gauss-Newton" if fit is continued else "by pycolmap"
    # The Gauss-Newton fit leaves the copy at the held fit: its refits start from the fitted K.
    spread = image_jackknife(fitted_start(copy, fit) if fit is continued else copy, fit.camera_model, False, jackknife)
    return fit, intrinsics_ranges(fit, f"a bundle adjustment of a copy of the written model, {start} ({how})",
                                  jackknife=spread), restart, rms_held
