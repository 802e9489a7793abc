"""Globally optimal affine upgrade: the plane at infinity from the modulus constraints (Sect. 6).

Objective.  For cameras P_i = [A_i|a_i] (P_1 = [I|0]) the modulus residual of view
i is gamma_i^(1/3) alpha_i - beta_i (13), where alpha, beta, gamma are the
coefficients of det(lambda I - (A_i - a_i p^T)) (6), affine in p.  The search runs
in the centred quasi-affine frame of a chirality region, where pi_inf = H_qa^T (v, 1),
alpha_i = a_i(v)/d(v) etc. with a, b, c, d linear in v, and (13) becomes (19).  The
reference view contributes nothing and is left out.

Weights of the views.  The residual is homogeneous of degree 2 in the scale of P_i,
so the scale of each camera is its weight (to the 4th power) in (13): (13) is only
defined once a scale per camera is fixed.  The default (``view_scaling=
"determinant"``, :func:`scale_views`) scales every camera so that
|det(A_i - a_i p_hat^T)| = 1 at one plane p_hat fixed before the search (the
Chebyshev centre of the chirality region, :func:`reference_plane`).  At the true
plane H_inf^i ~ K R_i K^-1, whose determinant is 1: this scaling depends only on the
physical plane p_hat and the images, not on the projective frame (a change of frame
that keeps P_1 = [I|0] leaves it, hence the objective, unchanged; tested) nor on the
cameras' translations.  Unit Frobenius norm (``"unit"``) does depend on them: |a_i|
grows with the camera's distance to the origin of the projective frame, so a far
camera gets a small A_i and a small weight, by an amount the gauge decides (on Table
1's scenes the two scalings' weights differ by up to ~5x between views; far more in
a badly scaled frame).
Measured (bench/bench_affine.py --scaling-study, sigma 0.1 %, 10 seeds, Delta f of the
certified DIAC from the certified plane): m = 5 1.63e-2 -> 1.70e-2, m = 10 4.47e-3
-> 3.68e-3, m = 20 3.10e-3 -> 2.99e-3 (Delta uv 1.52e-2 -> 1.55e-2, 6.70e-3 ->
5.14e-3, 2.68e-3 -> 2.45e-3): a modest gain at m >= 10, none at m = 5, node counts
unchanged.  The objective being fixed before the search, the certificate holds for it.

Tolerance.  ``epsilon`` is absolute on (13) (the paper's 1e-7).  With the
determinant scaling the residuals are those of det-one infinite homographies,
alpha = beta = 1 + 2 cos(theta_i) at the true plane, O(1) whatever the gauge, so
1e-7 has one meaning for every scene (about 15x the value of the unit-norm objective
on Table 1's scenes: a tighter stop); ``rel_gap`` adds a relative stop, gap <=
rel_gap * upper bound.

Relaxation (21), per box: bounds on a_j, b_j, c_j, d over the box intersected with
the chirality polytope (vertex enumeration of that small 3-D polytope, exact, in
closed form when no chiral plane cuts the box), the envelopes of
:mod:`colmap_autocal.bnb.envelopes`, the polytope's facets as linear rows and the
rotated cone r e >= sum (f_j - g_j)^2.  The upper bound is (19) at the relaxation's
point; with ``refine`` (the paper's pi_inf(2)) a few projected Levenberg-Marquardt
steps inside the box improve it, for boxes whose point is within a factor 2 of the
best value seen (elsewhere the refinement cannot matter and costs a solve's time).
The relaxation is assembled once as Clarabel matrices with a fixed sparsity pattern
and only its values are updated per box (:class:`ModulusRelaxation`);
:func:`reference_relaxation` is the same program written plainly in cvxpy, for the
tests.

Bounds tightening (``tighten``, optimality-based range reduction; not in the paper).
With an incumbent of value U, a node's box is shrunk to the bounding box of
{v: relaxation (21) holds with r <= U} (six solves, the envelopes recomputed on the
narrowed box after each), and again while a round halves the volume; every point
left out has an objective above U.  Why: the refined incumbent is the optimum from
the root on, so the search only has to raise lower bounds, and the relaxation's gap
falls with the square of the box size only (2e-7 at half-width 1e-3 around the
optimum of a 20-view scene whose optimum is 7.6e-5, unit-norm cameras): bisection needs ~27 halvings
along the optimum's path to reach 1e-7, while one tightening round shrinks all
three edges about four times.
"""

from __future__ import annotations

import itertools
import logging
import math
import time
from dataclasses import dataclass, field
from typing import Callable

import clarabel
import numpy as np
import scipy.sparse as sp
from scipy.optimize import linprog
from scipy.spatial import HalfspaceIntersection

from colmap_autocal.bnb.envelopes import (
    CBRT_TIMES_ROWS,
    CBRT_TIMES_VARS,
    LIFTED_ROWS,
    cbrt_times_rows,
    power_8_3_over_rows,
)
from colmap_autocal.bnb.search import BnBResult, NodeBound, Progress, branch_and_bound, within_tolerance
from colmap_autocal.errors import AutocalError
from colmap_autocal.projective.chirality import QuasiAffineFrame
from colmap_autocal.projective.reconstruction import ProjectiveReconstruction

logger = logging.getLogger(__name__)

