"""The metric stage's bounding problems: the SDPs (26) and relaxation (28) for Clarabel (Sect. 7.2-7.3).

From Chandraker, Agarwal, Kriegman, Belongie, "Globally optimal algorithms for
stratified autocalibration", IJCV 2010.  On a box of the five DIAC entries (w11,
w12, w13, w22, w23) intersected with omega >= eps I, the SDPs (26) bound each
lambda_i of (24), L_i <= lambda_i <= U_i, and relaxation (28) (the McCormick rows
(A.4) for V_i = lambda_i omega, with the PSD cone) bounds (24) from below; with a
cap on (24) the same program gives the bound tightening of
:mod:`colmap_autocal.stratified.metric`.  Choices beyond the paper, each valid
(every feasible point of (24) satisfies them):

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
* Both bounding problems are built once; a node only updates the constraint data.

Square pixels and zero skew (``square=True``, the default camera model of the metric
stage): omega = [[t + u^2, uv, u], [uv, t + v^2, v], [u, v, 1]] with t = f^2, three
unknowns.  The search is over a box of (t, u, v); relaxation (28) keeps its variables
(w on the w box the (t, u, v) box maps to, v_i, lambda_i) and gains t, U2 ~ u^2 and
V2 ~ v^2 with the model's equalities w11 = t + U2, w22 = t + V2, the McCormick rows
(A.4) of w12 = w13 w23 on the (u, v) box, and the convex envelopes of the squares
(U2 >= w13^2, a rotated second-order cone, and the secant above it).  Every DIAC of
the model in the box lifts to a feasible point, so the bound is valid for the model;
as the box shrinks the envelopes become exact and the gap closes.

:func:`colmap_autocal.testing.reference_solvers.diac_relaxation_reference` states (26)
and (28) plainly, for the tests.
"""

from __future__ import annotations

import math
import time

import clarabel
import numpy as np
import scipy.sparse as sp

from colmap_autocal.bnb.conic import SOLVED, FixedPattern, update_settings

# The order of the DIAC entries searched: (w11, w12, w13, w22, w23), omega_33 = 1.
DIAC_INDEX = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2))
_BOUND_MARGIN = 1e-6  # relative widening of the SDP bounds (26) against solver error


def _symmetric_basis() -> np.ndarray:
    E = np.zeros((6, 3, 3))
    for n, (j, k) in enumerate(DIAC_INDEX + ((2, 2),)):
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


def _settings() -> clarabel.DefaultSettings:
    settings = update_settings()
    settings.chordal_decomposition_enable = False  # in-place updates need it off as well
    return settings


_INFEASIBLE = (clarabel.SolverStatus.PrimalInfeasible,)


