"""A second certified hand-eye objective for model inputs: the motions A_i X = X B_i themselves, in L-inf.

Rotation first (:func:`certify_rotation`), then the translation and the model's scale for that
rotation (:func:`translation_for_rotation`); :func:`certify_motions` is the stage's entry.

For model inputs the camera motions' rotations R_A_i are known (the model's poses,
fixed by all its tracks), and R_A_i R_X = R_X R_B_i (Sect. 2 of Heller, Havlena,
Pajdla, PAMI 2016) binds R_X at any field of view.  The objective is

    f(R_X) = max_i d(R_A_i R_X, R_X R_B_i),   d the rotation angle of R_1^T R_2,

the L-inf rotation residual of the motions (Heller et al. CVPR 2011 [6] take R_X from
the rotations too, then the translation by L-inf minimization).  It is not the paper's
Problem 1 (epipolar angles, no use of R_A): its certificate is reported beside that one.

The bound: over a cube of rotation vectors of half-side sigma around c, every R = R_c E
has angle(E) <= r = min(pi, sqrt(3) sigma) (Hartley and Kahl, the paper's ref. [4]), and
d(R_A R, R R_B) = d(E^T M E, R_B^T) with M = R_c^T R_A^T R_c, a rotation of angle theta_A
about an axis a.  E^T M E has the same angle about E^T a, at most r from a, and two
rotations of angle theta about axes alpha apart are 4 asin(sin(theta/2) sin(alpha/2))
apart (their quaternions' dot product is 1 - 2 sin^2(theta/2) sin^2(alpha/2)).  So

    f_i(R) >= f_i(R_c) - 4 asin(sin(theta_A_i / 2) sin(r / 2)),

tighter than the plain Lipschitz bound 2 r by sin(theta_A_i / 2), and the lower bound of a
cube is the largest of these over i.  The search is breadth first over [-pi, pi]^3, all
cubes of a level at once in numpy (no LP), and stops when the gap closes to the
tolerance of the paper's certificate (search.certificate_tolerance).

The translation: for the certified R_X, R_A_i t_X + s t_A_i = R_X t_B_i + t_X (Sect. 2, t_A in
model units, s robot units per model unit) is linear in (t_X, s), and
g(t_X, s) = max_i |(R_A_i - I) t_X + s t_A_i - R_X t_B_i| (robot units) is minimized exactly as
a second-order cone program (Clarabel), s >= 0.  Its optimum is global for that rotation only:
the pair (R_X, t_X) is stratified, as the certified K of the upgrade is (docs/design.md 5.5).
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass

import clarabel
import numpy as np
from scipy import sparse

from colmap_autocal.errors import AutocalError
from colmap_autocal.handeye.geometry import cube_rotation_radius, rotation_angle, subdivide, transform_from
from colmap_autocal.handeye.motions import HandEyeData

logger = logging.getLogger(__name__)

MAX_CUBES = 1_000_000  # cubes of one level; the search stops uncertified beyond (measured: at most a few thousand)
CHUNK = 20_000  # cubes per vectorized evaluation: (CHUNK, n, 3, 3) work arrays, 29 MB for 20 motions
MAX_LEVELS = 40  # half-side pi / 2^40 ~ 3e-12 rad: below the rounding of the rotation residuals


@dataclass(frozen=True)
class RotationCertificate:
    """The L-inf rotation residual's global optimum over all rotations, and what proves it."""

    rotation_x: np.ndarray  # (3, 3) the best R_X found (upper bound)
    residual_rad: float  # f at rotation_x
    lower_bound_rad: float  # no rotation has f below this
    certified: bool  # residual - lower bound <= tolerance
    tolerance_rad: float
    cubes: int  # cubes evaluated, all levels
    levels: int
    seconds: float
    radius_rad: float  # every rotation with f <= residual lies within this angle of rotation_x (0: not computed)

    @property
    def gap_rad(self) -> float:
        return self.residual_rad - self.lower_bound_rad


def rotation_residuals(rotation_x: np.ndarray, rotation_a: np.ndarray, rotation_b: np.ndarray) -> np.ndarray:
    """d(R_A_i R_X, R_X R_B_i) (rad) for rotations R_X (K, 3, 3) and motions (n, 3, 3): shape (K, n).

    The angle of (R_A R_X)^T R_X R_B from its trace, tr(R_X^T R_A^T R_X R_B).
    """
    rx = np.asarray(rotation_x, float).reshape(-1, 1, 3, 3)
    # R_X^T R_A^T R_X by broadcast matrix products (a three-operand einsum is ~5x slower here).
    conj = np.transpose(rx, (0, 1, 3, 2)) @ np.transpose(np.asarray(rotation_a, float), (0, 2, 1))[None] @ rx
    trace = np.sum(conj * np.transpose(np.asarray(rotation_b, float), (0, 2, 1))[None], axis=(2, 3))
    return np.arccos(np.clip((trace - 1.0) / 2.0, -1.0, 1.0))


