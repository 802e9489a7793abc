"""The expansion of a residual's numerator in the cube's turn d, and its bounds (the coupled LP's, coupled.py).

F(d) = (Q^T v) x R_A_c (Q^T u), Q = exp([d]), w = R_A_c u: F(d) = c + F1 d + second_order(d) + O(|d|^3), c = v x w.
expansion_norms bounds the first two terms per correspondence (||F1||, and |second_order(d)| / |d|^2),
third_order_bound the exponential series' tail; tests/test_handeye_coupled.py checks all three on sampled turns.
"""

from __future__ import annotations

import math

import numpy as np


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b over the last axis (broadcast); np.cross's axis handling costs more than the products here."""
    return np.stack([a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1], a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
                     a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]], axis=-1)


def second_order(d: np.ndarray, v: np.ndarray, w: np.ndarray, r_a: np.ndarray) -> np.ndarray:
    """The second-order term (..., M, 3) of F(d) = (Q^T v) x R (Q^T u), Q = exp([d]), w = R u:
    (d x (d x v)) x w / 2 + v x (R d x (R d x w)) / 2 + (d x v) x (R d x w).  d (..., M, 3); v, w (M, 3); r_a (M, 3, 3)."""
    rd = np.einsum("mab,...mb->...ma", r_a, d)
    dv = cross(d, v)
    return cross(cross(d, dv), w) / 2 + cross(v, cross(rd, cross(rd, w))) / 2 + cross(dv, cross(rd, w))


def expansion_norms(v: np.ndarray, w: np.ndarray, r_a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(||F1||, h2) per correspondence (M,): the operator norm of F's first-order term (its matrix) and a bound of
    |second_order(d)| / |d|^2, sqrt(sum_c rho(A_c)^2) with A_c the symmetric matrices of its components."""
    m = len(v)
    eye = np.eye(3)
    basis = np.broadcast_to(eye[:, None, :], (3, m, 3))  # e_a for every correspondence
    rd = np.einsum("mab,jmb->jma", r_a, basis)
    f1 = -cross(cross(basis, v), w) - cross(v, cross(rd, w))  # (3, M, 3): column a of F1
    pairs = [(0, 1), (0, 2), (1, 2)]
    both = np.broadcast_to(np.array([eye[a] + eye[b] for a, b in pairs])[:, None, :], (3, m, 3))
    diag, off = second_order(basis, v, w, r_a), second_order(both, v, w, r_a)
    forms = np.zeros((m, 3, 3, 3))  # (M, component, a, b)
    for a in range(3):
        forms[:, :, a, a] = diag[a]
    for n, (a, b) in enumerate(pairs):
        forms[:, :, a, b] = forms[:, :, b, a] = (off[n] - diag[a] - diag[b]) / 2
    f1 = f1.transpose(1, 2, 0)
    f1_norm = np.sqrt(symmetric_spectral_radius(f1.transpose(0, 2, 1) @ f1))
    return f1_norm, np.sqrt(np.sum(symmetric_spectral_radius(forms) ** 2, axis=1))


def symmetric_spectral_radius(a: np.ndarray) -> np.ndarray:
    """max |eigenvalue| of symmetric 3x3 matrices (..., 3, 3), an upper bound within 1e-7 of it: the trigonometric
    closed form (Smith, CACM 1961), some 10x cheaper than a batched eigvalsh on the expansions' many small matrices."""
    q = np.trace(a, axis1=-2, axis2=-1) / 3
    off = a[..., 0, 1] ** 2 + a[..., 0, 2] ** 2 + a[..., 1, 2] ** 2
    p = np.sqrt(((a[..., 0, 0] - q) ** 2 + (a[..., 1, 1] - q) ** 2 + (a[..., 2, 2] - q) ** 2 + 2 * off) / 6)
    b = (a - q[..., None, None] * np.eye(3)) / np.where(p > 0, p, 1.0)[..., None, None]
    det = (b[..., 0, 0] * (b[..., 1, 1] * b[..., 2, 2] - b[..., 1, 2] ** 2)
           - b[..., 0, 1] * (b[..., 0, 1] * b[..., 2, 2] - b[..., 1, 2] * b[..., 0, 2])
           + b[..., 0, 2] * (b[..., 0, 1] * b[..., 1, 2] - b[..., 1, 1] * b[..., 0, 2]))
    phi = np.arccos(np.clip(det / 2, -1.0, 1.0)) / 3
    largest, smallest = q + 2 * p * np.cos(phi), q + 2 * p * np.cos(phi + 2 * np.pi / 3)
    # arccos near +-1 (repeated eigenvalues) turns a rounding of the determinant into an error of ~sqrt(1e-16) p.
    return np.maximum(np.abs(largest), np.abs(smallest)) * (1 + 1e-12) + 1e-7 * p + 1e-300


def cached_expansion_norms(
    norms: np.ndarray | None, idx: np.ndarray, v: np.ndarray, w: np.ndarray, r_a: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """expansion_norms of correspondences ``idx`` (their v, w, r_a given), from the cache ``norms`` (2, M) where known."""
    if norms is None:
        return expansion_norms(v, w, r_a)
    missing = np.isnan(norms[0, idx])
    if np.any(missing):
        norms[:, idx[missing]] = expansion_norms(v[missing], w[missing], r_a[missing])
    return norms[0, idx], norms[1, idx]


def third_order_bound(r: float) -> float:
    """Bound of |F(d) - c - F1 d - second_order(d)| for |d| <= r: the exponential series' tail tau = e^r - 1 - r
    - r^2/2 in each bearing and the products of order 3 and more."""
    tau = math.expm1(r) - r - r * r / 2
    low = 1 + r + r * r / 2
    return tau * (low + tau) + low * tau + r**3 + r**4 / 4
