"""The modulus constraints: exact coefficients, view scaling and residuals (Sect. 6).

From Chandraker, Agarwal, Kriegman, Belongie, "Globally optimal algorithms for
stratified autocalibration", IJCV 2010.  For cameras P_i = [A_i|a_i] (P_1 = [I|0],
eq. 4) the infinite homography of a plane p is A_i - a_i p^T; alpha, beta, gamma are
the coefficients of its characteristic polynomial (6), affine in p (15), and the
modulus constraint gamma alpha^3 = beta^3 (12) becomes the residual
gamma^(1/3) alpha - beta of objective (13).  In the quasi-affine frame of a
chirality region, pi_inf = H_qa^T (v, 1) and alpha = a(v)/d(v) etc. with a, b, c, d
linear in v (16)-(18), which gives the form (19) searched by
:mod:`colmap_autocal.stratified.affine`.  The scale of each camera is its weight in
(13): :func:`scale_views` fixes it (see that module's docstring for why).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from colmap_autocal.errors import AutocalError

# det(A_i - a_i p_hat^T) below this fraction of the size of its terms is zero up to rounding.
_SCALING_ROUNDING = 1e-12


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
