"""Globally optimal hand-eye calibration by branch and bound over rotations (Sects. 4-6).

The search (Algorithm 3) subdivides the cube [-pi, pi]^3 of rotation vectors
breadth first.  A cube D of half-side sigma is kept when the LP of Problem 5 is
feasible for the current best residual eps_min; the cone intersections of
Sect. 5.2 are built for the rotation at the centre with the widened bands
eps_min + gamma_ij (gamma from :func:`geometry.gamma_bound`, our derivation), the
constraints selected and pre-tested in 2D as in Algorithm 1.  A feasible LP's t'
is refined by Problem 6 and gives a candidate solution (Algorithm 2).  The search
stops when the cubes reach sigma_min; a bisection on eps over the surviving cubes
then gives a certified lower bound of the optimum.

The problem solved is Problem 1 restricted to weak chirality (geometry.py): every
correspondence has t_A . (v - R_A u) >= 0.  It is what selects one pyramid of
the two of Sect. 5.2; a pair whose pyramid cannot be told apart from its mirror
image over the whole cube gives no constraint.

Feasibility tests run in worker processes, which get the data once (initializer)
and then only batches of cube centres.
"""

from __future__ import annotations

import logging
import math
import os
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass, field

import highspy
import numpy as np

from colmap_autocal.handeye.geometry import (
    chirality_margin,
    cube_meets_ball,
    cube_rotation_radius,
    epipolar_residuals,
    gamma_bound,
    motion_axis_perturbation,
    rotation_from_vector,
    subdivide,
    transform_from,
    weak_chirality,
)
from colmap_autocal.handeye.motions import HandEyeData

logger = logging.getLogger(__name__)

SIGMA_MIN = 5e-4  # half-side; the paper's stopping criterion 2 sigma_min = 0.001 rad (Sect. 7)
MAX_CONSTRAINTS = 20  # s of Algorithm 1 (the paper's value)
CANDIDATE_FACTOR = 2  # pairs examined per motion: up to this times MAX_CONSTRAINTS
LP_TOLERANCE = 1e-9  # margin (normalized translation units) below which an LP counts as infeasible
REFINE_ITERATIONS = 8  # Levenberg-Marquardt steps of Problem 6
REFINE_FACTOR = 2.0  # Problem 6 runs from starting points with a residual below this times eps_min
LOWER_BOUND_STEPS = 12  # bisection steps on eps for the certificate


@dataclass(frozen=True)
class NodeOutcome:
    feasible: bool
    residual: float  # L-inf residual of the candidate (inf when there is none)
    t_prime: np.ndarray | None  # candidate t' (normalized units)
    constraints: int  # rows of the LP (0: no constraint, feasible by default)
    lp_solved: bool  # False when the cube's hint already satisfied the constraints
    lp_seconds: float  # wall time of building and solving the LP
    highs_seconds: float  # HiGHS's own run time
    pretest_rejected: bool  # infeasibility decided before any LP (2D pre-test or chirality)


@dataclass(frozen=True)
class LevelStats:
    sigma: float
    cubes: int
    feasible: int
    lps: int
    pretest_rejected: int
    eps_after: float


@dataclass(frozen=True)
class HandEyeResult:
    """Result of the search; translations in robot units."""

    cam_from_gripper: np.ndarray  # (4, 4) X
    residual_linf_rad: float  # Problem 1 objective at X
    lower_bound_rad: float  # certified: no rotation has a residual below this (0 when not computed)
    nodes: int  # cubes processed
    seconds: float
    certified: bool  # the search reached sigma_min without hitting a limit
    stopped_by: str  # "sigma_min", "no_cube_left", "node_limit", "time_limit"
    sigma_min: float
    initial_residual_rad: float  # eps_min the search started from (the start after its local descent)
    lps: int
    lp_seconds: float  # total wall time in the LPs (building + solving)
    highs_seconds: float  # of which inside HiGHS
    workers: int
    levels: tuple[LevelStats, ...] = ()
    baselines: tuple = field(default=())  # BaselineResult, when asked

    @property
    def gap_rad(self) -> float:
        return self.residual_linf_rad - self.lower_bound_rad


