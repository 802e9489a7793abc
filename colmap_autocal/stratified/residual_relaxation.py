"""Relaxation of each modulus residual as a whole, in the plane's own coordinates p (not in [C]).

Relaxation (21) of Chandraker et al. (IJCV 2010, Sect. 6.4) bounds the two terms
f_j = c_j^(1/3) a_j and g_j = d^(1/3) b_j of each residual separately, in the
quasi-affine frame's v.  Both terms carry the common factor d^(4/3) and, for small
rotations, nearly equal values: the residual is their difference, far smaller and far
flatter than either (for a pure translation gamma^(1/3) alpha - beta vanishes to third
order in the plane's error), so the separate envelopes leave a gap tens of times the
residual's range, and the bound does not lift off zero (castle photos, 28 degree lens).

This relaxation bounds the residual itself.  Over a box of v (intersected with the
chirality polytope, a convex polytope on which d keeps one sign) the map v -> p of
(16) is projective, so the region is a convex polytope in p whose vertices are the
images of the v-vertices, and its facets are linear rows in p.  In p, alpha, beta,
gamma (and the reference delta of pairs of views) are affine (15), so each residual
r_j(p) = gamma^(1/3) alpha - delta^(1/3) beta is a sum of terms x^(1/3) y with x, y
affine, and (delta = 1 for one camera) beta enters exactly.  Each term is bounded two
ways, both valid on the region:

* its second-order Taylor form about p0 (the image of the box centre), delta = p - p0:
  x^(1/3) y = T0 + g . delta + <Q, delta delta^T> + R, |R| <= R3, where R3 bounds the
  third derivative along the segment (x, y affine: phi''' = 10/27 x^(-8/3) y X^3 -
  2/3 x^(-5/3) X^2 Y, X = x - x0, Y = y - y0; only where x keeps one sign);
* the Appendix A envelopes (cube root envelope, McCormick, :func:`cbrt_times_rows`)
  over the ranges of x and y on the region.

delta delta^T is one lifted matrix D shared by every residual, with McCormick rows
over the box of delta and [[1, delta^T], [delta, D]] positive semidefinite (order-one
moment / Shor relaxation); the objective is r >= sum_j s_j^2 with s_j the relaxed
residual, a second-order cone.  Sharing D is what lets the bound lift: the exact
first and second order coefficients of the residual (with their cancellations) appear
once, and the views cannot each take their own worst case of delta delta^T.  The gap
falls with the cube of the box width (R3), the square for the shared D.

Where the region reaches d = 0 (the plane through the first camera's centre: p
unbounded) this relaxation does not exist and :meth:`ResidualRelaxation.prepare`
returns None; the search then uses (21).  The program's sparsity is fixed once
(:mod:`colmap_autocal.bnb.conic`); :func:`colmap_autocal.testing.reference_solvers`
has no plain twin of it: its tests sample the objective instead.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import clarabel
import numpy as np
import scipy.sparse as sp

from colmap_autocal.bnb.conic import SOLVED, FixedPattern, safe_minimum, update_settings
from colmap_autocal.bnb.envelopes import LIFTED_ROWS, cbrt_times_rows
from colmap_autocal.stratified.modulus import FrameForms
from colmap_autocal.stratified.polytope import box_planes

# d at the region's vertices must stay above this fraction of its largest magnitude:
# nearer to 0 the region in p is unbounded for all practical purposes.
_D_RATIO = 1e-6
# Relative widening of the Taylor remainder and of the term ranges against rounding.
_MARGIN = 1e-9
# The entries (k, l), k <= l, of the lifted delta delta^T, in the order of its variables.
_PAIRS = [(0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)]
_MCCORMICK_ROWS = 4
# Interior-point iterations of a tightening solve.  Converged ones take 22-50 (the 400-view
# orbit); on a sublevel set that is nearly empty (a box whose bound is just below the cap) they
# stall at 100-200 and end AlmostSolved, a third of that stage's solver time.  An end whose solve
# stops here is not moved (valid); the search then bisects instead.
_TIGHTEN_MAX_ITER = 60


@dataclass(frozen=True)
class ResidualBox:
    """One box's data in p: the expansion point, the region and the terms' forms there."""

    p0: np.ndarray  # (3,) the image of the box centre
    scale: np.ndarray  # (3,) delta = scale * u: the program's unknowns u are of order one
    delta_low: np.ndarray  # (3,) bounds of u = (p - p0) / scale on the region (and p0)
    delta_high: np.ndarray  # (3,)
    region_rows: np.ndarray  # (k, 4) rows of the region in u: rows @ (u, 1) >= 0
    x_low: np.ndarray  # (T,) ranges of each term's x and y on the region
    x_high: np.ndarray
    y_low: np.ndarray
    y_high: np.ndarray
    constant: np.ndarray  # (T,) the term at p0
    gradient: np.ndarray  # (T, 3) in u
    quadratic: np.ndarray  # (T, 3, 3) Q in u: term = constant + gradient . u + <Q, u u^T> + R
    remainder: np.ndarray  # (T,) bound on |R|; inf where x changes sign or R is no use


def taylor_terms(x_row: np.ndarray, y_row: np.ndarray, p0: np.ndarray, hull: np.ndarray):
    """Second-order Taylor form of x^(1/3) y (x, y affine in p) about p0, and the bound of its remainder.

    ``x_row``, ``y_row`` (T, 4): x = x_row @ (p, 1).  ``hull`` (q, 3): points whose convex
    hull holds p0 and the region (the segments from p0 stay in it).  Returns constant
    (T,), gradient (T, 3), Q (T, 3, 3) (the Hessian's half) and R3 (T,), inf where x
    reaches 0 on the hull.
    """
    q0 = np.append(p0, 1.0)
    x0, y0 = x_row @ q0, y_row @ q0
    cx, cy = x_row[:, :3], y_row[:, :3]
    u0 = np.cbrt(x0)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        constant = u0 * y0
        gradient = (y0 / (3.0 * u0**2))[:, None] * cx + u0[:, None] * cy
        outer_xy = cx[:, :, None] * cy[:, None, :]
        quadratic = (-y0 / (9.0 * u0**5))[:, None, None] * cx[:, :, None] * cx[:, None, :] + (
            1.0 / (6.0 * u0**2)
        )[:, None, None] * (outer_xy + outer_xy.transpose(0, 2, 1))
        xs = (hull - p0) @ cx.T + x0  # (q, T)
        ys = (hull - p0) @ cy.T + y0
        x_min_abs = np.min(np.abs(xs), axis=0)
        one_sign = (np.min(xs, axis=0) > 0.0) | (np.max(xs, axis=0) < 0.0)
        dx = np.max(np.abs(xs - x0), axis=0)
        dy = np.max(np.abs(ys - y0), axis=0)
        y_max = np.max(np.abs(ys), axis=0)
        third = 10.0 / 27.0 * y_max * dx**3 / x_min_abs ** (8.0 / 3.0) + 2.0 / 3.0 * dx**2 * dy / x_min_abs ** (5.0 / 3.0)
        remainder = third / 6.0
    remainder = np.where(one_sign & np.isfinite(remainder), remainder * (1.0 + _MARGIN), np.inf)
    return constant, gradient, quadratic, remainder


class ResidualRelaxation:
    """Lower bound of (13) over one box from the whole-residual relaxation (module docstring).

    Variables: delta (3), D (6: entries ``_PAIRS`` of delta delta^T), r, then per
    relaxed term z (its value) and t (its x^(1/3)).  Terms x^(1/3) y with x = 1 (the
    second term of one camera's residual, beta) are exact and have no variable.
    Rows (nonnegative cone): per relaxed term the 8 lifted envelope rows and 2 Taylor
    rows, the McCormick rows of D (24), the region's rows (the box's 6 faces and the
    polytope's facets in p) and the box of delta (6), then r <= cap (with ``cap``);
    the PSD cone of [[1, delta^T], [delta, D]]; the second-order cone
    (r + 1, r - 1, 2 s) with s the M relaxed residuals.

    ``forms`` are the frame's (v) forms; ``H_qa`` maps them to p (pi = H_qa^T (v, 1)).
    """

    def __init__(self, forms: FrameForms, H_qa: np.ndarray, facets: np.ndarray, d_sign: float, cap: bool = False):
        self.forms, self.H_qa = forms, np.asarray(H_qa, dtype=float)
        self.facets = np.asarray(facets, dtype=float)
        self.d_sign = float(d_sign)
        self.cap = cap
        M = forms.num_views
        self.num_views = M
        # p-forms of every row of W: pi = d (p, 1), so W @ (v, 1) = d (W_p @ (p, 1)).
        self.W_p = forms.W @ np.linalg.inv(self.H_qa.T)
        j = np.arange(M)
        x_index = np.concatenate([2 * M + j, forms.g_rows])
        y_index = np.concatenate([j, M + j])
        exact = x_index == len(forms.W) - 1  # x = d / d = 1: the term is y itself
        self.relaxed = np.flatnonzero(~exact)
        self.x_rows, self.y_rows = self.W_p[x_index[self.relaxed]], self.W_p[y_index[self.relaxed]]
        self.exact_terms = np.flatnonzero(exact)
        # per view: the exact second term's row (zeros when it is relaxed), and which SOC entries exist
        self._second_rows = np.where(exact[M:, None], self.W_p[y_index[M:]], 0.0)
        self._soc_mask = np.column_stack([np.ones((M, 4), dtype=bool), ~exact[M:]])
        T = len(self.relaxed)
        self.num_terms = T
        self.num_vars = 10 + 2 * T
        self._build(T, M)
        self.solves = 0

    # ------------------------------------------------------------------ layout

    def _build(self, T: int, M: int) -> None:
        nz = 10 + np.arange(T)  # z columns
        nt = 10 + T + np.arange(T)  # t columns
        rows, cols = [], []
        row = 0
        # envelope rows over (x, y, z, t): x, y are linear in delta (cols 0-2)
        self.env_start = row
        for k in range(T):
            for _ in range(LIFTED_ROWS):
                rows += [row] * 5
                cols += [0, 1, 2, nz[k], nt[k]]
                row += 1
        # Taylor rows: +-(z - g . delta - <Q, D>) <= R3 + ...
        self.taylor_start = row
        for k in range(T):
            for _ in range(2):
                rows += [row] * 10
                cols += [0, 1, 2, 3, 4, 5, 6, 7, 8, nz[k]]
                row += 1
        # McCormick rows of D: over (delta_k, delta_l, D_kl)
        self.mccormick_start = row
        for n, (k, m) in enumerate(_PAIRS):
            for _ in range(_MCCORMICK_ROWS):
                c = sorted({k, m}) + [3 + n]
                rows += [row] * len(c)
                cols += c
                row += 1
        # region rows (6 box faces + facets) and the box of delta (6)
        self.region_start = row
        self.num_region = 6 + len(self.facets)
        for _ in range(self.num_region + 6):
            rows += [row] * 3
            cols += [0, 1, 2]
            row += 1
        self.cap_row = -1
        if self.cap:
            self.cap_row = row
            rows.append(row)
            cols.append(9)
            row += 1
        self.num_linear = row
        # PSD cone of [[1, d^T], [d, D]], upper triangle by columns, off-diagonals scaled by sqrt 2
        self.psd_start = row
        psd_map = {(0, 0): None, (0, 1): 0, (0, 2): 1, (0, 3): 2}
        for n, (k, m) in enumerate(_PAIRS):
            psd_map[(k + 1, m + 1)] = 3 + n
        self._psd_entries = []
        for jj in range(4):
            for ii in range(jj + 1):
                col = psd_map[(ii, jj)]
                if col is not None:
                    rows.append(row)
                    cols.append(col)
                    self._psd_entries.append(-(1.0 if ii == jj else math.sqrt(2.0)))
                row += 1
        # second-order cone (r + 1, r - 1, 2 s_j)
        self.soc_start = row
        rows += [row, row + 1]
        cols += [9, 9]
        row += 2
        first = {int(k): i for i, k in enumerate(self.relaxed)}
        for jv in range(M):
            c = [0, 1, 2] + [int(nz[first[t]]) for t in (jv, M + jv) if t in first]
            rows += [row] * len(c)
            cols += c
            row += 1
        self.num_rows = row
        self._rows, self._cols = np.array(rows), np.array(cols)
        self._pattern = FixedPattern(self._rows, self._cols, (self.num_rows, self.num_vars))
        self._cones = [
            clarabel.NonnegativeConeT(self.num_linear),
            clarabel.PSDTriangleConeT(4),
            clarabel.SecondOrderConeT(M + 2),
        ]
        self._settings = update_settings()
        self._settings.tol_gap_abs = 1e-10
        self._settings.tol_gap_rel = 1e-8
        if self.cap:
            # Tightening needs the ends of v to ~1e-7 only and moves each out by the duality gap
            # (as ModulusRelaxation's): a looser stop saves interior-point iterations, not validity.
            self._settings.tol_gap_abs = 1e-7
            self._settings.tol_gap_rel = 1e-5
            self._settings.max_iter = _TIGHTEN_MAX_ITER
        self._P = sp.csc_matrix((self.num_vars, self.num_vars))
        self._solver: clarabel.DefaultSolver | None = None

    # ------------------------------------------------------------------ per box

    def prepare(self, vertices: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> ResidualBox | None:
        """The box's data in p from the vertices (q, 3) of box-and-polytope; None where d nears 0."""
        d_row = self.forms.d
        centre = 0.5 * (lower + upper)
        points = np.vstack([vertices, centre])
        d = points @ d_row[:3] + d_row[3]
        if not (np.all(self.d_sign * d > 0.0) and np.min(np.abs(d)) > _D_RATIO * np.max(np.abs(d))):
            return None
        pi = points @ self.H_qa[:3] + self.H_qa[3]  # rows pi^T = (v, 1)^T H_qa
        p = pi[:, :3] / pi[:, 3:]
        p0, hull = p[-1], p
        region = p[:-1]
        lo_d, hi_d = np.min(hull - p0, axis=0), np.max(hull - p0, axis=0)
        # Region rows l @ (v, 1) >= 0 in p: l^T H_qa^-T (p, 1) d >= 0, so sign(d) (H_qa^-1 l) @ (p, 1) >= 0.
        rows_v = np.vstack([box_planes(lower, upper), self.facets])
        rows_p = self.d_sign * np.linalg.solve(self.H_qa, rows_v.T).T
        scale = np.maximum(np.maximum(-lo_d, hi_d), 1e-300)
        rows_u = np.hstack([rows_p[:, :3] * scale, (rows_p[:, :3] @ p0 + rows_p[:, 3])[:, None]])
        # A row that cannot cut u's box [-1, 1]^3 is redundant (e.g. camera 1's, d >= 0, constant in p):
        # void it (0 <= 1) rather than normalize a vanishing normal.
        redundant = rows_u[:, 3] > np.sum(np.abs(rows_u[:, :3]), axis=1)
        rows_u[redundant] = [0.0, 0.0, 0.0, 1.0]
        rows_u[~redundant] /= np.linalg.norm(rows_u[~redundant, :3], axis=1, keepdims=True)
        qr = np.hstack([region, np.ones((len(region), 1))])
        xs, ys = qr @ self.x_rows.T, qr @ self.y_rows.T
        x_low, x_high, y_low, y_high = xs.min(0), xs.max(0), ys.min(0), ys.max(0)
        widen = lambda lo, hi: (_MARGIN * (1.0 + np.maximum(np.abs(lo), np.abs(hi))))  # noqa: E731
        mx, my = widen(x_low, x_high), widen(y_low, y_high)
        constant, gradient, quadratic, remainder = taylor_terms(self.x_rows, self.y_rows, p0, hull)
        # A remainder as large as the term itself makes its Taylor rows useless (the envelopes hold it):
        # void them, for the conditioning.
        spread = np.cbrt(np.maximum(np.abs(x_low), np.abs(x_high))) * np.maximum(np.abs(y_low), np.abs(y_high))
        remainder = np.where(remainder < spread, remainder, np.inf)
        return ResidualBox(
            p0, scale, lo_d / scale, hi_d / scale, rows_u, x_low - mx, x_high + mx, y_low - my, y_high + my,
            constant, gradient * scale, quadratic * scale[:, None] * scale[None, :], remainder,
        )

    def data(self, box: ResidualBox) -> tuple[np.ndarray, np.ndarray]:
        """CSC values of A and the vector b (Clarabel's s = b - A x) for one box."""
        T, M = self.num_terms, self.num_views
        q0 = np.append(box.p0, 1.0)
        values = np.zeros(len(self._rows))
        b = np.zeros(self.num_rows)
        pos = 0
        # envelopes: G @ (x, y, z, t) <= h with x = x0 + cx . delta
        if T:
            G, h = cbrt_times_rows(box.x_low, box.x_high, box.y_low, box.y_high, exact_halves=False)
            x0, y0 = self.x_rows @ q0, self.y_rows @ q0
            cx, cy = self.x_rows[:, :3] * box.scale, self.y_rows[:, :3] * box.scale
            coef = G[..., 0:1] * cx[:, None, :] + G[..., 1:2] * cy[:, None, :]  # (T, 8, 3)
            block = np.concatenate([coef, G[..., 2:4]], axis=2)  # (T, 8, 5)
            values[: block.size] = block.ravel()
            pos = block.size
            b[self.env_start : self.env_start + T * LIFTED_ROWS] = (h - G[..., 0] * x0[:, None] - G[..., 1] * y0[:, None]).ravel()
        # Taylor rows: z - g . delta - <Q, D> <= const + R3 and the reverse; inf R3 -> a void row
        finite = np.isfinite(box.remainder)
        qd = np.stack([box.quadratic[:, k, m] * (1.0 if k == m else 2.0) for k, m in _PAIRS], axis=1)  # (T, 6)
        lin = np.hstack([box.gradient, qd])  # (T, 9)
        taylor = np.zeros((T, 2, 10))
        taylor[:, 0, :9], taylor[:, 0, 9] = -lin, 1.0
        taylor[:, 1, :9], taylor[:, 1, 9] = lin, -1.0
        taylor[~finite] = 0.0
        rhs = np.zeros((T, 2))
        rhs[:, 0] = np.where(finite, box.constant + box.remainder, 1.0)
        rhs[:, 1] = np.where(finite, -box.constant + box.remainder, 1.0)
        values[pos : pos + taylor.size] = taylor.ravel()
        pos += taylor.size
        b[self.taylor_start : self.taylor_start + 2 * T] = rhs.ravel()
        # McCormick of D_kl = delta_k delta_l over the delta box
        lo, hi = box.delta_low, box.delta_high
        row = self.mccormick_start
        for k, m in _PAIRS:
            a_l, a_u, c_l, c_u = lo[k], hi[k], lo[m], hi[m]
            # D >= a_l d_m + c_l d_k - a_l c_l ; D >= a_u d_m + c_u d_k - a_u c_u
            # D <= a_u d_m + c_l d_k - a_u c_l ; D <= a_l d_m + c_u d_k - a_l c_u
            specs = [((c_l, a_l, -1.0), a_l * c_l), ((c_u, a_u, -1.0), a_u * c_u),
                     ((-c_l, -a_u, 1.0), -a_u * c_l), ((-c_u, -a_l, 1.0), -a_l * c_u)]
            for (g_k, g_m, g_D), rhs_value in specs:
                if k == m:
                    values[pos : pos + 2] = [g_k + g_m, g_D]
                    pos += 2
                else:
                    values[pos : pos + 3] = [g_k, g_m, g_D] if k < m else [g_m, g_k, g_D]
                    pos += 3
                b[row] = rhs_value
                row += 1
        # region rows: rows @ (delta, 1) >= 0  ->  -rows[:3] . delta <= rows[3]
        R = box.region_rows
        values[pos : pos + 3 * len(R)] = (-R[:, :3]).ravel()
        pos += 3 * len(R)
        b[self.region_start : self.region_start + len(R)] = R[:, 3]
        box_rows = np.vstack([np.eye(3), -np.eye(3)])
        values[pos : pos + 18] = box_rows.ravel()
        pos += 18
        start = self.region_start + len(R)
        b[start : start + 6] = np.concatenate([hi, -lo])
        if self.cap:
            values[pos] = 1.0
            pos += 1
        values[pos : pos + len(self._psd_entries)] = self._psd_entries
        pos += len(self._psd_entries)
        b[self.psd_start] = 1.0
        # SOC: s = b - A x = (r + 1, r - 1, 2 s_j)
        values[pos : pos + 2] = [-1.0, -1.0]
        pos += 2
        b[self.soc_start : self.soc_start + 2] = [1.0, -1.0]
        # s_j = term_j - term_{M+j}; an exact second term is beta_j = row @ (p0 + scale u, 1)
        coef = -self._second_rows[:, :3] * box.scale
        const = -(self._second_rows @ q0)
        entries = np.column_stack([-2.0 * coef, np.full(M, -2.0), np.full(M, 2.0)])
        soc_values = entries[self._soc_mask]
        values[pos : pos + len(soc_values)] = soc_values
        b[self.soc_start + 2 : self.soc_start + 2 + M] = 2.0 * const
        return self._pattern.data(values), b

    def _solve(self, data: np.ndarray, b: np.ndarray, q: np.ndarray):
        if self._solver is None:
            self._solver = clarabel.DefaultSolver(self._P, q, self._pattern.matrix(data), b, self._cones, self._settings)
        else:
            self._solver.update(q=q, A=data, b=b)
        start = time.perf_counter()
        solution = self._solver.solve()
        self.solves += 1
        return solution, time.perf_counter() - start

    def solve(self, box: ResidualBox) -> tuple[float, np.ndarray | None, float]:
        """(lower bound, the minimiser's p (3,) or None, solver seconds); the bound is NaN on failure, inf if empty."""
        data, b = self.data(box)
        q = np.zeros(self.num_vars)
        q[9] = 1.0
        solution, seconds = self._solve(data, b, q)
        if solution.status in SOLVED:
            bound = min(float(solution.obj_val), float(solution.obj_val_dual))
            return bound, box.p0 + box.scale * np.array(solution.x[:3]), seconds
        if solution.status == clarabel.SolverStatus.PrimalInfeasible:
            return math.inf, None, seconds
        return math.nan, None, seconds

    def _build_homogenized(self) -> None:
        """The layout of the Charnes-Cooper program of :meth:`tighten` (built on first use)."""
        if not hasattr(self, "_cc_pattern"):
            n, rows = self.num_vars, self._rows
            shifted = np.where(rows < self.num_linear, rows + 1, rows + 2)  # row 0: the normalization
            tau = n
            base = np.arange(self.num_rows)
            base = np.where(base < self.num_linear, base + 1, base + 2)
            self._cc_pattern = FixedPattern(
                np.concatenate([shifted, base, [1 + self.num_linear], [0, 0, 0, 0]]),
                np.concatenate([self._cols, np.full(self.num_rows, tau), [tau], [0, 1, 2, tau]]),
                (self.num_rows + 2, n + 1),
            )
            self._cc_cones = [clarabel.ZeroConeT(1), clarabel.NonnegativeConeT(self.num_linear + 1)] + self._cones[1:]
            self._cc_solver = None

    def tighten(
        self, box: ResidualBox, cap: float, axes: tuple[int, ...] = (0, 1, 2)
    ) -> tuple[np.ndarray, np.ndarray, float] | None:
        """Bounds (v_low, v_high) of v_i, i in ``axes``, over {relaxation holds with r <= cap}; solver seconds.

        v is linear-fractional in p, (v, 1) = d H_qa^-T (p, 1), so min v_i over the relaxed
        (convex, conic) sublevel set is a conic program after the Charnes-Cooper change
        of variables x' = x tau, tau = d: b - A x in K becomes b tau - A x' in K, with
        the normalization (row 4 of H_qa^-T) . (p, 1) tau = 1 and the objective linear.
        Each end is moved out by the solver's duality gap (other axes: +-inf); None when
        no point reaches ``cap``.  Needs ``cap=True`` at construction.
        """
        if not self.cap:
            raise ValueError("tighten() needs a relaxation built with cap=True")
        data, b = self.data(box)
        b[self.cap_row] = cap
        self._build_homogenized()
        n = self.num_vars
        G = self.d_sign * np.linalg.inv(self.H_qa.T)  # (v, 1) ~ G (p, 1), G[3] . (p, 1) = 1 / |d| > 0
        slopes = G[:, :3] * box.scale  # in u: G (p0 + scale u, 1)
        offsets = G @ np.append(box.p0, 1.0)
        values = np.concatenate([
            self._pattern_values(data), -b, [-1.0], np.append(slopes[3], offsets[3]),
        ])
        cc_data = self._cc_pattern.data(values)
        cc_b = np.zeros(self.num_rows + 2)
        cc_b[0] = 1.0
        low, high = np.full(3, -np.inf), np.full(3, np.inf)
        seconds = 0.0
        for i in axes:
            for sign in (1.0, -1.0):
                q = np.zeros(n + 1)
                q[:3], q[n] = sign * slopes[i], sign * offsets[i]
                if self._cc_solver is None:
                    self._cc_solver = clarabel.DefaultSolver(
                        sp.csc_matrix((n + 1, n + 1)), q, self._cc_pattern.matrix(cc_data), cc_b, self._cc_cones,
                        self._settings,
                    )
                else:
                    self._cc_solver.update(q=q, A=cc_data, b=cc_b)
                start = time.perf_counter()
                solution = self._cc_solver.solve()
                seconds += time.perf_counter() - start
                self.solves += 1
                if solution.status == clarabel.SolverStatus.PrimalInfeasible:
                    return None
                if solution.status not in SOLVED:
                    continue
                end = safe_minimum(solution, _MARGIN)
                if sign > 0:
                    low[i] = end
                else:
                    high[i] = -end
        return low, high, seconds

    def _pattern_values(self, csc_values: np.ndarray) -> np.ndarray:
        """Back from CSC order to construction order (the order :class:`FixedPattern` takes)."""
        values = np.empty_like(csc_values)
        values[self._pattern.order] = csc_values
        return values
