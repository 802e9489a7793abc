"""Globally optimal hand-eye calibration by branch and bound over rotations (Sects. 4-6).

The search (Algorithm 3) subdivides the cube [-pi, pi]^3 of rotation vectors
breadth first.  A cube D of half-side sigma is kept when the LP of Problem 5 is
feasible for the current best residual eps_min; the cone intersections of
Sect. 5.2 are built for the rotation at the centre with the widened bands
eps_min + gamma_ij (gamma from :func:`geometry.gamma_bound`, our derivation), the
constraints selected and pre-tested in 2D as in Algorithm 1 (with one addition for narrow
fields of view: other bases than the widest-aperture one, see ``_select``).  A feasible LP's t'
is refined by Problem 6 and gives a candidate solution (Algorithm 2).  The search
stops when the cubes reach sigma_min: as in Algorithm 3, the children of the last
level tested (half-side <= sigma_min) are not tested themselves.  A bisection on eps
over the surviving cubes then gives a certified lower bound of the optimum.

The problem solved is Problem 1 restricted to weak chirality (geometry.py): every
correspondence has t_A . (v - R_A u) >= 0.  It is what selects one pyramid of
the two of Sect. 5.2; a pair whose pyramid cannot be told apart from its mirror
image over the whole cube gives no constraint.

Feasibility tests run in worker processes, which get the data once (initializer)
and then only batches of cube centres.  Speed (bench/bench_handeye.py timing): the
geometry of a batch of cubes is vectorized over all correspondences of a motion
(v x R_A u as one matrix product, bands without trigonometry, components as
separate arrays); an LP is skipped when a known t' (the parent's, or any LP solution
of the batch) satisfies all its rows, which only ever proves feasibility; the LP goes
to HiGHS as arrays, without a HighsLp object.
"""

from __future__ import annotations

import ctypes
import logging
import math
import multiprocessing
import numbers
import operator
import os
import signal
import sys
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass, field

import highspy
import numpy as np
from threadpoolctl import threadpool_limits

