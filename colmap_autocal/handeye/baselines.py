"""Classical hand-eye solvers (OpenCV ``calibrateHandEye``) as the starting point and the comparison.

The model's poses have an unknown scale, which the classical methods cannot take:
the rotation of Tsai-Lenz (which uses the rotations only) is computed first, then
the translation t_X and the model scale lambda together by linear least squares on
(R_A - I) t_X + lambda t_A = R_X t_B (the translation part of A X = X B, Sect. 2).
Every OpenCV method then runs on the model poses rescaled by lambda.  Each result
gets the L-inf epipolar residual of Problem 1 on the search's correspondences.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import cv2
import numpy as np

from colmap_autocal.errors import AutocalError
from colmap_autocal.handeye.geometry import epipolar_terms, residual_and_chirality, transform_from
from colmap_autocal.handeye.motions import HandEyeData

logger = logging.getLogger(__name__)

METHODS = {
    "tsai": cv2.CALIB_HAND_EYE_TSAI,
    "park": cv2.CALIB_HAND_EYE_PARK,
    "horaud": cv2.CALIB_HAND_EYE_HORAUD,
    "andreff": cv2.CALIB_HAND_EYE_ANDREFF,
    "daniilidis": cv2.CALIB_HAND_EYE_DANIILIDIS,
}


@dataclass(frozen=True)
class BaselineResult:
    method: str
    cam_from_gripper: np.ndarray  # (4, 4), robot units
    residual_linf_rad: float  # Problem 1 objective on the search's correspondences
    chirality_ok: bool  # every correspondence in front (weak chirality, geometry.py)
    seconds: float
    model_scale: float = float("nan")  # robot units per model unit the model's poses were rescaled by


def solution_residual(data: HandEyeData, cam_from_gripper: np.ndarray) -> tuple[float, bool]:
    """L-inf epipolar residual of X = cam_from_gripper and whether weak chirality holds for all."""
    r_x, t_x = cam_from_gripper[:3, :3], cam_from_gripper[:3, 3]
    t_prime = -r_x.T @ t_x
    return residual_and_chirality(epipolar_terms(r_x, t_prime, data.rotation_b, data.t_b, data.u, data.v, data.motion))


def translation_and_scale(data: HandEyeData, rotation_x: np.ndarray) -> tuple[np.ndarray, float]:
    """t_X and lambda from (R_A - I) t_X + lambda t_A = R_X t_B, least squares over the motions."""
    rows = [np.column_stack([r_a - np.eye(3), t_a]) for r_a, t_a in zip(data.rotation_a, data.t_a)]
    rhs = [rotation_x @ t_b for t_b in data.t_b]
    solution, *_ = np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)
    return solution[:3], float(solution[3])


def _opencv(method: int, base_from_gripper: np.ndarray, cam_from_world: np.ndarray) -> np.ndarray:
    r_g2b = [m[:3, :3] for m in base_from_gripper]
    t_g2b = [m[:3, 3].reshape(3, 1) for m in base_from_gripper]
    r_t2c = [m[:3, :3] for m in cam_from_world]
    t_t2c = [m[:3, 3].reshape(3, 1) for m in cam_from_world]
    r_c2g, t_c2g = cv2.calibrateHandEye(r_g2b, t_g2b, r_t2c, t_t2c, method=method)
    gripper_from_cam = transform_from(np.asarray(r_c2g, float), np.asarray(t_c2g, float).ravel())
    return np.linalg.inv(gripper_from_cam)


def model_scale(data: HandEyeData) -> float:
    """lambda (robot units per model unit), with the Tsai-Lenz rotation."""
    x = _opencv(METHODS["tsai"], data.base_from_gripper, data.cam_from_world)
    _, scale = translation_and_scale(data, x[:3, :3])
    if not np.isfinite(scale) or scale <= 0:
        raise AutocalError(
            f"the model scale from the robot motions is {scale:.3g} (not positive): the robot log and the model "
            "do not describe the same motions"
        )
    return scale


def opencv_baselines(
    data: HandEyeData, methods: tuple[str, ...] = tuple(METHODS), *, scale: float | None = None
) -> tuple[BaselineResult, ...]:
    """Each OpenCV method on the model rescaled to robot units by ``scale`` (default: :func:`model_scale`),
    with its residual.

    The default scale is solved with t_X from the motions, where a robot's translation errors and a
    capture at one distance from the target make it wrong by percent (issue 10); calibrate.py reruns the
    methods with the scale of the recommended bundle (refine.model_scale_from_centers).
    """
    scale = model_scale(data) if scale is None else float(scale)
    logger.info("model scale: %.6g robot units per model unit", scale)
    scaled = data.cam_from_world.copy()
    scaled[:, :, 3] *= scale
    out = []
    for name in methods:
        start = time.perf_counter()
        try:
            x = _opencv(METHODS[name], data.base_from_gripper, scaled)
        except cv2.error as error:
            logger.warning("OpenCV %s failed: %s", name, error)
            continue
        seconds = time.perf_counter() - start
        if not np.all(np.isfinite(x)):
            logger.warning("OpenCV %s returned a non-finite result", name)
            continue
        residual, chirality_ok = solution_residual(data, x)
        out.append(BaselineResult(name, x, residual, chirality_ok, seconds, scale))
    return tuple(out)