def cube_decrease(theta_a: np.ndarray, sigma: float) -> np.ndarray:
    """4 asin(sin(theta_A / 2) sin(r / 2)), r = cube_rotation_radius(sigma): how far f_i can fall inside the cube."""
    r = cube_rotation_radius(sigma)
    return 4.0 * np.arcsin(np.clip(np.sin(np.asarray(theta_a, float) / 2.0) * math.sin(r / 2.0), 0.0, 1.0))


def _rotations(vectors: np.ndarray) -> np.ndarray:
    """exp([v]_x) for rotation vectors (K, 3), Rodrigues, vectorized."""
    angle = np.linalg.norm(vectors, axis=1)
    safe = np.where(angle > 1e-12, angle, 1.0)
    axis = vectors / safe[:, None]
    k = np.zeros((len(vectors), 3, 3))
    k[:, 0, 1], k[:, 0, 2], k[:, 1, 2] = -axis[:, 2], axis[:, 1], -axis[:, 0]
    k -= np.transpose(k, (0, 2, 1))
    s, c = np.sin(angle)[:, None, None], (1 - np.cos(angle))[:, None, None]
    return np.eye(3)[None] + s * k + c * (k @ k)


def certify_rotation(
    rotation_a: np.ndarray,
    rotation_b: np.ndarray,
    tolerance_of,
    *,
    max_seconds: float | None = None,
) -> RotationCertificate:
    """The global minimum of max_i d(R_A_i R_X, R_X R_B_i) over SO(3), certified to ``tolerance_of(residual)``.

    ``rotation_a``, ``rotation_b`` (n, 3, 3): the model's and the robot's motion rotations.
    Breadth first: each level keeps the cubes whose lower bound (module docstring) is at
    most the best residual, and splits them in 8.  The incumbent is the best cube centre.
    Stops certified when residual - lower bound <= tolerance, else (MAX_CUBES, MAX_LEVELS,
    ``max_seconds``) uncertified with the bound reached.
    """
    start = time.perf_counter()
    rotation_a, rotation_b = np.asarray(rotation_a, float), np.asarray(rotation_b, float)
    theta_a = rotation_angle(rotation_a)
    centers, sigma = np.zeros((1, 3)), math.pi
    best_value, best_rotation = math.inf, np.eye(3)
    lower, cubes, level = 0.0, 0, 0
    certified = False
    for level in range(1, MAX_LEVELS + 1):
        rotations = _rotations(centers)
        values = np.concatenate([rotation_residuals(rotations[k:k + CHUNK], rotation_a, rotation_b)
                                 for k in range(0, len(rotations), CHUNK)])
        f = values.max(axis=1)
        bounds = np.max(values - cube_decrease(theta_a, sigma)[None], axis=1)
        cubes += len(centers)
        k = int(np.argmin(f))
        if f[k] < best_value:
            best_value, best_rotation = float(f[k]), rotations[k]
        keep = bounds <= best_value
        lower = max(lower, float(np.min(bounds[keep])) if keep.any() else best_value)
        lower = min(max(lower, 0.0), best_value)
        if best_value - lower <= tolerance_of(best_value):
            certified = True
            break
        out_of_time = max_seconds is not None and time.perf_counter() - start > max_seconds
        if out_of_time or level == MAX_LEVELS or 8 * keep.sum() > MAX_CUBES:
            break  # before subdividing: the radius below is of this level's cubes
        centers, sigma = subdivide(centers[keep], sigma), sigma / 2
    survivors = centers[keep] if len(centers) else centers
    distances = rotation_angle(np.einsum("ji,kjl->kil", best_rotation, _rotations(survivors))) if len(survivors) else np.zeros(0)
    radius = float(np.max(distances) + cube_rotation_radius(sigma)) if len(distances) else 0.0
    result = RotationCertificate(best_rotation, best_value, lower, certified, tolerance_of(best_value), cubes, level,
                                 time.perf_counter() - start, radius)
    logger.info("rotation certificate: residual %.6g rad, lower bound %.6g (%s), %d cubes, %d levels, %.2f s",
                result.residual_rad, result.lower_bound_rad, "certified" if certified else "not certified",
                cubes, level, result.seconds)
    return result


