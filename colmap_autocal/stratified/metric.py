"""Globally optimal metric upgrade: the DIAC by branch and bound (Sect. 7.2-7.3).

Input: the infinite homographies H_inf^i = A_i - a_i p^T (m, 3, 3) in normalized image
coordinates (x_norm = T x_pix, ``image_normalization``), with P_1 = [I|0].  We minimize
(24), sum_i ||omega - lambda_i H_i omega H_i^T||_F^2 with omega_33 = 1,
lambda_i h3_i^T omega h3_i = 1, over the DIAC domain D of the intrinsics bounds, by
best-first branch and bound on the five entries (w11, w12, w13, w22, w23) only,
whatever the number of views.  A node's lower bound is relaxation (28): McCormick rows
(A.4) for v_i = lambda_i omega and bounds L_i <= lambda_i <= U_i from the small SDPs (26).

Choices beyond the paper, each valid (every feasible point of (24) satisfies them):

* D = box(bounds) intersected with {omega >= eps I}, eps = ``diac_min_eigenvalue``: a
  bound on lambda_min(K K^T) over the intrinsics ranges.  A plain PSD constraint admits
  singular omega, where h3^T omega h3 can vanish and U_i is infinite.
* Scale of H_i: the objective (24) does not depend on it (lambda_i absorbs it), but the
  conditioning of the relaxation does; each H_i is divided by the cube root of its
  determinant (22) so that lambda_i ~ 1 and the solver tolerances mean the same for
  every view.
* The lifted equality h3_i^T V_i h3_i = 1 (the image of lambda_i h3^T omega h3 = 1 under
  V_i = lambda_i omega, linear in V_i) is kept in (28).  The paper keeps only
  L_i <= lambda_i <= U_i; then lambda_i is free inside its interval, the objective is
  not stationary in it, and the relaxation gap shrinks only linearly with the box
  (measured: a box of width 1e-3 around the optimum of a noisy 5-view problem still
  has gap 3e-5 > epsilon, against 1.6e-7 with the equality).  ``lifted_equality=False``
  gives the paper's (28) for comparison.
* The 2m SDPs (26): h^T omega h is linear, so when the maximizing and minimizing
  corners of the box are themselves >= eps I they solve (26) exactly (most nodes once
  boxes are small).  Otherwise the 2m SDPs are solved as one block-separable Clarabel
  problem (the blocks share nothing, so its optimum is each block's optimum); L_i, U_i
  are widened by a relative 1e-6, far above Clarabel's 1e-8 tolerances, so solver
  error cannot make them invalid.
* Bound tightening at the root (``tighten``): with the incumbent's value f, the min and
  max of each DIAC entry over relaxation (28) plus ||residual||^2 <= f + epsilon (a
  second-order cone) bound every omega that can still beat the incumbent; repeated
  until it stalls, it shrinks the default box (w11 in [0.36, 400]) to a few 1e-3 per
  entry in 6-14 rounds, and the search then closes the gap in 1-2 nodes instead of
  150-450 (the depth of bisection down to the optimum's neighbourhood was the cost).
* Both bounding problems are built once; a node only updates the constraint data.
* The upper bound is (24) at the relaxation's omega; when it improves the incumbent it
  is refined by bounded least squares (optional, ``refine``), which does not affect
  the certificate.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from typing import Callable

import clarabel
import numpy as np
import scipy.optimize
import scipy.sparse as sp

from colmap_autocal.bnb.search import BnBResult, NodeBound, Progress, branch_and_bound
from colmap_autocal.errors import AutocalError
from colmap_autocal.stratified.intrinsics import (
    IntrinsicsBounds,
    diac_box,
    diac_matrix,
    diac_min_eigenvalue,
    intrinsics_from_diac,
    pixel_intrinsics,
)

logger = logging.getLogger(__name__)

_DIAC_INDEX = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2))
_BOUND_MARGIN = 1e-6  # relative widening of the SDP bounds (26) against solver error
# The data fix the calibration only if the Jacobian of (24) in the five DIAC entries has
# full rank; below this singular-value ratio it is rank deficient to numerical precision.
RANK_TOLERANCE = 1e-7
# Above this first-order relative standard deviation of fx or fy the calibration is, in
# practice, not fixed by the data (a near-critical motion under noise).
MAX_FOCAL_UNCERTAINTY = 0.1
# Root bound tightening: at most this many rounds, stopping after a round in which every
# edge of the box kept more than this fraction of its width (measured on noisy 10- and
# 20-view problems: 0.5 sometimes stops after 2 rounds and leaves ~300 nodes to the
# search, 0.75 and 0.9 leave 2 nodes; 0.75 needs fewer rounds).
MAX_TIGHTENING_ROUNDS = 30
TIGHTENING_STALL = 0.75


@dataclass(frozen=True)
class MetricResult:
    omega: np.ndarray  # (3, 3) normalized DIAC, omega_33 = 1
    K_normalized: np.ndarray  # (3, 3) upper triangular, K_33 = 1, omega = K K^T
    K: np.ndarray  # (3, 3) pixels: T^-1 K_normalized
    lower_bound: float
    upper_bound: float
    nodes: int  # boxes bounded: the full box, then the search over the tightened box
    seconds: float
    solver_seconds: float  # Clarabel's own time (SDPs (26) + relaxations (28))
    certified: bool
    stop_reason: str  # "gap", "node_limit", "time_limit"
    history: tuple[Progress, ...] = field(default=())
    focal_uncertainty: float = 0.0  # first-order relative std of fx, fy (the larger)
    tightening_rounds: int = 0  # rounds of root bound tightening (10 small conic solves each)
    sdp_solves: int = 0  # nodes whose bounds (26) needed the SDPs (the rest used box corners)
    sdp_seconds: float = 0.0  # Clarabel time in those SDPs (part of solver_seconds)
    message: str = ""  # empty, or why the result deserves a second look

    @property
    def gap(self) -> float:
        return self.upper_bound - self.lower_bound


def normalize_homographies(H_inf: np.ndarray) -> np.ndarray:
    """H / cbrt(det H) for every view (22): unit determinant, sign included."""
    H = np.asarray(H_inf, dtype=float)
    if H.ndim != 3 or H.shape[1:] != (3, 3) or len(H) == 0:
        raise AutocalError(f"infinite homographies must have shape (m, 3, 3), got {H.shape}")
    if not np.all(np.isfinite(H)):
        raise AutocalError("infinite homographies contain NaN or infinite entries")
    det = np.linalg.det(H)
    size = np.linalg.norm(H, axis=(1, 2)) ** 3
    singular = np.flatnonzero(~(np.abs(det) > 1e-12 * size))
    if singular.size:
        raise AutocalError(f"infinite homography of view(s) {singular.tolist()} is singular")
    return H / np.cbrt(det)[:, None, None]


def diac_residuals(omega: np.ndarray, H: np.ndarray) -> np.ndarray:
    """omega - lambda_i H_i omega H_i^T with lambda_i = 1 / (h3_i^T omega h3_i), the terms of (24)."""
    mapped = H @ omega @ H.transpose(0, 2, 1)
    return omega[None] - mapped / mapped[:, 2, 2][:, None, None]


def diac_objective(omega: np.ndarray, H: np.ndarray) -> float:
    """Objective (24) at omega (omega_33 = 1), lambda_i from the equality constraint."""
    return float(np.sum(diac_residuals(omega, H) ** 2))


def _symmetric_basis() -> np.ndarray:
    E = np.zeros((6, 3, 3))
    for n, (j, k) in enumerate(_DIAC_INDEX + ((2, 2),)):
        E[n, j, k] = E[n, k, j] = 1.0
    return E


def _psd_rows(eps: float) -> tuple[list[tuple[int, float]], np.ndarray]:
    """Clarabel's PSD triangle (columnwise upper, off-diagonals * sqrt 2) of omega - eps I.

    Returns, per cone row, the (DIAC entry, coefficient) of -A and the constant b.
    """
    r2 = math.sqrt(2.0)
    entries = [(0, 1.0), (1, r2), (3, 1.0), (2, r2), (4, r2), (None, 0.0)]
    b = np.array([-eps, 0.0, -eps, 0.0, 0.0, 1.0 - eps])
    return entries, b


class _CscBuilder:
    """A fixed sparsity pattern whose values are given in construction (COO) order."""

    def __init__(self, rows: np.ndarray, cols: np.ndarray, shape: tuple[int, int]) -> None:
        order = np.arange(1, len(rows) + 1, dtype=float)
        pattern = sp.coo_matrix((order, (rows, cols)), shape=shape).tocsc()
        if pattern.nnz != len(rows):
            raise ValueError("duplicate entries in a sparsity pattern")
        self.permutation = pattern.data.astype(int) - 1
        self.pattern = pattern

    def matrix(self, values: np.ndarray) -> sp.csc_matrix:
        A = self.pattern.copy()
        A.data = np.asarray(values, dtype=float)[self.permutation]
        return A

    def data(self, values: np.ndarray) -> np.ndarray:
        return np.asarray(values, dtype=float)[self.permutation]


def _settings() -> clarabel.DefaultSettings:
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    settings.presolve_enable = False  # both needed for in-place data updates
    settings.input_sparse_dropzeros = False
    settings.chordal_decomposition_enable = False
    return settings


_SOLVED = (clarabel.SolverStatus.Solved, clarabel.SolverStatus.AlmostSolved)
_INFEASIBLE = (clarabel.SolverStatus.PrimalInfeasible,)


class DiacRelaxation:
    """Relaxation (28) and the bound SDPs (26) for fixed (normalized) H, built once."""

    def __init__(self, H: np.ndarray, min_eigenvalue: float, lifted_equality: bool = True) -> None:
        self.H = np.asarray(H, dtype=float)
        self.lifted_equality = lifted_equality
        self.eps = float(min_eigenvalue)
        self.m = len(self.H)
        h = self.H[:, 2, :]
        # h^T omega h = c . w + h_3^2, c over (w11, w12, w13, w22, w23)
        self.c = np.stack(
            [h[:, 0] ** 2, 2 * h[:, 0] * h[:, 1], 2 * h[:, 0] * h[:, 2], h[:, 1] ** 2, 2 * h[:, 1] * h[:, 2]], axis=1
        )
        self.c0 = h[:, 2] ** 2
        self.h_norm_sq = np.sum(h**2, axis=1)
        self._build_lambda_problem()
        self._build_relaxation()
        self._lambda_solver = None
        self._relaxation_solver = None
        self.sdp_solves = 0
        self.sdp_seconds = 0.0

    # --- the SDPs (26): 2m blocks of 5 variables, only b changes per node ---------------
    def _build_lambda_problem(self) -> None:
        m, blocks = self.m, 2 * self.m
        rows, cols, vals = [], [], []
        for j in range(blocks):  # box rows: +w <= u, -w <= -l
            for k in range(5):
                rows += [10 * j + k, 10 * j + 5 + k]
                cols += [5 * j + k, 5 * j + k]
                vals += [1.0, -1.0]
        psd_entries, psd_b = _psd_rows(self.eps)
        base = 10 * blocks
        for j in range(blocks):
            for r, (entry, coef) in enumerate(psd_entries):
                if entry is not None:
                    rows.append(base + 6 * j + r)
                    cols.append(5 * j + entry)
                    vals.append(-coef)
        n_rows = base + 6 * blocks
        self._lam_A = sp.coo_matrix((vals, (rows, cols)), shape=(n_rows, 5 * blocks)).tocsc()
        self._lam_P = sp.csc_matrix((5 * blocks, 5 * blocks))
        sign = np.tile([-1.0, 1.0], m)  # even block: maximize, odd block: minimize
        self._lam_q = (sign[:, None] * np.repeat(self.c, 2, axis=0)).ravel()
        self._lam_b_psd = np.tile(psd_b, blocks)
        self._lam_cones = [clarabel.NonnegativeConeT(base)] + [clarabel.PSDTriangleConeT(3)] * blocks

    def lambda_bounds(self, lower: np.ndarray, upper: np.ndarray) -> tuple[np.ndarray | None, np.ndarray | None, float]:
        """(L, U, solver seconds): L_i <= lambda_i <= U_i over the box with omega >= eps I (26).

        h^T omega h is linear, so over the bare box its max and min sit at corners; when
        every such corner is itself >= eps I it solves the SDP (26) exactly and no solver
        is needed (the usual case once boxes are small).  (None, None, t) when the box
        holds no omega >= eps I.
        """
        positive = self.c >= 0.0
        corners = np.concatenate([np.where(positive, upper, lower), np.where(positive, lower, upper)])  # max, min
        matrices = np.zeros((2 * self.m, 3, 3))
        for n, (j, k) in enumerate(_DIAC_INDEX):
            matrices[:, j, k] = matrices[:, k, j] = corners[:, n]
        matrices[:, 2, 2] = 1.0
        seconds = 0.0
        if np.all(np.linalg.eigvalsh(matrices)[:, 0] >= self.eps):
            quad_max = np.einsum("ij,ij->i", self.c, corners[: self.m]) + self.c0
            quad_min = np.einsum("ij,ij->i", self.c, corners[self.m :]) + self.c0
        else:
            box_b = np.tile(np.concatenate([upper, -lower]), 2 * self.m)
            b = np.concatenate([box_b, self._lam_b_psd])
            if self._lambda_solver is None:
                self._lambda_solver = clarabel.DefaultSolver(
                    self._lam_P, self._lam_q, self._lam_A, b, self._lam_cones, _settings()
                )
            else:
                self._lambda_solver.update(b=b)
            t0 = time.perf_counter()
            solution = self._lambda_solver.solve()
            seconds = time.perf_counter() - t0
            self.sdp_solves += 1
            self.sdp_seconds += seconds
            if solution.status in _INFEASIBLE:
                return None, None, seconds
            if solution.status not in _SOLVED:
                raise _SolverFailure(f"bound SDPs (26): {solution.status}")
            x = np.asarray(solution.x).reshape(2 * self.m, 5)
            quad_max = np.einsum("ij,ij->i", self.c, x[0::2]) + self.c0
            quad_min = np.einsum("ij,ij->i", self.c, x[1::2]) + self.c0
        quad_min = np.maximum(quad_min * (1.0 - _BOUND_MARGIN), self.eps * self.h_norm_sq)
        return 1.0 / (quad_max * (1.0 + _BOUND_MARGIN)), 1.0 / quad_min, seconds

    # --- relaxation (28): variables w (5), then per view v_i (5) and lambda_i -----------
    def _build_relaxation(self) -> None:
        m = self.m
        n = 5 + 6 * m
        E = _symmetric_basis()
        # residual_i = omega - H V_i H^T = M_i x + vec(E33)
        M = np.zeros((9 * m, n))
        for i, H in enumerate(self.H):
            M[9 * i : 9 * i + 9, 0:5] = E[:5].reshape(5, 9).T
            mapped = H @ E @ H.T  # (6, 3, 3): images of the basis, the last is E33 (lambda_i)
            M[9 * i : 9 * i + 9, 5 + 6 * i : 11 + 6 * i] = -mapped.reshape(6, 9).T
        c = np.tile(E[5].ravel(), m)
        self._P = sp.triu(sp.csc_matrix(2.0 * M.T @ M)).tocsc()
        self._q = 2.0 * M.T @ c
        self._constant = float(c @ c)
        self._M, self._c_res = M, c

        rows, cols = [], []
        # box on w (rows 0..9), lambda bounds (10..10+2m): constant coefficients
        for k in range(5):
            rows += [k, 5 + k]
            cols += [k, k]
        lam_col = 5 + 6 * np.arange(m) + 5
        for i in range(m):
            rows += [10 + 2 * i, 11 + 2 * i]
            cols += [int(lam_col[i])] * 2
        const_vals = [1.0, -1.0] * 5 + [1.0, -1.0] * m
        # McCormick (28): for view i, entry k, four rows of (v, w, lambda)
        base = 10 + 2 * m
        i_idx, k_idx, t_idx = np.meshgrid(np.arange(m), np.arange(5), np.arange(4), indexing="ij")
        mc_rows = base + 4 * (5 * i_idx + k_idx) + t_idx
        mc_rows = np.repeat(mc_rows[..., None], 3, axis=-1)
        mc_cols = np.stack([5 + 6 * i_idx + k_idx, k_idx, 5 + 6 * i_idx + 5], axis=-1)
        self._n_mccormick = 20 * m
        psd_base = base + 20 * m
        psd_entries, psd_b = _psd_rows(self.eps)
        psd_rows, psd_cols, psd_vals = [], [], []
        for r, (entry, coef) in enumerate(psd_entries):
            if entry is not None:
                psd_rows.append(psd_base + r)
                psd_cols.append(entry)
                psd_vals.append(-coef)
        # the lifted equality h3_i^T V_i h3_i = 1 (zero cone, after the PSD rows)
        eq_rows, eq_cols, eq_vals = [], [], []
        if self.lifted_equality:
            for i in range(m):
                for k in range(6):
                    eq_rows.append(psd_base + 6 + i)
                    eq_cols.append(5 + 6 * i + k)
                    eq_vals.append(self.c[i, k] if k < 5 else self.c0[i])
        n_eq = m if self.lifted_equality else 0
        all_rows = np.concatenate([rows, mc_rows.ravel(), psd_rows, eq_rows]).astype(int)
        all_cols = np.concatenate([cols, mc_cols.ravel(), psd_cols, eq_cols]).astype(int)
        self._n_rows = psd_base + 6 + n_eq
        self._relax_A = _CscBuilder(all_rows, all_cols, (self._n_rows, n))
        self._const_vals = np.array(const_vals)
        self._psd_vals = np.array(psd_vals + eq_vals)
        self._psd_b = np.concatenate([psd_b, np.ones(n_eq)])
        self._relax_cones = [clarabel.NonnegativeConeT(psd_base), clarabel.PSDTriangleConeT(3)]
        if n_eq:
            self._relax_cones.append(clarabel.ZeroConeT(n_eq))
        self.n = n

    def _relaxation_data(self, lower, upper, L, U) -> tuple[np.ndarray, np.ndarray]:
        l, u = lower[None, :], upper[None, :]
        Lc, Uc = L[:, None], U[:, None]
        one = np.ones((self.m, 5))
        # rows: v - U w - l lam <= -U l ; v - L w - u lam <= -L u ;
        #       -v + L w + l lam <= L l ; -v + U w + u lam <= U u
        coefficients = np.stack(
            [
                np.stack([one, -Uc * one, -l * one], -1),
                np.stack([one, -Lc * one, -u * one], -1),
                np.stack([-one, Lc * one, l * one], -1),
                np.stack([-one, Uc * one, u * one], -1),
            ],
            axis=2,
        )  # (m, 5, 4, 3)
        rhs = np.stack([-Uc * l, -Lc * u, Lc * l, Uc * u], axis=-1)  # (m, 5, 4)
        values = np.concatenate([self._const_vals, coefficients.ravel(), self._psd_vals])
        lam_b = np.stack([U, -L], axis=1).ravel()
        b = np.concatenate([upper, -lower, lam_b, rhs.ravel(), self._psd_b])
        return values, b

    def relaxation(self, lower, upper, L, U) -> tuple[float, np.ndarray | None, float]:
        """(lower bound, w of the minimizer, solver seconds) of relaxation (28) on the box."""
        values, b = self._relaxation_data(lower, upper, L, U)
        if self._relaxation_solver is None:
            A = self._relax_A.matrix(values)
            self._relaxation_solver = clarabel.DefaultSolver(self._P, self._q, A, b, self._relax_cones, _settings())
        else:
            self._relaxation_solver.update(A=self._relax_A.data(values), b=b)
        t0 = time.perf_counter()
        solution = self._relaxation_solver.solve()
        seconds = time.perf_counter() - t0
        if solution.status in _INFEASIBLE:
            return math.inf, None, seconds
        if solution.status not in _SOLVED:
            raise _SolverFailure(f"relaxation (28): {solution.status}")
        value = min(solution.obj_val, solution.obj_val_dual) + self._constant
        return max(value, 0.0), np.asarray(solution.x[:5]), seconds

    def tighten(self, lower: np.ndarray, upper: np.ndarray, value_bound: float) -> tuple[np.ndarray, np.ndarray, float]:
        """Shrink the box to the points whose objective (24) can be <= ``value_bound``.

        Optimality-based bound tightening: min and max of each w_k over relaxation (28)
        with the extra constraint ||residual|| <= sqrt(value_bound) (a second-order
        cone).  Every omega of the box with (24) <= value_bound lifts to a feasible point
        of it, so the global optimum stays inside.  A solve that does not succeed leaves
        its side of the box as it was.  Returns (lower, upper, solver seconds).
        """
        L, U, seconds = self.lambda_bounds(lower, upper)
        if L is None:
            return lower, upper, seconds
        values, b = self._relaxation_data(lower, upper, L, U)
        A = sp.vstack([self._relax_A.matrix(values), sp.csc_matrix((1, self.n)), sp.csc_matrix(-self._M)]).tocsc()
        b = np.concatenate([b, [math.sqrt(value_bound)], self._c_res])
        cones = self._relax_cones + [clarabel.SecondOrderConeT(1 + len(self._c_res))]
        P = sp.csc_matrix((self.n, self.n))
        new_lower, new_upper = lower.copy(), upper.copy()
        solver = None
        for k in range(5):
            for sense in (1.0, -1.0):
                q = np.zeros(self.n)
                q[k] = sense
                if solver is None:
                    solver = clarabel.DefaultSolver(P, q, A, b, cones, _settings())
                else:
                    solver.update(q=q)
                t0 = time.perf_counter()
                solution = solver.solve()
                seconds += time.perf_counter() - t0
                if solution.status not in _SOLVED:
                    continue
                # the smaller of the primal and dual objectives bounds the minimum from
                # below up to solver tolerance (1e-8), which the margin covers
                value = sense * min(solution.obj_val, solution.obj_val_dual)
                margin = 1e-7 * (upper[k] - lower[k]) + 1e-7 * (1.0 + abs(value))
                if sense > 0:
                    new_lower[k] = min(max(lower[k], value - margin), upper[k])
                else:
                    new_upper[k] = max(min(upper[k], value + margin), new_lower[k])
        return new_lower, new_upper, seconds

    def lower_bound(self, lower: np.ndarray, upper: np.ndarray) -> tuple[float, np.ndarray | None, float]:
        """Bound SDPs (26) then relaxation (28): (lower bound, w, solver seconds)."""
        L, U, t_lambda = self.lambda_bounds(lower, upper)
        if L is None:
            return math.inf, None, t_lambda
        value, w, t_relax = self.relaxation(lower, upper, L, U)
        return value, w, t_lambda + t_relax


class _SolverFailure(RuntimeError):
    pass


def relaxation_reference(
    H: np.ndarray, lower: np.ndarray, upper: np.ndarray, min_eigenvalue: float, lifted_equality: bool = True
) -> float:
    """Plain cvxpy statement of (26) and (28) on one box: the readable reference.

    ``H`` must already be normalized as metric_upgrade does.  Returns +inf if the box
    holds no omega >= eps I.  Slow (2m + 1 problems rebuilt); for tests only.
    """
    import cvxpy as cp

    m = len(H)
    eps_I = min_eigenvalue * np.eye(3)

    def domain(W):
        cons = [W[2, 2] == 1, W - eps_I >> 0]
        for n, (j, k) in enumerate(_DIAC_INDEX):
            cons += [W[j, k] >= lower[n], W[j, k] <= upper[n]]
        return cons

    L, U = np.zeros(m), np.zeros(m)
    for i in range(m):
        h = H[i, 2]
        values = []
        for sense in (cp.Maximize, cp.Minimize):
            W = cp.Variable((3, 3), symmetric=True)
            problem = cp.Problem(sense(h @ W @ h), domain(W))
            problem.solve(solver=cp.CLARABEL)
            if problem.status in ("infeasible", "infeasible_inaccurate"):
                return math.inf
            values.append(problem.value)
        L[i], U[i] = 1.0 / values[0], 1.0 / max(values[1], min_eigenvalue * float(h @ h))

    W = cp.Variable((3, 3), symmetric=True)
    V = [cp.Variable((3, 3), symmetric=True) for _ in range(m)]
    lam = cp.Variable(m)
    cons = domain(W) + [lam >= L, lam <= U]
    for i in range(m):
        cons.append(V[i][2, 2] == lam[i])
        if lifted_equality:  # h3^T V_i h3 = lambda_i h3^T omega h3 = 1, linear in V_i
            cons.append(H[i, 2] @ V[i] @ H[i, 2] == 1)
        for n, (j, k) in enumerate(_DIAC_INDEX):
            v, w, lo, hi = V[i][j, k], W[j, k], lower[n], upper[n]
            cons += [  # (28), i.e. (A.4) with x = omega_jk, y = lambda_i
                v <= U[i] * w + lo * lam[i] - U[i] * lo,
                v <= L[i] * w + hi * lam[i] - L[i] * hi,
                v >= L[i] * w + lo * lam[i] - L[i] * lo,
                v >= U[i] * w + hi * lam[i] - U[i] * hi,
            ]
    objective = sum(cp.sum_squares(W - H[i] @ V[i] @ H[i].T) for i in range(m))
    problem = cp.Problem(cp.Minimize(objective), cons)
    problem.solve(solver=cp.CLARABEL)
    if problem.status in ("infeasible", "infeasible_inaccurate"):
        return math.inf
    return float(problem.value)


def _feasible(w: np.ndarray, lower: np.ndarray, upper: np.ndarray, eps: float) -> bool:
    return bool(np.all(w >= lower) and np.all(w <= upper) and np.linalg.eigvalsh(diac_matrix(w))[0] >= eps)


def _refine(w0: np.ndarray, H: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """Local minimum of (24) from w0 within the box (the incumbent only; no certificate role).

    The caller checks the result against omega >= eps I; where the iterates leave the
    positive definite cone (h3^T omega h3 <= 0 is possible there) the residuals are
    replaced by a large constant so that the step is rejected.
    """
    x = np.clip(w0, lower, upper)
    free = upper > lower  # entries the bounds fix (e.g. a known principal point) stay put

    def residuals(z):
        w = x.copy()
        w[free] = z
        omega = diac_matrix(w)
        mapped = H @ omega @ H.transpose(0, 2, 1)
        if not np.all(mapped[:, 2, 2] > 0.0):
            return np.full(9 * len(H), 1e6)
        return (omega[None] - mapped / mapped[:, 2, 2][:, None, None]).ravel()

    if not np.any(free):
        return x
    result = scipy.optimize.least_squares(
        residuals, x[free], bounds=(lower[free], upper[free]), method="trf",
        xtol=1e-15, ftol=1e-15, gtol=1e-15, max_nfev=200,
    )
    x[free] = result.x
    return x


def _calibration_uncertainty(w: np.ndarray, H: np.ndarray, free: np.ndarray) -> tuple[float, float]:
    """(singular-value ratio of d residuals / d w, first-order relative std of fx, fy).

    Only the ``free`` entries count (those the bounds fix need no support from the
    data).  The residual noise level is estimated from the optimum of (24); only the 8
    entries per view other than the (3, 3) one (identically zero) count as observations.
    """
    def residuals(x):
        return diac_residuals(diac_matrix(x), H).ravel()

    steps = [d for d in np.diag(1e-6 * np.maximum(1.0, np.abs(w)))[free]]
    if not steps:
        return 1.0, 0.0
    J = np.stack([(residuals(w + d) - residuals(w - d)) / (2 * d.max()) for d in steps], axis=1)
    s = np.linalg.svd(J, compute_uv=False)
    ratio = float(s[-1] / s[0]) if s[0] > 0 else 0.0
    if ratio <= RANK_TOLERANCE:
        return ratio, math.inf
    dof = max(8 * len(H) - len(steps), 1)
    r = residuals(w)
    covariance = float(r @ r) / dof * np.linalg.inv(J.T @ J)
    def focals(x):
        K = intrinsics_from_diac(diac_matrix(x))
        return np.array([K[0, 0], K[1, 1]])

    gradients = np.stack([(focals(w + d) - focals(w - d)) / (2 * d.max()) for d in steps], axis=1)  # (2, free)
    variances = np.einsum("ij,jk,ik->i", gradients, covariance, gradients)
    return ratio, float(np.max(np.sqrt(np.maximum(variances, 0.0)) / focals(w)))


def metric_upgrade(
    H_inf: np.ndarray,
    image_size: tuple[float, float],
    bounds: IntrinsicsBounds = IntrinsicsBounds(),
    *,
    epsilon: float = 1e-5,
    max_nodes: int = 20_000,
    max_seconds: float = 120.0,
    refine: bool = True,
    tighten: bool = True,
    lifted_equality: bool = True,
    progress: Callable[[Progress], None] | None = None,
) -> MetricResult:
    """Globally optimal DIAC (24) by branch and bound over the DIAC box of ``bounds``.

    ``H_inf`` (m, 3, 3): infinite homographies in normalized image coordinates (any
    scale per view).  ``epsilon``: absolute gap on (24) at which the result is
    certified (the paper's 1e-5).  Raises AutocalError for bad bounds, singular
    homographies, or data that do not fix the calibration (pure translation, rotations
    all about one axis, ...: rank-deficient Jacobian of (24) at the optimum, or a
    first-order focal uncertainty above MAX_FOCAL_UNCERTAINTY).  A node or time limit
    returns ``certified=False`` with the gap reached; ``max_nodes`` counts every box
    bounded, the full box included, so root tightening needs ``max_nodes >= 2``, and
    ``max_seconds`` is checked by the search only (tightening rounds are not cut).
    ``refine``: local refinement of the incumbent; ``tighten``: root bound tightening;
    ``lifted_equality=False``: the paper's relaxation (28) exactly (see the module
    docstring); the last three are for comparisons, the defaults are the fast path.
    """
    start = time.perf_counter()
    H = normalize_homographies(H_inf)
    lower, upper = diac_box(bounds, image_size)
    eps = diac_min_eigenvalue(bounds, image_size)
    relaxation = DiacRelaxation(H, eps, lifted_equality=lifted_equality)
    best: list = [math.inf, None]  # incumbent value and point, across tightening and search

    def bound(box_lower: np.ndarray, box_upper: np.ndarray) -> NodeBound:
        try:
            value, w, seconds = relaxation.lower_bound(box_lower, box_upper)
        except _SolverFailure as failure:
            logger.warning("metric upgrade: %s on box %s..%s; box kept open", failure, box_lower, box_upper)
            return NodeBound(lower_bound=math.nan)
        if w is None:
            return NodeBound(lower_bound=value, solver_seconds=seconds)
        point = np.clip(w, box_lower, box_upper)
        if not _feasible(point, lower, upper, eps):
            return NodeBound(lower_bound=value, solver_seconds=seconds)
        point_value = diac_objective(diac_matrix(point), H)
        if refine and point_value < best[0]:
            refined = _refine(point, H, lower, upper)
            if _feasible(refined, lower, upper, eps):
                refined_value = diac_objective(diac_matrix(refined), H)
                if refined_value < point_value:
                    point, point_value = refined, refined_value
        if point_value < best[0]:
            best[0], best[1] = point_value, point
        return NodeBound(lower_bound=value, point=point, value=point_value, solver_seconds=seconds)

    box_lower, box_upper = lower, upper
    tightening_seconds, rounds, root_nodes = 0.0, 0, 0
    tightening_history: list[Progress] = []
    if tighten and max_nodes > 1:  # the full box's bound counts as a node
        root = bound(lower, upper)
        tightening_seconds, root_nodes = root.solver_seconds, 1
        # Bound tightening at the root: each round shrinks the box to where (24) can
        # still be within epsilon of the incumbent; rounds stop once they stall.
        while root.lower_bound < math.inf and best[1] is not None and rounds < MAX_TIGHTENING_ROUNDS:
            new_lower, new_upper, seconds = relaxation.tighten(box_lower, box_upper, best[0] + epsilon)
            tightening_seconds += seconds
            rounds += 1
            shrink = (new_upper - new_lower) / np.maximum(box_upper - box_lower, 1e-300)
            box_lower, box_upper = new_lower, new_upper
            state = Progress(1, min(root.lower_bound, best[0]), best[0], 1, time.perf_counter() - start)
            tightening_history.append(state)
            if progress is not None:
                progress(state)
            if shrink.min() > TIGHTENING_STALL:
                break
    search: BnBResult = branch_and_bound(
        bound,
        box_lower,
        box_upper,
        abs_gap=epsilon,
        max_nodes=max_nodes - root_nodes,
        max_seconds=max(max_seconds - (time.perf_counter() - start), 0.0),
        incumbent=None if best[1] is None else (best[1], best[0]),
        progress=progress,
    )
    if search.x is None:
        raise AutocalError(
            "metric upgrade: no DIAC inside the intrinsics bounds is positive definite"
            if search.stop_reason == "infeasible"
            else f"metric upgrade: no feasible DIAC found ({search.stop_reason} after {search.nodes} nodes)"
        )
    # The conditioning diagnostics need the residual at a local minimum, not at an
    # incumbent a node limit may have left far from one.
    local = _refine(search.x, H, lower, upper)
    if not _feasible(local, lower, upper, eps):
        local = search.x
    local_value = diac_objective(diac_matrix(local), H)
    x, upper_bound = search.x, search.upper_bound
    if refine and local_value < upper_bound:
        x, upper_bound = local, local_value
    omega = diac_matrix(x)
    K_normalized = intrinsics_from_diac(omega)
    K = pixel_intrinsics(K_normalized, image_size)

    ratio, focal_uncertainty = _calibration_uncertainty(local, H, upper > lower)
    if ratio <= RANK_TOLERANCE:
        raise AutocalError(
            "metric upgrade: the views do not fix the calibration (the infinite homographies leave a "
            "family of DIACs with the same cost: pure translation, or rotations all about one axis?)"
        )
    if focal_uncertainty > MAX_FOCAL_UNCERTAINTY:
        raise AutocalError(
            f"metric upgrade: the views barely fix the calibration (focal length uncertain by about "
            f"{100 * focal_uncertainty:.0f} %): the motion is close to critical (nearly pure translation, "
            "or rotations nearly about one axis)"
        )

    messages = []
    if not search.certified:
        gap = upper_bound - min(search.lower_bound, upper_bound)
        messages.append(f"not certified: {search.stop_reason} after {search.nodes} nodes, gap {gap:.3g}")
    at_bounds = bounds.parameters_at_bounds(K, image_size)
    if at_bounds:
        messages.append(f"the estimate of {', '.join(at_bounds)} lies on or outside the intrinsics bounds: widen them")
    message = "; ".join(messages)
    if message:
        logger.warning("metric upgrade: %s", message)
    return MetricResult(
        omega=omega,
        K_normalized=K_normalized,
        K=K,
        lower_bound=min(search.lower_bound, upper_bound),
        upper_bound=upper_bound,
        nodes=search.nodes + root_nodes,
        seconds=time.perf_counter() - start,
        solver_seconds=search.solver_seconds + tightening_seconds,
        certified=search.certified,
        stop_reason=search.stop_reason,
        history=tuple(tightening_history) + search.history,
        focal_uncertainty=focal_uncertainty,
        tightening_rounds=rounds,
        sdp_solves=relaxation.sdp_solves,
        sdp_seconds=relaxation.sdp_seconds,
        message=message,
    )
