"""Pure geometry of the hand-eye branch and bound (Heller, Havlena, Pajdla, PAMI 2016, Sects. 2-5).

Conventions, used by every module of :mod:`colmap_autocal.handeye`:

* X = cam_from_gripper = [R_X | t_X]; a motion i is the pair (A_i, B_i) with
  A_i X = X B_i (Sect. 2), B_i = gripper0_from_gripper1 and A_i = cam0_from_cam1.
* t' = -R_X^T t_X, so R_A = R_X R_B R_X^T and t_A = R_X ((R_B - I) t' + t_B).
* Correspondence (u, v): u the bearing (unit vector) in the second camera of the
  motion, v in the first; the epipolar plane of (u, v) under A has the normal
  c = v x R_A u, and the residual |e| = |angle(c, t_A) - pi/2| is the angle between
  t_A and that plane.
* Chirality (the paper assumes it, Sect. 2): with positive depths t_A = d0 v - d1 R_A u,
  hence t_A . (v - R_A u) = (d0 + d1)(1 - v . R_A u) > 0.  This "weak chirality"
  inequality is the one the search uses to pick one of the two pyramids of Sect. 5.2.
* Rotations inside a cube of the search are rotation vectors (angle-axis, Sect. 3).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

SQRT3 = float(np.sqrt(3.0))


def rotation_from_vector(vector: np.ndarray) -> np.ndarray:
    """R = exp([alpha]_x) (Rodrigues' formula, Sect. 3); works on (3,) or (k, 3)."""
    return Rotation.from_rotvec(np.asarray(vector, float)).as_matrix()


def vector_from_rotation(rotation: np.ndarray) -> np.ndarray:
    """[alpha]_x = log R with ||alpha|| <= pi (Sect. 3)."""
    return Rotation.from_matrix(np.asarray(rotation, float)).as_rotvec()


def rotation_angle(rotation: np.ndarray) -> np.ndarray:
    """The angle of R in [0, pi] (the distance d_angle(I, R) of Sect. 3)."""
    rotation = np.asarray(rotation, float)
    cos = (np.trace(rotation, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.arccos(np.clip(cos, -1.0, 1.0))


def camera_motions(rotation_x: np.ndarray, rotation_b: np.ndarray) -> np.ndarray:
    """R_A_i = R_X R_B_i R_X^T (Sect. 2), for (n, 3, 3) robot rotations."""
    return rotation_x @ rotation_b @ rotation_x.T


def camera_translations(rotation_x: np.ndarray, t_prime: np.ndarray, rotation_b: np.ndarray, t_b: np.ndarray) -> np.ndarray:
    """t_A_i = R_X ((R_B_i - I) t' + t_B_i) (Sect. 2), shape (n, 3)."""
    t_rob = np.einsum("nij,j->ni", rotation_b, t_prime) - t_prime + t_b
    return t_rob @ rotation_x.T


@dataclass(frozen=True)
class EpipolarTerms:
    """The terms of every residual at one (R_X, t') (Sect. 2), one row per correspondence, each (M, 3)."""

    v: np.ndarray  # bearing in the first camera of the motion
    w: np.ndarray  # R_A u, the bearing in the second camera turned into the first
    c: np.ndarray  # v x R_A u, the normal of the epipolar plane
    t: np.ndarray  # t_A of the correspondence's motion


def epipolar_terms(
    rotation_x: np.ndarray,
    t_prime: np.ndarray,
    rotation_b: np.ndarray,
    t_b: np.ndarray,
    u: np.ndarray,
    v: np.ndarray,
    motion: np.ndarray,
) -> EpipolarTerms:
    """R_A u, c = v x R_A u and t_A of each correspondence's motion (Sect. 2).

    Shapes: rotation_b (n, 3, 3), t_b (n, 3), u and v (M, 3), motion (M,) indices into n.
    """
    r_a = camera_motions(rotation_x, rotation_b)
    t_a = camera_translations(rotation_x, t_prime, rotation_b, t_b)
    w = np.einsum("kij,kj->ki", r_a[motion], u)
    return EpipolarTerms(v=v, w=w, c=np.cross(v, w), t=t_a[motion])


def plane_angles(terms: EpipolarTerms) -> np.ndarray:
    """|e_ij| = |angle([v]_x R_A u, t_A) - pi/2| of Sect. 2, one per correspondence.

    Computed as asin(|c.t| / (|c| |t|)), the angle between t_A and the epipolar plane.
    A vanishing c (v parallel to R_A u) or t_A gives pi/2, the worst value.
    """
    c, t = terms.c, terms.t
    denom = np.linalg.norm(c, axis=1) * np.linalg.norm(t, axis=1)
    ratio = np.divide(np.abs(np.sum(c * t, axis=1)), denom, out=np.ones(len(c)), where=denom > 1e-300)
    return np.arcsin(np.clip(ratio, 0.0, 1.0))


def signed_plane_angles(terms: EpipolarTerms) -> np.ndarray:
    """Signed e_ij of Sect. 2: asin(c . t_A / (|c| |t_A|)) (the terms of Problem 6)."""
    c, t = terms.c, terms.t
    denom = np.maximum(np.linalg.norm(c, axis=1) * np.linalg.norm(t, axis=1), 1e-300)
    return np.arcsin(np.clip(np.sum(c * t, axis=1) / denom, -1.0, 1.0))


def weak_chirality(terms: EpipolarTerms) -> np.ndarray:
    """t_A . (v - R_A u) / |t_A| per correspondence; >= 0 when the points are in front (module doc)."""
    norm = np.linalg.norm(terms.t, axis=1)
    return np.sum(terms.t * (terms.v - terms.w), axis=1) / np.maximum(norm, 1e-300)


def residual_and_chirality(terms: EpipolarTerms) -> tuple[float, bool]:
    """The objective of Problem 1 (max |e_ij|) and whether weak chirality holds for every correspondence."""
    return float(np.max(plane_angles(terms))), bool(np.all(weak_chirality(terms) >= 0))


def epipolar_residuals(
    rotation_x: np.ndarray,
    t_prime: np.ndarray,
    rotation_b: np.ndarray,
    t_b: np.ndarray,
    u: np.ndarray,
    v: np.ndarray,
    motion: np.ndarray,
) -> np.ndarray:
    """:func:`plane_angles` at (R_X, t'), from the arrays of :func:`epipolar_terms` (for callers outside)."""
    return plane_angles(epipolar_terms(rotation_x, t_prime, rotation_b, t_b, u, v, motion))


def cube_rotation_radius(sigma: float) -> float:
    """Largest rotation angle between a cube's centre and any rotation of the cube.

    d_angle(exp a, exp b) <= ||a - b|| (Hartley and Kahl, ref. [4]), and
    ||a - b|| <= sqrt(3) sigma in a cube of half-side sigma.
    """
    return min(np.pi, SQRT3 * sigma)


def motion_axis_perturbation(beta_norm: np.ndarray, sigma: float) -> np.ndarray:
    """psi_i = 2 ||beta_i|| sin(sqrt(3) sigma / 2), the bound of Problem 4 on angle(R_A u, R_A_bar u).

    R_A = exp([R_X beta]_x); R_X beta turns by at most sqrt(3) sigma, so
    ||R_X beta - R_X_bar beta|| <= 2 ||beta|| sin(sqrt(3) sigma / 2) and, by the
    inequality of :func:`cube_rotation_radius`, so does the angle of R_A R_A_bar^T.
    """
    half = min(np.pi, SQRT3 * sigma) / 2.0
    return np.minimum(np.pi, 2.0 * np.asarray(beta_norm, float) * np.sin(half))


def plane_normal_perturbation(phi: np.ndarray, psi: np.ndarray) -> np.ndarray:
    """Largest turn of the plane (v, w) when w moves by at most psi, angle(v, w_bar) = phi.

    Seen from v, the cap of radius psi around w_bar spans the longitudes
    +-asin(sin psi / sin phi) (right spherical triangle tangent to the cap), valid when
    psi < min(phi, pi - phi) (the condition of Lemma 9 / Problem 4); elsewhere pi/2.
    The normal v x w turns by that dihedral angle.
    """
    phi = np.asarray(phi, float)
    psi = np.broadcast_to(np.asarray(psi, float), phi.shape)
    valid = (psi < phi) & (psi < np.pi - phi)
    sin_phi = np.sin(phi)
    ratio = np.divide(np.sin(psi), sin_phi, out=np.ones_like(phi), where=valid & (sin_phi > 0))
    out = np.full(phi.shape, np.pi / 2)
    out[valid] = np.arcsin(np.clip(ratio[valid], 0.0, 1.0))
    return out


def gamma_bound(phi: np.ndarray, beta_norm: np.ndarray, sigma: float) -> np.ndarray:
    """gamma_ij of Problem 4: max over the cube of | |e_ij(R)| - |e_ij(R_bar)| | for fixed t'.

    |e| is the angle between t_A and the epipolar plane; it is 1-Lipschitz in the
    direction of t_A and in the plane's normal.  t_A = R_X (...) turns by at most
    sqrt(3) sigma; the normal by at most :func:`plane_normal_perturbation`.  The
    supplementary proof of the paper is not available: this derivation is ours and
    is checked by sampling in tests/test_handeye_geometry.py.  pi/2 (no information)
    where the condition of Lemma 9 fails.
    """
    psi = motion_axis_perturbation(beta_norm, sigma)
    return np.minimum(np.pi / 2, cube_rotation_radius(sigma) + plane_normal_perturbation(phi, psi))


def widened_bands(sin_phi: np.ndarray, psi: float, sigma: float, eps: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where delta = eps + gamma_ij < pi/2, and cos delta, sin delta there: :func:`gamma_bound` for the hot loop.

    delta is the half-width of the band of Problem 4 around the epipolar plane
    (alpha_ij = pi - 2 delta).  With phi in [0, pi], Lemma 9's condition
    psi < min(phi, pi - phi) holds iff psi < pi/2 and sin psi < sin phi; there
    delta = A + asin(x) with A = eps + sqrt(3) sigma and x = sin psi / sin phi, so
    delta < pi/2 iff x < cos A, cos delta = cos A sqrt(1 - x^2) - sin A x and
    sin delta = sin A sqrt(1 - x^2) + cos A x: no phi, no arcsin, no division by a
    vanishing sin phi.  Outside ``usable`` both are 0.
    """
    sin_phi = np.asarray(sin_phi, float)
    a = eps + cube_rotation_radius(sigma)
    if psi >= np.pi / 2 or a >= np.pi / 2:
        zero = np.zeros(sin_phi.shape)
        return np.zeros(sin_phi.shape, bool), zero, zero
    cos_a, sin_a = np.cos(a), np.sin(a)
    usable = sin_phi * cos_a > np.sin(psi)  # x < cos A; also sin phi > sin psi >= 0
    x = np.divide(np.sin(psi), sin_phi, out=np.zeros(sin_phi.shape), where=usable)
    root = np.sqrt(1.0 - x * x)
    return usable, np.where(usable, cos_a * root - sin_a * x, 0.0), np.where(usable, sin_a * root + cos_a * x, 0.0)


def chirality_margin(sigma: float, psi: np.ndarray, b_norm: np.ndarray) -> np.ndarray:
    """How far t_A_bar . (v - w_bar) / |t_A_bar| may differ from its value at any rotation of the cube.

    t_A turns by at most sqrt(3) sigma (chord 2 sin(sqrt(3) sigma / 2)), w by psi
    (chord 2 sin(psi / 2)), and |v - w| <= |v - w_bar| + 2 sin(psi / 2).
    """
    chord_t = 2.0 * np.sin(min(np.pi, SQRT3 * sigma) / 2.0)
    chord_w = 2.0 * np.sin(np.asarray(psi, float) / 2.0)
    return chord_t * (b_norm + chord_w) + chord_w


def cube_meets_ball(centers: np.ndarray, sigma: float, radius: float = np.pi) -> np.ndarray:
    """Whether cubes of half-side sigma around ``centers`` meet the ball B_pi (Algorithm 3)."""
    nearest = np.maximum(np.abs(centers) - sigma, 0.0)
    return np.linalg.norm(nearest, axis=1) <= radius


def subdivide(centers: np.ndarray, sigma: float) -> np.ndarray:
    """The 8 sub-cubes of half-side sigma/2 of each cube (Algorithm 3, SubdivideBlock)."""
    offsets = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float) * (sigma / 2)
    return (centers[:, None, :] + offsets[None, :, :]).reshape(-1, 3)


def transform_from(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """A 4x4 homogeneous transform."""
    out = np.eye(4)
    out[:3, :3] = rotation
    out[:3, 3] = translation
    return out


def cross_map(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """M (9, 3m) with (R.ravel() @ M).reshape(3, m) = v x (R u) for correspondences u, v given as (3, m)."""
    skew = np.zeros((u.shape[1], 3, 3))
    skew[:, 0, 1], skew[:, 0, 2], skew[:, 1, 2] = -v[2], v[1], -v[0]
    skew[:, 1, 0], skew[:, 2, 0], skew[:, 2, 1] = v[2], -v[1], v[0]
    return np.einsum("map,qm->pqam", skew, u).reshape(9, 3 * u.shape[1])


def dot3(a: tuple, b: tuple) -> np.ndarray:
    """a . b for vectors given as three component arrays."""
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def cross3(a: tuple, b: tuple) -> tuple:
    """a x b for vectors given as three component arrays."""
    return a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]
