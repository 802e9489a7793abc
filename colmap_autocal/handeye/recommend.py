"""The recommended X: a refinement from every start, kept on the objective the data support (issue 10).

The starts are the paper's search X, the motion certificate's X and each OpenCV method's X
(calibrate.py).  From each: the two-view Sampson least squares (refine.py), then, with the model's
tracks, the bundle tied to the robot (cam_k_from_base = X gripper_k_from_base), the maximum-likelihood X
when the robot's poses are exact.  The robot check (pose_refine.robot_consistency) then decides which
objective the data support.  When the tracks fit as well tied to the robot as with the model's own
cameras, the tied bundle of lowest cost is recommended.  When they fit materially and significantly
worse, robot pose errors dominate that objective (and the epipolar and Sampson ones, which use the
robot's motions as exact), so the bundle that also corrects each robot pose
(pose_refine.bundle_with_robot_errors: the tracks and the model's poses decide, the robot's errors are
unknowns with a prior) runs from every distinct tied solution at one robot noise, the lowest cost is
kept, and its noise is then re-estimated (EM).

Each start's outcome says whether it reached the recommended X: the recommendation rests on the
certificates (the paper's search, the motion certificate) whose X led to it, which is what the result
check judges (checks.handeye_checks).
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from colmap_autocal.errors import AutocalError
from colmap_autocal.handeye.motions import HandEyeData
from colmap_autocal.handeye.pose_refine import (
    EM_ROUNDS,
    RobotConsistency,
    bundle_with_robot_errors,
    pose_refine_hand_eye,
    robot_consistency,
)
from colmap_autocal.handeye.refine import RefinedResult, Tracks, bundle_refine_hand_eye, refine_hand_eye

logger = logging.getLogger(__name__)

# Two refinements reached the same X when they are this many of its 1-sigma apart or closer: distinct local
# minima lie many sigma apart, one minimum reached from two starts agrees to the solvers' tolerance (~1e-6 sigma).
REACH_SIGMAS = 0.1
REACH_FLOOR_RAD = 1e-9  # below any 1-sigma: exact data
CERTIFICATES = ("search", "motion certificate")  # the starts that carry a certificate (calibrate.py)


@dataclass(frozen=True)
class StartOutcome:
    """Where the recommendation's objective led from one start."""

    name: str  # "search", "motion certificate", "opencv park", ...
    cam_from_gripper: np.ndarray | None  # (4, 4); None when the refinement from it failed (chirality, no bundle)
    cost: float  # the objective at it (comparable between the starts of one recommendation)
    reached: bool  # it is the recommended X (within REACH_SIGMAS of its 1-sigma)


@dataclass(frozen=True)
class Recommendation:
    refined: RefinedResult  # the recommended X; ``residual`` names its objective
    starts: tuple[StartOutcome, ...]
    check: RobotConsistency | None = None  # the robot check (with tracks)
    tied: RefinedResult | None = None  # the tied bundle, when the robot check replaced it

    @property
    def rests_on(self) -> tuple[str, ...]:
        """The certificates whose X reached the recommended one."""
        return tuple(s.name for s in self.starts if s.reached and s.name in CERTIFICATES)


def same_solution(a: np.ndarray, b: np.ndarray, refined: RefinedResult) -> bool:
    """Are two X the same minimum: within REACH_SIGMAS of ``refined``'s 1-sigma in rotation and translation?"""
    rotation_tol = max(REACH_SIGMAS * math.radians(refined.rotation_std_deg) * math.sqrt(3), REACH_FLOOR_RAD)
    unit = max(float(np.linalg.norm(a[:3, 3])), 1e-300)
    translation_tol = max(REACH_SIGMAS * refined.translation_std, REACH_FLOOR_RAD * unit)
    if not (math.isfinite(rotation_tol) and math.isfinite(translation_tol)):
        return False
    # The rotation vector's norm: arccos of the trace loses half the digits near 0 (1.5e-8 rad for equal X).
    return (float(Rotation.from_matrix(a[:3, :3].T @ b[:3, :3]).magnitude()) <= rotation_tol
            and float(np.linalg.norm(a[:3, 3] - b[:3, 3])) <= translation_tol)


def _lowest(results: list[tuple[str, RefinedResult]], key) -> tuple[str, RefinedResult]:
    """The result of lowest ``key``; equal ones (by a relative 1e-9) keep the first start's (the search's)."""
    best = results[0]
    for name, result in results[1:]:
        if key(result) < key(best[1]) * (1 - 1e-9):
            best = (name, result)
    return best


def _outcomes(results: list[tuple[str, RefinedResult | None]], best: RefinedResult, key) -> tuple[StartOutcome, ...]:
    return tuple(
        StartOutcome(name, None if r is None else r.cam_from_gripper, math.nan if r is None else key(r),
                     r is not None and same_solution(r.cam_from_gripper, best.cam_from_gripper, best))
        for name, r in results
    )


