"""Hand-eye calibration of a metric COLMAP model and a robot log: the stage's one entry point.

The result carries two estimates of X: the certified L-inf optimum of the branch
and bound (``cam_from_gripper``, ``residual_linf_rad``, ``certified``: the
certificate belongs to it) and, in ``refined``, the least-squares refinement of
:mod:`colmap_autocal.handeye.refine` started from it (a bundle adjustment of the
model's tracks with the cameras tied to the robot when the tracks are known, else
a two-view Sampson least squares over the motions), which is the more accurate
estimate under Gaussian noise and the one to use for the robot (no certificate).

Beside them: ``motion_certificate``, a second certified objective for model inputs
(motion_certificate.py: the L-inf rotation residual of A_i X = X B_i over the model's
camera motions, then t_X and the scale for that rotation), whose X is one more start; and
``robot_check`` (pose_refine.py): when the tracks fit materially and significantly worse
with the cameras tied to the robot than with the model's, ``refined`` is the bundle that
also corrects each robot pose, and ``refined_tied`` keeps the tied one.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from colmap_autocal.errors import AutocalError
from colmap_autocal.handeye.baselines import BaselineResult, opencv_baselines, solution_residual
from colmap_autocal.handeye.motion_certificate import MotionCertificate, certify_motions
from colmap_autocal.handeye.motions import MIN_POSES, HandEyeData, bearings, build_handeye_data
from colmap_autocal.handeye.pose_refine import RobotConsistency
from colmap_autocal.handeye.recommend import CERTIFICATES, StartOutcome, recommend
from colmap_autocal.handeye.refine import RefinedResult, Tracks
from colmap_autocal.handeye.robot_log import RobotLog
from colmap_autocal.handeye.search import (
    SIGMA_MIN,
    HandEyeResult,
    certificate_tolerance,
    check_search_options,
    solve_branch_and_bound,
)
from colmap_autocal.io.model import Observations

logger = logging.getLogger(__name__)

DEFAULT_MAX_SECONDS = 300.0  # the search's time limit, as the scene run's handeye_max_seconds
# The scene run's limit on the paper's search when the motion certificate holds: the recommended X can rest on
# that certificate, so a search that has not certified in a minute (issue 10's target on narrow lenses and planar
# targets, met with the axis sets: docs/design.md 5.5) would only delay the answer.
RUN_SEARCH_BUDGET_SECONDS = 60.0


def match_log_to_model(
    log: RobotLog, image_names: tuple[str, ...], *, skip_unknown: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """(log rows, model image indices) of the images present in both.

    A log image that is not among the model's (registered) images is an error
    naming it, unless ``skip_unknown``; fewer than MIN_POSES matches is an error.
    """
    index = {name: k for k, name in enumerate(image_names)}
    unknown = [(name, where) for name, where in zip(log.image_names, log.where) if name not in index]
    if unknown and not skip_unknown:
        listed = ", ".join(f"'{n}' ({w})" for n, w in unknown[:3])
        more = f" and {len(unknown) - 3} more" if len(unknown) > 3 else ""
        raise AutocalError(
            f"{len(unknown)} image(s) of the robot log are not in the model: {listed}{more} "
            "(unregistered or misnamed; --skip-missing ignores them)",
            log.source,
        )
    if unknown:
        logger.warning("%d robot log image(s) are not in the model, e.g. %s", len(unknown), unknown[0][0])
    rows = np.array([k for k, name in enumerate(log.image_names) if name in index], dtype=np.int64)
    images = np.array([index[log.image_names[k]] for k in rows], dtype=np.int64)
    if len(rows) < MIN_POSES:
        raise AutocalError(
            f"only {len(rows)} image(s) have both a robot pose and a model pose; at least {MIN_POSES} are needed",
            log.source,
        )
    return rows, images


@dataclass(frozen=True)
class ModelHandEyeData(HandEyeData):
    """The motions and correspondences of a model, with all its tracks for the bundle refinement."""

    tracks: Tracks | None = None


def tracks_from_observations(K: np.ndarray, obs_pose: np.ndarray, obs_point: np.ndarray, obs_xy: np.ndarray) -> Tracks:
    """Bearings of every observation (pixels through the calibrated camera K[pose])."""
    obs_pose = np.asarray(obs_pose)
    bearing = np.empty((len(obs_pose), 3))
    for p in np.unique(obs_pose):
        rows = obs_pose == p
        bearing[rows] = bearings(np.asarray(K[p], float), np.asarray(obs_xy, float)[rows])
    return Tracks(obs_pose, np.asarray(obs_point), bearing, np.asarray(obs_xy, float), np.asarray(K, float))


def handeye_data_from_model(
    observations: Observations, log: RobotLog, *, skip_unknown: bool = False, **options
) -> ModelHandEyeData:
    """Pair the log's gripper poses with the model's images and build the motions (motions.py) and tracks."""
    rows, images = match_log_to_model(log, observations.image_names, skip_unknown=skip_unknown)
    pose_of_image = np.full(observations.num_images, -1, dtype=np.int64)
    pose_of_image[images] = np.arange(len(images))
    keep = pose_of_image[observations.obs_image] >= 0
    track_args = (
        observations.K[images],
        pose_of_image[observations.obs_image[keep]],
        observations.obs_point[keep],
        observations.obs_xy[keep],
    )
    try:
        data = build_handeye_data(
            log.base_from_gripper[rows],
            observations.cam_from_world[images],
            *track_args,
            pose_names=tuple(observations.image_names[k] for k in images),
            **options,
        )
    except AutocalError as error:  # degenerate motions: the log's poses are what the user can change
        if error.path is not None or log.source is None:
            raise
        raise AutocalError(error.problem, log.source) from None
    fields = {f.name: getattr(data, f.name) for f in dataclasses.fields(data)}
    return ModelHandEyeData(**fields, tracks=tracks_from_observations(*track_args))


@dataclass(frozen=True)
class CalibrationResult(HandEyeResult):
    """The search's result (certified L-inf X) and its least-squares refinement."""

    refined: RefinedResult | None = None  # the recommended X; None when refinement was not asked for
    motion_certificate: MotionCertificate | None = None  # the motions' L-inf certificate (motion_certificate.py)
    robot_check: RobotConsistency | None = None  # are the robot's poses as accurate as the tracks? (pose_refine.py)
    refined_tied: RefinedResult | None = None  # the bundle tied to the robot, when the robot check replaced it
    starts: tuple[StartOutcome, ...] = ()  # where the recommendation's objective led from each start (recommend.py)
    baselines_scale_source: str = ""  # what the OpenCV methods' model scale came from
    search_budget_seconds: float | None = None  # the paper's search's time limit as applied (max_seconds or the budget)

    @property
    def rests_on(self) -> tuple[str, ...]:
        """The certificates ("search", "motion certificate") whose X reached the recommended one."""
        return tuple(s.name for s in self.starts if s.reached and s.name in CERTIFICATES)


