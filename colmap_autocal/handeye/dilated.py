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

import math
import time

import numpy as np

from colmap_autocal.handeye.coupled import coupled_test
from colmap_autocal.handeye.geometry import cube_rotation_radius
from colmap_autocal.handeye.lp import solve_margin_lp
from colmap_autocal.handeye.outcome import NodeOutcome

# The turned pyramids cost a second Algorithm 1 per motion; at a half-side where they refute under
# DILATED_MIN_YIELD of the first DILATED_TRIAL cubes this process tested (robot_arm at 0.098: 20 of 19,544, where
# they tripled the level's time) the rest of that level goes without them.  Speed only: skipping a valid test is valid.
DILATED_TRIAL = 256
DILATED_MIN_YIELD = 0.01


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


def dilated_test(problem, r_a, g, h, psi, pyramids, eps, sigma, rows, rhs, use, counts, outcomes, stats, found, tolerance) -> None:
    """The test of the cubes of a batch still kept (algorithms.FeasibilityProblem ``problem``; the arrays of its
    ``_test``): pyramids of the true t_A (``_select`` without the turn of
    t_A, sigma 0 in its bands and margins; its infeasibility proofs hold for the true t_A too), turned by
    r = sqrt(3) sigma once per motion, as rows on t' beside Problem 5's in one LP."""
    alive = np.array([k for k in range(len(r_a)) if outcomes[k] is None or outcomes[k].feasible], dtype=int)
    tried = problem.dilated_yield.setdefault(float(sigma), [0, 0])
    if len(alive) == 0 or (tried[0] >= DILATED_TRIAL and tried[1] < DILATED_MIN_YIELD * tried[0]):
        return
    tried[0] += len(alive)
    start = time.thread_time()
    n = len(problem.rotation_b)
    dead = np.zeros(len(alive), bool)
    on_t, on_h = [], []
    cones = np.zeros((len(alive), n, 3)), np.full((len(alive), n), -1.0)
    for i in range(n):
        infeasible, normals, use_i, _, region = problem._select(r_a[alive, i], i, 0.0, eps, float(psi[i]))
        dead |= infeasible
        if region is None:
            continue
        faces = np.where(use_i[..., None], normals, 0.0)
        cones[0][:, i], cones[1][:, i] = region[0], region[1]
        turned, valid = dilated_rows(*region, faces, cube_rotation_radius(sigma))  # (A, F + 4, 3) on x = G t' + h
        turned = np.where(valid[:, None, None], turned, np.nan)
        on_t.append(turned @ g[alive, i])
        on_h.append(-np.einsum("afc,ac->af", turned, h[alive, i]))
    on_t = np.concatenate(on_t, axis=1) if on_t else np.zeros((len(alive), 0, 3))
    on_h = np.concatenate(on_h, axis=1) if on_h else np.zeros((len(alive), 0))
    valid = np.isfinite(on_h)
    geometry_seconds = (time.thread_time() - start) / len(alive)
    for a, k in enumerate(alive):
        kept = stats.pop(int(k), (int(counts[k]), False, 0.0, 0.0))
        (count, solved, lp_s, highs_s), (first_lps, coupled_lps, box) = kept[:4], (*kept[4:], 0, 0, None)[:3]
        if dead[a]:
            outcomes[k] = NodeOutcome(False, math.inf, None, count, solved, lp_s + geometry_seconds, highs_s, True,
                                      first_lps, coupled_lps, box)
            tried[1] += 1
            continue
        extra_rows, extra_rhs = on_t[a][valid[a]].reshape(-1, 3), on_h[a][valid[a]].reshape(-1)
        known = found[k]
        if len(extra_rhs) == 0:
            if np.all(np.isfinite(known)):
                stats[int(k)] = (count, solved, lp_s + geometry_seconds, highs_s, first_lps, coupled_lps, box)
            continue
        lp_start = time.thread_time()
        base, base_rhs = np.vstack([rows[k][use[k]], extra_rows]), np.concatenate([rhs[k][use[k]], extra_rhs])
        if np.all(np.isfinite(known)) and np.all(extra_rows @ known - extra_rhs >= 0):
            s, t_prime, own = 0.0, known, 0.0
        else:
            s, t_prime, own = solve_margin_lp(problem.highs(), base, base_rhs)
        if problem.common_turn and s >= -tolerance:
            # coupled.py's LP with these cones around the true t_A (widened by the turn) and the turned rows.
            w = np.einsum("kab,kb->ka", r_a[k][problem.motion], problem.u)
            start_t = t_prime if math.isfinite(s) else np.zeros(3)
            feasible, _, lps, own_c, box_c = coupled_test(
                problem.highs(), r_a[k], g[k], h[k], problem.v, w, problem.motion, pyramids[k], eps, sigma, base,
                base_rhs, start_t, tolerance, None if box is None else box[:6], cone=(cones[0][a], cones[1][a]), own_box=False)
            own, coupled_lps = own + own_c, coupled_lps + lps
            box = box if box_c is None else np.r_[box_c, eps]
            if not feasible:
                s = -math.inf
        seconds = lp_s + geometry_seconds + time.thread_time() - lp_start
        if s < -tolerance:
            outcomes[k] = NodeOutcome(False, math.inf, None, count + len(extra_rhs), True, seconds, highs_s + own,
                                      False, first_lps, coupled_lps, None)
            tried[1] += 1
        elif math.isfinite(s):
            found[k] = t_prime
            stats[int(k)] = (count + len(extra_rhs), True, seconds, highs_s + own, first_lps, coupled_lps, box)
        elif np.all(np.isfinite(known)):
            stats[int(k)] = (count, solved, seconds, highs_s + own, first_lps, coupled_lps, box)
