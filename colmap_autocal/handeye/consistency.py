"""A fast hand-eye residual of robot poses against camera poses, for checking a log rather than calibrating.

The motions are all pairs of poses (an even subset beyond ``MAX_PAIRS``): B =
gripper_p_from_gripper_q, A = cam_p_from_cam_q, with A X = X B.  The rotation of X is
Park and Martin's closed form (alpha_i = R_X beta_i for the rotation vectors, solved
as orthogonal Procrustes), then t_X and the model scale by linear least squares, as
baselines.translation_and_scale.  The residual is dimensionless: the RMS over the
motions of the rotation error angle (rad) and of the translation error divided by
the RMS robot translation, combined as sqrt(rot^2 + trans^2).  It is what the time
offset search minimizes and what tells a log of gripper_from_base (inverted) from one
of base_from_gripper.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

logger = logging.getLogger(__name__)

MAX_PAIRS = 5000  # motions per evaluation (the offset search runs ~120 of them)


def pose_pairs(n: int, max_pairs: int = MAX_PAIRS) -> tuple[np.ndarray, np.ndarray]:
    """(p, q) indices of all pairs p < q, an evenly spread subset when there are more than ``max_pairs``."""
    p, q = np.triu_indices(n, k=1)
    if len(p) > max_pairs:
        keep = np.linspace(0, len(p) - 1, max_pairs).round().astype(int)
        p, q = p[keep], q[keep]
    return p, q


def _homogeneous(cam_from_world: np.ndarray) -> np.ndarray:
    out = np.tile(np.eye(4), (len(cam_from_world), 1, 1))
    out[:, :3, :] = cam_from_world[:, :3, :]
    return out


def park_residual(base_from_gripper: np.ndarray, cam_from_world: np.ndarray) -> float:
    """The residual of the module doc for poses of the same images (cam_from_world (N, 3, 4) or (N, 4, 4))."""
    if len(base_from_gripper) < 3:
        return float("nan")
    p, q = pose_pairs(len(base_from_gripper))
    b = np.linalg.inv(base_from_gripper[p]) @ base_from_gripper[q]
    cams = _homogeneous(cam_from_world)
    a = cams[p] @ np.linalg.inv(cams[q])
    alpha = Rotation.from_matrix(a[:, :3, :3]).as_rotvec()
    beta = Rotation.from_matrix(b[:, :3, :3]).as_rotvec()
    u, _, vt = np.linalg.svd(alpha.T @ beta)  # max sum alpha_i . R beta_i
    r_x = u @ np.diag([1, 1, np.linalg.det(u @ vt)]) @ vt
    # Rotation error of A X = X B: the angle of (R_X R_B R_X^T)^T R_A.
    predicted = r_x @ b[:, :3, :3] @ r_x.T
    rotation_error = Rotation.from_matrix(np.transpose(predicted, (0, 2, 1)) @ a[:, :3, :3]).magnitude()
    lhs = np.concatenate([a[:, :3, :3] - np.eye(3), a[:, :3, 3:]], axis=2).reshape(-1, 4)
    rhs = (b[:, :3, 3] @ r_x.T).reshape(-1)
    solution, *_ = np.linalg.lstsq(lhs, rhs, rcond=None)
    translation_error = np.linalg.norm((lhs @ solution - rhs).reshape(-1, 3), axis=1)
    robot_scale = np.sqrt(np.mean(np.sum(b[:, :3, 3] ** 2, axis=1)))
    relative = translation_error / robot_scale if robot_scale > 0 else np.zeros_like(translation_error)
    return float(np.sqrt(np.mean(rotation_error**2) + np.mean(relative**2)))


@dataclass(frozen=True)
class DirectionCheck:
    """The residual of the log as read (base_from_gripper) and of its inverse (gripper_from_base)."""

    residual: float
    residual_inverted: float

    @property
    def looks_inverted(self) -> bool:
        return self.residual_inverted < self.residual


def check_direction(base_from_gripper: np.ndarray, cam_from_world: np.ndarray, source: object = None) -> DirectionCheck:
    """Compare both readings of the log; warn when the inverse fits the camera motions better."""
    check = DirectionCheck(
        park_residual(base_from_gripper, cam_from_world), park_residual(np.linalg.inv(base_from_gripper), cam_from_world)
    )
    if check.looks_inverted:
        logger.warning(
            "%s: the robot log looks inverted (gripper_from_base): its inverse fits the camera motions better "
            "(residual %.3g against %.3g as read); if so, pass --invert",
            source or "robot log", check.residual_inverted, check.residual,
        )
    return check
