"""One turn for every motion: the first-order rows of a cube with the bilinear terms lifted (ours, beyond Heller et al.).

Problem 4 of Heller, Havlena, Pajdla (PAMI 2016) and first_order.py let each correspondence (Problem 4) or each
motion (first_order.py) turn on its own; here one rotation serves every motion, as in the problem itself.  In the
camera frame of the cube's centre R_c, with x_i = g_i t' + h_i (the centre's t_A, g_i = R_c (R_B_i - I),
h_i = R_c t_B_i) and Q = R R_c^T = exp([d]), |d| <= r = sqrt(3) sigma, the same for all motions:

* the true t_A_i = Q x_i = x_i + d x x_i + e, |e| <= q(r) |x_i| (q of first_order.remainder_bound);
* the true R_A u = Q R Q^T u (R = R_A at the centre): Q R Q^T - R = [d - R d] R + E1 (R - I) + (R - I) E2 +
  D (R - I) D^T with D = Q - I, E1 = D - [d], E2 = D^T + [d] (from Q Q^T = I: D + D^T + D D^T = 0), so
  R_A u = w + (d - R d) x w + dw2, |dw2| <= s (2 q + c^2), s = |R - I| = 2 sin(beta/2), c = 2 sin(r/2);
* hence the numerator n . t_A = c_bar . x + d^T B x + rest, with c_bar = v x w and
  B = -[c_bar]_x + (v . w)(I - R)^T - (I - R)^T v w^T, and |rest| <= (|c_bar| q + s (2 q + c^2 + r c)) |x|;
  |n| <= |c_bar| + s (r + 2 q + c^2).

The bilinear d^T B x = <B g, W> + (B h) . d with W = d t'^T lifted; |x_i| <= m_i . x_i / cos alpha_i from a cone
(m_i, rho_i) holding the true t_A_i (dilated.py's, alpha = rho + r), which also bounds W: y_i = (m_i . x_i) d
= W g_i^T m_i + (m_i . h_i) d has |y_i|_inf <= r m_i . x_i.  So e_ij <= eps implies two rows linear in
z = (t', d, W):  |c_bar . x + <B g, W> + (B h) . d| <= K (m . x) / cos alpha,
K = sin(eps) (|c_bar| + s (r + 2 q + c^2)) + |c_bar| q + s (2 q + c^2 + r c).  The motions' translations are then
coupled through t' and their turns through d, which Problem 5 cannot.  Valid for every rotation of the cube;
tested by sampling in tests/test_handeye_common_turn.py.
"""

from __future__ import annotations

import math

import numpy as np

COLUMNS = 15  # t' (3), d (3), W (9, row-major: W_ab = d_a t'_b)


def common_turn_rows(
    r_a: np.ndarray, g: np.ndarray, h: np.ndarray, v: np.ndarray, w: np.ndarray, motion: np.ndarray,
    axis: np.ndarray, cos_rho: np.ndarray, eps, turn: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Rows A z >= b of the module doc for one cube; z = (t', d, W).

    Shapes: r_a, g (n, 3, 3), h (n, 3) at the cube's centre (algorithms.py); v, w (M, 3) bearings (w = R_A u at
    the centre), motion (M,); axis (n, 3), cos_rho (n,) the cones holding each motion's true t_A (-1: none, its
    correspondences give no row); eps a scalar or (M,).  Returns A (R, 15), b (R,).
    """
    q = math.hypot(1.0 - math.cos(turn), turn - math.sin(turn))
    chord = 2.0 * math.sin(turn / 2.0)
    alpha = np.arccos(np.clip(cos_rho, -1.0, 1.0)) + turn
    located = (cos_rho > 0) & (alpha < np.pi / 2 - 1e-6)
    sel = np.flatnonzero(located[motion])
    mo, vi, wi = motion[sel], v[sel], w[sel]
    eps = np.broadcast_to(np.asarray(eps, float), motion.shape)[sel]
    c = np.cross(vi, wi)
    c_norm = np.linalg.norm(c, axis=1)
    i_minus_r = np.eye(3) - r_a  # (n, 3, 3)
    s = np.linalg.norm(i_minus_r, ord=2, axis=(1, 2))[mo]  # |R - I| = 2 sin(beta / 2)
    k = (np.sin(np.minimum(eps, np.pi / 2)) * (c_norm + s * (turn + 2 * q + chord**2)) + c_norm * q
         + s * (2 * q + chord**2 + turn * chord)) / np.cos(alpha[mo])
    skew = np.zeros((len(sel), 3, 3))
    skew[:, 0, 1], skew[:, 0, 2], skew[:, 1, 2] = -c[:, 2], c[:, 1], -c[:, 0]
    skew[:, 1, 0], skew[:, 2, 0], skew[:, 2, 1] = c[:, 2], -c[:, 1], c[:, 0]
    imr_t = i_minus_r[mo].transpose(0, 2, 1)
    b = (-skew + np.sum(vi * wi, axis=1)[:, None, None] * imr_t
         - np.einsum("kab,kb,kc->kac", imr_t, vi, wi))  # d^T B x
    bg = b @ g[mo]  # coefficients of W
    bh = np.einsum("kab,kb->ka", b, h[mo])  # of d
    mg = np.einsum("na,nab->nb", axis, g)[mo]  # m . x = mg . t' + mh
    mh = np.einsum("na,na->n", axis, h)[mo]
    cg = np.einsum("ka,kab->kb", c, g[mo])
    ch = np.einsum("ka,ka->k", c, h[mo])
    blocks, rhs = [], []
    for sign in (1.0, -1.0):  # k (m . x) - sign (c . x + <B g, W> + (B h) . d) >= 0
        blocks.append(np.concatenate([k[:, None] * mg - sign * cg, -sign * bh, -sign * bg.reshape(-1, 9)], axis=1))
        rhs.append(-(k * mh - sign * ch))
    for i in np.flatnonzero(located):
        gm, m_h = g[i].T @ axis[i], float(axis[i] @ h[i])
        for a in range(3):
            for sign in (1.0, -1.0):  # turn (m . x) - sign y_a >= 0
                row = np.zeros(COLUMNS)
                row[:3] = turn * gm
                row[3 + a] = -sign * m_h
                row[6 + 3 * a:9 + 3 * a] = -sign * gm
                blocks.append(row[None])
                rhs.append(np.array([-turn * m_h]))
    for a in range(3):
        for sign in (1.0, -1.0):  # turn - sign d_a >= 0
            row = np.zeros(COLUMNS)
            row[3 + a] = -sign
            blocks.append(row[None])
            rhs.append(np.array([-turn]))
    return np.vstack(blocks), np.concatenate(rhs)
