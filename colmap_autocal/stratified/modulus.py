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
    """alpha_i(p) = alpha[i] @ (p, 1), likewise beta and gamma (eq. 6, 15), views ``views``.

    Pairs of views (r, j) of several cameras (:func:`pair_modulus_coefficients`) add
    ``references``: delta_r(p) = references[k] @ (p, 1) = det(H_r(p)) for the reference
    ``reference_index[i]`` of term i (-1: the first camera, whose delta is 1), and
    alpha, beta, gamma are then those of det(mu H_r - H_j) (see there).
    """

    alpha: np.ndarray  # (M, 4)
    beta: np.ndarray  # (M, 4)
    gamma: np.ndarray  # (M, 4)
    views: np.ndarray  # (M,) indices of the cameras used (all but the reference)
    references: np.ndarray | None = None  # (R, 4) det(H_r(p)) of the reference views other than the first
    reference_index: np.ndarray | None = None  # (M,) row of ``references`` per term, -1 for the first camera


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


def _adjugate(X: np.ndarray) -> np.ndarray:
    """adj(X) of (..., 3, 3) matrices (rows: cross products of columns), defined when X is singular."""
    cols = [X[..., :, k] for k in range(3)]
    return np.stack([np.cross(cols[1], cols[2]), np.cross(cols[2], cols[0]), np.cross(cols[0], cols[1])], axis=-2)


