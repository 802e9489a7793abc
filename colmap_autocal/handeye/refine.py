"""Least-squares refinement of a hand-eye solution (after the certified L-inf search).

The branch and bound certifies the L-inf optimum of Problem 1.  Under Gaussian
noise that estimator is not efficient: it is decided by the few worst
correspondences, and at the paper's noise of 1e-3 rad it lies 0.1-1.7 degrees
from the true X in the ball scenes, whereas least squares over all
correspondences lies a few hundredths of a degree away.  Practitioners refine the
global solution locally; this module does that, over R_X and t_X at once:

* :func:`refine_hand_eye`, two-view, on the motions' correspondences only
  (``HandEyeData``).  ``residual="sampson"`` (default): the first-order geometric
  error of the epipolar constraint f = t_A . (v x R_A u) under isotropic angular
  noise on both bearings, f / |grad f| with the gradient in the tangent planes of
  v and w = R_A u (first-order maximum likelihood; radians of bearing error).
  ``residual="angular"``: the paper's e_ij, i.e. Problem 6 with the rotation free.
* :func:`bundle_refine_hand_eye`, the maximum-likelihood estimate: a bundle
  adjustment of every observation of the model's tracks with the cameras tied to
  the robot (cam_k_from_base = X gripper_k_from_base), unknowns X and the points;
  optionally the intrinsics too.

A refined solution has no certificate; it is reported beside the certified one,
never in its place.  Its 1-sigma figures come from the Gauss-Newton covariance
noise^2 (J^T J)^-1 (points eliminated by their Schur complement in the bundle).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from colmap_autocal.errors import AutocalError
from colmap_autocal.handeye.geometry import (
    EpipolarTerms,
    epipolar_terms,
    residual_and_chirality,
    rotation_from_vector,
    signed_plane_angles,
    transform_from,
)
from colmap_autocal.handeye.motions import HandEyeData

logger = logging.getLogger(__name__)

RESIDUALS = ("sampson", "angular")
GRADIENT_FLOOR = 1e-12  # |grad f| below this: the point lies on the baseline, it carries no information


@dataclass(frozen=True)
class RefinedResult:
    """A locally optimal least-squares X (no certificate); translations in robot units."""

    cam_from_gripper: np.ndarray  # (4, 4)
    residual: str  # "sampson", "angular" (two-view), "bundle" or "bundle_intrinsics"
    residual_linf_rad: float  # Problem 1 objective (the paper's e_ij) at this X, comparable with the certified one
    residual_rms_rad: float  # RMS of the least-squares residuals minimized
    noise_rad: float  # noise estimate sqrt(sum r^2 / (residuals - parameters)) of the residuals minimized
    rotation_std_deg: float  # 1-sigma of the rotation (RMS over the three axes), Gauss-Newton covariance
    translation_std: float  # expected norm of the t_X error (sqrt of the trace of its covariance), robot units
    chirality_ok: bool  # weak chirality of every correspondence (geometry.py)
    iterations: int
    seconds: float
    converged: bool
    started_from: str = ""  # which solution the refinement started from (calibrate.py)
    intrinsics: np.ndarray | None = None  # (C, 4) fx, fy, cx, cy (pixels) per camera, when refined too
    cost: float = float("nan")  # the objective minimized at the solution (sum of its squared residuals)
    model_scale: float | None = None  # robot units per model unit of the cameras this bundle fits (model_scale_from_centers)


def model_scale_from_centers(cam_from_world: np.ndarray, base_centers: np.ndarray) -> float:
    """The model's scale (robot units per model unit) fitting the model's camera centres to those of a bundle.

    ``cam_from_world`` (N, 3, 4) the model's poses, ``base_centers`` (N, 3) the same cameras' centres in the
    robot's base frame.  The similarity of least squares (Umeyama 1991): the rotation aligning the centred
    point sets (scipy's Kabsch), then s = sum <b_k, R m_k> / sum |m_k|^2.  The bundle's points are metric
    through the robot, so this is the scale the tracks and the robot fit together, not one solved with t_X
    from the motions (baselines.py).
    """
    cam_from_world = np.asarray(cam_from_world, float)
    model = -np.einsum("kji,kj->ki", cam_from_world[:, :, :3], cam_from_world[:, :, 3])
    m = model - model.mean(axis=0)
    b = np.asarray(base_centers, float) - np.mean(base_centers, axis=0)
    rotation, _ = Rotation.align_vectors(b, m)
    return float(np.sum(b * rotation.apply(m)) / max(np.sum(m * m), 1e-300))


def sampson_residuals(terms: EpipolarTerms) -> np.ndarray:
    """Signed first-order geometric error of t_A . (v x R_A u) = 0 (the epipolar constraint of Sect. 2).

    f / sqrt(|P_v (w x t)|^2 + |P_w (t x v)|^2) with t = t_A / |t_A|, w = R_A u and
    P_x = I - x x^T the projection onto the tangent plane of the unit vector x: the
    angle by which v and w must turn (together, least squares) to meet the constraint.
    """
    v, w, t_a = terms.v, terms.w, terms.t
    t = t_a / np.maximum(np.linalg.norm(t_a, axis=1, keepdims=True), 1e-300)
    f = np.sum(t * np.cross(v, w), axis=1)
    grad_v = np.cross(w, t)
    grad_v -= np.sum(grad_v * v, axis=1, keepdims=True) * v
    grad_w = np.cross(t, v)
    grad_w -= np.sum(grad_w * w, axis=1, keepdims=True) * w
    norm = np.sqrt(np.sum(grad_v**2, axis=1) + np.sum(grad_w**2, axis=1))
    return f / np.maximum(norm, GRADIENT_FLOOR)


# "angular": the signed e_ij of Sect. 2, the terms of Problem 6.
_RESIDUAL_FUNCTIONS = {"sampson": sampson_residuals, "angular": signed_plane_angles}


def refine_hand_eye(
    data: HandEyeData,
    cam_from_gripper: np.ndarray,
    *,
    residual: str = "sampson",
    loss: str = "linear",
    max_evaluations: int = 2000,
) -> RefinedResult:
    """Least squares over (R_X, t') of the epipolar residuals of all correspondences, from ``cam_from_gripper``.

    Parameters: a rotation vector delta with R_X = exp([delta]_x) R_0 and t' in
    units of the median robot translation (well-conditioned).  ``loss`` is
    scipy's (``"soft_l1"``, ``"huber"``, ... for data with outliers).
    """
    if residual not in _RESIDUAL_FUNCTIONS:
        raise AutocalError(f"unknown refinement residual '{residual}' (choose from {', '.join(RESIDUALS)})")
    function = _RESIDUAL_FUNCTIONS[residual]
    start = time.perf_counter()
    unit = float(np.median(np.linalg.norm(data.t_b, axis=1))) or 1.0
    rotation_b, t_b = np.asarray(data.rotation_b, float), np.asarray(data.t_b, float) / unit
    u, v, motion = np.asarray(data.u, float), np.asarray(data.v, float), np.asarray(data.motion)
    r0 = np.asarray(cam_from_gripper, float)[:3, :3]
    t0 = -r0.T @ np.asarray(cam_from_gripper, float)[:3, 3] / unit

    def unpack(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return rotation_from_vector(x[:3]) @ r0, x[3:]

    def residuals(x: np.ndarray) -> np.ndarray:
        rotation, t_prime = unpack(x)
        return function(epipolar_terms(rotation, t_prime, rotation_b, t_b, u, v, motion))

    solution = least_squares(
        residuals, np.concatenate([np.zeros(3), t0]), method="lm" if loss == "linear" else "trf", loss=loss,
        x_scale=1.0, max_nfev=max_evaluations, xtol=1e-12, ftol=1e-12, gtol=1e-12,
    )
    rotation, t_prime = unpack(solution.x)
    t_x = -rotation @ t_prime * unit
    terms = epipolar_terms(rotation, t_prime, rotation_b, t_b, u, v, motion)
    final = function(terms)
    residual_linf, chirality_ok = residual_and_chirality(terms)
    dof = max(len(final) - 6, 1)  # all six are observable: the robot fixes the scale of t'
    noise = float(np.sqrt(np.sum(final**2) / dof))
    rotation_std, translation_std = _standard_deviations(solution.jac, noise, rotation, t_prime, unit)
    result = RefinedResult(
        cam_from_gripper=transform_from(rotation, t_x),
        residual=residual,
        residual_linf_rad=residual_linf,
        residual_rms_rad=float(np.sqrt(np.mean(final**2))),
        noise_rad=noise,
        rotation_std_deg=rotation_std,
        translation_std=translation_std,
        chirality_ok=chirality_ok,
        iterations=int(solution.nfev),
        seconds=time.perf_counter() - start,
        converged=bool(solution.success),
    )
    logger.info(
        "refined (%s): rms %.3g rad, L-inf %.3g rad, rotation 1-sigma %.3g deg, translation 1-sigma %.3g",
        residual, result.residual_rms_rad, result.residual_linf_rad, rotation_std, translation_std,
    )
    return result


def _standard_deviations(
    jac: np.ndarray, noise: float, rotation: np.ndarray, t_prime: np.ndarray, unit: float
) -> tuple[float, float]:
    """1-sigma of R_X (deg, RMS over axes) and the expected norm of the t_X error (robot units),
    from noise^2 (J^T J)^-1 (the correlation of motions sharing an image is ignored).

    t_X = -unit R_X t' and d(R_X t') = [delta]_x R_X t' = -[R_X t']_x delta (delta acts on the
    left of R_0), so d t_X / d(delta, t') = unit [[R_X t']_x, -R_X].
    """
    jtj = jac.T @ jac
    try:
        covariance = noise**2 * np.linalg.inv(jtj)
    except np.linalg.LinAlgError:
        return float("inf"), float("inf")
    rt = rotation @ t_prime
    skew = np.array([[0, -rt[2], rt[1]], [rt[2], 0, -rt[0]], [-rt[1], rt[0], 0]])
    jt = unit * np.hstack([skew, -rotation])  # d t_X / d(delta, t'), with t_X = -R t' * unit
    cov_t = jt @ covariance @ jt.T
    rotation_std = float(np.degrees(np.sqrt(max(np.trace(covariance[:3, :3]), 0.0) / 3)))
    return rotation_std, float(np.sqrt(max(np.trace(cov_t), 0.0)))


# -- bundle adjustment: the maximum-likelihood X ------------------------------------------------

MIN_TRIANGULATION_EIGENVALUE = 1e-4  # of sum (I - d d^T) over a track's rays: ~0.8 degree of parallax
MIN_DEPTH_COSINE = 1e-3  # a point this close to 90 degrees off an observed bearing is behind/at the rim


@dataclass(frozen=True)
class Tracks:
    """All observations of the calibration's poses: point ``point[k]`` seen along ``bearing[k]`` in pose ``pose[k]``.

    Poses index ``HandEyeData.base_from_gripper``; bearings are unit vectors in the camera.
    """

    pose: np.ndarray  # (K,)
    point: np.ndarray  # (K,)
    bearing: np.ndarray  # (K, 3)
    pixels: np.ndarray | None = None  # (K, 2) the measured pixels, for refining the intrinsics
    K: np.ndarray | None = None  # (N, 3, 3) per pose; poses with equal K share one camera


def tangent_bases(bearing: np.ndarray) -> np.ndarray:
    """(K, 3, 2) orthonormal bases of the tangent planes of unit vectors."""
    helper = np.where(np.abs(bearing[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    e1 = np.cross(bearing, helper)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    return np.stack([e1, np.cross(bearing, e1)], axis=2)


def bearing_residuals(cam_points: np.ndarray, bearing: np.ndarray, basis: np.ndarray) -> np.ndarray:
    """Gnomonic (tangent-plane) error of predicted camera-frame points against observed bearings, (K, 2).

    B^T p / (b . p): the offset on the plane tangent at the observed bearing b, equal
    to the angular error to first order; a point behind the camera is clamped to a
    large error rather than mistaken for its antipode.
    """
    depth = np.maximum(np.sum(cam_points * bearing, axis=1), MIN_DEPTH_COSINE * np.linalg.norm(cam_points, axis=1))
    return np.einsum("kia,ki->ka", basis, cam_points) / depth[:, None]


def triangulate_rays(centers: np.ndarray, directions: np.ndarray, point: np.ndarray, num_points: int) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares intersection of the rays of each point: sum (I - d d^T)(p - c) = 0.

    Returns the points (P, 3) and the smallest eigenvalue of each normal matrix (its parallax).
    """
    projector = np.eye(3)[None] - directions[:, :, None] * directions[:, None, :]
    normal = np.zeros((num_points, 3, 3))
    rhs = np.zeros((num_points, 3))
    np.add.at(normal, point, projector)
    np.add.at(rhs, point, np.einsum("kij,kj->ki", projector, centers))
    smallest = np.linalg.eigvalsh(normal)[:, 0]
    safe = smallest > 1e-12
    points = np.zeros((num_points, 3))
    points[safe] = np.linalg.solve(normal[safe], rhs[safe][..., None])[..., 0]
    return points, smallest