def calibrate_hand_eye(
    data: HandEyeData,
    *,
    baselines: bool = False,
    sigma_min: float = SIGMA_MIN,
    workers: int | None = None,
    max_seconds: float | None = DEFAULT_MAX_SECONDS,
    max_nodes: int | None = None,
    refine: bool = True,
    tracks: Tracks | None = None,
    refine_intrinsics: bool = False,
    budget_if_motions_certified: float | None = None,
    on_search_start=None,
    on_search_progress=None,
) -> CalibrationResult:
    """The globally optimal X = cam_from_gripper (robot units), started from the best OpenCV method,
    and (``refine``) the recommended least-squares X in ``refined`` (recommend.py).

    The OpenCV methods and the motions' certificate always run (the best chiral one by
    epipolar residual gives the initial eps_min); ``baselines`` keeps the OpenCV results
    in the returned result, rerun with the model scale of the recommended bundle when there is one
    (``baselines_scale_source`` says which).  ``tracks`` (default: those of a
    :class:`ModelHandEyeData`) enable the bundle refinement; ``refine_intrinsics``
    frees fx, fy, cx, cy in it (worth it when the model's K is doubtful, e.g. from
    self-calibration; it costs accuracy when K is right, most with narrow fields of view).

    The search stops after ``max_seconds`` (default DEFAULT_MAX_SECONDS; None: no
    limit), or after ``budget_if_motions_certified`` when that is smaller and the motion
    certificate holds (the scene run's budget: the recommendation can rest on that certificate),
    and its result is then not certified.  ``workers`` (default: one per
    CPU) is capped at the CPU count.  Bad options are an AutocalError, raised
    before any work.  ``on_search_start(limit_seconds, motion)`` is called just before the search (the CLI
    says how long it may take); ``on_search_progress(state)`` with the search's
    :class:`~colmap_autocal.handeye.search.SearchProgress` as it goes.
    """
    sigma_min, workers = check_search_options(sigma_min, workers, max_seconds)
    classical: tuple[BaselineResult, ...] = ()
    try:
        classical = opencv_baselines(data)
    except AutocalError as error:
        logger.warning("no classical starting point (%s); the search starts from eps = pi/2", error)
    usable = [b for b in classical if b.chirality_ok and math.isfinite(b.residual_linf_rad)]
    candidates = [(b.residual_linf_rad, b.cam_from_gripper) for b in usable]
    motion = None
    try:
        motion = certify_motions(data, certificate_tolerance, max_seconds=max_seconds)
    except AutocalError as error:
        logger.warning("no certificate of the motions (%s)", error)
    else:
        residual, chiral = solution_residual(data, motion.cam_from_gripper)
        if chiral and math.isfinite(residual):
            candidates.append((residual, motion.cam_from_gripper))  # one more start for the search's eps_min
    initial = min(candidates, key=lambda c: c[0])[1] if candidates else None
    budget = max_seconds
    if budget_if_motions_certified is not None and motion is not None and motion.certified:
        budget = budget_if_motions_certified if budget is None else min(budget, budget_if_motions_certified)
    if on_search_start is not None:
        on_search_start(budget, motion)
    result = solve_branch_and_bound(
        data, initial=initial, sigma_min=sigma_min, workers=workers, max_seconds=budget, max_nodes=max_nodes,
        progress=on_search_progress,
    )
    recommendation = None
    if refine:
        starts = [("search", result.cam_from_gripper)] + [(f"opencv {b.method}", b.cam_from_gripper) for b in usable]
        if motion is not None:
            starts.append(("motion certificate", motion.cam_from_gripper))
        tracks = tracks if tracks is not None else getattr(data, "tracks", None)
        recommendation = recommend(data, starts, tracks, refine_intrinsics=refine_intrinsics)
        if recommendation is None:
            logger.warning("no least-squares refinement kept chirality; only the L-inf solution is reported")
        else:
            logger.info("recommended X: %s, from the %s solution; reached from %s", recommendation.refined.residual,
                        recommendation.refined.started_from,
                        ", ".join(s.name for s in recommendation.starts if s.reached))
    scale_source = "motions: Tsai's rotation, then t_X and the scale by least squares (baselines.model_scale)"
    refined = None if recommendation is None else recommendation.refined
    if baselines and refined is not None and refined.model_scale is not None and math.isfinite(refined.model_scale):
        classical = opencv_baselines(data, scale=refined.model_scale)
        scale_source = f"the recommended bundle's cameras ({refined.residual}: refine.model_scale_from_centers)"
    fields = {f.name: getattr(result, f.name) for f in dataclasses.fields(result)}
    fields["baselines"] = classical if baselines else ()
    return CalibrationResult(
        **fields, refined=refined, motion_certificate=motion,
        robot_check=None if recommendation is None else recommendation.check,
        refined_tied=None if recommendation is None else recommendation.tied,
        starts=() if recommendation is None else recommendation.starts,
        baselines_scale_source=scale_source if baselines else "", search_budget_seconds=budget,
    )


