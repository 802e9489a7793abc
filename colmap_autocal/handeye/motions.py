"""Relative motions and bearing correspondences for hand-eye calibration (Sect. 2).

A motion joins two poses p (first) and q (second) of the gripper:
B = gripper_p_from_gripper_q = (base_from_gripper_p)^-1 base_from_gripper_q from the
robot, and A = cam_p_from_cam_q from the model (its scale is unknown, only its
rotation and the direction of its translation are used in the search).  The
correspondences of a motion are the model's tracks seen in both images: u the
bearing in image q, v in image p (unit vectors K^-1 x, normalized; the pixels x come
undistorted through the model's COLMAP cameras, :func:`colmap_autocal.io.model.undistorted_keypoints`).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from colmap_autocal.errors import AutocalError
from colmap_autocal.handeye.geometry import rotation_angle, vector_from_rotation

logger = logging.getLogger(__name__)

MIN_ROTATION_DEG = 2.0  # motions closer than this to 0 or 180 degrees are dropped
MIN_AXIS_SEPARATION_DEG = 3.0  # all axes within this of one line: degenerate
MIN_PARALLAX_DEG = 3.0  # correspondences with less parallax carry no chirality (geometry.py)
MIN_CORRESPONDENCES = 8  # per motion
MAX_CORRESPONDENCES = 300  # per motion, a random subset beyond (speed)
MIN_POSES = 3


@dataclass(frozen=True)
class HandEyeData:
    """The input of the search: n motions and M correspondences."""

    rotation_b: np.ndarray  # (n, 3, 3) robot motions B_i
    t_b: np.ndarray  # (n, 3) robot units
    rotation_a: np.ndarray  # (n, 3, 3) camera motions A_i from the model
    t_a: np.ndarray  # (n, 3) model units (unknown scale)
    u: np.ndarray  # (M, 3) bearings in the second camera of their motion
    v: np.ndarray  # (M, 3) bearings in the first camera
    motion: np.ndarray  # (M,) motion index of each correspondence
    pairs: np.ndarray  # (n, 2) pose indices (p, q) of each motion
    base_from_gripper: np.ndarray  # (N, 4, 4) the poses used
    cam_from_world: np.ndarray  # (N, 3, 4) the model's poses of the same images
    pose_names: tuple[str, ...] = ()

    @property
    def num_motions(self) -> int:
        return len(self.rotation_b)

    @property
    def num_correspondences(self) -> int:
        return len(self.u)

    @property
    def beta_norm(self) -> np.ndarray:
        """||beta_i||, the rotation angles of the B_i (Problem 4)."""
        return rotation_angle(self.rotation_b)


def bearings(K: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Unit vectors K^-1 (x, y, 1) through a calibrated camera (pixels in COLMAP's convention)."""
    rays = np.column_stack([xy, np.ones(len(xy))]) @ np.linalg.inv(K).T
    return rays / np.linalg.norm(rays, axis=1, keepdims=True)


def relative_robot_motion(base_from_gripper_p: np.ndarray, base_from_gripper_q: np.ndarray) -> np.ndarray:
    """B = gripper_p_from_gripper_q (4x4), so that A X = X B with A = cam_p_from_cam_q."""
    return np.linalg.solve(base_from_gripper_p, base_from_gripper_q)