class DiacRelaxation:
    """Relaxation (28) and the bound SDPs (26) for fixed (normalized) H, built once."""

    def __init__(
        self, H: np.ndarray, min_eigenvalue: float, lifted_equality: bool = True, square: bool = False
    ) -> None:
        self.H = np.asarray(H, dtype=float)
        self.lifted_equality = lifted_equality
        self.square = square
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
        for n, (j, k) in enumerate(DIAC_INDEX):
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
            if solution.status not in SOLVED:
                raise SolverFailure(f"bound SDPs (26): {solution.status}")
            x = np.asarray(solution.x).reshape(2 * self.m, 5)
            quad_max = np.einsum("ij,ij->i", self.c, x[0::2]) + self.c0
            quad_min = np.einsum("ij,ij->i", self.c, x[1::2]) + self.c0
        quad_min = np.maximum(quad_min * (1.0 - _BOUND_MARGIN), self.eps * self.h_norm_sq)
        return 1.0 / (quad_max * (1.0 + _BOUND_MARGIN)), 1.0 / quad_min, seconds

    # --- relaxation (28): variables w (5), then per view v_i (5) and lambda_i -----------
    # (square model: then t, U2, V2)
    def _build_relaxation(self) -> None:
        m = self.m
        self.t_index = 5 + 6 * m  # t = f^2 of the square model (unused otherwise)
        n = 5 + 6 * m + (3 if self.square else 0)
        E = _symmetric_basis()
        # residual_i = omega - H V_i H^T = M_i x + vec(E33); M is sparse (11 columns a row):
        # dense, M^T M cost 21 GFlop and 0.6 s of the metric stage at 400 views
        mapped = np.einsum("iab,kbc,idc->ikad", self.H, E, self.H)  # (m, 6, 3, 3): images of the basis, E33 last
        M = sp.hstack([
            sp.csr_matrix(np.tile(E[:5].reshape(5, 9).T, (m, 1))),
            sp.block_diag(list(-mapped.reshape(m, 6, 9).transpose(0, 2, 1)), format="csr"),
            sp.csr_matrix((9 * m, n - 5 - 6 * m)),
        ]).tocsc()
        c = np.tile(E[5].ravel(), m)
        self._P = sp.triu(2.0 * (M.T @ M)).tocsc()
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
        sq_rows, sq_cols = _square_pattern(psd_base + 6 + n_eq, self.t_index) if self.square else ([], [])
        all_rows = np.concatenate([rows, mc_rows.ravel(), psd_rows, eq_rows, sq_rows]).astype(int)
        all_cols = np.concatenate([cols, mc_cols.ravel(), psd_cols, eq_cols, sq_cols]).astype(int)
        self._n_rows = psd_base + 6 + n_eq + (SQUARE_ROWS if self.square else 0)
        self._relax_A = FixedPattern(all_rows, all_cols, (self._n_rows, n))
        self._const_vals = np.array(const_vals)
        self._psd_vals = np.array(psd_vals + eq_vals)
        self._psd_b = np.concatenate([psd_b, np.ones(n_eq)])
        self._relax_cones = [clarabel.NonnegativeConeT(psd_base), clarabel.PSDTriangleConeT(3)]
        if n_eq:
            self._relax_cones.append(clarabel.ZeroConeT(n_eq))
        if self.square:
            self._relax_cones += [
                clarabel.NonnegativeConeT(8), clarabel.ZeroConeT(2),
                clarabel.SecondOrderConeT(3), clarabel.SecondOrderConeT(3),
            ]
        self.n = n

    def _relaxation_data(self, lower, upper, L, U, model_box=None) -> tuple[np.ndarray, np.ndarray]:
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
        if self.square:
            if model_box is None:
                raise ValueError("the square model's relaxation needs the (t, u, v) box")
            sq_values, sq_b = _square_data(*model_box)
            values, b = np.concatenate([values, sq_values]), np.concatenate([b, sq_b])
        return values, b

    def _point(self, x) -> np.ndarray:
        """w (5) of a solution, then t for the square model."""
        x = np.asarray(x)
        return np.append(x[:5], x[self.t_index]) if self.square else x[:5].copy()

    def relaxation(self, lower, upper, L, U, model_box=None) -> tuple[float, np.ndarray | None, float]:
        """(lower bound, w of the minimizer (and its t, square model), solver seconds) of relaxation (28)."""
        values, b = self._relaxation_data(lower, upper, L, U, model_box)
        if self._relaxation_solver is None:
            A = self._relax_A.matrix(self._relax_A.data(values))
            self._relaxation_solver = clarabel.DefaultSolver(self._P, self._q, A, b, self._relax_cones, _settings())
        else:
            self._relaxation_solver.update(A=self._relax_A.data(values), b=b)
        t0 = time.perf_counter()
        solution = self._relaxation_solver.solve()
        seconds = time.perf_counter() - t0
        if solution.status in _INFEASIBLE:
            return math.inf, None, seconds
        if solution.status not in SOLVED:
            raise SolverFailure(f"relaxation (28): {solution.status}")
        value = min(solution.obj_val, solution.obj_val_dual) + self._constant
        return max(value, 0.0), self._point(solution.x), seconds

    def tighten(
        self, lower: np.ndarray, upper: np.ndarray, value_bound: float, model_box=None
    ) -> tuple[np.ndarray, np.ndarray, float]:
        """Shrink the box to the points whose objective (24) can be <= ``value_bound``.

        Optimality-based bound tightening: min and max of each w_k over relaxation (28)
        with the extra constraint ||residual|| <= sqrt(value_bound) (a second-order
        cone).  Every omega of the box with (24) <= value_bound lifts to a feasible point
        of it, so the global optimum stays inside.  A solve that does not succeed leaves
        its side of the box as it was.  Returns (lower, upper, solver seconds): of the w
        box, or for the square model of ``model_box``, the (t, u, v) box.
        """
        L, U, seconds = self.lambda_bounds(lower, upper)
        # the variables tightened: w's five entries, or the square model's (t, w13, w23)
        if model_box is None:
            variables, box_lower, box_upper = list(range(5)), lower, upper
        else:
            variables, (box_lower, box_upper) = [self.t_index, 2, 4], model_box
        box_lower, box_upper = np.asarray(box_lower, dtype=float), np.asarray(box_upper, dtype=float)
        if L is None:
            return box_lower, box_upper, seconds
        values, b = self._relaxation_data(lower, upper, L, U, model_box)
        relaxation_A = self._relax_A.matrix(self._relax_A.data(values))
        A = sp.vstack([relaxation_A, sp.csc_matrix((1, self.n)), -self._M]).tocsc()
        b = np.concatenate([b, [math.sqrt(value_bound)], self._c_res])
        cones = self._relax_cones + [clarabel.SecondOrderConeT(1 + len(self._c_res))]
        P = sp.csc_matrix((self.n, self.n))
        new_lower, new_upper = box_lower.copy(), box_upper.copy()
        solver = None
        for k, variable in enumerate(variables):
            for sense in (1.0, -1.0):
                q = np.zeros(self.n)
                q[variable] = sense
                if solver is None:
                    solver = clarabel.DefaultSolver(P, q, A, b, cones, _settings())
                else:
                    solver.update(q=q)
                t0 = time.perf_counter()
                solution = solver.solve()
                seconds += time.perf_counter() - t0
                if solution.status not in SOLVED:
                    continue
                # the smaller of the primal and dual objectives bounds the minimum from
                # below up to solver tolerance (1e-8), which the margin covers
                value = sense * min(solution.obj_val, solution.obj_val_dual)
                margin = 1e-7 * (box_upper[k] - box_lower[k]) + 1e-7 * (1.0 + abs(value))
                if sense > 0:
                    new_lower[k] = min(max(box_lower[k], value - margin), box_upper[k])
                else:
                    new_upper[k] = max(min(box_upper[k], value + margin), new_lower[k])
        return new_lower, new_upper, seconds

    def lower_bound(
        self, lower: np.ndarray, upper: np.ndarray, model_box=None
    ) -> tuple[float, np.ndarray | None, float]:
        """Bound SDPs (26) then relaxation (28): (lower bound, w (and t, square model), solver seconds).

        ``lower``, ``upper``: the w box; ``model_box``: the square model's (t, u, v)
        box (lower, upper), whose DIACs the w box must hold.
        """
        L, U, t_lambda = self.lambda_bounds(lower, upper)
        if L is None:
            return math.inf, None, t_lambda
        value, w, t_relax = self.relaxation(lower, upper, L, U, model_box)
        return value, w, t_lambda + t_relax


