"""One rotation for every motion, the bilinear d t'^T lifted: the coupled LP of a cube (ours, beyond Heller et al.).

first_order.py gives each motion its own rotation perturbation z_i = |s_i| d: the motions are relaxed apart,
so its bands close only at first order in the cube's radius r.  Here the one turn d of the cube is shared by
every motion, as in Problem 1 itself, at the cost of a lifting.  With R = exp([d]) R_c, |d| <= r = sqrt(3)
sigma, x_i = G_i t' + h_i (the centre's t_A, G_i = R_c (R_B_i - I), h_i = R_c t_B_i), v, w = R_A_c u, c = v x w:

* the numerator of a residual is exactly n . t_A = x . F(d), F(d) = (Q^T v) x R_A_c (Q^T u), Q = exp([d]), and
  |n| = |F(d)| <= 1 (a cross product of unit vectors);
* F(d) = c + F1 d + N(d) with x . F1 d = d^T H x, H = (v.w)(I - R_A^T) - w v^T + R_A^T v w^T, and the remainder
  |N(d)| <= min(remainder_bound(r), r^2 h2 + third_order_bound(r)): first_order.py's bound for any bearings,
  or the second-order term bounded per correspondence by h2 = sqrt(sum_c rho(A_c)^2) over the symmetric
  matrices of its three components (expansion_norms; v and w are close and its terms nearly cancel, 5x
  below the first bound on the timing task) and the exponential series' tail;
* d^T H x = <H G_i, W> + (H h_i) . d with W = d t'^T (3x3, shared by all correspondences);
* x_i lies within an angle a_i of a unit m_i (cos a_i > 0): the narrowest pyramid of Sect. 5.2 for motion i
  (Algorithm 1 at the cube's widened bands proves it holds x_i) or dilated.py's cone around the true t_A_i
  widened by r (x_i = Q^T t_A_i), whichever is narrower; so |x_i| <= l_i / cos a_i with l_i = m_i . x_i.

So e <= eps gives, for every correspondence of a located motion, two rows linear in z = (t', d, W):

    |c . x + <H G_i, W> + (H h_i) . d| <= (sin(eps) min(1, |c| + 2r, |c| + r ||F1|| + N) + N) l_i / cos a_i.

W is bounded two ways, both rows of the LP: by the cone, y_i = l_i d = W G_i^T m_i + (m_i . h_i) d has
|y_i|_inf <= r l_i (6 rows per located motion; no box needed), and the McCormick envelope of W over
|d_a| <= r and the bounding box [L, U] of the feasible t' (six small LPs over the t' rows, their ends the
LPs' dual bounds; the envelope's gap is r (U - L) / 2 per entry, second order once the box is small).
15 columns whatever the number of motions.

Three refinements keep the gap second order in r at the fine cubes of a flat optimum (design 5.5):
|F(d)| <= |c| + f . d + |F1 d|^2 / (2 |c|) + |N|, f = F1^T c_hat, with (f . d) l lifted through W (the constant
bound's 2 r / |c| was 1 % of the band); the t' box is tightened by the coupled rows themselves (tighten_box);
and that box bounds |x_i| <= m . x_i + q_i (box_norm_bounds) where the pyramid's l / cos a is looser.
Valid for every rotation of the cube: tested by sampling rotations at cube corners
(tests/test_handeye_coupled.py, which also fails on a bound without the turn).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from functools import partial

import highspy
import numpy as np

from colmap_autocal.handeye.expansion import cached_expansion_norms, cross, third_order_bound
from colmap_autocal.handeye.first_order import pyramid_axis, pyramid_faces, remainder_bound
from colmap_autocal.handeye.geometry import cube_rotation_radius
from colmap_autocal.handeye.lp import extend_max_margin, solve_max_margin

COLUMNS = 15  # t' (3), d (3), Y = d t'^T (9, Y_ab at 6 + 3 a + b)
ADD_ROWS = 40  # rows added per round of the row generation of coupled_test
ROUNDS = 8  # rounds; a cube still undecided after them is kept (always valid)
TIGHTEN_GAIN = 0.01  # the relative gain in K below which coupled_rows keeps the first remainder bound
FIRST_PER_MOTION = 8  # rows per motion (largest |c|) in the first round of row generation (common_turn.py's 8 per motion)
BOX_ROUNDS = 3  # rounds of the box's tightening by the coupled rows (tighten_box); each is six LPs
BOX_SHRINK = 0.5  # a round that leaves the box's widest side above this share of the last stops the tightening
BOX_MARGIN = 1e-12  # widening of the t' box (relative to 1 + |bound|) for the rounding of its dual bound
_INF = highspy.kHighsInf
_NO_BOX = (np.full(3, -np.inf), np.full(3, np.inf))  # a t' box of no bound: no envelope, W bounded by the cones only
_COLWISE = int(highspy.MatrixFormat.kColwise)
_MINIMIZE = int(highspy.ObjSense.kMinimize)


@dataclass(frozen=True)
class CoupledRows:
    """The rows A z >= b of the module doc, z = (t', d, W)."""

    rows: np.ndarray  # (2M', 15): two per correspondence of a located motion, unit norm
    rhs: np.ndarray  # (2M',)
    t_rows: np.ndarray  # (F, 3): the pyramids' faces f . x >= 0 in t', unit norm
    t_rhs: np.ndarray  # (F,)
    w_rows: np.ndarray  # (6L, 15): the cone's bound of W, six per located motion, unit norm
    w_rhs: np.ndarray  # (6L,)
    first: np.ndarray  # (2M',) bool: the rows in the first round of row generation


def coupled_rows(
    r_a: np.ndarray, g: np.ndarray, h: np.ndarray, v: np.ndarray, w: np.ndarray, motion: np.ndarray,
    edges: np.ndarray, eps, sigma: float, cone: tuple[np.ndarray, np.ndarray] | None = None,
    box: tuple[np.ndarray, np.ndarray] | None = None, norms: np.ndarray | None = None,
) -> CoupledRows:
    """The rows of the module doc for one cube.

    Shapes: r_a, g (n, 3, 3), h (n, 3) at the cube's centre (algorithms.py); v, w (M, 3) the
    bearings (w = R_A_c u), motion (M,); edges (n, 4, 3) of each motion's pyramid holding x_i, NaN
    for none; ``cone`` (axis (n, 3), cos rho (n,), -1: none) cones holding the true t_A_i (dilated.py);
    eps a scalar or (M,); ``box`` (lower (3,), upper (3,)) a box holding every feasible t' of the cube at eps
    (tighten_box), which bounds |x_i| more tightly than a pyramid where its image is narrow (box_norm_bounds).
    ``norms`` (2, M), NaN where unknown: the cube's expansion_norms, filled in place (they do not depend on the box
    or the radius, and a cube's rows are built again after each tightening of its box).
    A motion with neither a pyramid, a cone nor such a box gives no row.
    """
    r = cube_rotation_radius(sigma)
    axis, cos_a = pyramid_axis(edges)
    pyramid = np.all(np.isfinite(edges.reshape(len(edges), -1)), axis=1) & (cos_a > 0)
    cos_a = np.where(pyramid, cos_a, -1.0)
    if cone is not None:
        alpha = np.arccos(np.clip(cone[1], -1.0, 1.0)) + r
        turned = np.all(np.isfinite(cone[0]), axis=1) & (cone[1] > 0) & (alpha < np.pi / 2 - 1e-6)
        wider = turned & (np.cos(alpha) > cos_a)
        axis, cos_a = np.where(wider[:, None], cone[0], axis), np.where(wider, np.cos(alpha), cos_a)
    offset = np.zeros(len(g))
    if box is not None:
        box_axis, box_offset, centre_norm = box_norm_bounds(g, h, *box)
        # |x| <= m . x + q beats |x| <= l / cos a where q / |x| < 1 / cos a - 1 (about a^2 / 2)
        looseness = 1.0 / np.where(cos_a > 0, cos_a, 1.0) - 1.0
        better = np.isfinite(box_offset) & ((cos_a <= 0) | (box_offset < looseness * centre_norm))
        axis = np.where(better[:, None], box_axis, axis)
        cos_a, offset = np.where(better, 1.0, cos_a), np.where(better, box_offset, 0.0)
    located = cos_a > 0
    used = np.flatnonzero(pyramid)
    faces = pyramid_faces(edges[used])  # (u, 4, 3)
    t_rows = np.einsum("ufa,uab->ufb", faces, g[used]).reshape(-1, 3)
    t_rhs = -np.einsum("ufa,ua->uf", faces, h[used]).reshape(-1)
    sel = np.flatnonzero(located[motion])
    mo, vi, wi = motion[sel], v[sel], w[sel]
    eps = np.broadcast_to(np.asarray(eps, float), motion.shape)[sel]
    c = cross(vi, wi)
    vw = np.einsum("ka,ka->k", vi, wi)
    # H G = (v.w)(G - R_A^T G) - w (G^T v)^T + (R_A^T v)(G^T w)^T and H h likewise: outer products, no (M, 3, 3) matmul.
    r_at = r_a.transpose(0, 2, 1)
    g_m, h_m = g[mo], h[mo]
    q = np.einsum("kba,kb->ka", r_a[mo], vi)  # R_A^T v
    hg = (vw[:, None, None] * (g - r_at @ g)[mo] - wi[:, :, None] * np.einsum("ka,kab->kb", vi, g_m)[:, None, :]
          + q[:, :, None] * np.einsum("ka,kab->kb", wi, g_m)[:, None, :]).reshape(-1, 9)  # <H G, W>, W_ab at 3 a + b
    hh = (vw[:, None] * (h - np.einsum("nab,nb->na", r_at, h))[mo] - wi * np.einsum("ka,ka->k", vi, h_m)[:, None]
          + q * np.einsum("ka,ka->k", wi, h_m)[:, None])
    c_norm = np.linalg.norm(c, axis=1)
    sin_eps = np.sin(np.minimum(eps, np.pi / 2))
    rest = np.full(len(sel), remainder_bound(r))  # |N(d)|
    n_bound = np.minimum(1.0, c_norm + 2.0 * r)  # |F(d)|
    rank = np.empty(len(sel), int)
    order = np.lexsort((-c_norm, mo))
    rank[order] = np.arange(len(sel)) - np.searchsorted(mo[order], mo[order])
    # The expansion's bounds only where they can lower K by over TIGHTEN_GAIN: on small cubes the remainder is
    # negligible beside sin(eps) |c|, and the norm's bound is the linear one below.  Every such correspondence gets
    # them: those of small |c| bind on flat optima (their |c| + 2 r is the loosest), and refuted most cubes there.
    tighten = rest > TIGHTEN_GAIN * (sin_eps * n_bound + rest)
    first = tighten & (rank < FIRST_PER_MOTION)
    tighten = np.flatnonzero(tighten)
    if len(tighten):
        f1_norm, second = cached_expansion_norms(norms, sel[tighten], vi[tighten], wi[tighten], r_a[mo[tighten]])
        rest[tighten] = np.minimum(rest[tighten], r * r * second + third_order_bound(r))
        n_bound[tighten] = np.minimum(n_bound[tighten], c_norm[tighten] + r * f1_norm + rest[tighten])
    cos_m = cos_a[mo]
    k = (sin_eps * n_bound + rest) / cos_m
    # |F(d)| <= |c| + f . d + q + |N| with f = F1^T c_hat = (v.w)(I - R_A^T) c_hat and q = |F1 d|^2 / (2 |c|): the
    # norm's first order is kept, its gap is second order.  (f . d) |x| <= (f . d) l + |f| r (1/cos a - 1) l, and
    # (f . d) l = <f lg^T, W> + lh f . d.  Used where its worst case in the cube is within the constant bound's.
    c_hat = c / np.maximum(c_norm, 1e-300)[:, None]
    f = vw[:, None] * (c_hat - np.einsum("kba,kb->ka", r_a[mo], c_hat))
    f_norm = np.linalg.norm(f, axis=1)
    norm_gap = (2.0 * r) ** 2 / (2.0 * np.maximum(c_norm, 1e-300))  # |F1 d| <= 2 |d|
    if len(tighten):
        norm_gap[tighten] = (r * f1_norm) ** 2 / (2.0 * np.maximum(c_norm[tighten], 1e-300))
    k_linear = (sin_eps * (c_norm + norm_gap + rest) + rest) / cos_m + sin_eps * f_norm * r * (1.0 / cos_m - 1.0)
    linear = (c_norm > 0) & (k_linear + sin_eps * f_norm * r / cos_m <= k)
    # With the box's bound (cos a = 1), (f . d) |x| <= (f . d) l + |f| r q: a constant, on the right-hand side.
    extra = np.where(linear, sin_eps * f_norm * r * offset[mo], 0.0)
    k = np.where(linear, k_linear, k)
    f = np.where(linear[:, None], sin_eps[:, None] * f, 0.0)
    lg = np.einsum("na,nab->nb", axis, g)[mo]  # l = lg . t' + lh
    lh = (np.einsum("na,na->n", axis, h) + offset)[mo]
    cg = np.einsum("ka,kab->kb", c, g_m)  # c . x = cg . t' + ch
    ch = np.einsum("ka,ka->k", c, h_m)
    # k l + sin(eps) (f . d) l - sign (c . x + <HG, W> + Hh . d) >= 0, sign +1 then -1
    kl = k[:, None] * lg
    fd = lh[:, None] * f
    fw = (f[:, :, None] * lg[:, None, :]).reshape(-1, 9)
    rows = np.vstack([np.hstack([kl - cg, fd - hh, fw - hg]), np.hstack([kl + cg, fd + hh, fw + hg])])
    rhs = np.concatenate([ch - k * lh - extra, -ch - k * lh - extra])
    return CoupledRows(*_unit(rows, rhs), *_unit(t_rows, t_rhs), *_unit(*_cone_rows(axis, g, h, located, r)),
                       np.concatenate([first, first]))


def box_norm_bounds(g: np.ndarray, h: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> tuple[np.ndarray, ...]:
    """(m (n, 3), q (n,), |x0| (n,)) with |x_i| <= m_i . x_i + q_i for every x_i = G_i t' + h_i, t' in the box:
    |x0 + e| <= |x0| + x0_hat . e + |e|^2 / (2 |x0|) for any e (square both sides), x0 the image of the box's
    centre, |e| <= ||G_i||_2 |half-sides|, m = x0_hat.  q is inf where the box's image may hold 0.
    """
    middle, half = (lower + upper) / 2, np.linalg.norm((upper - lower) / 2)
    x0 = np.einsum("nab,b->na", g, middle) + h
    norm = np.linalg.norm(x0, axis=1)
    spread = np.linalg.norm(g, ord=2, axis=(1, 2)) * half
    q = np.where(norm > spread, spread**2 / (2.0 * np.maximum(norm, 1e-300)), np.inf)
    return x0 / np.maximum(norm, 1e-300)[:, None], q, norm


def _cone_rows(axis: np.ndarray, g: np.ndarray, h: np.ndarray, located: np.ndarray, r: float) -> tuple[np.ndarray, np.ndarray]:
    """r l_i - sign (W G_i^T m_i + (m_i . h_i) d)_a >= 0 for each located motion i, axis a, sign: (6L, 15), (6L,)."""
    idx = np.flatnonzero(located)
    gm = np.einsum("nab,na->nb", g[idx], axis[idx])  # G^T m: l = gm . t' + mh
    mh = np.einsum("na,na->n", axis[idx], h[idx])
    rows, rhs = np.zeros((len(idx), 3, 2, COLUMNS)), np.zeros((len(idx), 3, 2))
    for a in range(3):
        for s, sign in enumerate((1.0, -1.0)):
            rows[:, a, s, :3] = r * gm
            rows[:, a, s, 3 + a] = -sign * mh
            rows[:, a, s, 6 + 3 * a:9 + 3 * a] = -sign * gm
            rhs[:, a, s] = -r * mh
    return rows.reshape(-1, COLUMNS), rhs.reshape(-1)


def mccormick_rows(lower: np.ndarray, upper: np.ndarray, r: float) -> tuple[np.ndarray, np.ndarray]:
    """The McCormick envelope of Y_ab = d_a t'_b over |d_a| <= r, lower_b <= t'_b <= upper_b: (36, 15), (36,)."""
    rows, rhs = np.zeros((36, COLUMNS)), np.zeros(36)
    n = 0
    for a in range(3):
        for b in range(3):
            lo, hi = lower[b], upper[b]
            # Y >= -r t + lo d + r lo;  Y >= r t + hi d - r hi;  Y <= r t + lo d - r lo;  Y <= -r t + hi d + r hi
            for sign_y, coef_t, coef_d, value in ((1, r, -lo, r * lo), (1, -r, -hi, -r * hi),
                                                  (-1, r, lo, r * lo), (-1, -r, hi, -r * hi)):
                rows[n, 6 + 3 * a + b], rows[n, b], rows[n, 3 + a], rhs[n] = sign_y, coef_t, coef_d, value
                n += 1
    return _unit(rows, rhs)


def t_prime_box(highs: highspy.Highs, rows: np.ndarray, rhs: np.ndarray) -> tuple[str, np.ndarray, np.ndarray, int, float]:
    """Bounding box of {t' : rows t' >= rhs} by six LPs on one model (each warm-started from the last).

    Returns (status, lower (3,), upper (3,), LPs, HiGHS CPU seconds); status "bounded",
    "infeasible" (no t': the cube holds no solution) or "unknown" (unbounded or a solver failure).
    """
    f = len(rows)
    highs.passModel(3, f, 3 * f, _COLWISE, _MINIMIZE, 0.0, np.zeros(3), np.full(3, -_INF), np.full(3, _INF),
                    np.ascontiguousarray(rhs), np.full(f, _INF), np.arange(0, 3 * f, f, dtype=np.int32),
                    np.tile(np.arange(f, dtype=np.int32), 3), np.ascontiguousarray(rows.T).ravel(),
                    np.zeros(3, dtype=np.int32))
    lower, upper = np.zeros(3), np.zeros(3)
    own, lps = 0.0, 0
    for col in range(3):
        for sign in (1.0, -1.0):
            highs.changeColsCost(3, np.arange(3, dtype=np.int32), np.where(np.arange(3) == col, sign, 0.0))
            before = time.thread_time()
            highs.run()
            own, lps = own + time.thread_time() - before, lps + 1
            status = highs.getModelStatus()
            if status == highspy.HighsModelStatus.kInfeasible:
                return "infeasible", lower, upper, lps, own
            if status != highspy.HighsModelStatus.kOptimal:
                return "unknown", lower, upper, lps, own
            value = sign * _dual_bound(highs, rows, rhs, np.where(np.arange(3) == col, sign, 0.0))
            margin = BOX_MARGIN * (1.0 + abs(value))
            if sign > 0:
                lower[col] = value - margin
            else:
                upper[col] = value + margin
    return "bounded", lower, upper, lps, own


def _dual_bound(highs: highspy.Highs, rows: np.ndarray, rhs: np.ndarray, cost: np.ndarray) -> float:
    """A lower bound of min cost . t' subject to rows t' >= rhs from HiGHS's duals y, whatever its tolerances.

    For every feasible t', cost . t' = y . (rows t') + (cost - rows^T y) . t' >= y . rhs - |cost - rows^T y|_1
    |t'|_inf with y >= 0; |t'|_inf is taken at the LP's solution plus 1 (t' is in units of the median robot
    translation), and the dual residual is at rounding level, so that term only covers it.
    """
    solution = highs.getSolution()
    y = np.maximum(np.asarray(solution.row_dual), 0.0)
    residual = float(np.abs(cost - rows.T @ y).sum())
    return float(rhs @ y) - residual * (1.0 + float(np.max(np.abs(solution.col_value))))


def solve_coupled_lp(highs: highspy.Highs, rows: np.ndarray, rhs: np.ndarray, r: float) -> tuple[float, np.ndarray, float]:
    """max mu subject to rows x - mu >= rhs (unit rows), mu <= 1, |d_a| <= r; rows (F, 15).

    Returns (mu, x (15,), HiGHS CPU seconds); mu is inf on a solver failure (never prune on it).
    """
    return solve_max_margin(highs, rows, rhs, (slice(3, 6), r))


def coupled_test(
    highs: highspy.Highs, r_a: np.ndarray, g: np.ndarray, h: np.ndarray, v: np.ndarray, w: np.ndarray,
    motion: np.ndarray, edges: np.ndarray, eps: float, sigma: float, rows: np.ndarray, rhs: np.ndarray,
    t_start: np.ndarray, tolerance: float, known_box: np.ndarray | None = None,
    cone: tuple[np.ndarray, np.ndarray] | None = None, own_box: bool = True,
) -> tuple[bool, np.ndarray | None, int, float, np.ndarray | None]:
    """Whether the rows of :func:`coupled_rows` (``edges``, ``cone``) with the t' rows ``rows`` t' >= ``rhs``
    (F, 3; Problem 5's, and any other rows valid for the cube) may be met.

    ``known_box`` (6,): (lower, upper) of a t' box valid for this cube at this eps (a parent cube's,
    proven at an eps at least this one: the cube is inside it, so its feasible t' are too).  The cube
    is first tested with that box, or, given a ``cone``, without a box (W bounded by the cones only); only
    a cube that test keeps pays for its own box (:func:`t_prime_box`, six LPs), intersected with the known
    one, and is tested again, unless ``own_box`` is False (the common turn: the cubes it keeps had the
    coupled LP with a box before it, or get it in the full test after the screen).  Each test is row
    generation as in first_order.first_order_test: the ADD_ROWS rows tightest at (t_start, d = 0, W = 0),
    then the most violated at each solution, ROUNDS times at most; infeasible on a subset proves the cube
    infeasible; a solution meeting every row, the last round or a solver failure keeps it.  A cube whose t' polytope
    is unbounded (no box) is tested without the envelope, W bounded by the pyramids' rows only.
    Returns (feasible, t' or None, LPs, HiGHS seconds, the cube's own box (6,) or None).
    """
    norms = np.full((2, len(motion)), np.nan)
    rows_with_box = partial(coupled_rows, r_a, g, h, v, w, motion, edges, eps, sigma, cone, norms=norms)
    coupled = rows_with_box(None if known_box is None else (known_box[:3], known_box[3:]))
    if len(coupled.rhs) == 0:
        return True, None, 0, 0.0, None
    t_rows, t_rhs = _unit(np.vstack([rows, coupled.t_rows]), np.concatenate([rhs, coupled.t_rhs]))
    r = cube_rotation_radius(sigma)
    lps, own_total, t_prime = 0, 0.0, None
    tested_first = known_box is not None or cone is not None
    if tested_first:
        # With a cone (the common turn, coarse cubes) W is bounded well enough without a box to refute most cubes
        # before paying for one; on Algorithm 1's pyramids alone the cube goes straight to its box (lp10's order).
        first_box = _NO_BOX if known_box is None else (known_box[:3], known_box[3:])
        feasible, t_prime, lps, own_total, _ = _row_generation(highs, coupled, t_rows, t_rhs, *first_box, r, t_start,
                                                               tolerance)
        if not feasible or not own_box:
            return feasible, t_prime, lps, own_total, None
    status, lower, upper, n, own = t_prime_box(highs, t_rows, t_rhs)
    lps, own_total = lps + n, own_total + own
    if status != "bounded":
        if tested_first:
            return True, t_prime, lps, own_total, None
        # An unbounded t' polytope (coarse cubes, wide pyramids) gives no envelope; the pyramids' bound of W remains.
        feasible, t_prime, n, own, _ = _row_generation(highs, coupled, t_rows, t_rhs, *_NO_BOX, r, t_start, tolerance)
        return feasible, t_prime, lps + n, own_total + own, None
    if known_box is not None:
        lower, upper = np.maximum(lower, known_box[:3]), np.minimum(upper, known_box[3:])
    feasible, t_found, n, own, active = _row_generation(highs, coupled, t_rows, t_rhs, lower, upper, r, t_start,
                                                        tolerance)
    lps, own_total = lps + n, own_total + own
    t_prime = t_found if t_found is not None else t_prime
    for _ in range(BOX_ROUNDS if feasible else 0):
        # The coupled rows bound t' far tighter than the box they started from, and a tighter box a tighter envelope.
        changed, new_lower, new_upper, n, own = tighten_box(highs, coupled, t_rows, t_rhs, lower, upper, r, active,
                                                           tolerance)
        lps, own_total = lps + n, own_total + own
        if not changed:
            break
        shrink = np.max(new_upper - new_lower) / max(np.max(upper - lower), 1e-300)
        lower, upper = new_lower, new_upper
        coupled = rows_with_box((lower, upper))  # the box now bounds |x_i| too (box_norm_bounds)
        feasible, t_found, n, own, active = _row_generation(highs, coupled, t_rows, t_rhs, lower, upper, r,
                                                            t_prime if t_prime is not None else t_start, tolerance)
        lps, own_total = lps + n, own_total + own
        t_prime = t_found if t_found is not None else t_prime
        if not feasible or shrink > BOX_SHRINK:
            break
    if not feasible:
        return False, None, lps, own_total, None
    return True, t_prime, lps, own_total, np.concatenate([lower, upper])


def _row_generation(
    highs: highspy.Highs, coupled: CoupledRows, t_rows: np.ndarray, t_rhs: np.ndarray, lower: np.ndarray,
    upper: np.ndarray, r: float, t_start: np.ndarray, tolerance: float,
) -> tuple[bool, np.ndarray | None, int, float, np.ndarray]:
    """One test of :func:`coupled_test` with the t' box [lower, upper] (infinite: no envelope, W bounded by the
    cones' rows only): (feasible, t' or None, LPs, HiGHS seconds, the coupled rows in its last LP (bool))."""
    active = coupled.first.copy()  # the rows that bind most often (coupled_rows), with the tightest ADD_ROWS below
    if np.any(lower > upper):
        return False, None, 0, 0.0, active  # no t' in the box: proven, as the box holds every feasible t'
    base, base_rhs = _base_rows(coupled, t_rows, t_rhs, lower, upper, r)
    x = np.concatenate([np.clip(t_start, lower, upper), np.zeros(COLUMNS - 3)])
    mu, lps, own_total = math.inf, 0, 0.0
    for round_ in range(ROUNDS):
        slack = coupled.rows @ x - coupled.rhs
        if round_ and np.min(slack) >= -tolerance:
            break  # x meets every row
        added = np.argsort(np.where(active, np.inf, slack))[:ADD_ROWS]
        if round_:
            # The rounds after the first add their rows to the last LP and resume from its basis.
            added = added[~active[added]]
            if len(added) == 0:
                break
            mu, x, own = extend_max_margin(highs, coupled.rows[added], coupled.rhs[added])
        else:
            active[added] = True
            idx = np.flatnonzero(active)
            mu, x, own = solve_coupled_lp(highs, np.vstack([base, coupled.rows[idx]]),
                                          np.concatenate([base_rhs, coupled.rhs[idx]]), r)
        active[added] = True
        lps, own_total = lps + 1, own_total + own
        if not math.isfinite(mu) or mu < -tolerance:
            break
    if mu < -tolerance:
        return False, None, lps, own_total, active
    return True, (x[:3] if math.isfinite(mu) else None), lps, own_total, active


def _base_rows(coupled: CoupledRows, t_rows: np.ndarray, t_rhs: np.ndarray, lower: np.ndarray, upper: np.ndarray,
               r: float) -> tuple[np.ndarray, np.ndarray]:
    """The rows (F, 15) every coupled LP of a cube has: t' rows, the cones' bound of W, the envelope (finite box)."""
    base, base_rhs = [np.pad(t_rows, ((0, 0), (0, COLUMNS - 3))), coupled.w_rows], [t_rhs, coupled.w_rhs]
    if np.all(np.isfinite(lower)) and np.all(np.isfinite(upper)):
        envelope, envelope_rhs = mccormick_rows(lower, upper, r)
        base, base_rhs = base + [envelope], base_rhs + [envelope_rhs]
    return np.vstack(base), np.concatenate(base_rhs)


def tighten_box(
    highs: highspy.Highs, coupled: CoupledRows, t_rows: np.ndarray, t_rhs: np.ndarray, lower: np.ndarray,
    upper: np.ndarray, r: float, active: np.ndarray, tolerance: float,
) -> tuple[bool, np.ndarray, np.ndarray, int, float]:
    """The t' box [lower, upper] (finite) shrunk to min and max of each t'_b over the coupled LP (optimization-based
    bound tightening): (changed, lower, upper, LPs, HiGHS seconds); changed is also True when an LP was not solved
    (infeasible, most often), so that the caller tests the cube again.

    Why: the envelope's gap r (U - L) / 2 is first order in r with Problem 5's box, set by the eps-band whatever the
    cube's size; the coupled rows bound t' some 10x tighter, and that box's envelope refutes most cubes kept before.
    The rows ``active`` (bool, of ``coupled.rows``) start the model; rows the solutions violate are added (row
    generation).  Each end is a dual bound, y . rhs + min over the columns' box of (c - A^T y) . z for y >= 0,
    valid whatever HiGHS's tolerances (columns t' in the box, |d_a| <= r, |W_ab| <= r max(|L_b|, |U_b|)).  A model
    HiGHS does not solve to optimality leaves that end as it was.
    """
    base, base_rhs = _base_rows(coupled, t_rows, t_rhs, lower, upper, r)
    rows, rhs = np.vstack([base, coupled.rows[active]]), np.concatenate([base_rhs, coupled.rhs[active]])
    in_model = active.copy()
    w_bound = r * np.tile(np.maximum(np.abs(lower), np.abs(upper)), 3)
    col_lower = np.concatenate([lower, np.full(3, -r), -w_bound])
    col_upper = np.concatenate([upper, np.full(3, r), w_bound])
    f = len(rows)
    highs.passModel(COLUMNS, f, COLUMNS * f, _COLWISE, _MINIMIZE, 0.0, np.zeros(COLUMNS), col_lower, col_upper,
                    np.ascontiguousarray(rhs), np.full(f, _INF), np.arange(0, COLUMNS * f, f, dtype=np.int32),
                    np.tile(np.arange(f, dtype=np.int32), COLUMNS), np.ascontiguousarray(rows.T).ravel(),
                    np.zeros(COLUMNS, dtype=np.int32))
    new_lower, new_upper = lower.copy(), upper.copy()
    lps, own, unsolved = 0, 0.0, False
    for col in range(3):
        for sign in (1.0, -1.0):
            cost = np.zeros(COLUMNS)
            cost[col] = sign
            highs.changeColsCost(COLUMNS, np.arange(COLUMNS, dtype=np.int32), cost)
            for _ in range(ROUNDS):
                before = time.thread_time()
                highs.run()
                own, lps = own + time.thread_time() - before, lps + 1
                if highs.getModelStatus() != highspy.HighsModelStatus.kOptimal:
                    break
                x = np.asarray(highs.getSolution().col_value)
                slack = np.where(in_model, np.inf, coupled.rows @ x - coupled.rhs)
                added = np.argsort(slack)[:ADD_ROWS]
                added = added[slack[added] < -tolerance]
                if len(added) == 0:
                    break
                highs.addRows(len(added), np.ascontiguousarray(coupled.rhs[added]), np.full(len(added), _INF),
                              len(added) * COLUMNS, np.arange(0, len(added) * COLUMNS, COLUMNS, dtype=np.int32),
                              np.tile(np.arange(COLUMNS, dtype=np.int32), len(added)),
                              np.ascontiguousarray(coupled.rows[added]).ravel())
                rows, rhs = np.vstack([rows, coupled.rows[added]]), np.concatenate([rhs, coupled.rhs[added]])
                in_model[added] = True
            if highs.getModelStatus() != highspy.HighsModelStatus.kOptimal:
                unsolved = True
                continue
            y = np.maximum(np.asarray(highs.getSolution().row_dual), 0.0)
            reduced = cost - rows.T @ y
            value = sign * (float(rhs @ y) + float(np.sum(np.minimum(reduced * col_lower, reduced * col_upper))))
            margin = BOX_MARGIN * (1.0 + abs(value))
            if sign > 0:
                new_lower[col] = max(new_lower[col], value - margin)
            else:
                new_upper[col] = min(new_upper[col], value + margin)
    changed = unsolved or bool(np.any(new_lower > lower) or np.any(new_upper < upper))
    return changed, new_lower, new_upper, lps, own


def _unit(rows: np.ndarray, rhs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rows and right-hand sides scaled to unit row norm (a zero row is left as it is)."""
    norm = np.linalg.norm(rows, axis=1)
    norm = np.where(norm > 0, norm, 1.0)
    return rows / norm[:, None], rhs / norm
