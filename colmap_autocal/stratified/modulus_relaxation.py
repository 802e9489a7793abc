"""Relaxation (21) of the modulus objective on one box, as a Clarabel SOCP (Sect. 6).

From Chandraker, Agarwal, Kriegman, Belongie, "Globally optimal algorithms for
stratified autocalibration", IJCV 2010.  Per box: bounds on a_j, b_j, c_j, d of
(16)-(18) over the box intersected with the chirality polytope
(:mod:`colmap_autocal.stratified.polytope`), the envelopes of
:mod:`colmap_autocal.bnb.envelopes` (Appendix A) for the terms f_j = c_j^(1/3) a_j,
g_j = d^(1/3) b_j and for d^(8/3), the polytope's facets as linear rows and the
rotated cone r e >= sum (f_j - g_j)^2 of (20).  The program is assembled once as
Clarabel matrices with a fixed sparsity pattern (:mod:`colmap_autocal.bnb.conic`)
and only its values are updated per box (:class:`ModulusRelaxation`);
:func:`colmap_autocal.testing.reference_solvers.modulus_relaxation_reference` is the
same program stated plainly, for the tests.  With a cap r <= U on the
objective it also gives the optimality-based bounds tightening of
:mod:`colmap_autocal.stratified.affine` (not in the paper).
"""

from __future__ import annotations

import itertools
import math
import time
from dataclasses import dataclass
from typing import Callable

import clarabel
import numpy as np
import scipy.sparse as sp

from colmap_autocal.bnb.conic import SOLVED, FixedPattern, safe_minimum, update_settings
from colmap_autocal.bnb.envelopes import (
    CBRT_TIMES_ROWS,
    CBRT_TIMES_VARS,
    LIFTED_ROWS,
    cbrt_times_rows,
    power_8_3_over_rows,
)
from colmap_autocal.stratified.modulus import FrameForms

# Absolute slack (relative to |v|) on each end found by bounds tightening, beyond the
# solver's own duality gap.
_TIGHTEN_MARGIN = 1e-9


@dataclass(frozen=True)
class TermBounds:
    """Bounds over one box of the linear forms (rows of FrameForms.W)."""

    low: np.ndarray  # (3M + 1,)
    high: np.ndarray  # (3M + 1,)


def term_intervals(forms: FrameForms, bounds: TermBounds) -> tuple[np.ndarray, ...]:
    """x and y of the 2M terms z = x^(1/3) y: f_j = c_j^(1/3) a_j, g_j = x_j^(1/3) b_j (x_j = d for one camera).

    Returns (x_index, y_index, x_l, x_u, y_l, y_u): indices are rows of W.
    """
    M = forms.num_views
    j = np.arange(M)
    x_index = np.concatenate([2 * M + j, forms.g_rows])
    y_index = np.concatenate([j, M + j])
    return (
        x_index,
        y_index,
        bounds.low[x_index],
        bounds.high[x_index],
        bounds.low[y_index],
        bounds.high[y_index],
    )


@dataclass(frozen=True)
class RelaxationSolution:
    """One solve of (21): its lower bound, the minimiser's v (3,), Clarabel's status and time."""

    lower_bound: float  # NaN when the solver failed
    v: np.ndarray | None
    status: str
    solver_seconds: float


