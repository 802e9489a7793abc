"""Pyramids of the true translation, turned once per motion: rows of a coarse-cube test (ours, beyond Heller et al.).

Problem 4 of Heller, Havlena, Pajdla (PAMI 2016) widens every band by gamma_ij = sqrt(3) sigma +
asin(sin psi / sin phi) (geometry.gamma_bound): the first term is the turn of t_A = R s between the
cube's centre R_c and a rotation R of the cube, the second the turn of the epipolar plane.  The first
is the same rotation Q = R_c R^T (angle <= r = sqrt(3) sigma) for every correspondence of a motion, and
widening each band by it separately loses that: with a narrow fan of epipolar normals (planar targets,
narrow lenses) bands wider than half the fan meet in no pyramid of Sect. 5.2, and at half-side 0.1
Problem 5 prunes nothing.

Here the pyramids are built for the true t_A, from the centre's normals with the bands widened by the
plane's turn only (eps + asin(sin psi / sin phi), and chirality margins by the turn of R_A u only):
t_A lies within eps of its plane, and that plane within the plane turn of the centre's.  A pyramid P
(edges l1..l4, axis m, every edge within rho of m: first_order.pyramid_axis) holds t_A, and the
translation of the centre x = R_c s = Q t_A is within r of it.  Hence, when rho + r < pi/2, with
alpha = rho + r:

* x lies in the circular cone of axis m and half-angle alpha, so |x| <= m . x / cos alpha and, for a
  unit e orthogonal to m, (sin alpha m - cos alpha e) . x >= 0 (a plane tangent to that cone);
* for a face of P with unit inward normal f (f . t_A >= 0, so angle(f, t_A) <= pi/2 and
  angle(f, x) <= pi/2 + r): f . x >= -sin r |x| >= -(sin r / cos alpha) m . x.

Both are homogeneous and linear in x = G t' + h, so they join Problem 5's rows in its LP over t' and
couple the motions through t' as Problem 5 does.  Valid for every rotation of the cube; tested by
sampling in tests/test_handeye_dilated.py.
"""

from __future__ import annotations

import numpy as np


def dilated_rows(axis: np.ndarray, cos_rho: np.ndarray, faces: np.ndarray, turn: float) -> tuple[np.ndarray, np.ndarray]:
    """Rows n (..., F + 4, 3) with n . x >= 0 for every x within ``turn`` (rad) of a direction t that lies within rho
    of the unit ``axis`` (..., 3) and meets f . t >= 0 for the unit inward normals ``faces`` (..., F, 3) (zero rows:
    none; the faces of the motion's pyramids).  Each face is opened by the turn, and four planes tangent to the
    circular cone of half-angle rho + turn are added.  Returns (rows, valid (...)): rows are zero where not
    valid (cos_rho <= 0, or rho + turn >= pi/2, where the cone bounds nothing).
    """
    axis, cos_rho, faces = np.asarray(axis, float), np.asarray(cos_rho, float), np.asarray(faces, float)
    alpha = np.arccos(np.clip(cos_rho, -1.0, 1.0)) + turn
    valid = np.all(np.isfinite(axis), axis=-1) & (cos_rho > 0) & (alpha < np.pi / 2 - 1e-6)
    axis = np.where(valid[..., None], axis, 0.0)
    alpha = np.where(valid, alpha, 0.0)
    open_faces = np.where(valid[..., None, None], faces, 0.0) + (np.sin(turn) / np.cos(alpha))[..., None, None] * axis[..., None, :]
    tangent = tangent_planes(axis, alpha)
    rows = np.concatenate([open_faces, tangent], axis=-2)
    return np.where(valid[..., None, None], rows, 0.0), valid


def tangent_planes(axis: np.ndarray, alpha) -> np.ndarray:
    """Unit inward normals (..., 4, 3) of four planes tangent to the circular cone (axis (..., 3), half-angle alpha (...))."""
    axis = np.asarray(axis, float)
    alpha = np.asarray(alpha, float)
    helper = np.where(np.abs(axis[..., :1]) < 0.9, np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]))
    e1 = np.cross(axis, helper)
    e1 = e1 / np.maximum(np.linalg.norm(e1, axis=-1, keepdims=True), 1e-300)
    e2 = np.cross(axis, e1)
    around = np.stack([e1, -e1, e2, -e2], axis=-2)
    return np.sin(alpha)[..., None, None] * axis[..., None, :] - np.cos(alpha)[..., None, None] * around
