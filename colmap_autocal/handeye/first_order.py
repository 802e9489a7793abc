"""A first-order relaxation of Problem 3 on small rotation cubes (ours, beyond Heller, Havlena, Pajdla, PAMI 2016).

Problem 4 widens every band by one gamma_ij, the worst turn of its epipolar plane over the
cube in any direction.  With a narrow field of view or a planar target gamma_ij (about
sqrt(3) sigma (1 + ||beta_i|| / sin phi)) exceeds the residual down to sigma_min, and Problem
5 prunes nothing.  This relaxation keeps the rotation's effect to first order, with
the same rotation perturbation for every correspondence of a motion, and widens the bands only
by second-order terms.

Derivation, in the camera frame at the cube's centre R_c (s = R_c ((R_B - I) t' + t_B), the
t_A of the centre, linear in t'; v, w = R_A_c u, c = v x w as in geometry.py).  A rotation of
the cube is R = R_c exp([d]), |d| <= r = sqrt(3) sigma (geometry.cube_rotation_radius), and
its residual is e = asin(|n(d) . s| / (|n(d)| |s|)) with n(d) = (E^T v) x (E_A^T w), E = exp([d]),
E_A = R_A_c E R_A_c^T (the plane of the correspondence turned, s fixed):

* n(d) = c + d^T H s-linear part + N2 with d . (H s) = ((v x d) x w) . s + (v x (w x R_A d)) . s,
  H = (v.w)(I - R_A^T) - w v^T + R_A^T v w^T, and |N2| <= 2 q(r) + (2 sin(r/2))^2, where
  q(r) = sqrt((1 - cos r)^2 + (r - sin r)^2) bounds |exp(-[d]) x - x + d x x| for unit x;
* |n(d)| <= min(1, |c| + 2r) (each bearing turns by at most r);
* s lies in the pyramid P of Sect. 5.2 of one pair of the motion (Problem 5 holds at the
  centre with the widened bands, and chirality picks the pyramid), hence within rho of its
  axis m: |s| <= l / cos rho with l = m . s, and |d^T H (s_hat - m)| <= 2 r ||H|| sin(rho / 2).

With z_i = |s_i| d (|z_i|_inf <= r |s_i|), e <= eps implies, for every correspondence,
|c . s + p . z_i| <= K l / cos rho with p = H m and K = sin(eps) min(1, |c| + 2r) + 2 q(r) +
(2 sin(r/2))^2 + 2 r ||H||_F sin(rho/2): linear in (t', z_1, ..., z_n).  Each motion has its
own z_i (the rotation's effect is shared inside a motion, relaxed across motions).  The rows
are valid for every rotation of the cube; tested by sampling (tests/test_handeye_first_order.py).
"""

from __future__ import annotations

import math

import highspy
import numpy as np

from colmap_autocal.handeye.geometry import cube_rotation_radius

# The LP's columns: t' (3), then z_i (3) per localized motion, then the margin.
_COLWISE = int(highspy.MatrixFormat.kColwise)
ADD_ROWS = 40  # rows added per round of the row generation of first_order_test
ROUNDS = 8  # rounds; a cube still undecided after them is kept (always valid)
_MINIMIZE = int(highspy.ObjSense.kMinimize)


def remainder_bound(r: float) -> float:
    """|N2| bound of the module doc: 2 q(r) + (2 sin(r/2))^2, for rotations within r of the centre."""
    q = math.hypot(1.0 - math.cos(r), r - math.sin(r))
    return 2.0 * q + (2.0 * math.sin(r / 2.0)) ** 2


