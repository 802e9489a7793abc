"""One turn for every motion: the first-order rows of a cube with the bilinear terms lifted (ours, beyond Heller et al.).

Problem 4 of Heller, Havlena, Pajdla (PAMI 2016) and first_order.py let each correspondence (Problem 4) or each
motion (first_order.py) turn on its own; here one rotation serves every motion, as in the problem itself.  In the
camera frame of the cube's centre R_c, with x_i = g_i t' + h_i (the centre's t_A, g_i = R_c (R_B_i - I),
h_i = R_c t_B_i) and Q = R R_c^T = exp([d]), |d| <= r = sqrt(3) sigma, the same for all motions:

* the numerator is exactly n . t_A = (v x Q R Q^T u) . (Q x) = x . F(d), F(d) = (Q^T v) x R (Q^T u) (R = R_A at
  the centre, w = R u), a rotation-free form;
* expanding Q^T = exp(-[d]) in each bearing, F(d) = c_bar + F1 d + H2(d) + F3 with c_bar = v x w,
  F1 d = -(d x v) x w - v x (R d x w), H2(d) = (d x (d x v)) x w / 2 + v x (R d x (R d x w)) / 2
  + (d x v) x (R d x w) (second_order), and |F3| <= the products of order 3 and more with the series' tail
  e^r - 1 - r - r^2/2 (third_order_bound); |H2(d)| <= h2 |d|^2 with h2 = sqrt(sum_c rho(A_c)^2) over the
  symmetric matrices of H2's components (expansion_norms), where the crude bounds (every term by its norms)
  are several times larger: v and w are close, and the terms of H2 nearly cancel;
* x . F1 d = d^T B x with B = -[c_bar]_x + (v . w)(I - R)^T - (I - R)^T v w^T, and |n| = |F(d)|.

The bilinear d^T B x = <B g, W> + (B h) . d with W = d t'^T lifted; |x_i| <= m_i . x_i / cos alpha_i from a cone
(m_i, rho_i) holding the true t_A_i (dilated.py's, alpha = rho + r), which also bounds W: y_i = (m_i . x_i) d
= W g_i^T m_i + (m_i . h_i) d has |y_i|_inf <= r m_i . x_i.  So e_ij <= eps implies two rows linear in
z = (t', d, W):  |c_bar . x + <B g, W> + (B h) . d| <= K (m . x) / cos alpha,
K = sin(eps) (|c_bar| + r ||F1|| + rest) + rest, rest = r^2 h2 + |F3|.  The motions' translations are then
coupled through t' and their turns through d, which Problem 5 cannot.  Valid for every rotation of the cube;
tested by sampling in tests/test_handeye_common_turn.py.
"""

from __future__ import annotations

import math

import numpy as np

COLUMNS = 15  # t' (3), d (3), W (9, row-major: W_ab = d_a t'_b)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b over the last axis (broadcast); np.cross's axis handling costs more than the products here."""
    return np.stack([a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1], a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
                     a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]], axis=-1)


def second_order(d: np.ndarray, v: np.ndarray, w: np.ndarray, r_a: np.ndarray) -> np.ndarray:
    """H2(d) (..., M, 3), the second-order term of F(d) = (Q^T v) x R (Q^T u) for Q = exp([d]) (module doc), w = R u:
    (d x (d x v)) x w / 2 + v x (R d x (R d x w)) / 2 + (d x v) x (R d x w).  d (..., M, 3); v, w (M, 3); r_a (M, 3, 3)."""
    rd = np.einsum("mab,...mb->...ma", r_a, d)
    dv = _cross(d, v)
    return _cross(_cross(d, dv), w) / 2 + _cross(v, _cross(rd, _cross(rd, w))) / 2 + _cross(dv, _cross(rd, w))


def expansion_norms(v: np.ndarray, w: np.ndarray, r_a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(||F1||, h2) per correspondence (M,): the operator norm of the first-order term of F (its matrix) and a bound
    of |H2(d)| / |d|^2, sqrt(sum_c rho(A_c)^2) with A_c the symmetric matrices of H2's components."""
    m = len(v)
    eye = np.eye(3)
    basis = np.broadcast_to(eye[:, None, :], (3, m, 3))  # e_a for every correspondence
    rd = np.einsum("mab,jmb->jma", r_a, basis)
    f1 = -_cross(_cross(basis, v), w) - _cross(v, _cross(rd, w))  # (3, M, 3): column a of F1
    pairs = [(0, 1), (0, 2), (1, 2)]
    both = np.broadcast_to(np.array([eye[a] + eye[b] for a, b in pairs])[:, None, :], (3, m, 3))
    diag, off = second_order(basis, v, w, r_a), second_order(both, v, w, r_a)
    forms = np.zeros((m, 3, 3, 3))  # (M, component, a, b)
    for a in range(3):
        forms[:, :, a, a] = diag[a]
    for n, (a, b) in enumerate(pairs):
        forms[:, :, a, b] = forms[:, :, b, a] = (off[n] - diag[a] - diag[b]) / 2
    spectral = np.max(np.abs(np.linalg.eigvalsh(forms)), axis=2)  # (M, 3)
    return np.linalg.norm(f1.transpose(1, 2, 0), ord=2, axis=(1, 2)), np.sqrt(np.sum(spectral**2, axis=1))


def third_order_bound(r: float) -> float:
    """Bound of |F(d) - c - F1 d - H2(d)| for |d| <= r: the exponential series' tail tau = e^r - 1 - r - r^2/2 in
    each bearing and the products of order 3 and more (module doc)."""
    tau = math.expm1(r) - r - r * r / 2
    low = 1 + r + r * r / 2
    return tau * (low + tau) + low * tau + r**3 + r**4 / 4


def common_turn_rows(
    r_a: np.ndarray, g: np.ndarray, h: np.ndarray, v: np.ndarray, w: np.ndarray, motion: np.ndarray,
    axis: np.ndarray, cos_rho: np.ndarray, eps, turn: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Rows A z >= b of the module doc for one cube; z = (t', d, W).

    Shapes: r_a, g (n, 3, 3), h (n, 3) at the cube's centre (algorithms.py); v, w (M, 3) bearings (w = R_A u at
    the centre), motion (M,); axis (n, 3), cos_rho (n,) the cones holding each motion's true t_A (-1: none, its
    correspondences give no row); eps a scalar or (M,).  Returns A (R, 15), b (R,).
    """
    alpha = np.arccos(np.clip(cos_rho, -1.0, 1.0)) + turn
    located = (cos_rho > 0) & (alpha < np.pi / 2 - 1e-6)
    sel = np.flatnonzero(located[motion])
    mo, vi, wi = motion[sel], v[sel], w[sel]
    eps = np.broadcast_to(np.asarray(eps, float), motion.shape)[sel]
    c = np.cross(vi, wi)
    c_norm = np.linalg.norm(c, axis=1)
    i_minus_r = np.eye(3) - r_a  # (n, 3, 3)
    first, second = expansion_norms(vi, wi, r_a[mo])
    rest = turn**2 * second + third_order_bound(turn)  # |F(d) - c - F1 d|
    k = (np.sin(np.minimum(eps, np.pi / 2)) * (c_norm + turn * first + rest) + rest) / np.cos(alpha[mo])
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
