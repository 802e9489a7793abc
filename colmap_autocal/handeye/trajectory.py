"""Timed gripper trajectories (TUM files, ROS bags) and their poses at given times.

A pose between two rows is interpolated: SLERP for the rotation, linear for the
translation.  Which rows may be used is the caller's choice: ``max_gap`` bounds the
distance from the time to each of the two rows (a robot log sampled far more sparsely
than that is not interpolated, its nearest row is used when close enough).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from colmap_autocal.errors import AutocalError


@dataclass(frozen=True)
class Trajectory:
    """base_from_gripper at increasing timestamps (seconds, the log's clock)."""

    stamps: np.ndarray  # (n,)
    base_from_gripper: np.ndarray  # (n, 4, 4)
    where: tuple[str, ...]  # "line 7" or "message 3 of /tf": for messages
    source: Path | None = None

    def __len__(self) -> int:
        return len(self.stamps)


def sorted_trajectory(stamps: np.ndarray, poses: np.ndarray, where: list[str], source: Path | None) -> Trajectory:
    """The rows in time order; two rows at one time are refused (which one holds would be arbitrary)."""
    stamps = np.asarray(stamps, float)
    if not len(stamps):
        raise AutocalError("the trajectory holds no poses", source)
    order = np.argsort(stamps, kind="stable")
    ordered = stamps[order]
    same = np.flatnonzero(np.diff(ordered) == 0)
    if len(same):
        a, b = order[same[0]], order[same[0] + 1]
        raise AutocalError(f"{where[a]} and {where[b]} have the same timestamp {stamps[a]}", source)
    return Trajectory(ordered, np.asarray(poses, float)[order], tuple(where[k] for k in order), source)


def inverted(trajectory: Trajectory) -> Trajectory:
    """The trajectory of the inverse poses (a log of gripper_from_base read as base_from_gripper)."""
    return Trajectory(trajectory.stamps, np.linalg.inv(trajectory.base_from_gripper), trajectory.where, trajectory.source)


def interpolate_poses(
    stamps: np.ndarray, poses: np.ndarray, times: np.ndarray, max_gap: float = np.inf
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(poses (k, 4, 4), valid (k,), nearest row (k,)) at ``times``.

    Inside the span, between rows both within ``max_gap`` of the time: interpolated.
    Else the nearest row when within ``max_gap``; else invalid (identity returned).
    """
    times = np.asarray(times, float)
    n = len(stamps)
    right = np.clip(np.searchsorted(stamps, times), 1, max(n - 1, 1))
    left = right - 1 if n > 1 else np.zeros_like(right)
    right = right if n > 1 else np.zeros_like(right)
    d_left, d_right = np.abs(times - stamps[left]), np.abs(stamps[right] - times)
    nearest = np.where(d_left <= d_right, left, right)
    inside = (stamps[left] <= times) & (times <= stamps[right]) & (d_left <= max_gap) & (d_right <= max_gap) & (right > left)
    near_ok = np.minimum(d_left, d_right) <= max_gap
    out = np.tile(np.eye(4), (len(times), 1, 1))
    out[near_ok] = poses[nearest[near_ok]]
    if np.any(inside):
        a, b = left[inside], right[inside]
        w = (times[inside] - stamps[a]) / (stamps[b] - stamps[a])
        ra, rb = Rotation.from_matrix(poses[a, :3, :3]), Rotation.from_matrix(poses[b, :3, :3])
        step = (ra.inv() * rb).as_rotvec()  # the shorter arc, as SLERP takes it
        out[inside, :3, :3] = (ra * Rotation.from_rotvec(w[:, None] * step)).as_matrix()
        out[inside, :3, 3] = (1 - w[:, None]) * poses[a, :3, 3] + w[:, None] * poses[b, :3, 3]
    return out, inside | near_ok, nearest


def poses_at(trajectory: Trajectory, times: np.ndarray, max_gap: float = np.inf) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`interpolate_poses` on a trajectory."""
    return interpolate_poses(trajectory.stamps, trajectory.base_from_gripper, times, max_gap)