# Vertices of box-and-polytope are accepted up to this violation (relative to the
# box size): accepting a slightly infeasible vertex only loosens the bounds.
_VERTEX_TOLERANCE = 1e-9
# Brute-force vertex enumeration tries all triples of planes; beyond this many chiral
# planes cutting a box, qhull is cheaper.
_MAX_BRUTE_FORCE_ROWS = 12
# Relative widening of every bound on a_j, b_j, c_j, d: absorbs rounding in the
# vertex computation so the bounds stay valid.
_BOUND_MARGIN = 1e-11
_REFINE_ITERATIONS = 10
_REFINE_FACTOR = 2.0  # refine a box's point only if within this factor of the best seen
# Absolute slack (relative to |v|) on each end found by bounds tightening, beyond the
# solver's own duality gap.
_TIGHTEN_MARGIN = 1e-9
# Bounds tightening is repeated on a node while a round shrinks its box's volume to
# at most this fraction; at most _TIGHTEN_ROUNDS rounds per node.
_TIGHTEN_VOLUME = 0.5
_TIGHTEN_ROUNDS = 4
# det(A_i - a_i p_hat^T) below this fraction of the size of its terms is zero up to rounding.
_SCALING_ROUNDING = 1e-12


# --------------------------------------------------------------------------- modulus constraints


@dataclass(frozen=True)
class ModulusCoefficients:
    """alpha_i(p) = alpha[i] @ (p, 1), likewise beta and gamma (eq. 6, 15), views ``views``."""

    alpha: np.ndarray  # (M, 4)
    beta: np.ndarray  # (M, 4)
    gamma: np.ndarray  # (M, 4)
    views: np.ndarray  # (M,) indices of the cameras used (all but the reference)


