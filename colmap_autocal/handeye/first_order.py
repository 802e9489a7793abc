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
from dataclasses import dataclass

import highspy
import numpy as np

from colmap_autocal.handeye.geometry import cube_rotation_radius, gamma_bound
from colmap_autocal.handeye.lp import solve_max_margin

ADD_ROWS = 40  # rows added per round of the row generation of first_order_test
ROUNDS = 8  # rounds; a cube still undecided after them is kept (always valid)


@dataclass(frozen=True)
class FirstOrderRows:
    """The rows of :func:`first_order_rows`, two per correspondence kept compact (t' part and z_i part)."""

    t_coef: np.ndarray  # (2M', 3): row j and row M' + j belong to correspondence j (signs + and -)
    z_coef: np.ndarray  # (2M', 3) on the columns z_col .. z_col + 2
    z_col: np.ndarray  # (2M',)
    rhs: np.ndarray  # (2M',)
    fixed: np.ndarray  # (F, width): the z boxes and pyramids, always in the LP
    fixed_rhs: np.ndarray  # (F,)
    pair: np.ndarray  # (M,) row of each correspondence among the first M' (-1: its motion gives none)

    @property
    def width(self) -> int:
        return self.fixed.shape[1] if self.fixed.size else 3

    def norms(self) -> np.ndarray:
        return np.sqrt(np.einsum("ka,ka->k", self.t_coef, self.t_coef) + np.einsum("ka,ka->k", self.z_coef, self.z_coef))

    def slacks(self, x: np.ndarray) -> np.ndarray:
        """rows x - rhs, one per row (unscaled)."""
        z = x[self.z_col[:, None] + np.arange(3)]
        return self.t_coef @ x[:3] + np.einsum("ka,ka->k", self.z_coef, z) - self.rhs

    def dense(self, idx: np.ndarray) -> np.ndarray:
        """Rows ``idx`` as a (len(idx), width) matrix."""
        out = np.zeros((len(idx), self.width))
        out[:, :3] = self.t_coef[idx]
        np.put_along_axis(out, self.z_col[idx][:, None] + np.arange(3), self.z_coef[idx], axis=1)
        return out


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
    edges: np.ndarray, eps: float, sigma: float, beta: np.ndarray | None = None,
) -> FirstOrderRows:
    """The rows A x >= b of the module doc for one cube; x = (t', z_i of each motion used).

    Shapes: r_a, g (n, 3, 3), h (n, 3) at the cube's centre (algorithms.py); v, w (M, 3) the
    bearings (w = R_A_c u), motion (M,) their motions; edges (n, 4, 3), NaN for a motion
    without a pyramid (it gives no row).  With ``beta`` (n,), the motions' rotation angles, a
    motion is used only when its band is narrower than Problem 5's for most of its correspondences (eps + gamma_ij,
    geometry.gamma_bound): wider rows add little and cost an LP.
    """
    r = cube_rotation_radius(sigma)
    sin_eps = math.sin(min(eps, math.pi / 2))
    axis, cos_rho = pyramid_axis(edges)
    located = np.all(np.isfinite(edges.reshape(len(edges), -1)), axis=1) & (cos_rho > 0)
    sel = np.flatnonzero(located[motion])
    mo = motion[sel]
    vi, wi, m, cr = v[sel], w[sel], axis[mo], cos_rho[mo]
    c = np.cross(vi, wi)
    c_norm = np.linalg.norm(c, axis=1)
    r_at = r_a[mo].transpose(0, 2, 1)  # R_A^T per correspondence
    q = np.einsum("kab,kb->ka", r_at, vi)  # R_A^T v
    vw = np.sum(vi * wi, axis=1)
    # p = H m = (w x m) x v + R_A^T ((m x v) x w) for H = (v.w)(I - R_A^T) - w v^T + R_A^T v w^T, and
    # ||H||_F <= |v.w| ||I - R_A||_F + ||w v^T - q w^T||_F, with ||I - R_A||_F = 2 sqrt(2) sin(angle / 2).
    p = np.cross(np.cross(wi, m), vi) + np.einsum("kab,kb->ka", r_at, np.cross(np.cross(m, vi), wi))
    angle_a = np.arccos(np.clip((np.trace(r_a, axis1=1, axis2=2) - 1) / 2, -1, 1))[mo]
    h_norm = (np.abs(vw) * 2 * math.sqrt(2) * np.sin(angle_a / 2)
              + np.sqrt(np.maximum(0.0, 2 - 2 * np.sum(wi * q, axis=1) * vw)))
    k = (sin_eps * np.minimum(1.0, c_norm + 2.0 * r) + remainder_bound(r)
         + 2.0 * r * h_norm * np.sqrt(np.maximum(0.0, (1.0 - cr) / 2.0))) / cr
    use = located.copy()
    if beta is not None:
        old = np.sin(np.minimum(eps + gamma_bound(np.arctan2(c_norm, vw), beta[mo], sigma), np.pi / 2))
        narrower = np.bincount(mo, weights=k < old * c_norm, minlength=len(edges))
        use &= narrower > 0.5 * np.bincount(mo, minlength=len(edges))
    column = np.full(len(edges), -1)
    column[use] = 3 + 3 * np.arange(np.count_nonzero(use))
    width = 3 + 3 * np.count_nonzero(use)
    keep = use[mo]
    sel, mo, c, p, k = sel[keep], mo[keep], c[keep], p[keep], k[keep]
    gm = np.einsum("nab,na->nb", g, axis)  # l = gm . t' + mh per motion
    mh = np.einsum("na,na->n", h, axis)
    gc = np.einsum("ka,kab->kb", c, g[mo])  # c . s = gc . t' + ch
    ch = np.einsum("ka,ka->k", c, h[mo])
    # K l - sign (c . s + p . z_i) >= 0 for sign +1 (first M rows) and -1
    t_coef = np.concatenate([k[:, None] * gm[mo] - gc, k[:, None] * gm[mo] + gc])
    z_coef = np.concatenate([-p, p])
    rhs = np.concatenate([-(k * mh[mo] - ch), -(k * mh[mo] + ch)])
    used = np.flatnonzero(use)
    fixed = np.zeros((len(used), 10, width))  # r l / cos rho -+ z_a >= 0, then s in the pyramid: f . s >= 0
    fixed[:, :6, :3] = (r / cos_rho[used])[:, None, None] * gm[used][:, None, :]
    faces = pyramid_faces(edges[used])
    fixed[:, 6:, :3] = faces @ g[used]
    for n, i in enumerate(used):
        fixed[n, :6, column[i]:column[i] + 3] = np.vstack([-np.eye(3), np.eye(3)])
    fixed_rhs = np.concatenate([np.repeat((-r / cos_rho[used] * mh[used])[:, None], 6, axis=1),
                                -np.einsum("nfa,na->nf", faces, h[used])], axis=1)
    pair = np.full(len(motion), -1)
    pair[sel] = np.arange(len(sel))
    return FirstOrderRows(t_coef, z_coef, np.tile(column[mo], 2), rhs, fixed.reshape(-1, width),
                          fixed_rhs.reshape(-1), pair)