def relative_camera_motion(cam_from_world_p: np.ndarray, cam_from_world_q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A = cam_p_from_cam_q = C_p C_q^-1 as (R_A, t_A), from two (3, 4) poses."""
    r = cam_from_world_p[:, :3] @ cam_from_world_q[:, :3].T
    return r, cam_from_world_p[:, 3] - r @ cam_from_world_q[:, 3]


def _axis_angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle between rotation axes as lines (sign-free), degrees."""
    return np.degrees(np.arccos(np.clip(np.abs(a @ b), 0.0, 1.0)))


def _usable_correspondences(
    r_a: np.ndarray, t_a: np.ndarray, u: np.ndarray, v: np.ndarray, min_parallax_deg: float
) -> np.ndarray:
    """Points in front of both model cameras with parallax >= min_parallax_deg (weak chirality holds)."""
    w = u @ r_a.T
    parallax = np.degrees(np.arccos(np.clip(np.sum(v * w, axis=1), -1.0, 1.0)))
    # Depths from v d0 - w d1 = t_A, least squares per point.
    vv, ww, vw = 1.0, 1.0, np.sum(v * w, axis=1)
    vt, wt = v @ t_a, w @ t_a
    det = vv * ww - vw * vw
    safe = np.abs(det) > 1e-12
    d0 = np.where(safe, (ww * vt - vw * wt) / np.where(safe, det, 1), -1)
    d1 = np.where(safe, (vw * vt - vv * wt) / np.where(safe, det, 1), -1)
    return safe & (d0 > 0) & (d1 > 0) & (parallax >= min_parallax_deg)


def build_handeye_data(
    base_from_gripper: np.ndarray,
    cam_from_world: np.ndarray,
    K: np.ndarray,
    obs_pose: np.ndarray,
    obs_point: np.ndarray,
    obs_xy: np.ndarray,
    *,
    pose_names: tuple[str, ...] = (),
    max_motions: int | None = None,
    consecutive: bool = False,
    min_rotation_deg: float = MIN_ROTATION_DEG,
    min_axis_separation_deg: float = MIN_AXIS_SEPARATION_DEG,
    min_parallax_deg: float = MIN_PARALLAX_DEG,
    min_correspondences: int = MIN_CORRESPONDENCES,
    max_correspondences: int | None = MAX_CORRESPONDENCES,
    seed: int = 0,
) -> HandEyeData:
    """Motions with well-separated rotation axes and their correspondences.

    ``base_from_gripper`` (N, 4, 4), ``cam_from_world`` (N, 3, 4), ``K`` (N, 3, 3)
    are per pose; observation k is point ``obs_point[k]`` at pixel ``obs_xy[k]`` in
    pose ``obs_pose[k]``.  Candidate motions are all pose pairs (only consecutive
    ones with ``consecutive``) whose robot rotation is at least ``min_rotation_deg``
    from 0 and from 180 degrees and that share ``min_correspondences`` usable tracks.
    From them, up to ``max_motions`` (default N - 1) are picked greedily: first the
    largest rotation, then each time the motion whose axis is farthest from the
    axes already picked.  All axes within ``min_axis_separation_deg`` of one line
    is an error: the rotation about that line and the translation along it are not
    observable.
    """
    if max_correspondences is not None and (
        not isinstance(max_correspondences, (int, np.integer)) or isinstance(max_correspondences, bool) or max_correspondences < 1
    ):
        raise AutocalError(f"max_correspondences must be an integer >= 1 or None (all), got {max_correspondences!r}")
    base_from_gripper = np.asarray(base_from_gripper, float)
    cam_from_world = np.asarray(cam_from_world, float)
    n_poses = len(base_from_gripper)
    if n_poses < MIN_POSES:
        raise AutocalError(f"{n_poses} image(s) have both a robot pose and a model pose; at least {MIN_POSES} are needed")
    if max_motions is None:
        max_motions = n_poses - 1
    rng = np.random.default_rng(seed)
    bearings_all = np.empty((len(obs_xy), 3))
    for p in range(n_poses):
        rows = obs_pose == p
        bearings_all[rows] = bearings(np.asarray(K[p], float), np.asarray(obs_xy, float)[rows])
    point_rows = [dict(zip(obs_point[obs_pose == p].tolist(), np.flatnonzero(obs_pose == p).tolist())) for p in range(n_poses)]

    candidates = []
    dropped_rotation = 0
    angle_mismatch = []
    pairs = [(p, p + 1) for p in range(n_poses - 1)] if consecutive else [(p, q) for p in range(n_poses) for q in range(p + 1, n_poses)]
    for p, q in pairs:
        b = relative_robot_motion(base_from_gripper[p], base_from_gripper[q])
        angle_b = float(np.degrees(rotation_angle(b[:3, :3])))
        if angle_b < min_rotation_deg or angle_b > 180.0 - min_rotation_deg:
            dropped_rotation += 1
            continue
        r_a, t_a = relative_camera_motion(cam_from_world[p], cam_from_world[q])
        angle_mismatch.append(abs(float(np.degrees(rotation_angle(r_a))) - angle_b))
        shared = sorted(set(point_rows[p]) & set(point_rows[q]))
        rows_v = np.array([point_rows[p][k] for k in shared], dtype=np.int64)
        rows_u = np.array([point_rows[q][k] for k in shared], dtype=np.int64)
        if len(shared) == 0:
            continue
        u, v = bearings_all[rows_u], bearings_all[rows_v]
        keep = _usable_correspondences(r_a, t_a, u, v, min_parallax_deg)
        if keep.sum() < min_correspondences:
            continue
        u, v = u[keep], v[keep]
        if max_correspondences is not None and len(u) > max_correspondences:
            pick = np.sort(rng.choice(len(u), size=max_correspondences, replace=False))
            u, v = u[pick], v[pick]
        axis = vector_from_rotation(b[:3, :3])
        candidates.append(dict(pair=(p, q), b=b, r_a=r_a, t_a=t_a, u=u, v=v, angle=angle_b, axis=axis / np.linalg.norm(axis)))
    if dropped_rotation:
        logger.info("dropped %d motion(s) with a rotation within %g degrees of 0 or 180", dropped_rotation, min_rotation_deg)
    if angle_mismatch and np.median(angle_mismatch) > 1.0:
        logger.warning(
            "robot and model rotation angles of the motions differ by %.2f degrees (median): are the log and the "
            "images matched?",
            float(np.median(angle_mismatch)),
        )
    if not candidates:
        raise AutocalError(
            f"no motion has a rotation between {min_rotation_deg:g} and {180 - min_rotation_deg:g} degrees and "
            f"{min_correspondences} shared points with parallax >= {min_parallax_deg:g} degrees"
        )
    axes = np.array([c["axis"] for c in candidates])
    spread = float(np.max(_axis_angle_deg(axes, axes.T))) if len(axes) > 1 else 0.0
    if spread < min_axis_separation_deg:
        raise AutocalError(
            f"all {len(candidates)} usable robot motions rotate about parallel axes (spread {spread:.2f} degrees < "
            f"{min_axis_separation_deg:g}): the hand-eye rotation about that axis and the translation along it are not "
            "observable; move the gripper about at least two different axes"
        )

    chosen = [int(np.argmax([c["angle"] for c in candidates]))]
    while len(chosen) < min(max_motions, len(candidates)):
        rest = [k for k in range(len(candidates)) if k not in chosen]
        separation = np.min(_axis_angle_deg(axes[rest], axes[chosen].T), axis=1)
        sizes = np.array([len(candidates[k]["u"]) for k in rest])
        chosen.append(rest[int(np.lexsort((-sizes, -np.round(separation, 6)))[0])])
    chosen.sort()
    picked = [candidates[k] for k in chosen]
    logger.info(
        "%d motion(s) of %d candidates, %d correspondences, axis spread %.1f degrees",
        len(picked),
        len(candidates),
        sum(len(c["u"]) for c in picked),
        spread,
    )
    return HandEyeData(
        rotation_b=np.array([c["b"][:3, :3] for c in picked]),
        t_b=np.array([c["b"][:3, 3] for c in picked]),
        rotation_a=np.array([c["r_a"] for c in picked]),
        t_a=np.array([c["t_a"] for c in picked]),
        u=np.concatenate([c["u"] for c in picked]),
        v=np.concatenate([c["v"] for c in picked]),
        motion=np.concatenate([np.full(len(c["u"]), i) for i, c in enumerate(picked)]),
        pairs=np.array([c["pair"] for c in picked], dtype=np.int64),
        base_from_gripper=base_from_gripper,
        cam_from_world=cam_from_world,
        pose_names=tuple(pose_names),
    )