from colmap_autocal.errors import AutocalError
from colmap_autocal.handeye.geometry import (
    chirality_margin,
    cube_meets_ball,
    cube_rotation_radius,
    epipolar_residuals,
    widened_bands,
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
REFINE_PER_BATCH = 8  # and from at most this many per batch of cubes, the lowest residuals first
LOWER_BOUND_STEPS = 12  # bisection steps on eps for the certificate
MAX_BATCH = 256  # cubes per vectorized feasibility call (larger batches amortize numpy's per-call cost)

# The fixed parts of Problem 5's LP (columns t'_1, t'_2, t'_3, s): maximize s, s <= 1.
_LP_COST = np.array([0.0, 0.0, 0.0, -1.0])
_LP_COL_LOWER = np.full(4, -highspy.kHighsInf)
_LP_COL_UPPER = np.array([highspy.kHighsInf, highspy.kHighsInf, highspy.kHighsInf, 1.0])
_LP_INTEGRALITY = np.zeros(4, dtype=np.int32)  # all continuous
_COLWISE = int(highspy.MatrixFormat.kColwise)
_MINIMIZE = int(highspy.ObjSense.kMinimize)


def quiet_highs() -> highspy.Highs:
    """A HiGHS instance that logs nothing, not even its banner.

    ``highspy.Highs()`` enables its callbacks in the constructor, which prints the
    banner before output_flag can be set (HiGHS issues #1932, #2749); the core class
    underneath has the same solver methods and does not.
    """
    core = getattr(getattr(highspy, "_core", None), "_Highs", None)
    # the core class is private: should a release drop it, a banner is the only cost
    highs = core() if core is not None else highspy.Highs()
    highs.setOptionValue("output_flag", False)
    return highs


@dataclass(frozen=True)
class NodeOutcome:
    feasible: bool
    residual: float  # L-inf residual of the candidate (inf when there is none)
    t_prime: np.ndarray | None  # candidate t' (normalized units)
    constraints: int  # rows of the LP (0: no constraint, feasible by default)
    lp_solved: bool  # False when the cube's hint already satisfied the constraints
    lp_seconds: float  # CPU time of building and solving the LP
    highs_seconds: float  # CPU time inside HiGHS's run()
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
    lp_seconds: float  # total CPU time in the LPs (building + solving), all workers
    highs_seconds: float  # of which inside HiGHS's run()
    workers: int
    levels: tuple[LevelStats, ...] = ()
    baselines: tuple = field(default=())  # BaselineResult, when asked
    lower_bound_seconds: float = 0.0  # wall time of the certificate's bisection (included in seconds)
    lower_bound_lps: int = 0  # LPs of the bisection (not in lps)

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
        # Per motion, components first (3, m): the layout of the vectorized geometry.
        self._u_t = [np.ascontiguousarray(self.u[a:b].T) for a, b in zip(self.bounds[:-1], self.bounds[1:])]
        self._v_t = [np.ascontiguousarray(self.v[a:b].T) for a, b in zip(self.bounds[:-1], self.bounds[1:])]
        # c = v x R_A u is linear in the 9 entries of R_A: one (9, 3m) map per motion makes it a matrix product.
        self._cross_maps = [_cross_map(u, v) for u, v in zip(self._u_t, self._v_t)]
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
        jac = np.empty_like(c_hat)
        for _ in range(REFINE_ITERATIONS):
            grad_t = (c_hat - np.sum(c_hat * t_hat, axis=2, keepdims=True) * t_hat) / np.maximum(scale, 1e-300)[..., None]
            for i, (a, b) in enumerate(zip(self.bounds[:-1], self.bounds[1:])):
                jac[:, a:b] = grad_t[:, a:b] @ g[:, i]  # rows grad_t^T G_i of motion i
            jtj = jac.transpose(0, 2, 1) @ jac
            jtr = (jac.transpose(0, 2, 1) @ r[..., None])[..., 0]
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
            self._highs = quiet_highs()
            self._highs.setOptionValue("presolve", "off")
            self._highs.setOptionValue("simplex_strategy", 1)  # dual simplex: the fastest on these 4-column LPs
        highs = self._highs
        m = len(rows)
        # Arrays straight into passModel: filling a HighsLp attribute by attribute cost more than the solve.
        status = highs.passModel(
            4, m, 4 * m, _COLWISE, _MINIMIZE, 0.0, _LP_COST, _LP_COL_LOWER, _LP_COL_UPPER,
            np.ascontiguousarray(rhs), np.full(m, highspy.kHighsInf), np.arange(0, 4 * m, m, dtype=np.int32),
            np.tile(np.arange(m, dtype=np.int32), 4), np.concatenate([rows.T.ravel(), np.full(m, -1.0)]), _LP_INTEGRALITY,
        )
        # CPU time of this thread: on a shared machine HiGHS's own (wall) run time counts other processes too.
        before = time.thread_time()
        if status == highspy.HighsStatus.kError or highs.run() == highspy.HighsStatus.kError:
            return math.inf, np.zeros(3), time.thread_time() - before
        own = time.thread_time() - before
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

        ``hints`` (K, 3), NaN for none: a t' per cube (the parent's solution).  Any t'
        that satisfies a cube's constraints proves its LP feasible, and the LP is then
        not solved: the cube's hint is tried first, then the solution of every LP solved
        in the batch (siblings and neighbours share most of their feasible sets).
        """
        k_cubes = len(centers)
        no_incumbent = eps >= np.pi / 2
        if cube_rotation_radius(sigma) + eps >= np.pi / 2 and not no_incumbent:
            return [NodeOutcome(True, math.inf, None, 0, False, 0.0, 0.0, False)] * k_cubes  # every band is the sphere
        r_bar = rotation_from_vector(centers).reshape(k_cubes, 3, 3)
        g = r_bar[:, None] @ (self.rotation_b - np.eye(3))[None]  # (K, n, 3, 3)
        h = np.einsum("kij,nj->kni", r_bar, self.t_b)  # (K, n, 3)
        r_a = r_bar[:, None] @ self.rotation_b[None] @ r_bar.transpose(0, 2, 1)[:, None]  # (K, n, 3, 3)
        if no_incumbent:
            # Nothing can be pruned yet; every cube proposes a candidate from its centre.
            t_ls = self._least_squares_t(r_a, g, h)
            return self._candidates(r_a, g, h, np.arange(k_cubes), t_ls, [(0, False, 0.0, 0.0)] * k_cubes)

        psi = motion_axis_perturbation(self.beta, sigma)
        rejected = np.zeros(k_cubes, bool)
        pieces = []
        # Motions with small rotations have the tightest bands: they reject cubes first, and
        # cubes already proven infeasible skip the remaining motions.
        for i in np.argsort(self.beta, kind="stable"):
            alive = np.flatnonzero(~rejected)
            if len(alive) == 0:
                break
            infeasible, normals, use = self._select(r_a[alive, i], i, sigma, eps, float(psi[i]))
            rejected[alive[infeasible]] = True
            if normals is not None:
                pieces.append((alive, normals @ g[alive, i], -(normals @ h[alive, i][..., None])[..., 0], use))
        # All rows of a cube side by side, unused ones masked: (K, F, 3), (K, F), (K, F).
        width = sum(piece[1].shape[1] for piece in pieces)
        rows, rhs, use = np.zeros((k_cubes, width, 3)), np.zeros((k_cubes, width)), np.zeros((k_cubes, width), bool)
        col = 0
        for alive, a, b, mask in pieces:
            f = a.shape[1]
            rows[alive, col : col + f], rhs[alive, col : col + f], use[alive, col : col + f] = a, b, mask
            col += f
        use &= ~rejected[:, None]
        counts = np.count_nonzero(use, axis=1)

        outcomes: list[NodeOutcome | None] = [None] * k_cubes
        for k in np.flatnonzero(rejected):
            outcomes[k] = NodeOutcome(False, math.inf, None, 0, False, 0.0, 0.0, True)
        for k in np.flatnonzero(~rejected & (counts == 0)):
            outcomes[k] = NodeOutcome(True, math.inf, None, 0, False, 0.0, 0.0, False)
        pending = np.flatnonzero(counts > 0)
        found = np.full((k_cubes, 3), np.nan)
        stats: dict[int, tuple] = {}

        def accept(idx: np.ndarray, t_prime: np.ndarray) -> np.ndarray:
            """Marks the cubes ``idx`` that t_prime ((3,) or (len(idx), 3)) satisfies; returns the others."""
            t_prime = np.broadcast_to(t_prime, (len(idx), 3))
            finite = np.all(np.isfinite(t_prime), axis=1)
            slack = np.einsum("kfj,kj->kf", rows[idx], np.where(finite[:, None], t_prime, 0.0)) - rhs[idx]
            ok = finite & np.all((slack >= 0) | ~use[idx], axis=1)
            for n in np.flatnonzero(ok):
                found[idx[n]] = t_prime[n]
                stats[int(idx[n])] = (int(counts[idx[n]]), False, 0.0, 0.0)
            return idx[~ok]

        if hints is not None and len(pending):
            pending = accept(pending, np.asarray(hints, float)[pending])
        while len(pending):
            k, pending = pending[0], pending[1:]
            start = time.thread_time()
            s, t_prime, own = self._solve_lp(rows[k][use[k]], rhs[k][use[k]])
            seconds = time.thread_time() - start
            if s < -LP_TOLERANCE:
                outcomes[k] = NodeOutcome(False, math.inf, None, int(counts[k]), True, seconds, own, False)
            elif not math.isfinite(s):
                outcomes[k] = NodeOutcome(True, math.inf, None, int(counts[k]), True, seconds, own, False)
            else:
                found[k] = t_prime
                stats[int(k)] = (int(counts[k]), True, seconds, own)
                if len(pending):
                    pending = accept(pending, t_prime)
        if stats:
            idx = np.array(sorted(stats))
            for k, outcome in zip(idx, self._candidates(r_a, g, h, idx, found[idx], [stats[k] for k in idx], eps)):
                outcomes[k] = outcome
        return outcomes

    def _least_squares_t(self, r_a: np.ndarray, g: np.ndarray, h: np.ndarray) -> np.ndarray:
        """t' minimizing sum (c_hat . t_A)^2 at each centre rotation (linearized epipolar constraint)."""
        normal = np.zeros((len(r_a), 3, 3))
        rhs = np.zeros((len(r_a), 3))
        for i in range(len(self.rotation_b)):
            c, _ = self._motion_geometry(r_a[:, i], i)
            c_hat = (c / np.maximum(np.linalg.norm(c, axis=1, keepdims=True), 1e-300)).transpose(0, 2, 1)
            a = c_hat @ g[:, i]  # rows c^T G_i
            value = -(c_hat @ h[:, i][..., None])[..., 0]
            normal += a.transpose(0, 2, 1) @ a
            rhs += (a.transpose(0, 2, 1) @ value[..., None])[..., 0]
        return np.linalg.solve(normal + 1e-12 * np.eye(3), rhs[..., None])[..., 0]

    def _candidates(
        self,
        r_a: np.ndarray,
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
        centres of large cubes cannot beat eps_min and dominated the run time, and from
        the REFINE_PER_BATCH best starting points of the batch only: neighbouring centres
        of small cubes refine to nearly the same point, and the search's best point is
        polished by the L-inf descent at the end anyway.
        """
        res_lp, chi_lp = self._center_residual(r_a[idx], g[idx], h[idx], t_lp)
        res_lp = np.where(chi_lp, res_lp, math.inf)
        t_ref, res_ref = t_lp.copy(), np.full(len(idx), math.inf)
        near = np.flatnonzero(np.minimum(res_lp, np.pi / 2) < REFINE_FACTOR * eps)
        near = near[np.argsort(res_lp[near], kind="stable")[:REFINE_PER_BATCH]]
        if len(near):
            sub = idx[near]
            t_ref[near] = self.refine(g[sub], h[sub], self._unit_normals(r_a[sub]), t_lp[near])
            res_near, chi_near = self._center_residual(r_a[sub], g[sub], h[sub], t_ref[near])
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

    def _motion_geometry(self, r_a: np.ndarray, i: int) -> tuple[np.ndarray, np.ndarray]:
        """For motion i at K centre rotations R_A (K, 3, 3): epipolar normals c = v x w and w = R_A u, both (K, 3, m).

        Components first, so that w is one matrix product over all correspondences and
        the cross and dot products are elementwise on contiguous rows.
        """
        m = self._u_t[i].shape[1]
        w = (r_a.reshape(-1, 3) @ self._u_t[i]).reshape(len(r_a), 3, m)
        return (r_a.reshape(-1, 9) @ self._cross_maps[i]).reshape(len(r_a), 3, m), w

    def _unit_normals(self, r_a: np.ndarray) -> np.ndarray:
        """Unit epipolar normals c_hat of every correspondence at K centre rotations, (K, M, 3)."""
        c_hat = []
        for i in range(len(self.rotation_b)):
            c, _ = self._motion_geometry(r_a[:, i], i)
            c_hat.append(c / np.maximum(np.sqrt(np.einsum("kcm,kcm->km", c, c)), 1e-300)[:, None])
        return np.concatenate(c_hat, axis=2).transpose(0, 2, 1)

    def _center_residual(
        self, r_a: np.ndarray, g: np.ndarray, h: np.ndarray, t_prime: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """L-inf residual and weak chirality at the centre rotations, for K cubes (as epipolar_residuals)."""
        t_a = np.einsum("knij,kj->kni", g, t_prime) + h
        worst = np.zeros(len(t_a))
        chiral = np.ones(len(t_a), bool)
        for i in range(len(self.rotation_b)):
            c, w = self._motion_geometry(r_a[:, i], i)
            t = t_a[:, i]
            denom = np.sqrt(np.einsum("kcm,kcm->km", c, c)) * np.linalg.norm(t, axis=1)[:, None]
            dot = np.abs(np.einsum("kcm,kc->km", c, t))
            # A vanishing c or t_A counts as the worst residual, pi/2, as in epipolar_residuals.
            ratio = np.divide(dot, denom, out=np.ones(denom.shape), where=denom > 1e-300)
            worst = np.maximum(worst, np.max(ratio, axis=1, initial=0.0))
            chiral &= np.all(t @ self._v_t[i] - np.einsum("kcm,kc->km", w, t) >= 0, axis=1)
        # asin is increasing: take it of the largest ratio only.
        return np.arcsin(np.minimum(worst, 1.0)), chiral

    def _select(
        self, r_a: np.ndarray, i: int, sigma: float, eps: float, psi: float
    ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
        """Algorithm 1 for motion i and K cubes with centre rotations R_A (K, 3, 3).

        Returns (infeasible (K,), face normals (K, F, 3) or None, which faces to use (K, F)).
        The base j has the widest aperture, or is an end of the fan of normals when that one has
        fewer than ``max_constraints`` partners (narrow fields of view); pairs (j, k) meeting Inequalities 2 and 3 are
        taken by increasing |c_j . c_k|; a pair counts when its pyramid lies robustly on the
        positive side of v_j - w_j over the whole cube (then the mirror pyramid is excluded
        by the chirality of j), up to ``max_constraints`` pairs.  A pair whose pyramid is
        robustly on the negative side of v_k - w_k proves infeasibility, and so does an empty
        intersection of the pyramids' projections onto the base plane (the 2D pre-test).
        """
        k_cubes, m = len(r_a), self._u_t[i].shape[1]
        none = (np.zeros(k_cubes, bool), None, np.zeros((k_cubes, 0), bool))
        if m < 2:
            return none
        c = (r_a.reshape(-1, 9) @ self._cross_maps[i]).reshape(k_cubes, 3, m)
        sin_phi = np.sqrt(np.einsum("kcm,kcm->km", c, c))  # |v x w| = sin angle(v, w)
        # Lemma 9's condition and a band narrower than the sphere; cos and sin of the half-width delta.
        usable, cos_d, sin_d = widened_bands(sin_phi, psi, sigma, eps)
        has_base = np.count_nonzero(usable, axis=1) >= 2
        if not np.any(has_base):
            return none
        ar = np.arange(k_cubes)
        inv = 1.0 / np.maximum(sin_phi, 1e-300)

        def pairs_with(j: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
            """Unit c_j (K, 3), cos angle(c_j, c_k) (K, m), and Inequalities 2 and 3 for base j:
            angle(c_j, c_k) in (d_j + d_k, pi - d_j - d_k), i.e. |c_j . c_k| < cos(d_j + d_k)."""
            cj_arr = c[ar, :, j] * inv[ar, j][:, None]
            cos = np.einsum("kcm,kc->km", c, cj_arr) * inv
            meet = usable & has_base[:, None]
            meet &= np.abs(cos) < cos_d[ar, j][:, None] * cos_d - sin_d[ar, j][:, None] * sin_d
            meet[ar, j] = False
            return cj_arr, cos, meet

        # The base of Sect. 5.3 has the widest aperture, but with a narrow field of view the normals
        # c span a narrow fan around t_A and that base often sits inside it, where no partner is
        # farther than half the fan: the two ends of the fan (the correspondence farthest from the
        # widest-aperture one, and the one farthest from that) are tried as bases too when the widest
        # one meets Inequalities 2-3 with fewer than max_constraints partners, and the base with the
        # most partners is kept.  Any base gives a valid relaxation.
        j = np.argmax(np.where(usable, sin_phi, -1.0), axis=1)  # the widest aperture: delta falls as sin phi grows
        cj_arr, cos, meet = pairs_with(j)
        count = np.count_nonzero(meet, axis=1)
        search = cos
        for _ in range(2):
            far = np.argmin(np.where(usable, np.abs(search), np.inf), axis=1)
            cj_far, cos_far, meet_far = pairs_with(far)
            count_far = np.count_nonzero(meet_far, axis=1)
            better = (count_far > count) & (count < self.max_constraints)
            j = np.where(better, far, j)
            cj_arr = np.where(better[:, None], cj_far, cj_arr)
            cos = np.where(better[:, None], cos_far, cos)
            meet = np.where(better[:, None], meet_far, meet)
            count = np.where(better, count_far, count)
            search = cos_far  # the next end is sought from the last one tried
        width = min(int(np.max(np.count_nonzero(meet, axis=1))), CANDIDATE_FACTOR * self.max_constraints)
        if width == 0:
            return none
        # Only the first candidates by |c_j . c_k| can be among the max_constraints pairs taken (fewer
        # candidates is still a valid relaxation); CANDIDATE_FACTOR bounds the work per cube.
        key = np.where(meet, np.abs(cos), np.inf)
        part = np.argpartition(key, width - 1, axis=1)[:, :width] if width < m else np.broadcast_to(np.arange(m), (k_cubes, m))
        order = np.take_along_axis(part, np.argsort(np.take_along_axis(key, part, axis=1), axis=1, kind="stable"), axis=1)
        flat = order + (ar * m)[:, None]
        take = lambda a: a.reshape(-1)[flat]  # noqa: E731  (K, m) -> (K, W); faster than take_along_axis
        meet = take(meet)
        # Components as separate (K, W) arrays from here: elementwise products beat matmul on 3-vectors.
        # Values of pairs that do not meet are replaced by harmless ones; their faces are masked below.
        cos, sk = np.where(meet, take(cos), 0.0), np.where(meet, take(sin_d), 0.0)
        sj = np.where(has_base, sin_d[ar, j], 0.0)[:, None]
        inv_k = take(inv)
        c_flat = c.reshape(-1)
        ck = tuple(c_flat[flat + (ar * 2 * m + a * m)[:, None]] * inv_k for a in range(3))
        u_t, v_t = self._u_t[i], self._v_t[i]
        w_k = np.einsum("kab,bkw->akw", r_a, u_t[:, order])
        bk = tuple(v_t[a][order] - w_k[a] for a in range(3))
        bj_arr = v_t[:, j].T - np.einsum("kab,bk->ka", r_a, u_t[:, j])
        bj = tuple(bj_arr[:, a, None] for a in range(3))
        cj = tuple(cj_arr[:, a, None] for a in range(3))
        mj = chirality_margin(sigma, psi, np.linalg.norm(bj_arr, axis=1))[:, None]
        mk = chirality_margin(sigma, psi, np.sqrt(_dot(bk, bk)))

        d = _cross(cj, ck)
        scale = np.where(_dot(d, bj) >= 0, 1.0, -1.0) / np.maximum(np.sqrt(_dot(d, d)), 1e-300)
        d = tuple(x * scale for x in d)
        one_minus = np.maximum(1.0 - cos * cos, 1e-300)
        edges = []
        # Edges l (unit) with c_j . l = s1 sin(d_j), c_k . l = s2 sin(d_k), on the side of d:
        # l1 (+,+), l2 (+,-), l3 (-,-), l4 (-,+).
        for s1, s2 in ((1, 1), (1, -1), (-1, -1), (-1, 1)):
            p, q = s1 * sj, s2 * sk
            a = (p - cos * q) / one_minus
            bb = (q - cos * p) / one_minus
            lam = np.sqrt(np.maximum(0.0, 1.0 - (a * p + bb * q)))
            edges.append(tuple(a * cj[x] + bb * ck[x] + lam * d[x] for x in range(3)))

        ok_j = meet & (np.minimum.reduce([_dot(edge, bj) for edge in edges]) > mj)
        infeasible = np.any(ok_j & (np.maximum.reduce([_dot(edge, bk) for edge in edges]) < -mk), axis=1)
        keep = ok_j & (np.cumsum(ok_j, axis=1) <= self.max_constraints)

        # 2D pre-test in the base plane.
        e1 = tuple(x / np.maximum(np.linalg.norm(bj_arr, axis=1), 1e-300)[:, None] for x in bj)
        e2 = _cross(cj, e1)
        angles = [np.arctan2(_dot(edge, e2), _dot(edge, e1)) for edge in edges]
        low = np.max(np.where(keep, np.minimum.reduce(angles), -np.inf), axis=1)
        high = np.min(np.where(keep, np.maximum.reduce(angles), np.inf), axis=1)
        infeasible |= keep.any(axis=1) & (low > high)

        # Faces on the bands of k, (l4, l1) and (l2, l3), for every pair; those of the base once.
        inside = tuple(sum(edge[x] for edge in edges) for x in range(3))
        first = np.argmax(keep, axis=1)
        base = [tuple(edge[x][ar, first][:, None] for x in range(3)) for edge in edges]
        inside_base = tuple(x[ar, first][:, None] for x in inside)
        has = keep.any(axis=1)[:, None]
        faces = (
            (_cross(edges[3], edges[0]), inside, keep),
            (_cross(edges[1], edges[2]), inside, keep),
            (_cross(base[0], base[1]), inside_base, has),
            (_cross(base[2], base[3]), inside_base, has),
        )
        normals = np.empty((k_cubes, 2 * width + 2, 3))
        use, col = [], 0
        for n, towards, mask in faces:
            f = n[0].shape[1]
            norm = np.sqrt(_dot(n, n))
            scale = np.where(_dot(n, towards) >= 0, 1.0, -1.0) / np.maximum(norm, 1e-300)
            for x in range(3):
                normals[:, col : col + f, x] = n[x] * scale
            use.append(mask & (norm > 1e-12))
            col += f
        return infeasible, normals, np.concatenate(use, axis=1)


def _cross_map(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """M (9, 3m) with (R.ravel() @ M).reshape(3, m) = v x (R u) for correspondences u, v given as (3, m)."""
    skew = np.zeros((u.shape[1], 3, 3))
    skew[:, 0, 1], skew[:, 0, 2], skew[:, 1, 2] = -v[2], v[1], -v[0]
    skew[:, 1, 0], skew[:, 2, 0], skew[:, 2, 1] = v[2], -v[1], v[0]
    return np.einsum("map,qm->pqam", skew, u).reshape(9, 3 * u.shape[1])


def _dot(a: tuple, b: tuple) -> np.ndarray:
    """a . b for vectors given as three component arrays."""
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _cross(a: tuple, b: tuple) -> tuple:
    """a x b for vectors given as three component arrays."""
    return a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]


# -- worker processes ---------------------------------------------------------------------------

_WORKER_PROBLEM: FeasibilityProblem | None = None


_PR_SET_PDEATHSIG = 1  # <linux/prctl.h>


def _die_with_parent(parent_pid: int | None) -> None:
    """Have the kernel SIGKILL this worker when the process that forked it dies.

    Without it a killed search (SIGKILL, e.g. a timeout) leaves its workers running,
    orphaned: nothing in them notices that the parent is gone.
    """
    if not sys.platform.startswith("linux"):
        return  # no equivalent elsewhere: workers still exit with a parent that shuts the pool down
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(ctypes.c_int(_PR_SET_PDEATHSIG), ctypes.c_ulong(signal.SIGKILL), ctypes.c_ulong(0),
                   ctypes.c_ulong(0), ctypes.c_ulong(0))
    except (OSError, AttributeError):
        return
    # The signal only comes for a death after prctl: a parent that died since the fork has
    # already left this worker re-parented, so it has to notice by itself.
    if parent_pid is not None and os.getppid() != parent_pid:
        os._exit(1)


def _init_worker(problem: FeasibilityProblem, parent_pid: int | None = None) -> None:
    _die_with_parent(parent_pid)
    global _WORKER_PROBLEM
    _WORKER_PROBLEM = problem
    # The matrix products are small: BLAS threads would only compete with the other workers.
    threadpool_limits(limits=1, user_api="blas")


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
        self.pool = None
        if workers > 1:
            context = multiprocessing.get_context()
            # The death signal is tied to the thread that forks the worker: the pool forks from the thread
            # that submits (this one, which outlives the pool), or from the forkserver, whose parent we
            # cannot name but which exits itself when we die.
            parent = None if context.get_start_method() == "forkserver" else os.getpid()
            self.pool = ProcessPoolExecutor(
                max_workers=workers, mp_context=context, initializer=_init_worker, initargs=(problem, parent)
            )

    def close(self) -> None:
        if self.pool is not None:
            self.pool.shutdown(cancel_futures=True)

    def run(self, centers: np.ndarray, hints: np.ndarray, sigma: float, eps_of, on_done, should_stop) -> None:
        """Test ``centers``; eps_of() gives the current eps_min at submission, on_done(slice, outcomes)."""
        n = len(centers)
        chunk = int(np.clip(math.ceil(n / (4 * self.workers)), 4, MAX_BATCH)) if self.pool else MAX_BATCH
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


def check_search_options(sigma_min: float, workers: int | None, max_seconds: float | None) -> tuple[float, int]:
    """(sigma_min, workers) of a search, or an AutocalError naming the bad option.

    sigma_min must be finite and > 0 (else the subdivision never stops), max_seconds
    None or finite and > 0, workers None (one per CPU) or an integer >= 1; more
    workers than CPUs only contend, so a larger request is capped with a warning.
    """
    if not _positive_real(sigma_min):
        raise AutocalError(f"sigma_min must be a finite number > 0 (rad), got {sigma_min!r}")
    if max_seconds is not None and not _positive_real(max_seconds):
        raise AutocalError(f"max_seconds must be a finite number > 0 or None (no limit), got {max_seconds!r}")
    cpus = os.cpu_count() or 1
    if workers is None:
        return float(sigma_min), cpus
    try:
        count = operator.index(workers)
    except TypeError:
        raise AutocalError(f"workers must be an integer >= 1, got {workers!r}") from None
    if count < 1:
        raise AutocalError(f"workers must be at least 1, got {count}")
    if count > cpus:
        logger.warning("workers=%d capped at the %d CPU(s) of this machine", count, cpus)
        count = cpus
    return float(sigma_min), count


def _positive_real(value) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(value) and value > 0


@threadpool_limits.wrap(limits=1, user_api="blas")  # small matrix products: threads only contend (workers too)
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
    ``max_seconds`` None is no time limit; bad options are an AutocalError
    (:func:`check_search_options`).
    """
    sigma_min, workers = check_search_options(sigma_min, workers, max_seconds)
    start_time = time.perf_counter()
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
            centre_residuals = np.full(len(centers), math.inf)
            level_lps = level_pre = 0

            def on_done(sl: slice, outcomes: list[NodeOutcome]) -> None:
                nonlocal level_lps, level_pre
                for k, outcome in zip(range(sl.start, sl.stop), outcomes):
                    feasible[k] = outcome.feasible
                    if outcome.t_prime is not None:
                        solutions[k] = outcome.t_prime
                        centre_residuals[k] = outcome.residual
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
            known_residuals = centre_residuals[feasible]
            known[np.isnan(known[:, 0])] = state["t"]
            if len(survivors) == 0:
                stopped_by = "no_cube_left"
                break
            if sigma / 2 <= sigma_min:
                # Algorithm 3 stops when the cubes reach sigma_min: the children of the
                # survivors are not tested (at sigma_min they would be the largest level by far).
                break
            centers = subdivide(survivors, sigma)
            hints = np.repeat(known, 8, axis=0)
            sigma /= 2
            inside = cube_meets_ball(centers, sigma)
            centers, hints = centers[inside], hints[inside]

        certified = stopped_by in ("sigma_min", "no_cube_left")
        rotation, t_prime, residual = _polish(problem, state["rotation"], state["t"], state["eps"])
        bound, bound_seconds, bound_lps = 0.0, 0.0, 0
        if certified and lower_bound and stopped_by == "no_cube_left":
            bound = state["eps"]
        elif certified and lower_bound:
            # The certificate may take at most as long as the search did.
            budget = time.perf_counter() - start_time
            bound_start = time.perf_counter()
            bound, bound_lps = _lower_bound(tester, survivors, known, known_residuals, sigma, state["eps"], budget)
            bound_seconds = time.perf_counter() - bound_start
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
        lower_bound_seconds=bound_seconds,
        lower_bound_lps=bound_lps,
    )