def rotation_distance_deg(a: np.ndarray, b: np.ndarray) -> float:
    """The angle (degrees) between the rotations of two transforms (4, 4), from the rotation vector (arccos of
    the trace loses half the digits near 0)."""
    return float(np.degrees(Rotation.from_matrix(a[:3, :3].T @ b[:3, :3]).magnitude()))


def motion_certificate_report(motion: MotionCertificate) -> dict:
    """The ``motion_certificate`` entry: the second certified objective, with its own bounds and scope."""
    r = motion.rotation
    return {
        "objective": "rotation_linf: max over the motions of angle(R_A R_X, R_X R_B), R_A the model's camera motions, "
        "R_B the robot's; then t_X and the model scale minimizing max |(R_A - I) t_X + s t_A - R_X t_B| for that R_X",
        "cam_from_gripper": np.round(motion.cam_from_gripper, 12).tolist(),
        "residual_rad": r.residual_rad,
        "lower_bound_rad": r.lower_bound_rad,
        "gap_rad": r.gap_rad,
        "gap_tolerance_rad": r.tolerance_rad,
        "certified": r.certified,
        "cubes": r.cubes,
        "seconds": r.seconds,
        "rotation_radius_rad": r.radius_rad,  # every R_X with a residual <= residual_rad lies within this angle
        "translation_residual": motion.translation_residual,
        "model_scale": motion.model_scale,
        "unexplained_motions": list(motion.unexplained),  # robot rotation worse than none for every X (checks.py)
        "bound_exceeds_motions": motion.bound_exceeds_motions,
        "scope": "the rotation over all of SO(3); the translation and scale are the exact optimum for that rotation "
        "(stratified, not a joint optimum); not the paper's Problem 1, whose certificate is the top-level one",
    }