def solve_rows_lp(highs: highspy.Highs, rows: np.ndarray, rhs: np.ndarray) -> tuple[float, np.ndarray, float]:
    """max mu subject to rows x - mu >= rhs (rows scaled to unit norm), mu <= 1: lp.solve_max_margin's LP.

    x is t' (3), then z_i (3) per localized motion.

    Returns (mu, x, HiGHS CPU seconds); mu is inf on a solver failure (never prune on it).
    The rows are feasible when mu >= -LP tolerance.
    """
    norm = np.maximum(np.linalg.norm(rows, axis=1), 1e-300)
    return solve_max_margin(highs, rows / norm[:, None], rhs / norm)


def first_order_test(
    highs: highspy.Highs, r_a: np.ndarray, g: np.ndarray, h: np.ndarray, v: np.ndarray, w: np.ndarray,
    motion: np.ndarray, edges: np.ndarray, eps: float, sigma: float, rows: np.ndarray, rhs: np.ndarray,
    t_start: np.ndarray, tolerance: float, beta: np.ndarray | None = None,
) -> tuple[bool, np.ndarray | None, int, float]:
    """Whether the rows of :func:`first_order_rows` with Problem 5's ``rows`` t' >= ``rhs`` (F, 3) may be met.

    Row generation: it starts from the rows tightest at (t_start, z = 0) and adds the ADD_ROWS
    most violated at each LP solution, ROUNDS times at most.  An LP infeasible on a subset of
    the rows proves the cube infeasible (a subset is a relaxation too); a solution meeting every
    row, or the last round, keeps it; so does a cube without rows (``beta``: see first_order_rows).
    Returns (feasible, t' or None, LPs, HiGHS seconds).
    """
    rows_1 = first_order_rows(r_a, g, h, v, w, motion, edges, eps, sigma, beta)
    if len(rows_1.rhs) == 0:
        return True, None, 0, 0.0
    base = np.vstack([rows_1.fixed, np.pad(rows, ((0, 0), (0, rows_1.width - 3)))]), np.concatenate([rows_1.fixed_rhs, rhs])
    norm = np.maximum(rows_1.norms(), 1e-300)
    x = np.concatenate([t_start, np.zeros(rows_1.width - 3)])
    active = np.zeros(len(norm), bool)
    mu, lps, own_total = math.inf, 0, 0.0
    for _ in range(ROUNDS):
        slack = rows_1.slacks(x) / norm
        if lps and np.min(slack, initial=0.0) >= -tolerance:
            break  # x meets every row
        active[np.argsort(np.where(active, np.inf, slack))[:ADD_ROWS]] = True
        idx = np.flatnonzero(active)
        mu, x, own = solve_rows_lp(highs, np.vstack([base[0], rows_1.dense(idx)]), np.concatenate([base[1], rows_1.rhs[idx]]))
        lps, own_total = lps + 1, own_total + own
        if not math.isfinite(mu) or mu < -tolerance:
            break
    if mu < -tolerance:
        return False, None, lps, own_total
    return True, (x[:3] if math.isfinite(mu) else None), lps, own_total
