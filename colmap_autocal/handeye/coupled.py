"""A coupled first-order relaxation of Problem 3 on small rotation cubes (ours, beyond Heller, Havlena, Pajdla, PAMI 2016).

first_order.py gives each motion its own rotation perturbation z_i = |s_i| d: the motions
are relaxed apart, so its bands close only at first order in the cube's radius r, and the
lower bound (lower_bound.py) had to subdivide the cubes near the optimum down to r below
the gap it proves (half-side 5e-5 for 1 % of the timing task's residual).  Here the one d
of the cube is shared by every motion, at the cost of a lifting:

With R = R_c exp([d]), |d| <= r = sqrt(3) sigma, s_i = G_i t' + h_i (the centre's t_A,
G_i = R_c (R_B_i - I), h_i = R_c t_B_i) and the notation of first_order.py (v, w = R_A_c u,
c = v x w, H = (v.w)(I - R_A^T) - w v^T + R_A^T v w^T), the numerator of a residual is
c . s + d^T H s + N2 . s with |N2| <= first_order.remainder_bound(r), and

    d^T H s = <H G_i, Y> + (H h_i) . d,    Y = d t'^T (3x3, shared by all correspondences).

Y is relaxed by its McCormick envelope over the box |d_a| <= r, t' in [L, U], where [L, U]
is the bounding box of Problem 5's feasible t' (six small LPs over Problem 5's rows and
the pyramids of Sect. 5.2; a cube whose box is unbounded is kept undecided).  With |n(d)|
<= min(1, |c| + 2r) and |s| <= l / cos rho (s in a pyramid of axis m, l = m . s),
e <= eps gives for every correspondence of a motion with a pyramid

    |c . s + <H G_i, Y> + (H h_i) . d| <= (sin(eps) min(1, |c| + 2r) + remainder_bound(r)) l / cos rho,

linear in x = (t', d, Y): 15 columns whatever the number of motions.  No rho term as in
first_order.py (d^T H s is exact here), and the envelope's gap is r (U - L) / 2 per entry,
second order once the box is small.  Valid for every rotation of the cube: tested by
sampling rotations at cube corners (tests/test_handeye_coupled.py).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import highspy
import numpy as np

from colmap_autocal.handeye.first_order import pyramid_axis, pyramid_faces, remainder_bound
from colmap_autocal.handeye.geometry import cube_rotation_radius

COLUMNS = 15  # t' (3), d (3), Y = d t'^T (9, Y_ab at 6 + 3 a + b)
ADD_ROWS = 40  # rows added per round of the row generation of coupled_test
ROUNDS = 8  # rounds; a cube still undecided after them is kept (always valid)
BOX_MARGIN = 1e-12  # widening of the t' box (relative to 1 + |bound|) for the rounding of its dual bound
_INF = highspy.kHighsInf
_COLWISE = int(highspy.MatrixFormat.kColwise)
_MINIMIZE = int(highspy.ObjSense.kMinimize)


@dataclass(frozen=True)
class CoupledRows:
    """The rows A x >= b of the module doc, x = (t', d, Y); two per correspondence of a located motion."""

    rows: np.ndarray  # (2M', 15), unit norm
    rhs: np.ndarray  # (2M',)
    t_rows: np.ndarray  # (F, 3): the pyramids' faces f . s >= 0 in t', unit norm
    t_rhs: np.ndarray  # (F,)


def coupled_rows(
    r_a: np.ndarray, g: np.ndarray, h: np.ndarray, v: np.ndarray, w: np.ndarray, motion: np.ndarray,
    edges: np.ndarray, eps: float, sigma: float,
) -> CoupledRows:
    """The rows of the module doc for one cube.

    Shapes: r_a, g (n, 3, 3), h (n, 3) at the cube's centre (algorithms.py); v, w (M, 3) the
    bearings (w = R_A_c u), motion (M,); edges (n, 4, 3) of each motion's pyramid, NaN for a
    motion without one (it gives no row).
    """
    r = cube_rotation_radius(sigma)
    axis, cos_rho = pyramid_axis(edges)
    located = np.all(np.isfinite(edges.reshape(len(edges), -1)), axis=1) & (cos_rho > 0)
    used = np.flatnonzero(located)
    faces = pyramid_faces(edges[used])  # (u, 4, 3)
    t_rows = np.einsum("ufa,uab->ufb", faces, g[used]).reshape(-1, 3)
    t_rhs = -np.einsum("ufa,ua->uf", faces, h[used]).reshape(-1)
    sel = np.flatnonzero(located[motion])
    mo, vi, wi = motion[sel], v[sel], w[sel]
    c = np.cross(vi, wi)
    vw = np.einsum("ka,ka->k", vi, wi)
    # H G = (v.w)(G - R_A^T G) - w (G^T v)^T + (R_A^T v)(G^T w)^T and H h likewise: outer products, no (M, 3, 3) matmul.
    r_at = r_a.transpose(0, 2, 1)
    g_m, h_m = g[mo], h[mo]
    q = np.einsum("kba,kb->ka", r_a[mo], vi)  # R_A^T v
    hg = (vw[:, None, None] * (g - r_at @ g)[mo] - wi[:, :, None] * np.einsum("ka,kab->kb", vi, g_m)[:, None, :]
          + q[:, :, None] * np.einsum("ka,kab->kb", wi, g_m)[:, None, :]).reshape(-1, 9)  # <H G, Y>, Y_ab at 3 a + b
    hh = (vw[:, None] * (h - np.einsum("nab,nb->na", r_at, h))[mo] - wi * np.einsum("ka,ka->k", vi, h_m)[:, None]
          + q * np.einsum("ka,ka->k", wi, h_m)[:, None])
    k = (math.sin(min(eps, math.pi / 2)) * np.minimum(1.0, np.linalg.norm(c, axis=1) + 2.0 * r)
         + remainder_bound(r)) / cos_rho[mo]
    lg = np.einsum("na,nab->nb", axis, g)[mo]  # l = lg . t' + lh
    lh = np.einsum("na,na->n", axis, h)[mo]
    cg = np.einsum("ka,kab->kb", c, g_m)  # c . s = cg . t' + ch
    ch = np.einsum("ka,ka->k", c, h_m)
    # k l - sign (c . s + <HG, Y> + Hh . d) >= 0, sign +1 then -1
    kl = k[:, None] * lg
    rows = np.vstack([np.hstack([kl - cg, -hh, -hg]), np.hstack([kl + cg, hh, hg])])
    rhs = np.concatenate([ch - k * lh, -ch - k * lh])
    return CoupledRows(*_unit(rows, rhs), *_unit(t_rows, t_rhs))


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
    f, cols = len(rows), COLUMNS + 1
    cost = np.zeros(cols)
    cost[-1] = -1.0
    lower = np.full(cols, -_INF)
    upper = np.full(cols, _INF)
    lower[3:6], upper[3:6], upper[-1] = -r, r, 1.0
    values = np.concatenate([np.ascontiguousarray(rows.T).ravel(), np.full(f, -1.0)])
    status = highs.passModel(cols, f, cols * f, _COLWISE, _MINIMIZE, 0.0, cost, lower, upper, np.ascontiguousarray(rhs),
                             np.full(f, _INF), np.arange(0, cols * f, f, dtype=np.int32),
                             np.tile(np.arange(f, dtype=np.int32), cols), values, np.zeros(cols, dtype=np.int32))
    before = time.thread_time()
    if status == highspy.HighsStatus.kError or highs.run() == highspy.HighsStatus.kError:
        return math.inf, np.zeros(COLUMNS), time.thread_time() - before
    own = time.thread_time() - before
    if highs.getModelStatus() != highspy.HighsModelStatus.kOptimal:
        return math.inf, np.zeros(COLUMNS), own
    x = np.array(highs.getSolution().col_value)
    return float(x[-1]), x[:-1], own


def coupled_test(
    highs: highspy.Highs, r_a: np.ndarray, g: np.ndarray, h: np.ndarray, v: np.ndarray, w: np.ndarray,
    motion: np.ndarray, edges: np.ndarray, eps: float, sigma: float, rows: np.ndarray, rhs: np.ndarray,
    t_start: np.ndarray, tolerance: float, known_box: np.ndarray | None = None,
) -> tuple[bool, np.ndarray | None, int, float, np.ndarray | None]:
    """Whether the rows of :func:`coupled_rows` with Problem 5's ``rows`` t' >= ``rhs`` (F, 3) may be met.

    ``known_box`` (6,): (lower, upper) of a t' box valid for this cube at this eps (a parent cube's,
    proven at an eps at least this one: the cube is inside it, so its feasible t' are too).  The cube
    is first tested with that box; only a cube it keeps pays for its own (:func:`t_prime_box`, six
    LPs), intersected with the known one, and is tested again.  Each test is row generation as in
    first_order.first_order_test: the ADD_ROWS rows tightest at (t_start, d = 0, Y = 0), then the most
    violated at each solution, ROUNDS times at most; infeasible on a subset proves the cube infeasible;
    a solution meeting every row, the last round, an unbounded box or a solver failure keeps it.
    Returns (feasible, t' or None, LPs, HiGHS seconds, the cube's own box (6,) or None).
    """
    coupled = coupled_rows(r_a, g, h, v, w, motion, edges, eps, sigma)
    if len(coupled.rhs) == 0:
        return True, None, 0, 0.0, None
    t_rows, t_rhs = _unit(np.vstack([rows, coupled.t_rows]), np.concatenate([rhs, coupled.t_rhs]))
    r = cube_rotation_radius(sigma)
    lps, own_total, t_prime = 0, 0.0, None
    if known_box is not None:
        feasible, t_prime, n, own = _row_generation(highs, coupled, t_rows, t_rhs, known_box[:3], known_box[3:], r,
                                                    t_start, tolerance)
        lps, own_total = lps + n, own_total + own
        if not feasible:
            return False, None, lps, own_total, None
    status, lower, upper, n, own = t_prime_box(highs, t_rows, t_rhs)
    lps, own_total = lps + n, own_total + own
    if status != "bounded":
        return True, t_prime, lps, own_total, None
    if known_box is not None:
        lower, upper = np.maximum(lower, known_box[:3]), np.minimum(upper, known_box[3:])
    feasible, t_found, n, own = _row_generation(highs, coupled, t_rows, t_rhs, lower, upper, r, t_start, tolerance)
    lps, own_total = lps + n, own_total + own
    if not feasible:
        return False, None, lps, own_total, None
    return True, (t_found if t_found is not None else t_prime), lps, own_total, np.concatenate([lower, upper])


def _row_generation(
    highs: highspy.Highs, coupled: CoupledRows, t_rows: np.ndarray, t_rhs: np.ndarray, lower: np.ndarray,
    upper: np.ndarray, r: float, t_start: np.ndarray, tolerance: float,
) -> tuple[bool, np.ndarray | None, int, float]:
    """One test of :func:`coupled_test` with the t' box [lower, upper]: (feasible, t' or None, LPs, HiGHS seconds)."""
    if np.any(lower > upper):
        return False, None, 0, 0.0  # no t' in the box: proven, as the box holds every feasible t'
    envelope, envelope_rhs = mccormick_rows(lower, upper, r)
    base = np.vstack([np.pad(t_rows, ((0, 0), (0, COLUMNS - 3))), envelope])
    base_rhs = np.concatenate([t_rhs, envelope_rhs])
    x = np.concatenate([np.clip(t_start, lower, upper), np.zeros(COLUMNS - 3)])
    active = np.zeros(len(coupled.rhs), bool)
    mu, lps, own_total = math.inf, 0, 0.0
    for round_ in range(ROUNDS):
        slack = coupled.rows @ x - coupled.rhs
        if round_ and np.min(slack) >= -tolerance:
            break  # x meets every row
        active[np.argsort(np.where(active, np.inf, slack))[:ADD_ROWS]] = True
        idx = np.flatnonzero(active)
        mu, x, own = solve_coupled_lp(highs, np.vstack([base, coupled.rows[idx]]), np.concatenate([base_rhs, coupled.rhs[idx]]), r)
        lps, own_total = lps + 1, own_total + own
        if not math.isfinite(mu) or mu < -tolerance:
            break
    if mu < -tolerance:
        return False, None, lps, own_total
    return True, (x[:3] if math.isfinite(mu) else None), lps, own_total


def _unit(rows: np.ndarray, rhs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rows and right-hand sides scaled to unit row norm (a zero row is left as it is)."""
    norm = np.linalg.norm(rows, axis=1)
    norm = np.where(norm > 0, norm, 1.0)
    return rows / norm[:, None], rhs / norm
