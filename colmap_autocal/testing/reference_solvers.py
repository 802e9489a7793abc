"""Plain cvxpy statements of the relaxations, the readable references for the Clarabel ones.

Chandraker, Agarwal, Kriegman, Belongie, "Globally optimal algorithms for stratified
autocalibration", IJCV 2010: relaxation (21) of the affine stage (Sect. 6) and the
bound SDPs (26) with relaxation (28) of the metric stage (Sect. 7.2-7.3), each
written as the paper states it.  The product assembles the same programs once as
Clarabel matrices with a fixed sparsity pattern
(:mod:`colmap_autocal.stratified.modulus_relaxation`,
:mod:`colmap_autocal.stratified.diac_relaxation`); the tests check that both give the
same bounds, and the benchmarks compare their times.  Slow: every call rebuilds its
problems.
"""

from __future__ import annotations

import math

import cvxpy as cp
import numpy as np

from colmap_autocal.bnb.envelopes import cbrt_times_rows, power_8_3_over_rows
from colmap_autocal.stratified.diac_relaxation import DIAC_INDEX
from colmap_autocal.stratified.modulus import FrameForms
from colmap_autocal.stratified.modulus_relaxation import TermBounds, term_intervals


def modulus_relaxation_reference(
    forms: FrameForms,
    facets: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    bounds: TermBounds,
    exact_halves: bool = False,
) -> tuple[float, np.ndarray]:
    """The relaxation (21) written plainly in cvxpy (the readable reference; slow).

    The same program as :class:`~colmap_autocal.stratified.modulus_relaxation.ModulusRelaxation`
    on the box ``lower``, ``upper`` (3,) with term bounds ``bounds``.  Returns the
    optimal r and v (3,).
    """
    M = forms.num_views
    x_index, y_index, x_l, x_u, y_l, y_u = term_intervals(forms, bounds)
    G, h = cbrt_times_rows(x_l, x_u, y_l, y_u, exact_halves)
    v = cp.Variable(3)
    r = cp.Variable()
    e = cp.Variable()
    z = cp.Variable(2 * M)  # f then g
    t = cp.Variable(2 * M)
    y_p = cp.Variable(2 * M)
    v1 = cp.hstack([v, np.ones(1)])
    constraints = [v >= lower, v <= upper, facets @ v1 >= 0]
    for k in range(2 * M):
        x = forms.W[x_index[k]] @ v1
        y = forms.W[y_index[k]] @ v1
        local = cp.hstack([x, y, z[k], t[k], y_p[k]] if exact_halves else [x, y, z[k], t[k]])
        constraints.append(G[k] @ local <= h[k])
    Ge, he = power_8_3_over_rows(bounds.low[-1], bounds.high[-1])
    constraints.append(Ge[0] @ cp.hstack([forms.d @ v1, e]) <= he[0])
    f, g = z[:M], z[M:]
    constraints.append(r >= cp.quad_over_lin(f - g, e))  # the rotated cone of (20)
    problem = cp.Problem(cp.Minimize(r), constraints)
    problem.solve(solver=cp.CLARABEL, tol_gap_abs=1e-10, tol_gap_rel=1e-9, tol_feas=1e-9)
    return float(problem.value), np.asarray(v.value)


def diac_relaxation_reference(
    H: np.ndarray, lower: np.ndarray, upper: np.ndarray, min_eigenvalue: float, lifted_equality: bool = True
) -> float:
    """Plain cvxpy statement of (26) and (28) on one box: the readable reference.

    The same bound as :meth:`~colmap_autocal.stratified.diac_relaxation.DiacRelaxation.lower_bound`.
    ``H`` (m, 3, 3) must already be normalized as metric_upgrade does; ``lower``,
    ``upper`` (5,) bound (w11, w12, w13, w22, w23).  Returns +inf if the box holds no
    omega >= eps I.  Slow (2m + 1 problems rebuilt); for tests only.
    """
    m = len(H)
    eps_I = min_eigenvalue * np.eye(3)

    def domain(W):
        cons = [W[2, 2] == 1, W - eps_I >> 0]
        for n, (j, k) in enumerate(DIAC_INDEX):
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
        for n, (j, k) in enumerate(DIAC_INDEX):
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