def refined_report(refined: RefinedResult) -> dict:
    """The ``refined`` entry of the report: the least-squares X beside the certified one."""
    return {
        "cam_from_gripper": np.round(refined.cam_from_gripper, 12).tolist(),
        "residual": refined.residual,
        "residual_linf_rad": refined.residual_linf_rad,
        "residual_rms_rad": refined.residual_rms_rad,
        "noise_rad": refined.noise_rad,
        "rotation_std_deg": refined.rotation_std_deg,
        "translation_std": refined.translation_std,
        "started_from": refined.started_from,
        "converged": refined.converged,
        "intrinsics_fx_fy_cx_cy": None if refined.intrinsics is None else np.round(refined.intrinsics, 6).tolist(),
        "model_scale": refined.model_scale,
        "certified": False,
        "note": "least-squares refinement of the certified L-inf solution: the recommended estimate under "
        "Gaussian noise; no global-optimality certificate (that belongs to the top-level cam_from_gripper)"
        + ("; it also corrects each robot pose, as the robot check found errors in them (robot_check)"
           if refined.residual == "bundle_robot_errors" else ""),
    }


def robot_check_report(result: CalibrationResult) -> dict:
    """The ``robot_check`` entry: the F-test of the robot's poses and, when it failed, how far the objectives disagree."""
    c = result.robot_check
    out = {"consistent": c.consistent, "statistic": c.statistic, "p_value": c.p_value,
           "bearing_rms_tied_rad": c.rms_tied_rad, "bearing_rms_model_rad": c.rms_free_rad}
    if result.refined_tied is not None and result.refined is not None:
        tied, recommended = result.refined_tied.cam_from_gripper, result.refined.cam_from_gripper
        out["tied_bundle"] = refined_report(result.refined_tied)
        out["objectives_disagree"] = {
            "rotation_deg": rotation_distance_deg(tied, recommended),
            "translation": float(np.linalg.norm(tied[:3, 3] - recommended[:3, 3])),
            "note": "the bundle with the cameras tied to the robot (robot poses exact) and the one correcting the robot "
            "poses give X this far apart; the latter is recommended (refined)",
        }
    return out


