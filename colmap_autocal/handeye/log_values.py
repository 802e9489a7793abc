"""Checked pose values of robot logs: quaternions, 4x4 matrices and numbers, every failure an AutocalError naming file and place.

Units are kept as given; translations beyond ``MAX_TRANSLATION`` are refused as corrupt.
Quaternions whose norm is within ``QUATERNION_NORM_TOL`` of 1 are normalized (logs
print 4-6 decimals); farther ones are errors, as they are not rotations.  Matrices
must have the last row (0, 0, 0, 1) and a rotation block within ``ROTATION_TOL`` of
orthonormal with determinant +1; such a block is projected onto SO(3).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from colmap_autocal.errors import AutocalError

QUATERNION_NORM_TOL = 1e-3
ROTATION_TOL = 1e-3
LAST_ROW_TOL = 1e-9
MAX_TRANSLATION = 1e9  # robot units: beyond any workcell in mm, a corrupt or misparsed value


def check_translation(t: np.ndarray, path: Path, where: str) -> None:
    if not np.all(np.abs(t) <= MAX_TRANSLATION):
        raise AutocalError(
            f"{where}: translation {t.tolist()} is beyond {MAX_TRANSLATION:g} robot units (corrupt or misparsed?)",
            path,
        )


def rotation_from_quaternion(q_wxyz: np.ndarray, path: Path, where: str) -> np.ndarray:
    """R of a unit quaternion (w, x, y, z); small norm errors are normalized (module doc)."""
    norm = float(np.linalg.norm(q_wxyz))
    if not math.isfinite(norm) or abs(norm - 1.0) > QUATERNION_NORM_TOL:
        raise AutocalError(
            f"{where}: quaternion norm is {norm:.6g}, not 1 (tolerance {QUATERNION_NORM_TOL:g}); "
            "is the column order qw,qx,qy,qz?",
            path,
        )
    w, x, y, z = q_wxyz / norm
    return Rotation.from_quat([x, y, z, w]).as_matrix()


def check_transform(matrix: object, path: Path | None, where: str) -> np.ndarray:
    try:
        m = np.asarray(matrix, dtype=float)
    except (TypeError, ValueError, OverflowError):
        raise AutocalError(f"{where}: base_from_gripper is not a 4x4 matrix of numbers", path) from None
    if m.shape != (4, 4):
        raise AutocalError(f"{where}: base_from_gripper has shape {m.shape}, expected 4x4", path)
    if not np.all(np.isfinite(m)):
        raise AutocalError(f"{where}: base_from_gripper holds a non-finite value", path)
    check_translation(m[:3, 3], path, where)
    if np.max(np.abs(m[3] - [0, 0, 0, 1])) > LAST_ROW_TOL:
        raise AutocalError(f"{where}: the last row of base_from_gripper is {m[3].tolist()}, expected [0, 0, 0, 1]", path)
    r = m[:3, :3]
    error = float(np.max(np.abs(r.T @ r - np.eye(3))))
    if error > ROTATION_TOL or np.linalg.det(r) <= 0:
        raise AutocalError(
            f"{where}: the rotation block is not a rotation (|R^T R - I| = {error:.3g}, det = {np.linalg.det(r):.3g}; "
            f"tolerance {ROTATION_TOL:g})",
            path,
        )
    uu, _, vt = np.linalg.svd(r)
    out = m.copy()
    out[:3, :3] = uu @ vt
    return out


def pose(t: Sequence[float], q_wxyz: Sequence[float], path: Path, where: str) -> np.ndarray:
    check_translation(np.asarray(t, float), path, where)
    out = np.eye(4)
    out[:3, :3] = rotation_from_quaternion(np.asarray(q_wxyz, float), path, where)
    out[:3, 3] = t
    return out


def parse_floats(fields: Sequence[str], path: Path, where: str) -> np.ndarray:
    try:
        values = np.array([float(f) for f in fields])
    except ValueError:
        raise AutocalError(f"{where}: malformed row, expected numbers but got {list(fields)}", path) from None
    if not np.all(np.isfinite(values)):
        raise AutocalError(f"{where}: malformed row, non-finite value in {list(fields)}", path)
    return values