def pyramid_axis(edges: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Axis m (unit, the normalized sum of the edges) and cos rho (the smallest cos angle(edge, m)).

    ``edges`` (..., 4, 3): unit edges l1..l4 of a pyramid of Sect. 5.2.  The pyramid is the convex
    cone of its edges, so every direction in it is within rho of m.
    """
    m = edges.sum(axis=-2)
    m = m / np.maximum(np.linalg.norm(m, axis=-1, keepdims=True), 1e-300)
    return m, np.min(np.einsum("...ec,...c->...e", edges, m), axis=-1)


def pyramid_faces(edges: np.ndarray) -> np.ndarray:
    """Face normals (..., 4, 3) of the pyramid with edges l1..l4, pointing inside (f . l >= 0 for every edge)."""
    faces = np.cross(edges, np.roll(edges, -1, axis=-2))
    inside = edges.sum(axis=-2, keepdims=True)
    sign = np.where(np.sum(faces * inside, axis=-1, keepdims=True) >= 0, 1.0, -1.0)
    return faces * sign


def first_order_rows(
    r_a: np.ndarray, g: np.ndarray, h: np.ndarray, v: np.ndarray, w: np.ndarray, motion: np.ndarray,
    edges: np.ndarray, eps: float, sigma: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The rows A x >= b of the module doc for one cube; x = (t', z_i of each localized motion).

    Shapes: r_a, g (n, 3, 3), h (n, 3) at the cube's centre (algorithms.py); v, w (M, 3) the
    bearings (w = R_A_c u), motion (M,) their motions; edges (n, 4, 3), NaN for a motion
    without a pyramid (it gives no row).  Returns (A, b, fixed, pair): ``fixed`` the rows of
    the z boxes and pyramids (always kept), ``pair`` (M,) each correspondence's first row
    index (its second is M rows further; -1 when its motion is not localized).
    """
    r = cube_rotation_radius(sigma)
    sin_eps = math.sin(min(eps, math.pi / 2))
    axis, cos_rho = pyramid_axis(edges)
    localized = np.flatnonzero(np.all(np.isfinite(edges.reshape(len(edges), -1)), axis=1) & (cos_rho > 0))
    n_loc = len(localized)
    column = np.full(len(edges), -1)
    column[localized] = 3 + 3 * np.arange(n_loc)
    width = 3 + 3 * n_loc
    sel = np.flatnonzero(column[motion] >= 0)
    mo = motion[sel]
    vi, wi, m, cr = v[sel], w[sel], axis[mo], cos_rho[mo]
    c = np.cross(vi, wi)
    r_at = r_a[mo].transpose(0, 2, 1)  # R_A^T per correspondence
    # p = H m = (w x m) x v + R_A^T ((m x v) x w);  H = (v.w)(I - R_A^T) - w v^T + R_A^T v w^T
    p = np.cross(np.cross(wi, m), vi) + np.einsum("kab,kb->ka", r_at, np.cross(np.cross(m, vi), wi))
    hmat = (np.sum(vi * wi, axis=1)[:, None, None] * (np.eye(3)[None] - r_at) - wi[:, :, None] * vi[:, None, :]
            + np.einsum("kab,kb->ka", r_at, vi)[:, :, None] * wi[:, None, :])
    h_norm = np.sqrt(np.einsum("kab,kab->k", hmat, hmat))
    sin_rho_half = np.sqrt(np.maximum(0.0, (1.0 - cr) / 2.0))
    k = (sin_eps * np.minimum(1.0, np.linalg.norm(c, axis=1) + 2.0 * r) + remainder_bound(r)
         + 2.0 * r * h_norm * sin_rho_half) / cr
    gm = np.einsum("nab,na->nb", g, axis)  # l = gm . t' + mh per motion
    mh = np.einsum("na,na->n", h, axis)
    gc = np.einsum("ka,kab->kb", c, g[mo])  # c . s = gc . t' + ch
    ch = np.einsum("ka,ka->k", c, h[mo])
    rows = np.zeros((2, len(sel), width))
    rhs = np.zeros((2, len(sel)))
    zcol = column[mo][:, None] + np.arange(3)
    for n, sign in enumerate((1.0, -1.0)):  # K l - sign (c . s + p . z) >= 0
        rows[n, :, :3] = k[:, None] * gm[mo] - sign * gc
        np.put_along_axis(rows[n], zcol, -sign * p, axis=1)
        rhs[n] = -(k * mh[mo] - sign * ch)
    fixed_rows, fixed_rhs = [], []
    for i in localized:
        box = np.zeros((10, width))  # r l / cos rho -+ z_a >= 0, then s in the pyramid: f . s >= 0
        box[:6, :3] = r / cos_rho[i] * gm[i]
        box[:6, column[i]:column[i] + 3] = np.vstack([-np.eye(3), np.eye(3)])
        faces = pyramid_faces(edges[i])
        box[6:, :3] = faces @ g[i]
        fixed_rows.append(box)
        fixed_rhs.append(np.concatenate([np.full(6, -r / cos_rho[i] * mh[i]), -(faces @ h[i])]))
    pair = np.full(len(motion), -1)
    pair[sel] = np.arange(len(sel))
    fixed = (np.vstack(fixed_rows) if fixed_rows else np.zeros((0, width)),
             np.concatenate(fixed_rhs) if fixed_rhs else np.zeros(0))
    return rows.reshape(-1, width), rhs.reshape(-1), fixed, pair


def solve_rows_lp(highs: highspy.Highs, rows: np.ndarray, rhs: np.ndarray) -> tuple[float, np.ndarray, float]:
    """max mu subject to rows x - mu >= rhs (rows scaled to unit norm), mu <= 1.

    Returns (mu, x, HiGHS CPU seconds); mu is inf on a solver failure (never prune on it).
    The rows are feasible when mu >= -LP tolerance.
    """
    import time

    norm = np.maximum(np.linalg.norm(rows, axis=1), 1e-300)
    rows, rhs = rows / norm[:, None], rhs / norm
    f, ncol = rows.shape
    cols = ncol + 1
    inf = highspy.kHighsInf
    cost = np.zeros(cols)
    cost[-1] = -1.0
    upper = np.full(cols, inf)
    upper[-1] = 1.0
    values = np.concatenate([rows.T.ravel(), np.full(f, -1.0)])
    status = highs.passModel(
        cols, f, cols * f, _COLWISE, _MINIMIZE, 0.0, cost, np.full(cols, -inf), upper,
        np.ascontiguousarray(rhs), np.full(f, inf), np.arange(0, cols * f, f, dtype=np.int32),
        np.tile(np.arange(f, dtype=np.int32), cols), values, np.zeros(cols, dtype=np.int32),
    )
    before = time.thread_time()
    if status == highspy.HighsStatus.kError or highs.run() == highspy.HighsStatus.kError:
        return math.inf, np.zeros(ncol), time.thread_time() - before
    own = time.thread_time() - before
    if highs.getModelStatus() != highspy.HighsModelStatus.kOptimal:
        return math.inf, np.zeros(ncol), own
    x = np.array(highs.getSolution().col_value)
    return float(x[-1]), x[:-1], own


def first_order_test(
    highs: highspy.Highs, r_a: np.ndarray, g: np.ndarray, h: np.ndarray, v: np.ndarray, w: np.ndarray,
    motion: np.ndarray, edges: np.ndarray, eps: float, sigma: float, rows: np.ndarray, rhs: np.ndarray,
    t_start: np.ndarray, tolerance: float,
) -> tuple[bool, np.ndarray | None, int, float]:
    """Whether the rows of :func:`first_order_rows` with Problem 5's ``rows`` t' >= ``rhs`` (F, 3) may be met.

    Row generation: it starts from the rows tightest at (t_start, z = 0) and adds the ADD_ROWS
    most violated at each LP solution, ROUNDS times at most.  An LP infeasible on a subset of
    the rows proves the cube infeasible (a subset is a relaxation too); a solution meeting every
    row, or the last round, keeps it.  Returns (feasible, t' or None, LPs, HiGHS seconds).
    """
    a, b, (fa, fb), _ = first_order_rows(r_a, g, h, v, w, motion, edges, eps, sigma)
    base = np.vstack([fa, np.pad(rows, ((0, 0), (0, a.shape[1] - 3)))]), np.concatenate([fb, rhs])
    norm = np.maximum(np.linalg.norm(a, axis=1), 1e-300)
    x = np.concatenate([t_start, np.zeros(a.shape[1] - 3)])
    active = np.zeros(len(a), bool)
    mu, lps, own_total = math.inf, 0, 0.0
    for _ in range(ROUNDS):
        slack = (a @ x - b) / norm
        if lps and np.min(slack, initial=0.0) >= -tolerance:
            break  # x meets every row
        active[np.argsort(np.where(active, np.inf, slack))[:ADD_ROWS]] = True
        mu, x, own = solve_rows_lp(highs, np.vstack([base[0], a[active]]), np.concatenate([base[1], b[active]]))
        lps, own_total = lps + 1, own_total + own
        if not math.isfinite(mu) or mu < -tolerance:
            break
    if mu < -tolerance:
        return False, None, lps, own_total
    return True, (x[:3] if math.isfinite(mu) else None), lps, own_total
