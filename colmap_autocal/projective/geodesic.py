"""Geodesic acceleration of a Levenberg-Marquardt step (Transtrum & Sethna 2012), for projective/bundle.py.

M. K. Transtrum and J. P. Sethna, "Improvements to the Levenberg-Marquardt algorithm for
nonlinear least-squares minimization", arXiv:1201.5885 (2012).  Where the cost's valley is
curved (a long orbit's soft modes, seen through the sphere charts and the perspective
division) the straight LM step leaves the valley, the damping stays up and the steps creep;
the second-order path v + a / 2 follows it.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from colmap_autocal.projective.schur import CAMERA_DOF

# The finite-difference step h, relative to the LM step, and the largest 2 ||a|| / ||v||
# accepted: the paper's recommended 0.1 and 0.75.
GEODESIC_STEP = 0.1
GEODESIC_MAX_RATIO = 0.75


def geodesic_acceleration(
    residuals_at: Callable[[np.ndarray, np.ndarray], np.ndarray],
    gradient: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]],
    solve: Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]],
    r: np.ndarray,
    Jc: np.ndarray,
    Jp: np.ndarray,
    velocity: tuple[np.ndarray, np.ndarray],
    obs_image: np.ndarray,
    obs_point: np.ndarray,
    scale: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """The second-order correction a of the LM step v (Transtrum & Sethna 2012).

    a = -(J^T J + damping D)^-1 J^T r_vv, r_vv the residuals' second directional derivative
    along v, by the finite difference (2 / h) ((r(h v) - r) / h - J v) (theirs); the
    step is then v + a / 2, the second-order path along the curved valley.  ``solve`` applies
    the damped system already factored for v, so a costs one residual evaluation and one
    back-substitution.  Zero when 2 ||a|| / ||v|| (scaled by ``scale``, the square roots of the
    normal equations' diagonal) exceeds GEODESIC_MAX_RATIO: the quadratic path is then no
    better than the straight one.  r (k, 2), Jc (k, 2, 11), Jp (k, 2, 3) as in the normal
    equations (weighted for the robust loss); ``residuals_at`` gives them at a chart step.
    """
    d_cam, d_pt = velocity
    m = len(d_cam) // CAMERA_DOF + 1
    full_cam = np.vstack([np.zeros((1, CAMERA_DOF)), d_cam.reshape(m - 1, CAMERA_DOF)])
    Jv = np.einsum("kij,kj->ki", Jc, full_cam[obs_image]) + np.einsum("kij,kj->ki", Jp, d_pt[obs_point])
    h = GEODESIC_STEP
    r_vv = (2.0 / h) * ((residuals_at(h * d_cam, h * d_pt) - r) / h - Jv)
    zero = np.zeros_like(d_cam), np.zeros_like(d_pt)
    if not np.all(np.isfinite(r_vv)):
        return zero
    a_cam, a_pt = solve(*gradient(r_vv))
    v_norm = np.linalg.norm(scale * np.concatenate([d_cam, d_pt.ravel()]))
    a_norm = np.linalg.norm(scale * np.concatenate([a_cam, a_pt.ravel()]))
    return (a_cam, a_pt) if 2.0 * a_norm <= GEODESIC_MAX_RATIO * v_norm else zero