def bundle_refine_hand_eye(
    data: HandEyeData,
    tracks: Tracks,
    cam_from_gripper: np.ndarray,
    *,
    refine_intrinsics: bool = False,
    max_iterations: int = 50,
) -> RefinedResult:
    """Maximum likelihood X under isotropic angular noise on every observed bearing (a bundle adjustment).

    The cameras are rigidly tied to the robot: cam_k_from_base = X gripper_k_from_base,
    so the unknowns are X and the scene points in the base frame (robot units); the
    residuals are every observation's tangent-plane bearing error (radians), across
    all poses at once rather than per motion.  Points come from triangulating each
    track with the cameras of ``cam_from_gripper``; tracks seen once, with less than
    ~0.8 degree of parallax or behind a camera are left out.  Levenberg-Marquardt with
    the points eliminated (Schur complement), see :func:`_bundle_lm`; the 1-sigma
    figures use the same Schur complement of J^T J.

    ``refine_intrinsics``: pinhole reprojection errors of ``tracks.pixels`` instead
    (maximum likelihood under pixel noise), with fx, fy, cx, cy of each camera free
    as well: the cameras tied to the robot pin the intrinsics down, so an error in the
    model's K no longer biases X.  Lens distortion stays as the model had it (none).
    """
    start = time.perf_counter()
    unit = float(np.median(np.linalg.norm(data.t_b, axis=1))) or 1.0
    x0 = np.asarray(cam_from_gripper, float)
    r0, t0 = x0[:3, :3], x0[:3, 3] / unit
    gripper_from_base = np.linalg.inv(np.asarray(data.base_from_gripper, float))
    g_rot, g_t = gripper_from_base[:, :3, :3], gripper_from_base[:, :3, 3] / unit

    pose, point, bearing = np.asarray(tracks.pose), np.asarray(tracks.point), np.asarray(tracks.bearing, float)
    if refine_intrinsics and (tracks.pixels is None or tracks.K is None):
        raise AutocalError("refining the intrinsics needs the pixels and K of the tracks")
    pixels = None if tracks.pixels is None else np.asarray(tracks.pixels, float)
    # Only points seen from two poses or more.
    _, point, counts = np.unique(point, return_inverse=True, return_counts=True)
    seen = counts[point] >= 2
    pose, bearing = pose[seen], bearing[seen]
    pixels = None if pixels is None else pixels[seen]
    ids, point = np.unique(point[seen], return_inverse=True)
    base_from_cam_rot = np.einsum("kji,jl->kil", g_rot, r0.T)  # R_G^T R_X^T
    centers = -np.einsum("kij,kj->ki", base_from_cam_rot, t0[None] + np.einsum("ij,kj->ki", r0, g_t))
    points, parallax = triangulate_rays(centers[pose], np.einsum("kij,kj->ki", base_from_cam_rot[pose], bearing), point, len(ids))
    cam = np.einsum("ij,kj->ki", r0, np.einsum("kij,kj->ki", g_rot[pose], points[point]) + g_t[pose]) + t0
    in_front = np.ones(len(ids), bool)
    np.logical_and.at(in_front, point, np.sum(cam * bearing, axis=1) > 0)
    good = (parallax > MIN_TRIANGULATION_EIGENVALUE) & in_front
    keep = good[point]
    pose, point, bearing = pose[keep], point[keep], bearing[keep]
    survivors, point = np.unique(point, return_inverse=True)
    points = points[survivors]
    if len(points) < 3:
        raise AutocalError(f"only {len(points)} scene point(s) can be triangulated from two poses or more: no bundle refinement")
    if refine_intrinsics:
        pose_K = np.asarray(tracks.K, float)
        cameras, camera_of_pose = np.unique(np.round(pose_K.reshape(len(pose_K), 9), 9), axis=0, return_inverse=True)
        camera_K = cameras.reshape(-1, 3, 3)
        intrinsics = camera_K[:, [0, 1, 0, 1], [0, 1, 2, 2]].ravel()  # fx, fy, cx, cy per camera
        errors = _PixelErrors(pixels[keep], camera_of_pose.ravel()[pose], len(camera_K), float(np.median(camera_K[:, 0, 0])))
    else:
        intrinsics, errors = np.zeros(0), _BearingErrors(bearing)
    rotation, t_x, intrinsics, points, final, schur, iterations, converged = _bundle_lm(
        r0, t0, intrinsics, g_rot[pose], g_t[pose], point, errors, points, max_iterations
    )
    t_prime = -rotation.T @ t_x
    noise = float(np.sqrt(np.sum(final**2) / max(final.size - len(schur) - points.size, 1)))
    try:
        covariance = noise**2 * np.linalg.inv(schur)
        rotation_std = float(np.degrees(np.sqrt(max(np.trace(covariance[:3, :3]), 0.0) / 3)))
        translation_std = float(unit * np.sqrt(max(np.trace(covariance[3:6, 3:6]), 0.0)))
    except np.linalg.LinAlgError:
        rotation_std = translation_std = float("inf")
    residual_linf, chirality_ok = residual_and_chirality(epipolar_terms(
        rotation, t_prime, np.asarray(data.rotation_b, float), np.asarray(data.t_b, float) / unit,
        np.asarray(data.u, float), np.asarray(data.v, float), np.asarray(data.motion)))
    base_from_gripper = np.asarray(data.base_from_gripper, float)
    centers = base_from_gripper[:, :3, 3] + np.einsum("kij,j->ki", base_from_gripper[:, :3, :3], -rotation.T @ t_x * unit)
    result = RefinedResult(
        cam_from_gripper=transform_from(rotation, t_x * unit),
        residual="bundle_intrinsics" if refine_intrinsics else "bundle",
        residual_linf_rad=residual_linf,
        residual_rms_rad=float(np.sqrt(np.mean(final**2))),
        noise_rad=noise,
        rotation_std_deg=rotation_std,
        translation_std=translation_std,
        chirality_ok=chirality_ok,
        iterations=iterations,
        seconds=time.perf_counter() - start,
        converged=converged,
        intrinsics=intrinsics.reshape(-1, 4) if refine_intrinsics else None,
        cost=float(np.sum(final**2)),
        model_scale=model_scale_from_centers(data.cam_from_world, centers),
    )
    logger.info(
        "bundle refinement: %d points, %d observations, rms %.3g rad, rotation 1-sigma %.3g deg, translation 1-sigma "
        "%.3g, %.2f s", len(points), len(pose), result.residual_rms_rad, rotation_std, translation_std, result.seconds,
    )
    return result


