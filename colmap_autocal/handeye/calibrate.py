"""Hand-eye calibration of a metric COLMAP model and a robot log: the stage's one entry point."""

from __future__ import annotations

import dataclasses
import logging
import math
from pathlib import Path

import numpy as np

from colmap_autocal.errors import AutocalError
from colmap_autocal.handeye.baselines import BaselineResult, opencv_baselines
from colmap_autocal.handeye.bnb import SIGMA_MIN, HandEyeResult, solve_branch_and_bound
from colmap_autocal.handeye.motions import MIN_POSES, HandEyeData, build_handeye_data
from colmap_autocal.handeye.robot_log import RobotLog
from colmap_autocal.observations import Observations

logger = logging.getLogger(__name__)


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


def handeye_data_from_model(
    observations: Observations, log: RobotLog, *, skip_unknown: bool = False, **options
) -> HandEyeData:
    """Pair the log's gripper poses with the model's images and build the motions (motions.py)."""
    rows, images = match_log_to_model(log, observations.image_names, skip_unknown=skip_unknown)
    pose_of_image = np.full(observations.num_images, -1, dtype=np.int64)
    pose_of_image[images] = np.arange(len(images))
    keep = pose_of_image[observations.obs_image] >= 0
    return build_handeye_data(
        log.base_from_gripper[rows],
        observations.cam_from_world[images],
        observations.K[images],
        pose_of_image[observations.obs_image[keep]],
        observations.obs_point[keep],
        observations.obs_xy[keep],
        pose_names=tuple(observations.image_names[k] for k in images),
        **options,
    )


def calibrate_hand_eye(
    data: HandEyeData,
    *,
    baselines: bool = False,
    sigma_min: float = SIGMA_MIN,
    workers: int | None = None,
    max_seconds: float | None = None,
    max_nodes: int | None = None,
) -> HandEyeResult:
    """The globally optimal X = cam_from_gripper (robot units), started from the best OpenCV method.

    The OpenCV methods always run (they give the initial eps_min); ``baselines``
    keeps their results in the returned :class:`HandEyeResult`.
    """
    classical: tuple[BaselineResult, ...] = ()
    try:
        classical = opencv_baselines(data)
    except AutocalError as error:
        logger.warning("no classical starting point (%s); the search starts from eps = pi/2", error)
    usable = [b for b in classical if b.chirality_ok and math.isfinite(b.residual_linf_rad)]
    initial = min(usable, key=lambda b: b.residual_linf_rad).cam_from_gripper if usable else None
    result = solve_branch_and_bound(
        data, initial=initial, sigma_min=sigma_min, workers=workers, max_seconds=max_seconds, max_nodes=max_nodes
    )
    return dataclasses.replace(result, baselines=classical if baselines else ())


def report(result: HandEyeResult, data: HandEyeData, *, model: str | Path | None = None, robot_log: str | Path | None = None) -> dict:
    """The JSON report of the DESIGN contract (cam_from_gripper, residual_linf_rad, nodes, seconds, certified) and more."""
    out = {
        "cam_from_gripper": np.round(result.cam_from_gripper, 12).tolist(),
        "residual_linf_rad": result.residual_linf_rad,
        "lower_bound_rad": result.lower_bound_rad,
        "gap_rad": result.gap_rad,
        "nodes": result.nodes,
        "seconds": result.seconds,
        "certified": result.certified,
        "stopped_by": result.stopped_by,
        "sigma_min": result.sigma_min,
        "initial_residual_rad": result.initial_residual_rad,
        "lps": result.lps,
        "lp_seconds": result.lp_seconds,
        "highs_seconds": result.highs_seconds,
        "workers": result.workers,
        "motions": [list(map(str, (data.pose_names[p], data.pose_names[q]))) if data.pose_names else [int(p), int(q)] for p, q in data.pairs],
        "correspondences": data.num_correspondences,
    }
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
            }
            for b in result.baselines
        }
    return out