def characteristic_coefficients(H: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """alpha, beta, gamma of det(lambda I - H) = lambda^3 - alpha lambda^2 + beta lambda - gamma (6).

    Vectorised over a leading axis.
    """
    alpha = np.trace(H, axis1=-2, axis2=-1)
    beta = 0.5 * (alpha**2 - np.trace(H @ H, axis1=-2, axis2=-1))
    gamma = np.linalg.det(H)
    return alpha, beta, gamma


def modulus_coefficients(cameras: np.ndarray) -> ModulusCoefficients:
    """Exact affine coefficients of alpha, beta, gamma in p for every view but the first.

    H(p) = A - a p^T is a rank-one update of A, so every coefficient of its
    characteristic polynomial is affine in p; evaluating at p = 0, e1, e2, e3 gives
    the coefficients exactly (up to rounding), with no symbolic expansion.
    """
    cameras = np.asarray(cameras, dtype=float)
    if cameras.ndim != 3 or cameras.shape[1:] != (3, 4) or len(cameras) < 2:
        raise AutocalError(f"the affine upgrade needs at least two 3x4 cameras, got an array of shape {cameras.shape}")
    first = cameras[0] / np.linalg.norm(cameras[0]) * math.sqrt(3.0)
    if not np.allclose(first, np.eye(3, 4), atol=1e-8):
        raise AutocalError("the modulus constraints need the first camera in the form [I|0] (eq. 4)")
    A, a = cameras[1:, :, :3], cameras[1:, :, 3]
    probes = np.vstack([np.zeros(3), np.eye(3)])  # p = 0, e1, e2, e3
    values = []
    for p in probes:
        values.append(characteristic_coefficients(A - a[:, :, None] * p[None, None, :]))
    values = np.array(values)  # (4 probes, 3 coefficients, M)
    constant = values[0]
    linear = values[1:] - constant[None]  # (3, 3, M)
    coefficients = np.concatenate([linear, constant[None]], axis=0).transpose(1, 2, 0)  # (3, M, 4)
    return ModulusCoefficients(
        alpha=coefficients[0], beta=coefficients[1], gamma=coefficients[2], views=np.arange(1, len(cameras))
    )


VIEW_SCALINGS = ("unit", "determinant")


def scale_views(coefficients: ModulusCoefficients, p_hat: np.ndarray) -> ModulusCoefficients:
    """The coefficients of the cameras s_i P_i with |det(s_i (A_i - a_i p_hat^T))| = 1.

    Scaling P_i by s scales alpha_i, beta_i, gamma_i by s, s^2, s^3 (6), so the
    residual (13) of view i by s^2.  At the true plane H_inf^i ~ K R_i K^-1 has
    determinant one up to that scale: fixing it at a plane p_hat known before the
    search weights the views independently of the projective gauge and of the
    cameras' translations (which set |a_i|, hence a unit-norm camera's |A_i|).
    p_hat must keep every camera centre off its plane (any point of a chirality
    region does), else some gamma_i(p_hat) = 0.
    """
    q = np.append(np.asarray(p_hat, dtype=float), 1.0)
    g = np.abs(coefficients.gamma @ q)
    rounding = _SCALING_ROUNDING * (np.abs(coefficients.gamma) @ np.abs(q))
    if not np.all(np.isfinite(g)) or not np.all(g > rounding):
        raise AutocalError("the reference plane of the view scaling passes through a camera centre")
    s = g ** (-1.0 / 3.0)
    return ModulusCoefficients(
        alpha=coefficients.alpha * s[:, None],
        beta=coefficients.beta * (s**2)[:, None],
        gamma=coefficients.gamma * (s**3)[:, None],
        views=coefficients.views,
    )


def modulus_residuals(coefficients: ModulusCoefficients, p: np.ndarray) -> np.ndarray:
    """gamma_i^(1/3) alpha_i - beta_i at p (the residuals of eq. 13)."""
    q = np.append(np.asarray(p, dtype=float), 1.0)
    return np.cbrt(coefficients.gamma @ q) * (coefficients.alpha @ q) - coefficients.beta @ q


def modulus_objective(coefficients: ModulusCoefficients, p: np.ndarray) -> float:
    """Eq. (13): sum_i (gamma_i^(1/3) alpha_i - beta_i)^2."""
    return float(np.sum(modulus_residuals(coefficients, p) ** 2))


def modulus_polynomial_residuals(coefficients: ModulusCoefficients, p: np.ndarray) -> np.ndarray:
    """gamma_i alpha_i^3 - beta_i^3 at p (the residuals of eq. 12)."""
    q = np.append(np.asarray(p, dtype=float), 1.0)
    return (coefficients.gamma @ q) * (coefficients.alpha @ q) ** 3 - (coefficients.beta @ q) ** 3


# --------------------------------------------------------------------------- the frame of the search


@dataclass(frozen=True)
class FrameForms:
    """a_j(v) = W[j] @ (v, 1) etc. in one quasi-affine frame (eq. 15-18).

    Rows of ``W``: a_1..a_M, b_1..b_M, c_1..c_M, d.
    """

    W: np.ndarray  # (3M + 1, 4)
    num_views: int

    @property
    def a(self) -> np.ndarray:
        return self.W[: self.num_views]

    @property
    def b(self) -> np.ndarray:
        return self.W[self.num_views : 2 * self.num_views]

    @property
    def c(self) -> np.ndarray:
        return self.W[2 * self.num_views : 3 * self.num_views]

    @property
    def d(self) -> np.ndarray:
        return self.W[-1]


def frame_forms(coefficients: ModulusCoefficients, H_qa: np.ndarray) -> FrameForms:
    """Eq. (16)-(18): alpha(p) d = (H_qa @ alpha_coefficients)^T (v, 1) with d = h_4^T (v, 1).

    pi = H_qa^T (v, 1) = (d p, d), so alpha(p) d = alpha[:3] . (d p) + alpha[3] d =
    alpha . pi = (H_qa alpha)^T (v, 1).
    """
    W = np.vstack([coefficients.alpha, coefficients.beta, coefficients.gamma, np.array([[0.0, 0.0, 0.0, 1.0]])])
    return FrameForms(W=W @ H_qa.T, num_views=len(coefficients.alpha))


def frame_residuals(forms: FrameForms, v: np.ndarray) -> np.ndarray:
    """Residuals of (19): (c_j^(1/3) a_j - d^(1/3) b_j) / d^(4/3) = gamma^(1/3) alpha - beta."""
    values = forms.W @ np.append(v, 1.0)
    M = forms.num_views
    a, b, c, d = values[:M], values[M : 2 * M], values[2 * M : 3 * M], values[-1]
    return np.cbrt(c / d) * a / d - b / d


def frame_jacobian(forms: FrameForms, v: np.ndarray) -> np.ndarray:
    """d/dv of :func:`frame_residuals` (M, 3)."""
    values = forms.W @ np.append(v, 1.0)
    M = forms.num_views
    a, b, c, d = values[:M], values[M : 2 * M], values[2 * M : 3 * M], values[-1]
    Wa, Wb, Wc, Wd = forms.a[:, :3], forms.b[:, :3], forms.c[:, :3], forms.d[:3]
    alpha, beta, gamma = a / d, b / d, c / d
    g13 = np.cbrt(gamma)
    # d(alpha)/dv = (Wa - alpha Wd) / d, likewise beta, gamma
    d_alpha = (Wa - alpha[:, None] * Wd) / d
    d_beta = (Wb - beta[:, None] * Wd) / d
    d_gamma = (Wc - gamma[:, None] * Wd) / d
    with np.errstate(divide="ignore", invalid="ignore"):
        d_g13 = d_gamma / (3.0 * g13[:, None] ** 2)
    return d_g13 * alpha[:, None] + g13[:, None] * d_alpha - d_beta


def frame_objective(forms: FrameForms, v: np.ndarray) -> float:
    """Eq. (19) at v (equal to (13) at p(v))."""
    r = frame_residuals(forms, v)
    value = float(np.dot(r, r))
    return value if math.isfinite(value) else math.inf


def plane_from_v(H_qa: np.ndarray, v: np.ndarray) -> np.ndarray:
    """pi_inf = H_qa^T (v, 1) in the projective frame, scaled to (p, 1)."""
    pi = H_qa.T @ np.append(v, 1.0)
    return pi / pi[3]


# --------------------------------------------------------------------------- bounds over box and polytope


def _unit_rows(rows: np.ndarray) -> np.ndarray:
    return rows / np.linalg.norm(rows[:, :3], axis=1, keepdims=True)


def _box_planes(lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """Rows a with a @ (v, 1) >= 0 for the six faces of the box."""
    eye = np.eye(3)
    return np.vstack([np.hstack([eye, -lower[:, None]]), np.hstack([-eye, upper[:, None]])])


def _chebyshev_centre(halfspaces: np.ndarray) -> tuple[np.ndarray, float]:
    """Centre and radius of the largest ball in {v: a @ (v, 1) >= 0} (HiGHS)."""
    norms = np.linalg.norm(halfspaces[:, :3], axis=1)
    res = linprog(
        np.array([0.0, 0.0, 0.0, -1.0]),
        A_ub=np.hstack([-halfspaces[:, :3], norms[:, None]]),
        b_ub=halfspaces[:, 3],
        bounds=[(None, None)] * 3 + [(None, None)],
        method="highs",
    )
    if res.status != 0:
        return np.zeros(3), -math.inf
    return res.x[:3], float(res.x[3])


_TRIPLES: dict[int, np.ndarray] = {}


def _triples(count: int) -> np.ndarray:
    if count not in _TRIPLES:
        _TRIPLES[count] = np.array(list(itertools.combinations(range(count), 3)), dtype=np.int64)
    return _TRIPLES[count]


def polytope_vertices(rows: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """Vertices (q, 3) of {v in [lower, upper]: rows @ (v, 1) >= 0}; empty if that set is.

    Every triple of planes is intersected and the feasible points kept (a small,
    exact enumeration for the few planes that cut a box); beyond
    ``_MAX_BRUTE_FORCE_ROWS`` planes, qhull from the Chebyshev centre.
    """
    scale = 1.0 + float(np.max(np.abs(np.concatenate([lower, upper]))))
    planes = np.vstack([_box_planes(lower, upper), _unit_rows(rows)]) if len(rows) else _box_planes(lower, upper)
    tolerance = _VERTEX_TOLERANCE * scale
    if len(rows) <= _MAX_BRUTE_FORCE_ROWS:
        triples = _triples(len(planes))
        N = planes[triples, :3]  # (T, 3, 3)
        rhs = -planes[triples, 3]
        det = np.linalg.det(N)
        ok = np.abs(det) > 1e-12
        points = np.linalg.solve(N[ok], rhs[ok][..., None])[..., 0]
        feasible = np.all(points @ planes[:, :3].T + planes[:, 3] >= -tolerance, axis=1)
        return points[feasible]
    # qhull needs a strictly interior point: the box centre usually is one, and costs
    # no LP (the Chebyshev centre is the fallback).
    centre = 0.5 * (lower + upper)
    if not np.min(planes[:, :3] @ centre + planes[:, 3]) > 100.0 * tolerance:
        centre, radius = _chebyshev_centre(planes)
        if not radius > tolerance:
            return np.zeros((0, 3))
    hs = HalfspaceIntersection(np.hstack([-planes[:, :3], -planes[:, 3:]]), centre)
    return hs.intersections


def linear_bounds(
    W: np.ndarray, rows: np.ndarray, lower: np.ndarray, upper: np.ndarray
) -> tuple[np.ndarray, np.ndarray] | None:
    """min and max of each W[k] @ (v, 1) over the box intersected with the polytope.

    Equivalent to the 2 len(W) LPs the paper mentions, but shared: chiral planes that
    cannot cut the box (interval arithmetic) are dropped; if none is left the bounds
    are in closed form, else the polytope's vertices give all of them at once.
    Returns None if the box misses the polytope.  The bounds are widened by a tiny
    margin so that rounding cannot make them invalid.
    """
    centre, half = 0.5 * (lower + upper), 0.5 * (upper - lower)
    if len(rows):
        mid = rows[:, :3] @ centre + rows[:, 3]
        spread = np.abs(rows[:, :3]) @ half
        if np.any(mid + spread <= 0.0):
            return None  # one chiral inequality fails on the whole box
        cutting = rows[mid - spread < 0.0]
    else:
        cutting = rows
    if len(cutting) == 0:
        mid = W[:, :3] @ centre + W[:, 3]
        spread = np.abs(W[:, :3]) @ half
        low, high = mid - spread, mid + spread
    else:
        vertices = polytope_vertices(cutting, lower, upper)
        if len(vertices) == 0:
            return None
        values = vertices @ W[:, :3].T + W[:, 3]
        low, high = values.min(axis=0), values.max(axis=0)
    margin = _BOUND_MARGIN * (1.0 + np.maximum(np.abs(low), np.abs(high)))
    return low - margin, high + margin


def facet_rows(rows: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """The chiral rows (unit normals) that are facets of polytope-and-box: the others are redundant.

    Raises AutocalError when the polytope has no interior in the box.
    """
    rows = _unit_rows(np.asarray(rows, dtype=float))
    planes = np.vstack([_box_planes(lower, upper), rows])
    centre, radius = _chebyshev_centre(planes)
    scale = 1.0 + float(np.max(np.abs(np.concatenate([lower, upper]))))
    if not radius > _VERTEX_TOLERANCE * scale:
        raise AutocalError(
            "the chirality polytope is empty or flat inside its box: the chiral inequalities are infeasible "
            "(corrupted reconstruction or outliers)"
        )
    hs = HalfspaceIntersection(np.hstack([-planes[:, :3], -planes[:, 3:]]), centre)
    vertices = hs.intersections
    slack = vertices @ rows[:, :3].T + rows[:, 3]
    active = np.sum(np.abs(slack) <= 1e-9 * scale, axis=0) >= 3
    return rows[active]


# --------------------------------------------------------------------------- the relaxation (21)


@dataclass(frozen=True)
class TermBounds:
    """Bounds over one box of the linear forms (rows of FrameForms.W)."""

    low: np.ndarray  # (3M + 1,)
    high: np.ndarray  # (3M + 1,)


def term_intervals(forms: FrameForms, bounds: TermBounds) -> tuple[np.ndarray, ...]:
    """x and y of the 2M terms z = x^(1/3) y: f_j = c_j^(1/3) a_j, g_j = d^(1/3) b_j.

    Returns (x_index, y_index, x_l, x_u, y_l, y_u): indices are rows of W.
    """
    M = forms.num_views
    j = np.arange(M)
    x_index = np.concatenate([2 * M + j, np.full(M, 3 * M)])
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
        self._order = np.lexsort((all_r, all_c))
        self._num_term_entries = r_term.size
        self._data = np.concatenate([np.zeros(r_term.size), box_v, facet_v, np.zeros(4), cap_v, soc_v])
        counts = np.bincount(all_c, minlength=self.num_vars)
        self._indptr = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        self._indices = all_r[self._order].astype(np.int64)
        self._b = np.zeros(self.num_rows)
        self._b[self.num_term_rows + 6 : self.num_term_rows + 6 + k] = self.facets[:, 3]
        self._q = np.zeros(self.num_vars)
        self._q[3] = 1.0
        self._P = sp.csc_matrix((self.num_vars, self.num_vars))
        self._cones = [clarabel.NonnegativeConeT(self.num_linear), clarabel.SecondOrderConeT(M + 2)]
        self._settings = clarabel.DefaultSettings()
        self._settings.verbose = False
        self._settings.presolve_enable = False  # keeps the pattern fixed for update()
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
        return data[self._order], b

    def solve(self, lower: np.ndarray, upper: np.ndarray, bounds: TermBounds) -> RelaxationSolution:
        data, b = self.data(lower, upper, bounds)
        if self._solver is None:
            A = sp.csc_matrix((data, self._indices, self._indptr), shape=(self.num_rows, self.num_vars))
            self._solver = clarabel.DefaultSolver(self._P, self._q, A, b, self._cones, self._settings)
        else:
            self._solver.update(A=data, b=b)
        start = time.perf_counter()
        solution = self._solver.solve()
        seconds = time.perf_counter() - start
        self.solves += 1
        status = str(solution.status)
        if solution.status in (clarabel.SolverStatus.Solved, clarabel.SolverStatus.AlmostSolved):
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
                A = sp.csc_matrix((data, self._indices, self._indptr), shape=(self.num_rows, self.num_vars))
                self._solver = clarabel.DefaultSolver(self._P, q, A, b, self._cones, self._settings)
            else:
                self._solver.update(q=q, A=data, b=b)
            start = time.perf_counter()
            solution = self._solver.solve()
            seconds += time.perf_counter() - start
            self.solves += 1
            if solution.status == clarabel.SolverStatus.PrimalInfeasible:
                return None
            if solution.status not in (clarabel.SolverStatus.Solved, clarabel.SolverStatus.AlmostSolved):
                continue
            primal, dual = float(solution.obj_val), float(solution.obj_val_dual)
            end = min(primal, dual) - abs(primal - dual) - _TIGHTEN_MARGIN * (1.0 + abs(primal))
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


def reference_relaxation(
    forms: FrameForms,
    facets: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    bounds: TermBounds,
    exact_halves: bool = False,
) -> tuple[float, np.ndarray]:
    """The relaxation (21) written plainly in cvxpy (the readable reference; slow).

    Returns the optimal r and v.
    """
    import cvxpy as cp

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


# --------------------------------------------------------------------------- branch and bound


@dataclass(frozen=True)
class FrameSearch:
    """The result of the search in one quasi-affine frame."""

    frame_index: int
    result: BnBResult


@dataclass(frozen=True)
class AffineResult:
    """The plane at infinity and its certificate (Sect. 6).

    ``plane_at_infinity`` is (p, 1) in the projective frame; ``plane_at_infinity_input``
    the same plane in the input model's frame (pi_input = from_input^T pi, unit
    norm, sign with a positive last coordinate when it has one).  Values are of
    (13) (sum of squared modulus residuals) with the cameras scaled as
    ``view_scaling`` says.
    """

    plane_at_infinity: np.ndarray  # (4,)
    plane_at_infinity_input: np.ndarray  # (4,)
    v: np.ndarray  # (3,) in the frame that holds the optimum
    frame_index: int
    lower_bound: float
    upper_bound: float
    nodes: int
    seconds: float
    solver_seconds: float
    certified: bool
    stop_reason: str
    epsilon: float
    rel_gap: float
    refine: bool
    conic_solves: int = 0  # relaxations solved, bounds tightening included
    history: tuple[Progress, ...] = field(default=())
    frame_searches: tuple[FrameSearch, ...] = field(default=())
    view_scaling: str = "determinant"  # the weighting of the views in (13), see affine_upgrade

    @property
    def gap(self) -> float:
        return self.upper_bound - self.lower_bound

    @property
    def iterations(self) -> int:
        """Branchings (each bounds two children): the paper's iteration count."""
        return (self.nodes - 1) // 2

    def to_report(self) -> dict:
        return {
            "plane_at_infinity": self.plane_at_infinity.tolist(),
            "plane_at_infinity_input": self.plane_at_infinity_input.tolist(),
            "lower_bound": self.lower_bound,
            "upper_bound": self.upper_bound,
            "nodes": self.nodes,
            "seconds": self.seconds,
            "solver_seconds": self.solver_seconds,
            "conic_solves": self.conic_solves,
            "certified": self.certified,
            "stop_reason": self.stop_reason,
            "epsilon": self.epsilon,
            "view_scaling": self.view_scaling,
        }


def d_sign(d_row: np.ndarray, facets: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> float:
    """The sign of d(v) = d_row @ (v, 1) on the chirality region; AutocalError if it changes.

    d does not depend on the cameras' scales: the check holds for every view scaling.
    """
    root = linear_bounds(d_row[None], facets, lower, upper)
    if root is None:
        raise AutocalError("the chirality box misses its own polytope (inconsistent quasi-affine frame)")
    d_low, d_high = root[0][-1], root[1][-1]
    # Rounding of d at the polytope's vertices is relative to the size of d's terms on the
    # box, not to d's range (which can be tiny when the region is thin in d).
    scale = float(np.abs(d_row[:3]) @ np.maximum(np.abs(lower), np.abs(upper)) + abs(d_row[3]))
    if d_low < -1e-8 * scale and d_high > 1e-8 * scale:
        raise AutocalError(
            f"d(v) = pi_inf,4 changes sign inside the chirality region (from {d_low:.3g} to {d_high:.3g}): "
            "the plane at infinity could pass through the first camera's centre, so the frame is not "
            "quasi-affine for the first camera (check the camera centre signs)"
        )
    # The closure reaches d = 0 (camera 1's centre on the plane), so the bound on the far side is
    # zero up to rounding: its sign means nothing, the side holding the range does.
    return 1.0 if d_high > -d_low else -1.0


class FrameProblem:
    """The modulus problem in one quasi-affine frame: the ``bound`` of the search."""

    def __init__(
        self,
        coefficients: ModulusCoefficients,
        frame: QuasiAffineFrame,
        refine: bool,
        tighten: bool = True,
        tolerance: float = 0.0,
    ) -> None:
        self.frame = frame
        self.forms = frame_forms(coefficients, frame.H_qa)
        self.lower = np.asarray(frame.box_lower, dtype=float)
        self.upper = np.asarray(frame.box_upper, dtype=float)
        self.facets = facet_rows(frame.inequalities, self.lower, self.upper)
        self.refine = refine
        self.relaxation = ModulusRelaxation(self.forms, self.facets)
        # ``tighten``: optimality-based bounds tightening at every node that the
        # incumbent does not close; nodes within ``tolerance`` of it are left alone.
        self.tighten = tighten
        self.tolerance = tolerance
        self.cap_relaxation = ModulusRelaxation(self.forms, self.facets, cap=True)
        self.d_sign = d_sign(self.forms.d, self.facets, self.lower, self.upper)
        self.best_value = math.inf  # best objective seen by bound(), to decide when to refine

    def bounds(self, lower: np.ndarray, upper: np.ndarray) -> TermBounds | None:
        result = linear_bounds(self.forms.W, self.facets, lower, upper)
        if result is None:
            return None
        low, high = result
        # d keeps the root's sign on the polytope; on a box only the closure can reach 0
        if self.d_sign > 0:
            low[-1] = max(low[-1], 0.0)
        else:
            high[-1] = min(high[-1], 0.0)
        if low[-1] >= high[-1]:
            return None
        return TermBounds(low, high)

    def feasible(self, v: np.ndarray) -> bool:
        return bool(np.all(self.facets[:, :3] @ v + self.facets[:, 3] > 0.0))

    def local_refine(self, v: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
        """Local least squares on (19) inside the box, from v ("pi_inf(2)").

        A few projected Levenberg-Marquardt steps in the three unknowns: cheaper than a
        general solver's set-up, and any point of the box it reaches is a valid upper
        bound (checked against the polytope by the caller).
        """
        v = np.clip(v, lower, upper)
        r = frame_residuals(self.forms, v)
        cost = float(r @ r)
        if not math.isfinite(cost):
            return v
        damping = 1e-3
        for _ in range(_REFINE_ITERATIONS):
            J = frame_jacobian(self.forms, v)
            if not np.all(np.isfinite(J)):
                break
            JtJ, Jtr = J.T @ J, J.T @ r
            scale = np.diag(JtJ).copy() + 1e-300
            improved = False
            for _ in range(8):
                step = np.linalg.solve(JtJ + damping * np.diag(scale), -Jtr)
                candidate = np.clip(v + step, lower, upper)
                r_new = frame_residuals(self.forms, candidate)
                cost_new = float(r_new @ r_new)
                if math.isfinite(cost_new) and cost_new < cost:
                    improved = True
                    converged = cost - cost_new <= 1e-10 * cost
                    v, r, cost = candidate, r_new, cost_new
                    damping = max(damping / 10.0, 1e-12)
                    break
                damping *= 10.0
            if not improved or converged:
                break
        return v

    def start_point(self) -> tuple[np.ndarray | None, float]:
        """A feasible point before the search and its value: local refinement from the Chebyshev centre.

        Used to order the frames' searches (best first); it does not change ``best_value``.
        """
        centre, radius = _chebyshev_centre(np.vstack([_box_planes(self.lower, self.upper), self.facets]))
        if not radius > 0.0:
            return None, math.inf
        point, value = centre, frame_objective(self.forms, centre)
        refined = self.local_refine(centre, self.lower, self.upper)
        if self.feasible(refined):
            refined_value = frame_objective(self.forms, refined)
            if refined_value < value:
                point, value = refined, refined_value
        return point, value

    def candidate(self, v: np.ndarray | None, lower: np.ndarray, upper: np.ndarray) -> tuple[np.ndarray | None, float]:
        """A feasible point of the box from the relaxation's v (refined if asked) and its value."""
        if v is None:
            return None, math.inf
        v = np.clip(v, lower, upper)
        point, value = None, math.inf
        if self.feasible(v):
            point, value = v, frame_objective(self.forms, v)
        # Refining costs as much as the solve; a point far above the incumbent would
        # have to improve by more than half to matter, which local steps rarely give.
        if self.refine and (point is None or value < _REFINE_FACTOR * self.best_value):
            start = v if point is not None else 0.5 * (lower + upper)
            refined = self.local_refine(start, lower, upper)
            if self.feasible(refined):
                refined_value = frame_objective(self.forms, refined)
                if refined_value < value:
                    point, value = refined, refined_value
        self.best_value = min(self.best_value, value)
        return point, value

    def bound(self, lower: np.ndarray, upper: np.ndarray) -> NodeBound:
        """Lower bound (21) of the box, a point of it, and (with ``tighten``) a smaller box.

        Bounds tightening keeps every point whose objective is at most the best value
        seen (the incumbent), so the lower bound returned holds for min(objective,
        incumbent) over the whole box, which is what the search needs.
        """
        bounds = self.bounds(lower, upper)
        if bounds is None:
            return NodeBound(lower_bound=math.inf)
        solution = self.relaxation.solve(lower, upper, bounds)
        seconds = solution.solver_seconds
        if solution.v is None:
            return NodeBound(lower_bound=solution.lower_bound, solver_seconds=seconds)
        best_point, best_value = self.candidate(solution.v, lower, upper)
        lower_bound = solution.lower_bound
        box_lower, box_upper = lower, upper
        cap = math.inf
        for _ in range(_TIGHTEN_ROUNDS if self.tighten else 0):
            if not (math.isfinite(self.best_value) and lower_bound < self.best_value - self.tolerance):
                break
            cap = self.best_value
            tightened = self.cap_relaxation.tighten(box_lower, box_upper, bounds, cap, self.bounds)
            if tightened is None:
                lower_bound = max(lower_bound, cap)
                break
            new_lower, new_upper, tighten_seconds = tightened
            seconds += tighten_seconds
            old_width, new_width = box_upper - box_lower, new_upper - new_lower
            ratio = float(np.prod(new_width / np.where(old_width > 0, old_width, 1.0)))
            box_lower, box_upper = new_lower, new_upper
            if ratio > _TIGHTEN_VOLUME:
                break  # little gained: the bound of the larger box stands
            bounds = self.bounds(box_lower, box_upper)
            if bounds is None:
                lower_bound = max(lower_bound, cap)
                break
            solution = self.relaxation.solve(box_lower, box_upper, bounds)
            seconds += solution.solver_seconds
            if math.isnan(solution.lower_bound):
                break
            lower_bound = max(lower_bound, solution.lower_bound)
            point, value = self.candidate(solution.v, box_lower, box_upper)
            if value < best_value:
                best_point, best_value = point, value
        return NodeBound(
            lower_bound=min(lower_bound, cap),
            point=best_point,
            value=best_value,
            solver_seconds=seconds,
            box_lower=None if cap == math.inf else box_lower,
            box_upper=None if cap == math.inf else box_upper,
        )


def reference_plane(frame: QuasiAffineFrame) -> np.ndarray:
    """(p, 1) of the Chebyshev centre of the frame's chirality polytope (in its box).

    A plane deep inside the region, known before the search (for :func:`scale_views`).
    The frame is checked first as :class:`FrameProblem` does (non-empty polytope, d of
    one sign), so a bad frame gets the same message.
    """
    lower, upper = np.asarray(frame.box_lower, float), np.asarray(frame.box_upper, float)
    facets = facet_rows(frame.inequalities, lower, upper)
    d_sign(np.asarray(frame.H_qa, float)[:, 3], facets, lower, upper)
    centre, _ = _chebyshev_centre(np.vstack([_box_planes(lower, upper), facets]))
    return plane_from_v(frame.H_qa, centre)


def _input_plane(reconstruction: ProjectiveReconstruction, plane: np.ndarray) -> np.ndarray:
    pi = reconstruction.from_input.T @ plane
    pi = pi / np.linalg.norm(pi)
    return pi if pi[3] >= 0 else -pi


def affine_upgrade(
    reconstruction: ProjectiveReconstruction,
    frames: list[QuasiAffineFrame],
    *,
    epsilon: float = 1e-7,
    rel_gap: float = 0.0,
    refine: bool = True,
    tighten: bool = True,
    max_nodes: int = 20_000,
    max_seconds: float = math.inf,
    progress: Callable[[Progress], None] | None = None,
    view_scaling: str = "determinant",
) -> AffineResult:
    """The globally optimal plane at infinity of (13) over the chirality regions ``frames``.

    ``refine`` selects the paper's pi_inf(2) (local optimisation of each box's point)
    over pi_inf(1); ``tighten`` adds optimality-based bounds tightening at each node
    (six more conic solves per round, far fewer nodes).  When two frames are feasible both are searched and the better
    optimum kept; the certificate then covers both (lowest lower bound of the two).
    The frames are searched in the order of their :meth:`FrameProblem.start_point`
    values, each search starting from the incumbent of the ones before it: a frame
    without the optimum then only has to be proved above that incumbent (not its own
    minimum to ``epsilon``).  Valid because every search's lower bound holds for
    min(objective, incumbent) over its region.
    A node or time limit gives ``certified=False`` and the gap reached.
    ``view_scaling`` weights the views of (13): "unit" keeps the reconstruction's
    unit-norm cameras, "determinant" applies :func:`scale_views` at the
    :func:`reference_plane` of the first frame (one objective for every frame).
    """
    start = time.perf_counter()
    if not frames:
        raise AutocalError("no quasi-affine frame: the chiral inequalities are infeasible")
    if view_scaling not in VIEW_SCALINGS:
        raise AutocalError(f"view_scaling must be one of {VIEW_SCALINGS}, got {view_scaling!r}")
    coefficients = modulus_coefficients(reconstruction.cameras)
    if view_scaling == "determinant":
        coefficients = scale_views(coefficients, reference_plane(frames[0])[:3])
    problems = [FrameProblem(coefficients, frame, refine, tighten=tighten, tolerance=epsilon) for frame in frames]
    # Search the frame with the best local optimum first, and hand the incumbent on:
    # a later frame then only has to prove that it holds nothing below it.
    # (One frame needs no order; its search finds its own first incumbent.)
    starts = [problem.start_point() for problem in problems] if len(frames) > 1 else [(None, math.inf)]
    order = sorted(range(len(frames)), key=lambda k: starts[k][1])
    best_index, best_v, best_value = -1, None, math.inf
    searches: list[FrameSearch] = []
    nodes_left, deadline = max_nodes, start + max_seconds
    for index in order:
        frame, problem = frames[index], problems[index]
        incumbent = None
        if best_v is not None:
            v_here = frame.plane_in_frame(frames[best_index].H_qa.T @ np.append(best_v, 1.0))
            if np.all(np.isfinite(v_here)):
                incumbent = (v_here, best_value)
                problem.best_value = min(problem.best_value, best_value)
        result = branch_and_bound(
            problem.bound,
            problem.lower,
            problem.upper,
            abs_gap=epsilon,
            rel_gap=rel_gap,
            max_nodes=max(nodes_left, 1),
            max_seconds=max(deadline - time.perf_counter(), 0.0),
            incumbent=incumbent,
            progress=progress,
        )
        nodes_left -= result.nodes
        searches.append(FrameSearch(index, result))
        if result.x is not None and result.upper_bound < best_value:
            best_index, best_v, best_value = index, result.x, result.upper_bound
        logger.info(
            "affine: frame %d (delta %+d): %s, %d nodes, lower %.6g upper %.6g",
            index, frame.delta, result.stop_reason, result.nodes, result.lower_bound, result.upper_bound,
        )
    searches.sort(key=lambda s: s.frame_index)
    if best_v is None:
        raise AutocalError(
            "the modulus search found no point satisfying the chiral inequalities "
            f"({', '.join(s.result.stop_reason for s in searches)})"
        )
    best = next(s for s in searches if s.frame_index == best_index)
    lower_bound = min(s.result.lower_bound for s in searches)
    upper_bound = best_value
    limits = [s.result.stop_reason for s in searches if s.result.stop_reason not in ("gap", "infeasible")]
    certified = not limits and within_tolerance(lower_bound, upper_bound, epsilon, rel_gap)
    stop_reason = limits[0] if limits else "gap"
    plane = plane_from_v(frames[best_index].H_qa, best_v)
    seconds = time.perf_counter() - start
    if not certified:
        logger.warning(
            "affine upgrade not certified (%s): gap %.3g between lower %.6g and upper %.6g",
            stop_reason, upper_bound - lower_bound, lower_bound, upper_bound,
        )
    return AffineResult(
        plane_at_infinity=plane,
        plane_at_infinity_input=_input_plane(reconstruction, plane),
        v=best_v,
        frame_index=best_index,
        lower_bound=lower_bound,
        upper_bound=upper_bound,
        nodes=sum(s.result.nodes for s in searches),
        seconds=seconds,
        solver_seconds=sum(s.result.solver_seconds for s in searches),
        certified=certified,
        stop_reason=stop_reason,
        epsilon=epsilon,
        rel_gap=rel_gap,
        refine=refine,
        conic_solves=sum(p.relaxation.solves + p.cap_relaxation.solves for p in problems),
        history=best.result.history,
        frame_searches=tuple(searches),
        view_scaling=view_scaling,
    )