# The square model's rows after those of (28): 8 inequalities, 2 equalities, two 3-cones.
SQUARE_ROWS = 16


def _square_pattern(row0: int, t: int) -> tuple[list[int], list[int]]:
    """(rows, cols) of the square model's constraints, in the order :func:`_square_data` gives values.

    Columns: w = 0..4 (w11, w12, w13, w22, w23), t, U2 = t + 1, V2 = t + 2.
    """
    U2, V2 = t + 1, t + 2
    entries = [
        # McCormick (A.4) of w12 = w13 w23, four rows over (w12, w13, w23)
        *[(row0 + r, c) for r in range(4) for c in (1, 2, 4)],
        (row0 + 4, U2), (row0 + 4, 2),  # secant: U2 <= (ul + uu) w13 - ul uu
        (row0 + 5, V2), (row0 + 5, 4),
        (row0 + 6, t), (row0 + 7, t),  # tl <= t <= tu
        (row0 + 8, 0), (row0 + 8, t), (row0 + 8, U2),  # w11 - t - U2 = 0
        (row0 + 9, 3), (row0 + 9, t), (row0 + 9, V2),  # w22 - t - V2 = 0
        # U2 >= w13^2: ((U2 + 1) / 2, (U2 - 1) / 2, w13) in the second-order cone
        (row0 + 10, U2), (row0 + 11, U2), (row0 + 12, 2),
        (row0 + 13, V2), (row0 + 14, V2), (row0 + 15, 4),
    ]
    return [r for r, _ in entries], [c for _, c in entries]


def _square_data(box_lower: np.ndarray, box_upper: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(A values, b) of the square model's rows for the (t, u, v) box (Clarabel: b - A x in the cones)."""
    (tl, ul, vl), (tu, uu, vu) = (np.asarray(x, dtype=float) for x in (box_lower, box_upper))
    values = [
        -1.0, vl, ul,  # w12 >= ul v + vl u - ul vl
        -1.0, vu, uu,  # w12 >= uu v + vu u - uu vu
        1.0, -vl, -uu,  # w12 <= uu v + vl u - uu vl
        1.0, -vu, -ul,  # w12 <= ul v + vu u - ul vu
        1.0, -(ul + uu),
        1.0, -(vl + vu),
        1.0, -1.0,
        1.0, -1.0, -1.0,
        1.0, -1.0, -1.0,
        -0.5, -0.5, -1.0,
        -0.5, -0.5, -1.0,
    ]
    b = [ul * vl, uu * vu, -uu * vl, -ul * vu, -ul * uu, -vl * vu, tu, -tl, 0.0, 0.0, 0.5, -0.5, 0.0, 0.5, -0.5, 0.0]
    return np.array(values), np.array(b)


class SolverFailure(RuntimeError):
    """Clarabel ended a bounding problem neither solved nor infeasible (the box stays open)."""