def pair_modulus_coefficients(cameras: np.ndarray, pairs: np.ndarray) -> ModulusCoefficients:
    """Exact affine coefficients in p of the modulus constraint of each pair (r, j) of views.

    For two views of one camera H_j H_r^-1 ~ K R_j R_r^T K^-1 is conjugate to a rotation
    (whatever the other views' intrinsics), and det(mu H_r - H_j) = det(H_r) det(mu I -
    H_j H_r^-1) = delta mu^3 - alpha mu^2 + beta mu - gamma with delta = det H_r,
    alpha = tr(adj(H_r) H_j), beta = tr(H_r adj(H_j)), gamma = det H_j, each affine in p
    (H = A - a p^T is a rank-one update).  Residual (13) of the pair, homogeneous:
    gamma^(1/3) alpha - delta^(1/3) beta = delta^(4/3) (modulus residual of H_j H_r^-1),
    equal to the single-camera residual when r is the first view (delta = 1).
    ``pairs`` (M, 2) of camera indices; r = 0 rows reduce to :func:`modulus_coefficients`.
    """
    cameras = np.asarray(cameras, dtype=float)
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    if len(pairs) == 0:
        raise AutocalError("the affine upgrade needs at least one pair of views of one camera")
    if np.any(pairs[:, 0] == pairs[:, 1]):
        raise AutocalError("a modulus pair needs two different views")
    probes = np.vstack([np.zeros(3), np.eye(3)])  # p = 0, e1, e2, e3
    A, a = cameras[:, :, :3], cameras[:, :, 3]
    values = []
    for p in probes:
        H = A - a[:, :, None] * p[None, None, :]
        Hr, Hj = H[pairs[:, 0]], H[pairs[:, 1]]
        values.append([
            np.einsum("mik,mki->m", _adjugate(Hr), Hj),
            np.einsum("mik,mki->m", Hr, _adjugate(Hj)),
            np.linalg.det(Hj),
            np.linalg.det(Hr),
        ])
    values = np.array(values)  # (4 probes, 4 coefficients, M)
    coefficients = np.concatenate([values[1:] - values[0][None], values[0][None]], axis=0).transpose(1, 2, 0)
    refs, reference_index = np.unique(pairs[:, 0], return_inverse=True)
    other = refs != 0
    index = np.where(other[reference_index], np.cumsum(other)[reference_index] - 1, -1)
    first_rows = [np.flatnonzero(reference_index == k)[0] for k in np.flatnonzero(other)]
    return ModulusCoefficients(
        alpha=coefficients[0], beta=coefficients[1], gamma=coefficients[2], views=pairs[:, 1],
        references=coefficients[3][first_rows].reshape(-1, 4), reference_index=index,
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
    if coefficients.references is None:
        return ModulusCoefficients(
            alpha=coefficients.alpha * s[:, None],
            beta=coefficients.beta * (s**2)[:, None],
            gamma=coefficients.gamma * (s**3)[:, None],
            views=coefficients.views,
        )
    # A reference view scaled by t scales delta, alpha, beta by t^3, t^2, t (det(mu t H_r - s H_j)).
    delta = np.abs(coefficients.references @ q)
    if not np.all(delta > _SCALING_ROUNDING * (np.abs(coefficients.references) @ np.abs(q))):
        raise AutocalError("the reference plane of the view scaling passes through a camera centre")
    t_ref = delta ** (-1.0 / 3.0)
    t = np.where(coefficients.reference_index < 0, 1.0, np.append(t_ref, 1.0)[coefficients.reference_index])
    return ModulusCoefficients(
        alpha=coefficients.alpha * (s * t**2)[:, None],
        beta=coefficients.beta * (s**2 * t)[:, None],
        gamma=coefficients.gamma * (s**3)[:, None],
        views=coefficients.views,
        references=coefficients.references * (t_ref**3)[:, None],
        reference_index=coefficients.reference_index,
    )


def modulus_residuals(coefficients: ModulusCoefficients, p: np.ndarray) -> np.ndarray:
    """gamma_i^(1/3) alpha_i - beta_i at p (the residuals of eq. 13)."""
    q = np.append(np.asarray(p, dtype=float), 1.0)
    delta = np.ones(len(coefficients.alpha))
    if coefficients.references is not None:
        delta = np.append(coefficients.references @ q, 1.0)[coefficients.reference_index]
    return np.cbrt(coefficients.gamma @ q) * (coefficients.alpha @ q) - np.cbrt(delta) * (coefficients.beta @ q)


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

    Rows of ``W``: a_1..a_M, b_1..b_M, c_1..c_M, the R reference forms delta_r d (pairs of
    views, :func:`pair_modulus_coefficients`), d.  Term j's second factor is
    x_j^(1/3) b_j with x_j the row ``g_rows[j]`` (d itself when the reference is the first view).
    """

    W: np.ndarray  # (3M + R + 1, 4)
    num_views: int
    reference_rows: np.ndarray | None = None  # (M,) row of W of each term's reference; None: all d

    @property
    def g_rows(self) -> np.ndarray:
        """(M,) rows x_j of W in the terms g_j = x_j^(1/3) b_j."""
        if self.reference_rows is None:
            return np.full(self.num_views, len(self.W) - 1)
        return self.reference_rows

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
    references = np.zeros((0, 4)) if coefficients.references is None else coefficients.references
    W = np.vstack([
        coefficients.alpha, coefficients.beta, coefficients.gamma, references, np.array([[0.0, 0.0, 0.0, 1.0]])
    ])
    M = len(coefficients.alpha)
    rows = None
    if coefficients.references is not None:
        rows = np.where(coefficients.reference_index < 0, len(W) - 1, 3 * M + coefficients.reference_index)
    return FrameForms(W=W @ H_qa.T, num_views=M, reference_rows=rows)


def frame_residuals(forms: FrameForms, v: np.ndarray) -> np.ndarray:
    """Residuals of (19): (c_j^(1/3) a_j - x_j^(1/3) b_j) / d^(4/3) = gamma^(1/3) alpha - delta^(1/3) beta.

    x_j = d (delta = 1) for one camera; see :class:`FrameForms`.
    """
    values = forms.W @ np.append(v, 1.0)
    M = forms.num_views
    a, b, c, x, d = values[:M], values[M : 2 * M], values[2 * M : 3 * M], values[forms.g_rows], values[-1]
    return np.cbrt(c / d) * a / d - np.cbrt(x / d) * b / d


def frame_jacobian(forms: FrameForms, v: np.ndarray) -> np.ndarray:
    """d/dv of :func:`frame_residuals` (M, 3)."""
    values = forms.W @ np.append(v, 1.0)
    M = forms.num_views
    a, b, c, x, d = values[:M], values[M : 2 * M], values[2 * M : 3 * M], values[forms.g_rows], values[-1]
    Wa, Wb, Wc, Wx, Wd = forms.a[:, :3], forms.b[:, :3], forms.c[:, :3], forms.W[forms.g_rows, :3], forms.d[:3]
    alpha, beta, gamma, delta = a / d, b / d, c / d, x / d
    g13, d13 = np.cbrt(gamma), np.cbrt(delta)
    # d(alpha)/dv = (Wa - alpha Wd) / d, likewise beta, gamma, delta (zero for delta = 1)
    d_alpha = (Wa - alpha[:, None] * Wd) / d
    d_beta = (Wb - beta[:, None] * Wd) / d
    d_gamma = (Wc - gamma[:, None] * Wd) / d
    d_delta = (Wx - delta[:, None] * Wd) / d
    with np.errstate(divide="ignore", invalid="ignore"):
        d_g13 = d_gamma / (3.0 * g13[:, None] ** 2)
        d_d13 = np.where(d_delta == 0.0, 0.0, d_delta / (3.0 * d13[:, None] ** 2))
    return d_g13 * alpha[:, None] + g13[:, None] * d_alpha - d_d13 * beta[:, None] - d13[:, None] * d_beta


def frame_objective(forms: FrameForms, v: np.ndarray) -> float:
    """Eq. (19) at v (equal to (13) at p(v))."""
    r = frame_residuals(forms, v)
    value = float(np.dot(r, r))
    return value if math.isfinite(value) else math.inf


def plane_from_v(H_qa: np.ndarray, v: np.ndarray) -> np.ndarray:
    """pi_inf = H_qa^T (v, 1) in the projective frame, scaled to (p, 1)."""
    pi = H_qa.T @ np.append(v, 1.0)
    return pi / pi[3]