class FeasibilityProblem:
    """Problem 5 and 6 for the data of one calibration; picklable, sent once to each worker."""

    def __init__(self, data: HandEyeData, max_constraints: int = MAX_CONSTRAINTS) -> None:
        order = np.argsort(data.motion, kind="stable")
        self.unit = float(np.median(np.linalg.norm(data.t_b, axis=1))) or 1.0
        self.rotation_b = np.asarray(data.rotation_b, float)
        self.t_b = np.asarray(data.t_b, float) / self.unit
        self.beta = np.asarray(data.beta_norm, float)
        self.u = np.asarray(data.u, float)[order]
        self.v = np.asarray(data.v, float)[order]
        self.motion = np.asarray(data.motion)[order]
        self.bounds = np.searchsorted(self.motion, np.arange(len(self.rotation_b) + 1))
        self.max_constraints = max_constraints
        self._highs: highspy.Highs | None = None

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_highs"] = None
        return state

    # -- residuals -------------------------------------------------------------------------

    def residuals(self, rotation_x: np.ndarray, t_prime: np.ndarray) -> tuple[float, bool]:
        """L-inf residual and weak chirality at (R_X, t'), t' in normalized units."""
        args = (rotation_x, t_prime, self.rotation_b, self.t_b, self.u, self.v, self.motion)
        return float(np.max(epipolar_residuals(*args))), bool(np.all(weak_chirality(*args) >= 0))

    # -- Problem 6 -------------------------------------------------------------------------

    def refine(self, g: np.ndarray, h: np.ndarray, c_hat: np.ndarray, t_prime: np.ndarray) -> np.ndarray:
        """Problem 6 for K cubes at once: min over t' of sum asin(c_hat . t_hat)^2 at each centre rotation.

        Levenberg-Marquardt with one damping per cube; t_A_i = G_i t' + h_i with
        G_i = R_bar (R_B_i - I), h_i = R_bar t_B_i.  Shapes: g (K, n, 3, 3),
        h (K, n, 3), c_hat (K, M, 3), t_prime (K, 3).
        """
        starts = self.bounds[:-1]

        def evaluate(tp: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
            t = (np.einsum("knij,kj->kni", g, tp) + h)[:, self.motion]
            norm = np.linalg.norm(t, axis=2, keepdims=True)
            t_hat = t / np.maximum(norm, 1e-300)
            s = np.clip(np.sum(c_hat * t_hat, axis=2), -1 + 1e-12, 1 - 1e-12)
            r = np.arcsin(s)
            return r, t_hat, norm[..., 0] * np.sqrt(1 - s * s), np.sum(r * r, axis=1)

        damping = np.full(len(t_prime), 1e-3)
        r, t_hat, scale, cost = evaluate(t_prime)
        active = np.ones(len(t_prime), bool)
        for _ in range(REFINE_ITERATIONS):
            grad_t = (c_hat - np.sum(c_hat * t_hat, axis=2, keepdims=True) * t_hat) / np.maximum(scale, 1e-300)[..., None]
            # J^T J and J^T r summed per motion first: J_m = grad_t_m^T G_i(m).
            outer = np.add.reduceat(grad_t[..., :, None] * grad_t[..., None, :], starts, axis=1)  # (K, n, 3, 3)
            gr = np.add.reduceat(grad_t * r[..., None], starts, axis=1)  # (K, n, 3)
            jtj = np.einsum("knai,knab,knbj->kij", g, outer, g)
            jtr = np.einsum("knai,kna->ki", g, gr)
            diag = np.einsum("kii->ki", jtj) + 1e-12
            system = jtj + damping[:, None, None] * np.einsum("ki,ij->kij", diag, np.eye(3))
            step = -np.linalg.solve(system, jtr[..., None])[..., 0]
            r_new, t_hat_new, scale_new, cost_new = evaluate(t_prime + step)
            better = active & (cost_new < cost)
            t_prime = np.where(better[:, None], t_prime + step, t_prime)
            r = np.where(better[:, None], r_new, r)
            t_hat = np.where(better[:, None, None], t_hat_new, t_hat)
            scale = np.where(better[:, None], scale_new, scale)
            active &= ~better | (cost - cost_new > 1e-10 * cost)
            cost = np.where(better, cost_new, cost)
            damping = np.where(better, np.maximum(damping / 10, 1e-9), damping * 10)
            active &= damping < 1e8
            if not np.any(active):
                break
        return t_prime

    # -- Problem 5 -------------------------------------------------------------------------

    def _solve_lp(self, rows: np.ndarray, rhs: np.ndarray) -> tuple[float, np.ndarray, float]:
        """max s subject to rows t' - s >= rhs, s <= 1; returns (s, t', HiGHS seconds)."""
        if self._highs is None:
            self._highs = highspy.Highs()
            self._highs.setOptionValue("output_flag", False)
            self._highs.setOptionValue("presolve", "off")
            self._highs.setOptionValue("simplex_strategy", 4)  # primal simplex: fastest on these 4-column LPs
        highs = self._highs
        inf = highspy.kHighsInf
        m = len(rows)
        lp = highspy.HighsLp()
        lp.num_col_, lp.num_row_ = 4, m
        lp.col_cost_ = np.array([0.0, 0.0, 0.0, -1.0])
        lp.col_lower_ = np.full(4, -inf)
        lp.col_upper_ = np.array([inf, inf, inf, 1.0])
        lp.row_lower_ = rhs
        lp.row_upper_ = np.full(m, inf)
        lp.a_matrix_.format_ = highspy.MatrixFormat.kColwise
        lp.a_matrix_.start_ = np.arange(0, 4 * m + 1, m, dtype=np.int32)
        lp.a_matrix_.index_ = np.tile(np.arange(m, dtype=np.int32), 4)
        lp.a_matrix_.value_ = np.column_stack([rows, -np.ones(m)]).T.ravel()
        highs.clearModel()
        highs.passModel(lp)
        before = highs.getRunTime()
        highs.run()
        own = highs.getRunTime() - before
        if highs.getModelStatus() != highspy.HighsModelStatus.kOptimal:
            # Never prune on a solver failure: report the cube feasible without a candidate.
            return math.inf, np.zeros(3), own
        x = np.array(highs.getSolution().col_value)
        return float(x[3]), x[:3], own

    def test(self, center: np.ndarray, sigma: float, eps: float, hint: np.ndarray | None = None) -> NodeOutcome:
        """Algorithm 2 for one cube of half-side sigma around ``center`` at eps_min = eps."""
        hints = None if hint is None else np.asarray(hint, float)[None]
        return self.test_batch(np.asarray(center, float)[None], sigma, eps, hints)[0]

    def test_batch(
        self, centers: np.ndarray, sigma: float, eps: float, hints: np.ndarray | None = None
    ) -> list[NodeOutcome]:
        """Algorithm 2 for K cubes of half-side sigma at eps_min = eps, vectorized over the cubes.

        ``hints`` (K, 3), NaN for none: a t' per cube (the parent's solution); when it
        satisfies the cube's constraints the LP is feasible and is not solved.
        """
        k_cubes = len(centers)
        no_incumbent = eps >= np.pi / 2
        if cube_rotation_radius(sigma) + eps >= np.pi / 2 and not no_incumbent:
            return [NodeOutcome(True, math.inf, None, 0, False, 0.0, 0.0, False)] * k_cubes  # every band is the sphere
        r_bar = rotation_from_vector(centers).reshape(k_cubes, 3, 3)
        g = r_bar[:, None] @ (self.rotation_b - np.eye(3))[None]  # (K, n, 3, 3)
        h = np.einsum("kij,nj->kni", r_bar, self.t_b)  # (K, n, 3)
        psi = motion_axis_perturbation(self.beta, sigma)
        if no_incumbent:
            # Nothing can be pruned yet; every cube proposes a candidate from its centre.
            t_ls = self._least_squares_t(r_bar, g, h)
            return self._candidates(r_bar, g, h, np.arange(k_cubes), t_ls, [(0, False, 0.0, 0.0)] * k_cubes)

        rejected = np.zeros(k_cubes, bool)
        rows: list[list[np.ndarray]] = [[] for _ in range(k_cubes)]
        rhs: list[list[np.ndarray]] = [[] for _ in range(k_cubes)]
        # Motions with small rotations have the tightest bands: they reject cubes first, and
        # cubes already proven infeasible skip the remaining motions.
        for i in np.argsort(self.beta, kind="stable"):
            alive = np.flatnonzero(~rejected)
            if len(alive) == 0:
                break
            sl = slice(self.bounds[i], self.bounds[i + 1])
            c_hat, b, phi = self._center_geometry(r_bar[alive], i)
            delta = eps + gamma_bound(phi, np.full(phi.shape, self.beta[i]), sigma)
            usable = (psi[i] < phi) & (psi[i] < np.pi - phi) & (delta < np.pi / 2)
            margin = chirality_margin(sigma, psi[i], np.linalg.norm(b, axis=2))
            verdict, normals, keep = self._select(c_hat, delta, b, margin, usable)
            rejected[alive[verdict]] = True
            if normals is None:
                continue
            row = normals @ g[alive, i]
            value = -(normals @ h[alive, i][..., None])[..., 0]
            for n in np.flatnonzero(keep.any(axis=1) & ~verdict):
                rows[alive[n]].append(row[n][keep[n]])
                rhs[alive[n]].append(value[n][keep[n]])

        outcomes: list[NodeOutcome | None] = [None] * k_cubes
        lp_feasible, lp_t = [], []
        for k in range(k_cubes):
            if rejected[k]:
                outcomes[k] = NodeOutcome(False, math.inf, None, 0, False, 0.0, 0.0, True)
                continue
            if not rows[k]:
                outcomes[k] = NodeOutcome(True, math.inf, None, 0, False, 0.0, 0.0, False)
                continue
            a, r_hs = np.concatenate(rows[k]), np.concatenate(rhs[k])
            if hints is not None and np.all(np.isfinite(hints[k])) and np.min(a @ hints[k] - r_hs) >= 0:
                outcomes[k] = (len(a), False, 0.0, 0.0)
                lp_feasible.append(k)
                lp_t.append(hints[k])
                continue
            start = time.perf_counter()
            s, t_prime, own = self._solve_lp(a, r_hs)
            seconds = time.perf_counter() - start
            if s < -LP_TOLERANCE:
                outcomes[k] = NodeOutcome(False, math.inf, None, len(a), True, seconds, own, False)
            elif not math.isfinite(s):
                outcomes[k] = NodeOutcome(True, math.inf, None, len(a), True, seconds, own, False)
            else:
                outcomes[k] = (len(a), True, seconds, own)  # completed below
                lp_feasible.append(k)
                lp_t.append(t_prime)
        if lp_feasible:
            stats = [outcomes[k] for k in lp_feasible]
            for k, outcome in zip(lp_feasible, self._candidates(r_bar, g, h, np.array(lp_feasible), np.array(lp_t), stats, eps)):
                outcomes[k] = outcome
        return outcomes

    def _least_squares_t(self, r_bar: np.ndarray, g: np.ndarray, h: np.ndarray) -> np.ndarray:
        """t' minimizing sum (c_hat . t_A)^2 at each centre rotation (linearized epipolar constraint)."""
        normal = np.zeros((len(r_bar), 3, 3))
        rhs = np.zeros((len(r_bar), 3))
        for i in range(len(self.rotation_b)):
            c_hat = self._center_geometry(r_bar, i)[0]
            a = c_hat @ g[:, i]  # rows c^T G_i
            value = -(c_hat @ h[:, i][..., None])[..., 0]
            normal += a.transpose(0, 2, 1) @ a
            rhs += (a.transpose(0, 2, 1) @ value[..., None])[..., 0]
        return np.linalg.solve(normal + 1e-12 * np.eye(3), rhs[..., None])[..., 0]

    def _candidates(
        self,
        r_bar: np.ndarray,
        g: np.ndarray,
        h: np.ndarray,
        idx: np.ndarray,
        t_lp: np.ndarray,
        stats: list,
        eps: float = math.inf,
    ) -> list[NodeOutcome]:
        """Feasible cubes ``idx`` with a starting t' each: Problem 6 from it; the better chiral one is the
        candidate.  ``stats`` holds (constraints, lp_solved, lp_seconds, highs_seconds) per cube.

        Problem 6 only serves the upper bound (Sect. 6), never the pruning: it is run where
        the starting point's residual is below REFINE_FACTOR * eps_min, as far-off
        centres of large cubes cannot beat eps_min and dominated the run time.
        """
        parts = [self._center_geometry(r_bar[idx], i) for i in range(len(self.rotation_b))]
        c_hat = np.concatenate([p[0] for p in parts], axis=1)
        b = np.concatenate([p[1] for p in parts], axis=1)
        res_lp, chi_lp = self._center_residual(g[idx], h[idx], c_hat, b, t_lp)
        res_lp = np.where(chi_lp, res_lp, math.inf)
        t_ref, res_ref = t_lp.copy(), np.full(len(idx), math.inf)
        near = np.flatnonzero(np.minimum(res_lp, np.pi / 2) < REFINE_FACTOR * eps)
        if len(near):
            t_ref[near] = self.refine(g[idx[near]], h[idx[near]], c_hat[near], t_lp[near])
            res_near, chi_near = self._center_residual(g[idx[near]], h[idx[near]], c_hat[near], b[near], t_ref[near])
            res_ref[near] = np.where(chi_near, res_near, math.inf)
        out = []
        for n, stat in enumerate(stats):
            if res_ref[n] <= res_lp[n] and math.isfinite(res_ref[n]):
                out.append(NodeOutcome(True, float(res_ref[n]), t_ref[n], *stat, False))
            elif math.isfinite(res_lp[n]):
                out.append(NodeOutcome(True, float(res_lp[n]), t_lp[n], *stat, False))
            else:
                out.append(NodeOutcome(True, math.inf, t_lp[n], *stat, False))
        return out

    def _center_geometry(self, r_bar: np.ndarray, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """For motion i at K centre rotations: unit epipolar normals c_hat, v - w and phi = angle(v, w).

        w = R_bar R_B R_bar^T u, computed without forming R_A per correspondence.
        """
        sl = slice(self.bounds[i], self.bounds[i + 1])
        w = ((self.u[sl][None] @ r_bar) @ self.rotation_b[i].T) @ r_bar.transpose(0, 2, 1)
        v = self.v[sl][None]
        c = np.cross(v, w)
        sin_phi = np.linalg.norm(c, axis=2)
        phi = np.arctan2(sin_phi, np.sum(v * w, axis=2))
        return c / np.maximum(sin_phi, 1e-300)[..., None], v - w, phi

    def _center_residual(
        self, g: np.ndarray, h: np.ndarray, c_hat: np.ndarray, b: np.ndarray, t_prime: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """L-inf residual and weak chirality at the centre rotations, for K cubes."""
        t = (np.einsum("knij,kj->kni", g, t_prime) + h)[:, self.motion]
        norm = np.maximum(np.linalg.norm(t, axis=2), 1e-300)
        residual = np.max(np.arcsin(np.clip(np.abs(np.sum(c_hat * t, axis=2)) / norm, 0, 1)), axis=1)
        return residual, np.all(np.sum(t * b, axis=2) >= 0, axis=1)

    def _select(
        self, c_hat: np.ndarray, delta: np.ndarray, b: np.ndarray, margin: np.ndarray, usable: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
        """Algorithm 1 for one motion and K cubes (arrays (K, m, ...)).

        Returns (infeasible (K,), face normals (K, F, 3) or None, which faces to use (K, F)).
        The base j has the widest aperture; pairs (j, k) meeting Inequalities 2 and 3 are
        taken by increasing |c_j . c_k|; a pair counts when its pyramid lies robustly on the
        positive side of v_j - w_j over the whole cube (then the mirror pyramid is excluded
        by the chirality of j), up to ``max_constraints`` pairs.  A pair whose pyramid is
        robustly on the negative side of v_k - w_k proves infeasibility, and so does an empty
        intersection of the pyramids' projections onto the base plane (the 2D pre-test).
        """
        k_cubes, m = usable.shape
        none = (np.zeros(k_cubes, bool), None, np.zeros((k_cubes, 0), bool))
        if m < 2:
            return none
        ar = np.arange(k_cubes)
        dl = np.where(usable, delta, np.inf)
        j = np.argmin(dl, axis=1)
        has_base = np.sum(usable, axis=1) >= 2
        cj, dj, bj, mj = c_hat[ar, j], dl[ar, j], b[ar, j], margin[ar, j]
        cos = (c_hat @ cj[:, :, None])[..., 0]
        theta = np.arccos(np.clip(cos, -1.0, 1.0))
        # Inequalities 2 and 3: both pairs of nappes intersect.
        meet = usable & has_base[:, None] & (theta > dj[:, None] + dl) & (theta < np.pi - dj[:, None] - dl)
        meet[ar, j] = False
        if not np.any(meet):
            return none
        order = np.argsort(np.where(meet, np.abs(cos), np.inf), axis=1, kind="stable")
        # Only the first candidates can be among the max_constraints pairs taken (fewer
        # candidates is still a valid relaxation); CANDIDATE_FACTOR bounds the work per cube.
        width = min(int(np.max(np.sum(meet, axis=1))), CANDIDATE_FACTOR * self.max_constraints)
        order = order[:, :width]
        take = lambda a: np.take_along_axis(a, order, axis=1)  # noqa: E731
        meet, cos, dk, mk = take(meet), take(cos), take(np.where(usable, delta, 0.0)), take(margin)
        ck = np.take_along_axis(c_hat, order[..., None], axis=1)
        bk = np.take_along_axis(b, order[..., None], axis=1)

        d = np.cross(cj[:, None], ck)
        d /= np.maximum(np.linalg.norm(d, axis=2, keepdims=True), 1e-300)
        d *= np.where((d @ bj[:, :, None])[..., 0] >= 0, 1.0, -1.0)[..., None]
        one_minus = np.maximum(1.0 - cos * cos, 1e-300)
        sj, sk = np.sin(dj)[:, None], np.sin(dk)
        edges = []
        # Edges l (unit) with c_j . l = s1 sin(d_j), c_k . l = s2 sin(d_k), on the side of d.
        for s1, s2 in ((1, 1), (1, -1), (-1, -1), (-1, 1)):
            p, q = s1 * sj, s2 * sk
            a = (p - cos * q) / one_minus
            bb = (q - cos * p) / one_minus
            lam = np.sqrt(np.maximum(0.0, 1.0 - (a * p + bb * q)))
            edges.append(a[..., None] * cj[:, None] + bb[..., None] * ck + lam[..., None] * d)
        edges = np.stack(edges, axis=2)  # (K, W, 4, 3): l1 (+,+), l2 (+,-), l3 (-,-), l4 (-,+)

        on_j = (edges @ bj[:, None, :, None])[..., 0]
        on_k = (edges @ bk[..., None])[..., 0]
        ok_j = meet & (np.min(on_j, axis=2) > mj[:, None])
        infeasible = np.any(ok_j & (np.max(on_k, axis=2) < -mk), axis=1)
        keep = ok_j & (np.cumsum(ok_j, axis=1) <= self.max_constraints)

        # 2D pre-test in the base plane.
        e1 = bj / np.maximum(np.linalg.norm(bj, axis=1, keepdims=True), 1e-300)
        e2 = np.cross(cj, e1)
        angles = np.arctan2((edges @ e2[:, None, :, None])[..., 0], (edges @ e1[:, None, :, None])[..., 0])
        low = np.max(np.where(keep, np.min(angles, axis=2), -np.inf), axis=1)
        high = np.min(np.where(keep, np.max(angles, axis=2), np.inf), axis=1)
        infeasible |= keep.any(axis=1) & (low > high)

        # Faces on the bands of k, (l4, l1) and (l2, l3), for every pair; those of the base once.
        inside = edges.sum(axis=2)
        first = np.argmax(keep, axis=1)
        base_edges = edges[ar, first]
        normals = np.concatenate(
            [
                np.cross(edges[:, :, 3], edges[:, :, 0]),
                np.cross(edges[:, :, 1], edges[:, :, 2]),
                np.cross(base_edges[:, None, 0], base_edges[:, None, 1]),
                np.cross(base_edges[:, None, 2], base_edges[:, None, 3]),
            ],
            axis=1,
        )
        inside_all = np.concatenate([inside, inside, inside[ar, first][:, None], inside[ar, first][:, None]], axis=1)
        normals *= np.where(np.sum(normals * inside_all, axis=2) >= 0, 1.0, -1.0)[..., None]
        norm = np.linalg.norm(normals, axis=2, keepdims=True)
        has = keep.any(axis=1)[:, None]
        use = np.concatenate([keep, keep, has, has], axis=1) & (norm[..., 0] > 1e-12)
        return infeasible, normals / np.maximum(norm, 1e-300), use

# -- worker processes ---------------------------------------------------------------------------

_WORKER_PROBLEM: FeasibilityProblem | None = None


def _init_worker(problem: FeasibilityProblem) -> None:
    global _WORKER_PROBLEM
    _WORKER_PROBLEM = problem


def _run_batch(
    centers: np.ndarray, hints: np.ndarray, sigma: float, eps: float, problem: FeasibilityProblem | None = None
) -> list[NodeOutcome]:
    problem = problem if problem is not None else _WORKER_PROBLEM
    return problem.test_batch(centers, sigma, eps, hints)


class _Tester:
    """Runs batches of feasibility tests in-process (workers=1) or in a process pool."""

    def __init__(self, problem: FeasibilityProblem, workers: int) -> None:
        self.problem = problem
        self.workers = workers
        self.pool = (
            ProcessPoolExecutor(max_workers=workers, initializer=_init_worker, initargs=(problem,)) if workers > 1 else None
        )

    def close(self) -> None:
        if self.pool is not None:
            self.pool.shutdown(cancel_futures=True)

    def run(self, centers: np.ndarray, hints: np.ndarray, sigma: float, eps_of, on_done, should_stop) -> None:
        """Test ``centers``; eps_of() gives the current eps_min at submission, on_done(slice, outcomes)."""
        n = len(centers)
        chunk = int(np.clip(math.ceil(n / (4 * self.workers)), 4, 64)) if self.pool else 64
        slices = [slice(a, min(n, a + chunk)) for a in range(0, n, chunk)]
        if self.pool is None:
            for sl in slices:
                on_done(sl, _run_batch(centers[sl], hints[sl], sigma, eps_of(), self.problem))
                if should_stop():
                    return
            return
        pending = {}
        queue = list(slices)
        while queue or pending:
            while queue and len(pending) < 2 * self.workers and not should_stop():
                sl = queue.pop(0)
                pending[self.pool.submit(_run_batch, centers[sl], hints[sl], sigma, eps_of())] = sl
            if not pending:
                return
            done, _ = wait(pending, return_when=FIRST_COMPLETED)
            for future in done:
                on_done(pending.pop(future), future.result())
            if should_stop():
                queue.clear()


def solve_branch_and_bound(
    data: HandEyeData,
    *,
    initial: np.ndarray | None = None,
    sigma_min: float = SIGMA_MIN,
    workers: int | None = None,
    max_nodes: int | None = None,
    max_seconds: float | None = None,
    max_constraints: int = MAX_CONSTRAINTS,
    lower_bound: bool = True,
    root_center: np.ndarray | None = None,
    root_half_side: float = math.pi,
) -> HandEyeResult:
    """Algorithm 3 from the start ``initial`` (a cam_from_gripper, e.g. the best OpenCV baseline).

    eps_min starts at the residual of ``initial`` after a local L-inf descent when it
    satisfies weak chirality, otherwise at pi/2 (no pruning until the search finds a
    candidate).  The search covers the cube of rotation vectors of half-side
    ``root_half_side`` around ``root_center`` (default: [-pi, pi]^3, all rotations);
    a smaller one is a prior on R_X and the certificate then holds inside it only.
    """
    start_time = time.perf_counter()
    workers = (os.cpu_count() or 1) if workers is None else max(1, int(workers))
    problem = FeasibilityProblem(data, max_constraints)
    best_rotation, best_t, eps = np.eye(3), np.zeros(3), math.pi / 2
    if initial is not None:
        r0 = np.asarray(initial, float)[:3, :3]
        t0 = -r0.T @ np.asarray(initial, float)[:3, 3] / problem.unit
        residual, chiral = problem.residuals(r0, t0)
        if chiral:
            # A local L-inf descent first: a lower eps_min prunes far more cubes.
            best_rotation, best_t, eps = _polish(problem, r0, t0, residual)
        else:
            logger.info("the starting solution violates chirality; starting from eps = pi/2")
    initial_eps = eps
    logger.info("hand-eye search: %d motions, %d correspondences, eps_min %.6g, %d worker(s)",
                data.num_motions, data.num_correspondences, eps, workers)

    state = dict(eps=eps, rotation=best_rotation, t=best_t, nodes=0, lps=0, lp_s=0.0, highs_s=0.0)
    stopped_by = "sigma_min"

    def over_limit() -> str | None:
        if max_nodes is not None and state["nodes"] >= max_nodes:
            return "node_limit"
        if max_seconds is not None and time.perf_counter() - start_time >= max_seconds:
            return "time_limit"
        return None

    centers = np.zeros((1, 3)) if root_center is None else np.asarray(root_center, float).reshape(1, 3)
    sigma = float(root_half_side)
    hints = np.full((1, 3), np.nan)
    levels: list[LevelStats] = []
    survivors = centers
    tester = _Tester(problem, workers)
    try:
        while True:
            feasible = np.zeros(len(centers), bool)
            solutions = np.full((len(centers), 3), np.nan)
            level_lps = level_pre = 0

            def on_done(sl: slice, outcomes: list[NodeOutcome]) -> None:
                nonlocal level_lps, level_pre
                for k, outcome in zip(range(sl.start, sl.stop), outcomes):
                    feasible[k] = outcome.feasible
                    if outcome.t_prime is not None:
                        solutions[k] = outcome.t_prime
                    state["nodes"] += 1
                    if outcome.lp_solved:
                        level_lps += 1
                        state["lps"] += 1
                        state["lp_s"] += outcome.lp_seconds
                        state["highs_s"] += outcome.highs_seconds
                    level_pre += outcome.pretest_rejected
                    if outcome.t_prime is not None and outcome.residual < state["eps"]:
                        state.update(eps=outcome.residual, rotation=rotation_from_vector(centers[k]), t=outcome.t_prime)

            tester.run(centers, hints, sigma, lambda: state["eps"], on_done, lambda: over_limit() is not None)
            limit = over_limit()
            levels.append(LevelStats(sigma, len(centers), int(feasible.sum()), level_lps, level_pre, state["eps"]))
            logger.info("sigma %.3g: %d cubes, %d feasible, %d LPs, eps_min %.6g", sigma, len(centers), feasible.sum(), level_lps, state["eps"])
            if limit is not None:
                stopped_by = limit
                break
            survivors = centers[feasible]
            # Children are first tried with their parent's t', else with the incumbent's.
            known = solutions[feasible]
            known[np.isnan(known[:, 0])] = state["t"]
            if len(survivors) == 0:
                stopped_by = "no_cube_left"
                break
            if sigma <= sigma_min:
                break
            centers = subdivide(survivors, sigma)
            hints = np.repeat(known, 8, axis=0)
            sigma /= 2
            inside = cube_meets_ball(centers, sigma)
            centers, hints = centers[inside], hints[inside]

        certified = stopped_by in ("sigma_min", "no_cube_left")
        rotation, t_prime, residual = _polish(problem, state["rotation"], state["t"], state["eps"])
        bound = 0.0
        if certified and lower_bound:
            # The certificate may take at most as long as the search did.
            budget = time.perf_counter() - start_time
            bound = state["eps"] if stopped_by == "no_cube_left" else _lower_bound(tester, survivors, sigma, state["eps"], budget)
    finally:
        tester.close()
    t_x = -rotation @ t_prime * problem.unit
    return HandEyeResult(
        cam_from_gripper=transform_from(rotation, t_x),
        residual_linf_rad=residual,
        lower_bound_rad=min(bound, residual),
        nodes=state["nodes"],
        seconds=time.perf_counter() - start_time,
        certified=certified,
        stopped_by=stopped_by,
        sigma_min=sigma_min,
        initial_residual_rad=initial_eps,
        lps=state["lps"],
        lp_seconds=state["lp_s"],
        highs_seconds=state["highs_s"],
        workers=workers,
        levels=tuple(levels),
    )


def _lower_bound(tester: _Tester, cubes: np.ndarray, sigma: float, eps_best: float, budget_seconds: float) -> float:
    """Largest eps (bisection) at which every surviving cube is infeasible: no solution has a smaller residual.

    Every cube pruned during the search was infeasible at an eps_min >= eps_best.  The
    bisection stops after LOWER_BOUND_STEPS steps or ``budget_seconds``; a step cut short
    does not raise the bound, so the value returned is always proven.
    """
    deadline = time.perf_counter() + budget_seconds
    lo, hi = 0.0, eps_best
    hints = np.full((len(cubes), 3), np.nan)
    for _ in range(LOWER_BOUND_STEPS):
        mid = (lo + hi) / 2
        found = [False]
        tested = [0]

        def on_done(sl: slice, outcomes: list[NodeOutcome]) -> None:
            tested[0] += len(outcomes)
            found[0] = found[0] or any(o.feasible for o in outcomes)

        tester.run(cubes, hints, sigma, lambda: mid, on_done, lambda: found[0] or time.perf_counter() > deadline)
        if found[0]:
            hi = mid
        elif tested[0] == len(cubes):
            lo = mid
        else:
            logger.info("lower-bound bisection stopped by its time budget at %.6g", lo)
            break
    return lo


def _polish(problem: FeasibilityProblem, rotation: np.ndarray, t_prime: np.ndarray, eps: float) -> tuple[np.ndarray, np.ndarray, float]:
    """Local L-inf descent on (R_X, t') from the search's best point (sequential LP with a trust region).

    It only lowers the upper bound: the certificate does not depend on it.  Keeps
    weak chirality.  Returns (R_X, t', residual).
    """
    residual, chiral = problem.residuals(rotation, t_prime)
    if not chiral:
        return rotation, t_prime, eps
    x = np.concatenate([np.zeros(3), t_prime])

    def signed(xx: np.ndarray) -> np.ndarray:
        r = rotation_from_vector(xx[:3]) @ rotation
        r_a = r @ problem.rotation_b @ r.T
        t_a = (np.einsum("nij,j->ni", problem.rotation_b, xx[3:]) - xx[3:] + problem.t_b) @ r.T
        w = np.einsum("kij,kj->ki", r_a[problem.motion], problem.u)
        c = np.cross(problem.v, w)
        t = t_a[problem.motion]
        return np.arcsin(np.clip(np.sum(c * t, 1) / (np.linalg.norm(c, axis=1) * np.linalg.norm(t, axis=1)), -1, 1))

    radius = 1e-2
    highs = highspy.Highs()
    highs.setOptionValue("output_flag", False)
    inf = highspy.kHighsInf
    for _ in range(40):
        e0 = signed(x)
        jac = np.empty((len(e0), 6))
        for k in range(6):
            step = np.zeros(6)
            step[k] = 1e-7
            jac[:, k] = (signed(x + step) - signed(x - step)) / 2e-7
        # min z  s.t.  -z <= e0 + J dx <= z,  |dx| <= radius
        m = len(e0)
        a = np.vstack([np.column_stack([jac, -np.ones(m)]), np.column_stack([-jac, -np.ones(m)])])
        lp = highspy.HighsLp()
        lp.num_col_, lp.num_row_ = 7, 2 * m
        lp.col_cost_ = np.r_[np.zeros(6), 1.0]
        lp.col_lower_ = np.r_[np.full(6, -radius), 0.0]
        lp.col_upper_ = np.r_[np.full(6, radius), inf]
        lp.row_lower_ = np.full(2 * m, -inf)
        lp.row_upper_ = np.r_[-e0, e0]
        lp.a_matrix_.format_ = highspy.MatrixFormat.kColwise
        lp.a_matrix_.start_ = np.arange(0, 7 * 2 * m + 1, 2 * m, dtype=np.int32)
        lp.a_matrix_.index_ = np.tile(np.arange(2 * m, dtype=np.int32), 7)
        lp.a_matrix_.value_ = a.T.ravel()
        highs.clearModel()
        highs.passModel(lp)
        highs.run()
        if highs.getModelStatus() != highspy.HighsModelStatus.kOptimal:
            break
        dx = np.array(highs.getSolution().col_value)[:6]
        candidate = x + dx
        r_new = rotation_from_vector(candidate[:3]) @ rotation
        res_new, chiral_new = problem.residuals(r_new, candidate[3:])
        if chiral_new and res_new < residual - 1e-15:
            gain = residual - res_new
            x, residual = candidate, res_new
            radius = min(radius * 2, 0.1)
            if gain < 1e-12:
                break
        else:
            radius /= 4
            if radius < 1e-12:
                break
    final_rotation = rotation_from_vector(x[:3]) @ rotation
    if residual <= eps:
        return final_rotation, x[3:], residual
    return rotation, t_prime, eps
