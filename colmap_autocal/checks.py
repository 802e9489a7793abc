"""Checks of a result before it is called a success.

A certificate proves that an estimate is the optimum of the stated objective over the
stated region; it does not prove that the estimate is right (docs/design.md 5.4).  These
checks catch the results whose certificate is worthless or whose estimate the data
contradict.  Each returns :class:`Flag` s (a code and a one-line message with the
figures); no flag means nothing was found, not that the result is true.

``fit`` -- the metric model explains the tracks much worse than the projective one.
    Every metric model (one camera K, poses) is a projective one, so the two
    least-squares fits are nested models of the same 2k image coordinates.  With
    p_proj = 11 m - 15 + 3 n parameters (15: the projective gauge) and
    p_metric = 6 m - 7 + c + 3 n (7: the similarity gauge; c: the camera's intrinsic
    parameters, 4 for PINHOLE), and Gaussian noise, if a metric model is true then
    F = ((RSS_metric - RSS_proj) / (p_proj - p_metric)) / (RSS_proj / (2k - p_proj))
    follows Fisher's F(p_proj - p_metric, 2k - p_proj) distribution.  The flag is raised
    at level FIT_TEST_LEVEL, and only for a material misfit: the misfit RMS
    sqrt((RSS_metric - RSS_proj) / 2k) at least MATERIAL_MISFIT of the noise RMS.  With
    tens of thousands of observations the F-test alone rejects 0.2 % RSS excesses (a
    bundled sample scene: 0.2371 px against 0.2367 px, p = 1e-4): lens and pixel-
    convention imperfections that the 11-dof cameras absorb, not a wrong K.  RSS_metric must be the metric least-squares fit, so it
    is taken after bundle adjustment; when none ran, a copy of the model is
    bundle-adjusted here, for its RSS only (no covariance, ranges.FIT_BA_FUNCTION_TOLERANCE)
    (the algebraic optimum of (24) is not a least-squares fit:
    its RMS is several times the noise even on clean data).  A flag means that no
    metric model near the certified K explains the tracks: a wrong plane at infinity,
    a bundle adjustment caught in a local minimum from a bad K, or intrinsics that
    vary between images.  A critical motion is not caught here: there a whole family
    of metric models fits equally well, which is what the next check is for.

``intrinsics`` -- the written K is contradicted by the tracks.  Without bundle adjustment
    the written K is the certified optimum of (24), an algebraic objective: on few views
    or few points it can be far from every K the image error allows (measured: 3 views
    certified fx 202 px where the tracks' least-squares fit gives 492 +- 3 and the
    truth is 500).  Holding K at the written one and fitting poses and points (a bundle
    adjustment of a copy, intrinsics fixed: the upgrade's ``rms_held``, the start of its
    free fit, stratified/ranges.held_fit) against the fit with fx, fy, cx, cy free
    are nested least squares again, the fitted intrinsics apart: the same F-test at
    FIT_TEST_LEVEL and the same MATERIAL_MISFIT as ``fit``.  A flag names the ranges the
    tracks allow (stratified/ranges.py); ``--bundle-adjust`` writes the fitted K.  When
    the bundle adjustment ran, the written K is the fitted one and there is nothing to test.

``bounds`` -- the written K on or outside the intrinsics ranges (``options.bounds.resolved``).
    The optimum over a region that lies on the region's edge is decided by the region,
    not by the data (a critical motion pushes it there: an orbit about one axis
    leaves the focal lengths and principal point free along a family).  The written K
    is checked: the certified one without bundle adjustment, else the adjusted one
    (which is not confined to the ranges).  A certified K on the edge that the bundle
    adjustment left is no flag: the metric stage's message says so (a warning), the
    ranges say how well the tracks fix the written K, and ``fit`` flags an adjustment
    caught in a worse minimum by the start (the upgrade restarts it from a ladder of K when
    the certified K is on the edge: stratified/restarts.py).  The skew is not: its range is a prior that keeps
    the search near a COLMAP camera (which has none, it is dropped on writing), so
    an estimate on it is expected under noise and changes no written intrinsic.

``handeye_log`` -- a robot log that does not describe the images: a motion whose robot rotation is, for
    every X, farther from the camera's than no rotation (motion_certificate.unexplained_motions, a proof
    with no threshold), or a motion certificate whose proven lower bound exceeds every camera rotation.

``handeye_gap`` -- a hand-eye certificate that certifies nothing.  The check judges the
    certificate the answer rests on: with a recommended (refined) X, the certificates whose X the
    recommendation's objective led to it (the paper's search, the motion certificate: the first that
    passes), and a recommendation reached from neither is flagged too; without one, the paper's.  The search proves
    that the optimum lies in [lower_bound, residual].  When the gap is at least as
    wide as the lower bound (lower bound <= residual / 2, a lower bound of 0
    included), an X with half the returned residual has not been excluded: the
    certificate says nothing about the returned X's quality (a coarse --sigma-min,
    or a robot log that does not belong to the images: residual 90 degrees, lower
    bound 0).  Below HANDEYE_RESIDUAL_FLOOR_RAD the residual is zero to rounding
    (noise-free data) and a lower bound of 0 is then tight.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pycolmap
import scipy.stats

from colmap_autocal.handeye.search import HandEyeResult
from colmap_autocal.stratified.ranges import FIT_BA_FUNCTION_TOLERANCE
from colmap_autocal.stratified.upgrade import (
    UpgradeResult,
    bundle_adjust_model,
)

# Level of the fit test: one clean run in a thousand is flagged by chance.
FIT_TEST_LEVEL = 1e-3
# A misfit RMS of half the noise raises the metric model's RMS by 12 % (sqrt(1.25)): the
# smallest excess that the RMS figures of the report show plainly; below it the F-test
# detects model imperfections of no consequence for K (module docstring).
MATERIAL_MISFIT = 0.5
# Residual RMS at which the data are noise-free to rounding (pixels): far below any feature
# detector's accuracy (~0.1 px), above the double-precision rounding of pixel coordinates
# of 1e4 px (~1e-12) and the bundle adjustments' convergence on exact data (~1e-12).
NUMERICAL_RMS_PIXELS = 1e-6
# Projective gauge (a 4x4 homography up to scale) and metric gauge (a similarity).
PROJECTIVE_GAUGE = 15
METRIC_GAUGE = 7
# Intrinsic parameters of the camera models the metric model is written in.
INTRINSIC_PARAMETERS = {"SIMPLE_PINHOLE": 3, "RADIAL": 5, "PINHOLE": 4, "OPENCV": 8}
# A hand-eye residual this small is zero to rounding: 1e-6 rad (0.2 arc seconds) is far below
# any bearing's accuracy (a pixel at f = 5000 px is 2e-4 rad) and above the LPs' 1e-9 tolerance.
HANDEYE_RESIDUAL_FLOOR_RAD = 1e-6


@dataclass(frozen=True)
class Flag:
    """One failed check: a short code ("fit", "bounds", "handeye_gap") and a line with its figures."""

    code: str
    message: str


@dataclass(frozen=True)
class FitTest:
    """The nested least-squares comparison of the metric fit with the projective one."""

    statistic: float  # F
    misfit_ratio: float  # sqrt((RSS_metric - RSS_proj) / 2k) / noise RMS sqrt(RSS_proj / (2k - p_proj))
    p_value: float  # P(F' >= F) under a true metric model
    dof_difference: int  # p_proj - p_metric
    dof_residual: int  # 2k - p_proj


def fit_test(
    rms_metric: float, rms_projective: float, num_observations: int, num_images: int, num_points: int,
    intrinsic_parameters: int,
) -> FitTest | None:
    """F-test of the metric fit against the projective one (module docstring); None without redundancy.

    RMS values are per coordinate (pixels), over ``num_observations`` 2D observations.
    """
    p_projective = 11 * num_images - PROJECTIVE_GAUGE + 3 * num_points
    p_metric = 6 * num_images - METRIC_GAUGE + intrinsic_parameters + 3 * num_points
    return nested_test(rms_metric, rms_projective, 2 * num_observations, p_projective - p_metric, p_projective)


def nested_test(rms_small: float, rms_large: float, coordinates: int, difference: int, p_large: int) -> FitTest | None:
    """F-test of a least-squares fit with ``difference`` fewer parameters than one with ``p_large``; None without redundancy.

    RMS values per coordinate over ``coordinates`` residuals (module docstring, ``fit``).
    """
    residual_dof = coordinates - p_large
    if difference < 1 or residual_dof < 1:
        return None
    rss_small, rss_large = coordinates * rms_small**2, coordinates * rms_large**2
    # Noise-free data: the variance estimate is floored at rounding, so exact fits pass.
    variance = max(rss_large / residual_dof, NUMERICAL_RMS_PIXELS**2)
    excess = max(rss_small - rss_large, 0.0)
    statistic = excess / difference / variance
    return FitTest(
        statistic=statistic,
        misfit_ratio=math.sqrt(excess / coordinates / variance),
        p_value=float(scipy.stats.f.sf(statistic, difference, residual_dof)),
        dof_difference=difference,
        dof_residual=residual_dof,
    )


def metric_least_squares(result: UpgradeResult) -> tuple[float, int, str]:
    """(RMS px, intrinsic parameters, what it is) of the metric least-squares fit.

    The result's own bundle adjustment when it ran, else one of a copy of its model
    (the result is left as it is).
    """
    bundle = result.bundle_adjustment
    if bundle is None and result.least_squares is not None:
        return result.least_squares.rms_after, INTRINSIC_PARAMETERS.get(result.least_squares.camera_model, 4), \
            "after bundle adjustment of a copy"
    if bundle is None:
        copy = pycolmap.Reconstruction(result.reconstruction)
        # Only the RSS is needed: no covariance (it cost as much as the adjustment at 100 images).
        bundle = bundle_adjust_model(
            copy, refine_distortion=False, covariance=False, function_tolerance=FIT_BA_FUNCTION_TOLERANCE
        )
        label = "after bundle adjustment of a copy"
    else:
        label = "after bundle adjustment"
    return bundle.rms_after, INTRINSIC_PARAMETERS.get(bundle.camera_model, 4), label


def fit_flags(result: UpgradeResult) -> tuple[Flag, ...]:
    """``fit``: the metric model explains the tracks significantly worse than the projective one."""
    projective = result.projective
    rms_metric, intrinsics, label = metric_least_squares(result)
    test = fit_test(
        rms_metric, result.rms_projective, len(projective.obs_image), len(projective.cameras),
        len(projective.points), intrinsics,
    )
    if test is None or not math.isfinite(rms_metric):
        return ()
    if test.p_value >= FIT_TEST_LEVEL or test.misfit_ratio < MATERIAL_MISFIT:
        return ()
    return (Flag("fit", (
        f"the metric model explains the tracks much worse than the projective one: reprojection RMS "
        f"{rms_metric:.4g} px ({label}) against {result.rms_projective:.4g} px, F = {test.statistic:.3g} on "
        f"({test.dof_difference}, {test.dof_residual}) degrees of freedom, p = {test.p_value:.2g} < "
        f"{FIT_TEST_LEVEL:g}, misfit {test.misfit_ratio:.2g} of the noise: no metric model near this K fits the data"
    )),)


def intrinsics_flags(result: UpgradeResult) -> tuple[Flag, ...]:
    """``intrinsics``: the written (certified) K fits the tracks significantly worse than the fitted K."""
    if result.bundle_adjustment is not None or result.least_squares is None or result.rms_held is None:
        return ()  # the written K is the least-squares one
    rms_held, rms_free = result.rms_held, result.least_squares.rms_after
    projective = result.projective
    cameras = len(result.reconstruction.cameras)
    intrinsics = INTRINSIC_PARAMETERS.get(result.least_squares.camera_model, 4) * cameras  # freed in the fit only
    p_free = 6 * len(projective.cameras) - METRIC_GAUGE + intrinsics + 3 * len(projective.points)
    test = nested_test(rms_held, rms_free, 2 * len(projective.obs_image), intrinsics, p_free)
    if test is None or not (math.isfinite(rms_held) and math.isfinite(rms_free)):
        return ()
    if test.p_value >= FIT_TEST_LEVEL or test.misfit_ratio < MATERIAL_MISFIT:
        return ()
    allowed = "" if result.ranges is None else "; " + "; ".join(
        f"{100 * result.ranges.level:.0f} % ranges{'' if cameras == 1 else f' of camera {c.camera_id}'}: {c.text()}"
        for c in result.ranges.cameras)
    return (Flag("intrinsics", (
        f"the tracks contradict the written K ({_intrinsics_text(result.K)}): reprojection RMS {rms_held:.4g} px with "
        f"it held against {rms_free:.4g} px with fx, fy, cx, cy fitted, F = {test.statistic:.3g} on "
        f"({test.dof_difference}, {test.dof_residual}) degrees of freedom, p = {test.p_value:.2g}, misfit "
        f"{test.misfit_ratio:.2g} of the noise{allowed}: the certified optimum of (24) is not what the image error "
        "says; --bundle-adjust writes the fitted K"
    )),)


def _intrinsics_text(K: np.ndarray) -> str:
    return f"fx {K[0, 0]:.1f} fy {K[1, 1]:.1f} cx {K[0, 2]:.1f} cy {K[1, 2]:.1f}"


def bounds_flags(result: UpgradeResult) -> tuple[Flag, ...]:
    """``bounds``: the written K on or outside the intrinsics ranges (not the skew)."""
    bounds = result.options.bounds
    resolved = bounds.resolved(result.image_size)
    ranges = ", ".join(f"{name} [{getattr(resolved, name)[0]:.1f}, {getattr(resolved, name)[1]:.1f}]"
                       for name in ("fx", "fy", "cx", "cy"))
    # Without bundle adjustment the written K is the certified one, without its skew.
    label, K = ("certified K", result.K_certified) if result.bundle_adjustment is None else ("written K", result.K)
    names = [name for name in bounds.parameters_at_bounds(K, result.image_size) if name != "skew"]
    if not names:
        return ()
    return (Flag("bounds", (
        f"the {label} ({_intrinsics_text(K)}) has {', '.join(names)} on or outside the intrinsics ranges "
        f"({ranges}): the search region decides it, not the data (a critical motion, or ranges to widen)"
    )),)


def upgrade_checks(result: UpgradeResult) -> tuple[Flag, ...]:
    """Every check of an upgrade (module docstring); the caller decides what to do with them."""
    return bounds_flags(result) + fit_flags(result) + intrinsics_flags(result)


def _bounds_nothing(residual: float, lower: float) -> bool:
    """The gap rule of ``handeye_gap``: a gap at least as wide as the lower bound, above the rounding floor."""
    return residual > HANDEYE_RESIDUAL_FLOOR_RAD and residual - lower >= lower


def handeye_certificates(result: HandEyeResult) -> list[tuple[str, float, float, str]]:
    """(name, residual, lower bound, stop) of the certificates the answer rests on, the one the check judges first.

    With a recommended (refined) X, those whose X the recommendation's objective led to it
    (``rests_on``, handeye/recommend.py: the paper's search, the motion certificate); else the paper's.
    """
    search = ("search", float(result.residual_linf_rad), float(result.lower_bound_rad),
              f"stopped by {result.stopped_by}, sigma_min {result.sigma_min:g} rad")
    if getattr(result, "refined", None) is None:
        return [search]
    out = []
    for name in result.rests_on:
        if name == "search":
            out.append(search)
        elif name == "motion certificate" and result.motion_certificate is not None:
            r = result.motion_certificate.rotation
            out.append((name, float(r.residual_rad), float(r.lower_bound_rad),
                        "certified" if r.certified else "not certified"))
    # Certificates that pass first: the answer rests on any one of them.
    return sorted(out, key=lambda c: _bounds_nothing(c[1], c[2]))


def handeye_log_flags(result: HandEyeResult) -> tuple[Flag, ...]:
    """``handeye_log``: robot motions that no X reconciles with the camera's (motion_certificate.unexplained_motions)."""
    motion = getattr(result, "motion_certificate", None)
    if motion is None or not (motion.unexplained or motion.bound_exceeds_motions):
        return ()
    listed = "; ".join(motion.unexplained[:3]) + (f" and {len(motion.unexplained) - 3} more" if len(motion.unexplained) > 3 else "")
    what = (f"the robot's rotation of {len(motion.unexplained)} motion(s) ({listed}) is, for every X, farther from the "
            "camera's than no rotation" if motion.unexplained else
            f"for every X some robot motion disagrees with its camera motion by at least "
            f"{math.degrees(motion.rotation.lower_bound_rad):.3g} deg, more than the largest camera rotation")
    return (Flag("handeye_log", f"{what}: the robot log does not describe these images' motions (another capture, "
                 "a shuffled or inverted log, or wrong poses)"),)


def handeye_checks(result: HandEyeResult) -> tuple[Flag, ...]:
    """``handeye_log`` (handeye_log_flags), then ``handeye_gap``: the certificate the answer rests on bounds
    nothing (module docstring), or it rests on none."""
    return handeye_log_flags(result) + _handeye_gap_flags(result)


def _handeye_gap_flags(result: HandEyeResult) -> tuple[Flag, ...]:
    certificates = handeye_certificates(result)
    if not certificates:
        starts = ", ".join(s.name for s in result.starts if s.reached) or "none"
        return (Flag("handeye_gap", (
            f"the recommended hand-eye X rests on no certificate: neither the paper's search nor the motion certificate "
            f"led to it (reached from: {starts}); compare it with the certified X in the report"
        )),)
    name, residual, lower, stop = certificates[0]
    if not _bounds_nothing(residual, lower):
        return ()
    what = "the hand-eye certificate" if name == "search" else f"the {name} the recommended X rests on"
    others = "".join(f"; the {n}: residual {r:.4g} rad, lower bound {b:.4g} rad" for n, r, b, _ in certificates[1:])
    return (Flag("handeye_gap", (
        f"{what} bounds nothing: L-inf residual {residual:.4g} rad ({math.degrees(residual):.3g} deg), "
        f"lower bound {lower:.4g} rad, gap {residual - lower:.4g} rad is not smaller than the lower bound ({stop})"
        f"{others}: a smaller --sigma-min, or a robot log that does not belong to these images"
    )),)


def flags_report(flags: tuple[Flag, ...]) -> list[dict[str, str]]:
    """The report's ``checks`` entry: [{"code": ..., "message": ...}, ...]."""
    return [{"code": flag.code, "message": flag.message} for flag in flags]