def _bundles(data: HandEyeData, tracks: Tracks, two_view: list[tuple[str, RefinedResult]],
             refine_intrinsics: bool) -> list[tuple[str, RefinedResult | None]]:
    """The bundle tied to the robot from each start's two-view refinement (None where it fails); starts whose
    two-view refinements converged together (same_solution) share one bundle."""
    out: list[tuple[str, RefinedResult | None]] = []
    done: list[tuple[RefinedResult, RefinedResult | None]] = []
    for name, start in two_view:
        known = next((b for t, b in done if same_solution(t.cam_from_gripper, start.cam_from_gripper, start)), False)
        if known is not False:
            out.append((name, known))
            continue
        try:
            bundle = bundle_refine_hand_eye(data, tracks, start.cam_from_gripper, refine_intrinsics=refine_intrinsics)
        except AutocalError as error:
            logger.info("no bundle refinement from %s (%s)", name, error)
            bundle = None
        bundle = bundle if bundle is not None and bundle.chirality_ok else None
        done.append((start, bundle))
        out.append((name, bundle))
    return out


def recommend(
    data: HandEyeData,
    starts: list[tuple[str, np.ndarray]],
    tracks: Tracks | None = None,
    *,
    refine_intrinsics: bool = False,
) -> Recommendation | None:
    """The recommended X from ``starts`` [(name, cam_from_gripper)] (module docstring); None when no refinement
    from any start keeps chirality.  The first start wins ties (the search's)."""
    two_view: list[tuple[str, RefinedResult]] = []
    for name, start in starts:
        refined = refine_hand_eye(data, start)
        if refined.chirality_ok and math.isfinite(refined.residual_rms_rad):
            two_view.append((name, refined))
        else:
            logger.info("refinement from %s discarded (chirality %s)", name, refined.chirality_ok)
    if not two_view:
        return None
    best_name, best = _lowest(two_view, _rms)
    fallback = Recommendation(dataclasses.replace(best, started_from=best_name), _outcomes(two_view, best, _rms))
    if tracks is None:
        return fallback
    bundles = _bundles(data, tracks, two_view, refine_intrinsics)
    usable = [(n, b) for n, b in bundles if b is not None]
    if not usable:
        logger.warning("no bundle refinement kept chirality; the two-view refinement is reported")
        return fallback
    tied_name, tied = _lowest(usable, _rms)
    check = robot_consistency(data, tracks, tied.cam_from_gripper)
    if check.consistent or refine_intrinsics:
        return Recommendation(dataclasses.replace(tied, started_from=tied_name), _outcomes(bundles, tied, _rms), check)
    logger.warning("the tracks fit worse with the cameras tied to the robot (bearing RMS %.3g rad) than with the "
                   "model's cameras (%.3g rad; F %.3g): the robot's poses have errors; refining them too",
                   check.rms_tied_rad, check.rms_free_rad, check.statistic)
    return _corrected(data, tracks, bundles, tied_name, tied, check)


def _corrected(data: HandEyeData, tracks: Tracks, bundles: list[tuple[str, RefinedResult | None]], tied_name: str,
               tied: RefinedResult, check: RobotConsistency) -> Recommendation:
    """The bundle correcting each robot pose from every distinct tied solution, at the robot noise of the
    absolute-pose fit (pose_refine.pose_refine_hand_eye from the best tied X and its scale); the lowest cost is
    kept and its noise re-estimated (EM_ROUNDS)."""
    poses = pose_refine_hand_eye(data, tied.cam_from_gripper, tied.model_scale or 1.0)
    noise = (check.rms_free_rad, math.radians(poses.rotation_noise_deg), poses.translation_noise)
    singles: list[tuple[str, RefinedResult | None]] = []
    done: list[tuple[RefinedResult, RefinedResult]] = []  # (tied bundle, its corrected bundle)
    for name, bundle in bundles:
        result = None
        if bundle is not None:
            # Tied bundles that converged together start the same corrected bundle: run it once.
            result = next((c for b, c in done if same_solution(b.cam_from_gripper, bundle.cam_from_gripper, bundle)), None)
            if result is None:
                result = bundle_with_robot_errors(data, tracks, bundle.cam_from_gripper, *noise, em_rounds=1)[0]
                done.append((bundle, result))
        singles.append((name, result if result is not None and result.chirality_ok else None))
    usable = [(n, r) for n, r in singles if r is not None]
    if not usable:
        logger.warning("the bundle with robot pose errors breaks chirality; the bundle tied to the robot is reported")
        return Recommendation(dataclasses.replace(tied, started_from=tied_name), _outcomes(bundles, tied, _rms), check)
    name, single = _lowest(usable, _cost)
    outcomes = _outcomes(singles, single, _cost)
    ml = single
    if EM_ROUNDS > 1:
        ml = bundle_with_robot_errors(data, tracks, single.cam_from_gripper, *noise, em_rounds=EM_ROUNDS)[0]
    if not ml.chirality_ok:
        ml = single
    return Recommendation(dataclasses.replace(ml, started_from=name), outcomes, check, tied)


def _rms(result: RefinedResult) -> float:
    """The key of the two-view and tied comparisons: the RMS, as the tracks a bundle keeps (parallax,
    chirality) depend a little on its start."""
    return result.residual_rms_rad


def _cost(result: RefinedResult) -> float:
    """The key of the corrected bundles' comparison: one point subset and one noise for all starts."""
    return result.cost