@dataclass(frozen=True)
class MotionCertificate:
    """The certified rotation, the L-inf translation and scale for it, as one X (robot units)."""

    cam_from_gripper: np.ndarray  # (4, 4)
    rotation: RotationCertificate
    translation_residual: float  # max_i |(R_A_i - I) t_X + s t_A_i - R_X t_B_i| at the optimum (robot units)
    model_scale: float  # s, robot units per model unit
    # Motions ("image_p image_q") whose robot rotation is, for every X, farther from the camera's than no rotation
    # (unexplained_motions); and whether the proven bound says that of some motion for every X.
    unexplained: tuple[str, ...] = ()
    bound_exceeds_motions: bool = False

    @property
    def certified(self) -> bool:
        return self.rotation.certified


def translation_for_rotation(data: HandEyeData, rotation_x: np.ndarray) -> tuple[np.ndarray, float, float]:
    """(t_X, s, g) minimizing g = max_i |(R_A_i - I) t_X + s t_A_i - R_X t_B_i| over t_X and s >= 0 (an SOCP).

    Variables (t_X, s, g); per motion the cone (g, M_i x - b_i) with M_i = [R_A_i - I, t_A_i],
    b_i = R_X t_B_i, in Clarabel's form s = b - A x.
    """
    n = data.num_motions
    m = np.concatenate([np.asarray(data.rotation_a, float) - np.eye(3)[None], np.asarray(data.t_a, float)[:, :, None]], axis=2)
    b = np.einsum("ij,nj->ni", np.asarray(rotation_x, float), np.asarray(data.t_b, float))
    rows = [np.array([[0, 0, 0, -1.0, 0]])]  # s >= 0
    rhs = [np.zeros(1)]
    for i in range(n):
        rows.append(np.vstack([[0, 0, 0, 0, -1.0], np.column_stack([-m[i], np.zeros(3)])]))
        rhs.append(np.concatenate([[0.0], -b[i]]))
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    solver = clarabel.DefaultSolver(
        sparse.csc_matrix((5, 5)), np.array([0, 0, 0, 0, 1.0]), sparse.csc_matrix(np.vstack(rows)), np.concatenate(rhs),
        [clarabel.NonnegativeConeT(1)] + [clarabel.SecondOrderConeT(4)] * n, settings,
    )
    solution = solver.solve()
    if str(solution.status) not in ("Solved", "AlmostSolved"):
        raise AutocalError(f"the translation of the motions has no L-inf solution (Clarabel: {solution.status})")
    x = np.asarray(solution.x)
    return x[:3], float(x[3]), float(x[4])


def unexplained_motions(rotation_a: np.ndarray, rotation_b: np.ndarray) -> np.ndarray:
    """Motions whose robot rotation no X can bring closer to the camera's than the identity is: (n,) bool.

    The angle is invariant under conjugation, so d(R_A R_X, R_X R_B) = d(R_A, R_X R_B R_X^T) >= |theta_A -
    theta_B| for every X, while the identity is theta_A from R_A: theta_B >= 2 theta_A proves, with no
    threshold, that the log's rotation explains nothing of that motion (a log of other images, or a pose of it
    that is wrong).  A matched log with 0.5-degree errors and motions of 10 degrees or more never meets it.
    """
    theta_a, theta_b = rotation_angle(np.asarray(rotation_a, float)), rotation_angle(np.asarray(rotation_b, float))
    return theta_b >= 2.0 * theta_a


def certify_motions(data: HandEyeData, tolerance_of, *, max_seconds: float | None = None) -> MotionCertificate:
    """The motions' L-inf certificate of a model input: certified R_X (:func:`certify_rotation`), then its
    L-inf t_X and scale (:func:`translation_for_rotation`), with the motions the log cannot explain.

    ``bound_exceeds_motions``: the proven lower bound is at least the largest camera rotation, so every X
    leaves some robot motion farther from its camera motion than no motion would be.
    """
    rotation = certify_rotation(data.rotation_a, data.rotation_b, tolerance_of, max_seconds=max_seconds)
    t_x, scale, residual = translation_for_rotation(data, rotation.rotation_x)
    names = [f"{data.pose_names[p]} {data.pose_names[q]}" if data.pose_names else f"{p} {q}" for p, q in data.pairs]
    unexplained = tuple(n for n, bad in zip(names, unexplained_motions(data.rotation_a, data.rotation_b)) if bad)
    exceeds = bool(rotation.lower_bound_rad >= float(np.max(rotation_angle(np.asarray(data.rotation_a, float)))))
    return MotionCertificate(transform_from(rotation.rotation_x, t_x), rotation, residual, scale, unexplained, exceeds)