def _skew_rows(m: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rows m (K, 2, 3) times -[v]_x for v (K, 3): m (-[v]_x) = v x m, row by row."""
    return np.cross(v[:, None, :], m)


class _BearingErrors:
    """Tangent-plane bearing errors (:func:`bearing_residuals`); no intrinsics."""

    num_intrinsics = 0

    def __init__(self, bearing: np.ndarray) -> None:
        self.bearing, self.basis = bearing, tangent_bases(bearing)

    def residuals(self, cam: np.ndarray, intrinsics: np.ndarray) -> np.ndarray:
        return bearing_residuals(cam, self.bearing, self.basis)

    def jacobians(self, cam: np.ndarray, intrinsics: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """d r / d cam = (B^T - r b^T) / (b . cam), and an empty intrinsics block."""
        depth = np.maximum(np.sum(cam * self.bearing, axis=1), MIN_DEPTH_COSINE * np.linalg.norm(cam, axis=1))
        m = (np.transpose(self.basis, (0, 2, 1)) - r[:, :, None] * self.bearing[:, None, :]) / depth[:, None, None]
        return m, np.zeros((len(cam), 2, 0))


class _PixelErrors:
    """Pinhole reprojection errors (fx X/Z + cx - x, fy Y/Z + cy - y) / f0 with (fx, fy, cx, cy) per camera.

    Divided by the initial focal length f0 so that they read as radians near the axis.
    """

    def __init__(self, pixels: np.ndarray, camera: np.ndarray, num_cameras: int, f0: float) -> None:
        self.pixels, self.camera, self.f0 = pixels, camera, f0
        self.num_intrinsics = 4 * num_cameras

    def residuals(self, cam: np.ndarray, intrinsics: np.ndarray) -> np.ndarray:
        k = intrinsics.reshape(-1, 4)[self.camera]
        z = np.where(cam[:, 2] > 0, cam[:, 2], np.nan)  # behind the camera: no projection
        projected = k[:, :2] * cam[:, :2] / z[:, None] + k[:, 2:]
        return np.nan_to_num((projected - self.pixels) / self.f0, nan=1.0)

    def jacobians(self, cam: np.ndarray, intrinsics: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        k = intrinsics.reshape(-1, 4)[self.camera]
        z = np.maximum(cam[:, 2], 1e-12)
        m = np.zeros((len(cam), 2, 3))
        m[:, 0, 0], m[:, 1, 1] = k[:, 0] / z, k[:, 1] / z
        m[:, :, 2] = -k[:, :2] * cam[:, :2] / z[:, None] ** 2
        jk = np.zeros((len(cam), 2, self.num_intrinsics))
        rows = np.arange(len(cam))
        base = 4 * self.camera
        jk[rows, 0, base] = cam[:, 0] / z
        jk[rows, 1, base + 1] = cam[:, 1] / z
        jk[rows, 0, base + 2] = 1.0
        jk[rows, 1, base + 3] = 1.0
        return m / self.f0, jk / self.f0


def _bundle_lm(
    rotation: np.ndarray,
    t_x: np.ndarray,
    intrinsics: np.ndarray,
    g_rot: np.ndarray,
    g_t: np.ndarray,
    point: np.ndarray,
    errors,
    points: np.ndarray,
    max_iterations: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, int, bool]:
    """Levenberg-Marquardt on (R_X, t_X, intrinsics, points) of :func:`bundle_refine_hand_eye`; per
    observation k, p_cam = R_X (G_k P + g_k) + t_X and r_k = errors.residuals(p_cam).

    Analytic Jacobian: d p_cam = -[R_X q]_x delta + d t_X + R_X G_k d P (R_X = exp([delta]_x) R_X),
    chained with ``errors.jacobians``.  The 3x3 point blocks are eliminated (Schur
    complement) so each step solves a small system in (delta, t_X, intrinsics).
    Returns R_X, t_X, intrinsics, points, the residuals, the undamped Schur complement
    at the solution, iterations and convergence.
    """
    num_points = len(points)
    num_global = 6 + errors.num_intrinsics

    def evaluate(rot, t, intr, pts):
        q = np.einsum("kij,kj->ki", g_rot, pts[point]) + g_t
        return q, errors.residuals(q @ rot.T + t, intr)

    def normal_equations(rot, t, intr, q, r):
        rq = q @ rot.T
        m, jk = errors.jacobians(rq + t, intr, r)
        jx = np.concatenate([_skew_rows(m, rq), m, jk], axis=2)  # (K, 2, num_global)
        jp = m @ (rot[None] @ g_rot)  # (K, 2, 3)
        h_pp = np.zeros((num_points, 3, 3))
        h_xp = np.zeros((num_points, num_global, 3))
        g_p = np.zeros((num_points, 3))
        np.add.at(h_pp, point, np.einsum("kai,kaj->kij", jp, jp))
        np.add.at(h_xp, point, np.einsum("kai,kaj->kij", jx, jp))
        np.add.at(g_p, point, np.einsum("kai,ka->ki", jp, r))
        return np.einsum("kai,kaj->ij", jx, jx), np.einsum("kai,ka->i", jx, r), h_pp, h_xp, g_p

    def schur(h_xx, h_pp, h_xp):
        inv_pp = np.linalg.inv(h_pp)
        return h_xx - np.einsum("pia,pab,pjb->ij", h_xp, inv_pp, h_xp), inv_pp

    q, r = evaluate(rotation, t_x, intrinsics, points)
    cost = float(np.sum(r**2))
    damping, converged, iterations = 1e-4, False, 0
    for iterations in range(1, max_iterations + 1):
        h_xx, g_x, h_pp, h_xp, g_p = normal_equations(rotation, t_x, intrinsics, q, r)
        while True:
            damped_pp = h_pp + damping * np.einsum("pii,ij->pij", h_pp, np.eye(3)) + 1e-18 * np.eye(3)
            s_damped, inv_pp = schur(h_xx + damping * np.diag(np.diag(h_xx)), damped_pp, h_xp)
            rhs = g_x - np.einsum("pia,pab,pb->i", h_xp, inv_pp, g_p)
            dx = -np.linalg.solve(s_damped, rhs)
            dp = -np.einsum("pab,pb->pa", inv_pp, g_p + np.einsum("pia,i->pa", h_xp, dx))
            trial = (rotation_from_vector(dx[:3]) @ rotation, t_x + dx[3:6], intrinsics + dx[6:], points + dp)
            new_q, new_r = evaluate(*trial)
            new_cost = float(np.sum(new_r**2))
            if new_cost < cost or damping > 1e10:
                break
            damping *= 10
        if new_cost >= cost:
            converged = True  # no descent left at any damping: a minimum to working precision
            break
        gain = cost - new_cost
        (rotation, t_x, intrinsics, points), q, r, cost = trial, new_q, new_r, new_cost
        damping = max(damping / 10, 1e-12)
        if gain <= 1e-12 * cost:
            converged = True
            break
    h_xx, _, h_pp, h_xp, _ = normal_equations(rotation, t_x, intrinsics, q, r)
    return rotation, t_x, intrinsics, points, r.ravel(), schur(h_xx, h_pp, h_xp)[0], iterations, converged