class ModulusRelaxation:
    """The SOCP (21) in Clarabel's form, sparsity fixed once, values updated per box.

    Variables: v (3), r, e, f (M), g (M), then per term t (and y_p with the exact
    halves).  Rows: 8 or 13 per term (:func:`cbrt_times_rows`), the box (6), the
    polytope's facets, e <= chord of d^(8/3) (A.1), all nonnegative; then the
    rotated cone as the second-order cone (r + e, r - e, 2 (f - g)), which says
    r e >= |f - g|^2 with r, e >= 0.

    ``exact_halves`` adds (A.6)/(A.7) where x and y keep their signs.  Off by default:
    on the scenes of Table 1 they leave every node count unchanged (the lifted
    envelope is as tight where it matters) and cost 60 % more rows.

    ``cap`` adds the row r <= cap (its value is given per call of :meth:`tighten`),
    for optimality-based bounds tightening: min / max of each v_i over the relaxed
    sublevel set of the incumbent.
    """

    def __init__(
        self,
        forms: FrameForms,
        facets: np.ndarray,
        settings: dict | None = None,
        exact_halves: bool = False,
        cap: bool = False,
    ) -> None:
        self.forms = forms
        self.cap = cap
        self.facets = np.asarray(facets, dtype=float)
        self.exact_halves = exact_halves
        M = forms.num_views
        T = 2 * M
        self.num_views, self.num_terms = M, T
        rows_per_term = CBRT_TIMES_ROWS if exact_halves else LIFTED_ROWS
        aux_per_term = CBRT_TIMES_VARS - 3 if exact_halves else 1
        self.rows_per_term = rows_per_term
        self.num_vars = 5 + 2 * M + aux_per_term * T
        z_cols = 5 + np.arange(T)  # f_1..f_M then g_1..g_M
        aux = 5 + 2 * M + aux_per_term * np.arange(T)
        # term block: rows (T, rows_per_term), columns v0 v1 v2 z t [y_p]
        columns = [np.zeros(T), np.ones(T), np.full(T, 2), z_cols] + [aux + k for k in range(aux_per_term)]
        cols = np.stack(columns, axis=1).astype(np.int64)
        width = cols.shape[1]
        term_rows = np.arange(T * rows_per_term).reshape(T, rows_per_term)
        r_term = np.repeat(term_rows[:, :, None], width, axis=2)
        c_term = np.repeat(cols[:, None, :], rows_per_term, axis=1)
        self.num_term_rows = T * rows_per_term
        row = self.num_term_rows
        box_r = row + np.arange(6)
        box_c = np.tile(np.arange(3), 2)
        box_v = np.concatenate([np.ones(3), -np.ones(3)])
        row += 6
        k = len(self.facets)
        facet_r = np.repeat(row + np.arange(k), 3)
        facet_c = np.tile(np.arange(3), k)
        facet_v = -self.facets[:, :3].ravel()
        row += k
        self.e_row = row
        e_r = np.full(4, row)
        e_c = np.array([0, 1, 2, 4])
        row += 1
        # optional row r <= cap (b holds the cap): the sublevel set of bounds tightening
        self.cap_row = row if cap else -1
        cap_r, cap_c, cap_v = (np.array([row]), np.array([3]), np.ones(1)) if cap else (np.zeros(0, int),) * 2 + (np.zeros(0),)
        row += int(cap)
        self.num_linear = row
        soc_r = np.concatenate([[row, row, row + 1, row + 1], row + 2 + np.arange(M), row + 2 + np.arange(M)])
        soc_c = np.concatenate([[3, 4, 3, 4], 5 + np.arange(M), 5 + M + np.arange(M)])
        soc_v = np.concatenate([[-1.0, -1.0, -1.0, 1.0], np.full(M, -2.0), np.full(M, 2.0)])
        self.num_rows = row + M + 2

        all_r = np.concatenate([r_term.ravel(), box_r, facet_r, e_r, cap_r, soc_r])
        all_c = np.concatenate([c_term.ravel(), box_c, facet_c, e_c, cap_c, soc_c])
        self._pattern = FixedPattern(all_r, all_c, (self.num_rows, self.num_vars))
        self._num_term_entries = r_term.size
        self._data = np.concatenate([np.zeros(r_term.size), box_v, facet_v, np.zeros(4), cap_v, soc_v])
        self._b = np.zeros(self.num_rows)
        self._b[self.num_term_rows + 6 : self.num_term_rows + 6 + k] = self.facets[:, 3]
        self._q = np.zeros(self.num_vars)
        self._q[3] = 1.0
        self._P = sp.csc_matrix((self.num_vars, self.num_vars))
        self._cones = [clarabel.NonnegativeConeT(self.num_linear), clarabel.SecondOrderConeT(M + 2)]
        self._settings = update_settings()
        # The lower bound must be accurate well below the paper's epsilon (1e-7).
        self._settings.tol_gap_abs = 1e-9
        self._settings.tol_gap_rel = 1e-8
        if cap:
            # Tightening needs ends of v (order one in the centred frame) to ~1e-7 only,
            # and tighten() moves each end out by the duality gap: a looser stop halves
            # the interior-point iterations without losing validity.
            self._settings.tol_gap_abs = 1e-7
            self._settings.tol_gap_rel = 1e-5
        for key, value in (settings or {}).items():
            setattr(self._settings, key, value)
        self._solver: clarabel.DefaultSolver | None = None
        self.solves = 0

    def data(self, lower: np.ndarray, upper: np.ndarray, bounds: TermBounds) -> tuple[np.ndarray, np.ndarray]:
        """CSC values of A and the vector b for one box."""
        forms = self.forms
        x_index, y_index, x_l, x_u, y_l, y_u = term_intervals(forms, bounds)
        G, h = cbrt_times_rows(x_l, x_u, y_l, y_u, self.exact_halves)  # over (x, y, z, t[, y_p])
        Wx, Wy = forms.W[x_index], forms.W[y_index]
        v_coef = G[..., 0:1] * Wx[:, None, :3] + G[..., 1:2] * Wy[:, None, :3]  # (T, rows, 3)
        rhs = h - G[..., 0] * Wx[:, None, 3] - G[..., 1] * Wy[:, None, 3]
        block = np.concatenate([v_coef, G[..., 2:]], axis=2)  # (T, rows, 3 + 1 + aux)
        data = self._data.copy()
        data[: self._num_term_entries] = block.ravel()
        Ge, he = power_8_3_over_rows(bounds.low[-1], bounds.high[-1])  # over (d, e)
        wd = forms.d
        data[self._num_term_entries + 6 + 3 * len(self.facets) :][:4] = np.concatenate(
            [Ge[0, 0] * wd[:3], [Ge[0, 1]]]
        )
        b = self._b.copy()
        b[: self.num_term_rows] = rhs.ravel()
        b[self.num_term_rows : self.num_term_rows + 3] = upper
        b[self.num_term_rows + 3 : self.num_term_rows + 6] = -lower
        b[self.e_row] = he[0] - Ge[0, 0] * wd[3]
        return self._pattern.data(data), b

    def solve(self, lower: np.ndarray, upper: np.ndarray, bounds: TermBounds) -> RelaxationSolution:
        data, b = self.data(lower, upper, bounds)
        if self._solver is None:
            A = self._pattern.matrix(data)
            self._solver = clarabel.DefaultSolver(self._P, self._q, A, b, self._cones, self._settings)
        else:
            self._solver.update(A=data, b=b)
        start = time.perf_counter()
        solution = self._solver.solve()
        seconds = time.perf_counter() - start
        self.solves += 1
        status = str(solution.status)
        if solution.status in SOLVED:
            lower_bound = min(float(solution.obj_val), float(solution.obj_val_dual))
            return RelaxationSolution(lower_bound, np.array(solution.x[:3]), status, seconds)
        if solution.status == clarabel.SolverStatus.PrimalInfeasible:
            return RelaxationSolution(math.inf, None, status, seconds)
        return RelaxationSolution(math.nan, None, status, seconds)

    def tighten(
        self,
        lower: np.ndarray,
        upper: np.ndarray,
        bounds: TermBounds,
        cap: float,
        rebound: Callable[[np.ndarray, np.ndarray], TermBounds | None] | None = None,
    ) -> tuple[np.ndarray, np.ndarray, float] | None:
        """Optimality-based bounds tightening: a box around {v: (21) holds with r <= cap}.

        Every point of the box whose objective (19) is at most ``cap`` satisfies the
        relaxation with r <= cap, so it stays in the returned box.  min and max of each
        v_i are solved in turn, each over the box already narrowed by the previous
        ones (the envelopes of the original box stay valid on a sub-box; ``rebound``,
        if given, recomputes the bounds of the terms on the narrowed box, which
        tightens the envelopes as well; None from it means the box left the
        polytope).  Each end is
        moved by the solver's duality gap less than its optimum, so that an inexact
        solve cannot cut a point off.  Returns (lower, upper, solver seconds), or None
        when no point of the box reaches ``cap``.  Needs ``cap=True`` at construction.
        """
        if not self.cap:
            raise ValueError("tighten() needs a relaxation built with cap=True")
        data, b = self.data(lower, upper, bounds)
        b[self.cap_row] = cap
        lower, upper = lower.copy(), upper.copy()
        seconds = 0.0
        for i, sign in itertools.product(range(3), (1.0, -1.0)):
            q = np.zeros(self.num_vars)
            q[i] = sign
            if self._solver is None:
                A = self._pattern.matrix(data)
                self._solver = clarabel.DefaultSolver(self._P, q, A, b, self._cones, self._settings)
            else:
                self._solver.update(q=q, A=data, b=b)
            start = time.perf_counter()
            solution = self._solver.solve()
            seconds += time.perf_counter() - start
            self.solves += 1
            if solution.status == clarabel.SolverStatus.PrimalInfeasible:
                return None
            if solution.status not in SOLVED:
                continue
            end = safe_minimum(solution, _TIGHTEN_MARGIN)
            if sign > 0:
                lower[i] = min(max(lower[i], end), upper[i])
            else:
                upper[i] = max(min(upper[i], -end), lower[i])
            if rebound is not None:
                bounds = rebound(lower, upper)
                if bounds is None:
                    return None
                data, b = self.data(lower, upper, bounds)
                b[self.cap_row] = cap
            else:
                b[self.num_term_rows + i] = upper[i]
                b[self.num_term_rows + 3 + i] = -lower[i]
        return lower, upper, seconds