def _lower_bound(
    tester: _Tester,
    cubes: np.ndarray,
    hints: np.ndarray,
    scores: np.ndarray,
    sigma: float,
    eps_best: float,
    budget_seconds: float,
) -> tuple[float, int]:
    """Largest eps (bisection) at which every surviving cube is infeasible: no solution has a smaller residual.

    Every cube pruned during the search was infeasible at an eps_min >= eps_best.  A cube
    proven infeasible at eps holds no point with a residual <= eps, so it is not tested
    again at a smaller eps.  One feasible cube ends a step, so the likely ones go first:
    those found feasible before, at the smallest eps first, then the others by
    distance to the cube feasible at the smallest eps (before any, by ``scores``, the
    residual of the search's candidate at the centre), in groups of growing size.  The bisection stops after LOWER_BOUND_STEPS steps or
    ``budget_seconds``; a step cut short does not raise the bound, so the value returned
    is always proven.  Returns (bound, LPs solved).
    """
    deadline = time.perf_counter() + budget_seconds
    lo, hi = 0.0, eps_best
    refuted = np.zeros(len(cubes))  # largest eps at which each cube was proven infeasible
    feasible_at = np.full(len(cubes), np.inf)  # smallest eps at which each cube was found feasible
    lps = [0]
    for _ in range(LOWER_BOUND_STEPS):
        mid = (lo + hi) / 2
        todo = np.flatnonzero(refuted < mid)
        if np.isfinite(feasible_at).any():
            # Feasible cubes at small eps cluster around the optimum: nearest to the last one first.
            scores = np.linalg.norm(cubes - cubes[np.argmin(feasible_at)], axis=1)
        todo = todo[np.lexsort((scores[todo], feasible_at[todo]))]
        found = [False]
        tested = [0]

        def run(group: np.ndarray) -> None:
            def on_done(sl: slice, outcomes: list[NodeOutcome]) -> None:
                tested[0] += len(outcomes)
                lps[0] += sum(outcome.lp_solved for outcome in outcomes)
                for k, outcome in zip(group[sl], outcomes):
                    if outcome.feasible:
                        found[0] = True
                        feasible_at[k] = min(feasible_at[k], mid)
                    else:
                        refuted[k] = max(refuted[k], mid)

            stop = lambda: found[0] or time.perf_counter() > deadline  # noqa: E731
            tester.run(cubes[group], hints[group], sigma, lambda: mid, on_done, stop)

        # Groups of growing size: the pool's batches grow with the group, and a feasible cube
        # among the first stops the step before the others are sent.
        first = int(np.count_nonzero(np.isfinite(feasible_at[todo])))
        for group in np.split(todo, sorted({first, first + 32, first + 256})):
            if found[0] or time.perf_counter() > deadline:
                break
            run(group)
        logger.debug("lower bound: eps %.6g %s, %d of %d cubes tested, %d LPs so far",
                     mid, "feasible" if found[0] else "refuted", tested[0], len(cubes), lps[0])
        if found[0]:
            hi = mid
        elif tested[0] == len(todo):
            lo = mid
        else:
            logger.info("lower-bound bisection stopped by its time budget at %.6g", lo)
            break
    return lo, lps[0]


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
    highs = quiet_highs()
    inf = highspy.kHighsInf
    for _ in range(40):
        e0 = signed(x)
        jac = np.empty((len(e0), 6))
        for k in range(6):
            step = np.zeros(6)
            step[k] = 1e-7
            jac[:, k] = (signed(x + step) - signed(x - step)) / 2e-7
        # min z  s.t.  -z <= e0 + J dx <= z,  |dx| <= radius.  Within the trust region row k
        # moves by at most |J_k|_1 radius: rows that stay below the largest guaranteed value
        # can never bind, and dropping them leaves the LP's optimum unchanged.
        reach = np.abs(jac).sum(axis=1) * radius
        binding = np.abs(e0) + reach >= np.max(np.abs(e0) - reach)
        e0, jac = e0[binding], jac[binding]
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