def _distance(x: np.ndarray, refined: RefinedResult) -> dict:
    """How far X lies from the recommended one, in degrees / robot units and in its 1-sigma (expected norms)."""
    rotation = rotation_distance_deg(x, refined.cam_from_gripper)
    translation = float(np.linalg.norm(x[:3, 3] - refined.cam_from_gripper[:3, 3]))
    sigma_rotation, sigma_translation = refined.rotation_std_deg * math.sqrt(3), refined.translation_std
    return {"rotation_deg": rotation, "translation": translation,
            "rotation_sigmas": rotation / sigma_rotation if sigma_rotation > 0 else None,
            "translation_sigmas": translation / sigma_translation if sigma_translation > 0 else None}


def recommendation_report(result: CalibrationResult) -> dict:
    """The ``recommendation`` entry: where each start led, the certificates the recommended X rests on, and how
    far the certified objectives' own optima lie from it (they disagree when robot pose errors dominate them)."""
    recommended = result.refined.cam_from_gripper
    own = {"search": result.cam_from_gripper}
    if result.motion_certificate is not None:
        own["motion certificate"] = result.motion_certificate.cam_from_gripper
    return {
        "objective": result.refined.residual,
        "rests_on": list(result.rests_on),
        "starts": [{
            "name": s.name, "reached": s.reached, "cost": s.cost,
            "rotation_deg": None if s.cam_from_gripper is None else rotation_distance_deg(s.cam_from_gripper, recommended),
            "translation": None if s.cam_from_gripper is None
            else float(np.linalg.norm(s.cam_from_gripper[:3, 3] - recommended[:3, 3])),
        } for s in result.starts],
        "certified_optima": {name: _distance(x, result.refined) for name, x in own.items()},
        "note": "rests_on: the certificates whose X the recommendation's objective led to the recommended X; "
        "certified_optima: how far each certified objective's own optimum lies from it, also in its 1-sigma "
        "(many sigma: the objectives disagree)",
    }


def report(result: CalibrationResult, data: HandEyeData, *, model: str | Path | None = None, robot_log: str | Path | None = None) -> dict:
    """The JSON report of the contract in docs/design.md 3.3 (cam_from_gripper, residual_linf_rad, nodes, seconds, certified) and more.

    The contract keys describe the certified L-inf solution; ``refined`` (when the
    result has one) the least-squares refinement.
    """
    out = {
        "cam_from_gripper": np.round(result.cam_from_gripper, 12).tolist(),
        "residual_linf_rad": result.residual_linf_rad,
        "lower_bound_rad": result.lower_bound_rad,
        "gap_rad": result.gap_rad,
        "gap_tolerance_rad": result.gap_tolerance_rad,
        "nodes": result.nodes,
        "seconds": result.seconds,
        "certified": result.certified,
        "stopped_by": result.stopped_by,
        "stop_reason": result.stop_reason,
        "sigma_min": result.sigma_min,
        "initial_residual_rad": result.initial_residual_rad,
        "lps": result.lps,
        "lp_seconds": result.lp_seconds,
        "highs_seconds": result.highs_seconds,
        "workers": result.workers,
        "motions": [
            [str(data.pose_names[p]), str(data.pose_names[q])] if data.pose_names else [int(p), int(q)]
            for p, q in data.pairs
        ],
        "correspondences": data.num_correspondences,
    }
    if result.search_budget_seconds is not None:
        out["search_budget_seconds"] = result.search_budget_seconds
    if result.refined is not None:
        out["refined"] = refined_report(result.refined)
        out["recommendation"] = recommendation_report(result)
    if result.motion_certificate is not None:
        out["motion_certificate"] = motion_certificate_report(result.motion_certificate)
    if result.robot_check is not None:
        out["robot_check"] = robot_check_report(result)
    if model is not None:
        out["model"] = str(model)
    if robot_log is not None:
        out["robot_log"] = str(robot_log)
    if result.baselines:
        out["baselines"] = {
            b.method: {
                "cam_from_gripper": np.round(b.cam_from_gripper, 12).tolist(),
                "residual_linf_rad": b.residual_linf_rad,
                "chirality_ok": b.chirality_ok,
                "model_scale": b.model_scale,
            }
            for b in result.baselines
        }
        out["baselines_scale_source"] = result.baselines_scale_source
    return out
