"""The traditional linear DIAC (Sect. 7.1): the baseline of Fig. 7.

Each infinite homography is scaled to unit determinant (22); the linear system
omega - H_i omega H_i^T = 0 (23) is solved in the least squares sense (Frobenius norm)
with omega_33 = 1, which is the paper's own reading of the traditional method in Sect.
7.3.1: (24) with lambda_i fixed a priori to det(H_i)^(-2/3) and minimized over omega
only, the PSD constraint ignored.  If that omega is not positive semidefinite it is
projected onto the PSD cone afterwards by dropping its negative eigenvalues (the
closest PSD matrix in the Frobenius norm) and rescaled to omega_33 = 1; K is its upper
triangular Cholesky factor.

(The other common normalization of the homogeneous system, ||omega||_F = 1 by the
smallest right singular vector, then omega_33 = 1, weights the equations differently;
through the pipeline at m = 5 and 0.1 % noise with the true plane at infinity both gave
a mean Delta f within 3 % of each other on the grid and random scenes.)
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from colmap_autocal.errors import AutocalError
from colmap_autocal.stratified.intrinsics import pixel_intrinsics
from colmap_autocal.stratified.metric import normalize_homographies

_ENTRIES = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))


@dataclass(frozen=True)
class LinearDiacResult:
    omega: np.ndarray  # (3, 3) normalized DIAC after the PSD projection, omega_33 = 1
    K_normalized: np.ndarray  # (3, 3) upper triangular; a zero diagonal entry if omega is singular
    K: np.ndarray  # (3, 3) pixels
    psd_projected: bool  # the least squares omega was indefinite and has been projected
    min_eigenvalue: float  # of the least squares omega before projection (omega_33 = 1)


def linear_system(H: np.ndarray) -> np.ndarray:
    """(9m, 6) matrix of omega -> omega - H_i omega H_i^T on (w11, w12, w13, w22, w23, w33), (23)."""
    rows = []
    for Hi in H:
        columns = []
        for j, k in _ENTRIES:
            E = np.zeros((3, 3))
            E[j, k] = E[k, j] = 1.0
            columns.append((E - Hi @ E @ Hi.T).ravel())
        rows.append(np.stack(columns, axis=1))
    return np.concatenate(rows, axis=0)


def _upper_cholesky_semidefinite(omega: np.ndarray) -> np.ndarray:
    """Upper-triangular K, K_33 = 1, with K K^T = omega for PSD omega (zeros where singular)."""
    k13, k23 = omega[0, 2], omega[1, 2]
    k22 = math.sqrt(max(omega[1, 1] - k23**2, 0.0))
    k12 = (omega[0, 1] - k13 * k23) / k22 if k22 > 0 else 0.0
    k11 = math.sqrt(max(omega[0, 0] - k13**2 - k12**2, 0.0))
    return np.array([[k11, k12, k13], [0.0, k22, k23], [0.0, 0.0, 1.0]])


def least_squares_diac(H: np.ndarray) -> np.ndarray:
    """omega with omega_33 = 1 minimizing sum_i ||omega - H_i omega H_i^T||_F^2 (23), H_i of unit determinant (22).

    Raises AutocalError when the views do not fix the five other entries (rank < 5).
    """
    A = linear_system(H)
    x, _, rank, _ = np.linalg.lstsq(A[:, :5], -A[:, 5], rcond=None)
    if rank < 5:
        raise AutocalError(f"linear DIAC: the infinite homographies fix only {rank} of the 5 DIAC entries")
    omega = np.empty((3, 3))
    for value, (j, k) in zip(np.append(x, 1.0), _ENTRIES):
        omega[j, k] = omega[k, j] = value
    return omega


def linear_diac(H_inf: np.ndarray, image_size: tuple[float, float]) -> LinearDiacResult:
    """Linear DIAC from infinite homographies in normalized coordinates (Sect. 7.1, (22)-(23))."""
    omega = least_squares_diac(normalize_homographies(H_inf))
    eigenvalues, eigenvectors = np.linalg.eigh(omega)
    projected = bool(eigenvalues[0] < 0.0)
    if projected:
        omega = (eigenvectors * np.maximum(eigenvalues, 0.0)) @ eigenvectors.T
        if not omega[2, 2] > 0.0:
            raise AutocalError("linear DIAC: the PSD projection has omega_33 = 0 (no camera matrix)")
        omega = omega / omega[2, 2]
    K_normalized = _upper_cholesky_semidefinite(omega)
    return LinearDiacResult(
        omega=omega,
        K_normalized=K_normalized,
        K=pixel_intrinsics(K_normalized, image_size),
        psd_projected=projected,
        min_eigenvalue=float(eigenvalues[0]),
    )
