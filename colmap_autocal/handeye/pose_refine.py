"""Hand-eye from the model's absolute poses, robust to robot pose errors: base_from_gripper_k = Z M_k(s) X.

The bundle of refine.py ties every camera to the robot (cam_k_from_base = X gripper_k_from_base):
it is the maximum-likelihood X when the robot's poses are exact.  A real arm's poses are not
(kinematic errors of 0.2-1 degree and a few mm, issue 10): tied cameras must then absorb them,
and the few worst poses drag X by degrees.  The model's own camera poses, fixed by all its
tracks, are far more accurate than that, so this module fits X to them instead, pose by pose:

    base_from_gripper_k ~ Z M_k(s) X,   M_k(s) = model_from_cam_k with its translation times s,

unknowns X = cam_from_gripper, Z = base_from_model (rigid) and the model's scale s (robot units
per model unit), residuals the rotation vector and the translation of
gripper_k_from_base Z M_k(s) X (the robot pose error of pose k, in the gripper frame), weighted by
the rotation and translation noise estimated from the fit itself (two variance components).
This is the "AX = ZB" form of hand-eye calibration (Zhuang et al. 1994; Dornaika and Horaud 1998)
as least squares over all poses: every pose enters once, no motion is chosen, and the scale is
solved jointly with t_X through the absolute poses.

:func:`robot_consistency` is the test that decides which estimate the data support: a nested
F-test of the tracks' fit with the cameras tied to the robot against the model's free cameras.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass

import numpy as np
import scipy.stats
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation
from threadpoolctl import threadpool_limits

from colmap_autocal.handeye.geometry import epipolar_terms, residual_and_chirality, rotation_from_vector, transform_from
from colmap_autocal.handeye.motions import HandEyeData
from colmap_autocal.handeye.refine import (
    RefinedResult,
    Tracks,
    bearing_residuals,
    model_scale_from_centers,
    tangent_bases,
    triangulate_rays,
)

logger = logging.getLogger(__name__)

VARIANCE_ROUNDS = 4  # re-weightings of the two variance components (rotation, translation); converged in 2-3
# Level of the robot-consistency test: one exact robot log in a thousand is taken for an inaccurate one
# (the level of the upgrade's fit test, checks.py FIT_TEST_LEVEL).
ROBOT_TEST_LEVEL = 1e-3
# And the misfit must matter: an excess RMS of half the noise (the tied RMS 12 % above the free one), the
# upgrade fit check's MATERIAL_MISFIT.  With 10^4 observations the F-test alone flags the few-percent
# differences of residual conventions (pixels in the model's BA, bearings here) that move X by nothing.
MATERIAL_MISFIT = 0.5
# A tied bearing RMS below this is zero to rounding (noise-free data): 1e-6 px at f = 1000 px, the upgrade
# checks' NUMERICAL_RMS_PIXELS; ratios of such residuals are rounding, not robot errors.
NUMERICAL_RMS_RAD = 1e-9


def _log(rotations: np.ndarray) -> np.ndarray:
    return Rotation.from_matrix(rotations).as_rotvec()


def _model_from_cam(cam_from_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) of model_from_cam_k for poses (N, 3, 4): R_k^T and -R_k^T t_k (model units)."""
    r = np.transpose(cam_from_world[:, :, :3], (0, 2, 1))
    return r, -np.einsum("kij,kj->ki", r, cam_from_world[:, :, 3])


def pose_residuals(x: np.ndarray, g_inv: np.ndarray, m_rot: np.ndarray, m_t: np.ndarray, unit: float) -> np.ndarray:
    """(N, 6) rotation vector (rad) and translation (units of ``unit``) of gripper_k_from_base Z M_k(s) X.

    ``x`` = (rotation vector of R_X, t_X / unit, rotation vector of R_Z, t_Z / unit, log s).
    """
    r_x, t_x = rotation_from_vector(x[:3]), x[3:6] * unit
    r_z, t_z, s = rotation_from_vector(x[6:9]), x[9:12] * unit, math.exp(x[12])
    rot = np.einsum("ij,kjl,lm->kim", r_z, m_rot, r_x)  # R_Z R_M R_X
    t = np.einsum("ij,kjl,l->ki", r_z, m_rot, t_x) + s * m_t @ r_z.T + t_z  # R_Z (R_M t_X + s t_M) + t_Z
    d_rot = np.einsum("kij,kjl->kil", g_inv[:, :3, :3], rot)
    d_t = np.einsum("kij,kj->ki", g_inv[:, :3, :3], t) + g_inv[:, :3, 3]
    return np.column_stack([_log(d_rot), d_t / unit])


@dataclass(frozen=True)
class PoseFit:
    """The absolute-pose least squares: X, the model's scale, and the robot's pose noise it implies."""

    refined: RefinedResult  # X with its 1-sigma figures (residual "poses")
    model_scale: float  # s, robot units per model unit
    rotation_noise_deg: float  # RMS robot pose error per axis, as fitted
    translation_noise: float  # RMS robot pose error per axis, robot units


def pose_refine_hand_eye(data: HandEyeData, cam_from_gripper: np.ndarray, model_scale: float) -> PoseFit:
    """Least squares of the robot pose errors of base_from_gripper_k ~ Z M_k(s) X (module docstring), from X, s.

    Z starts at the mean of G_k X^-1 M_k(s)^-1 over the poses; the rotation and translation
    weights are re-estimated VARIANCE_ROUNDS times from the residuals (each component's
    RMS, corrected by the degrees of freedom 6N / (6N - 13)).
    """
    start = time.perf_counter()
    unit = float(np.median(np.linalg.norm(data.t_b, axis=1))) or 1.0
    g = np.asarray(data.base_from_gripper, float)
    g_inv = np.linalg.inv(g)
    m_rot, m_t = _model_from_cam(np.asarray(data.cam_from_world, float))
    x0 = np.asarray(cam_from_gripper, float)
    # Z_k = G_k X^-1 M_k^-1: rotation R_G R_X^T R_M^T, translation t_G - R_Z_k (R_M t_X^-1 + s t_M) ...
    x_inv = np.linalg.inv(x0)
    z_rot = np.einsum("kij,jl,kml->kim", g[:, :3, :3], x_inv[:3, :3], m_rot)
    z_mean = Rotation.from_matrix(z_rot).mean().as_matrix()
    t_cam = np.einsum("kij,j->ki", g[:, :3, :3], x_inv[:3, 3]) + g[:, :3, 3]  # base position of each camera
    z_t = np.mean(t_cam - model_scale * m_t @ z_mean.T, axis=0)
    x = np.concatenate([_log(x0[:3, :3][None])[0], x0[:3, 3] / unit, _log(z_mean[None])[0], z_t / unit,
                        [math.log(model_scale)]])
    n = len(g)
    weights = np.ones(6)
    correction = math.sqrt(6 * n / max(6 * n - 13, 1))
    for _ in range(VARIANCE_ROUNDS):
        solution = least_squares(lambda p: (pose_residuals(p, g_inv, m_rot, m_t, unit) * weights).ravel(), x,
                                 method="lm", xtol=1e-14, ftol=1e-14, gtol=1e-14, max_nfev=2000)
        x = solution.x
        r = pose_residuals(x, g_inv, m_rot, m_t, unit)
        rot_rms = max(float(np.sqrt(np.mean(r[:, :3] ** 2))) * correction, 1e-12)
        t_rms = max(float(np.sqrt(np.mean(r[:, 3:] ** 2))) * correction, 1e-12)
        weights = np.repeat([1 / rot_rms, 1 / t_rms], 3)
    r_x, t_x = rotation_from_vector(x[:3]), x[3:6] * unit
    jac = solution.jac
    try:
        covariance = np.linalg.inv(jac.T @ jac)  # the weights make the residuals unit-variance
        rotation_std = float(np.degrees(np.sqrt(max(np.trace(covariance[:3, :3]), 0.0) / 3)))
        translation_std = float(unit * np.sqrt(max(np.trace(covariance[3:6, 3:6]), 0.0)))
    except np.linalg.LinAlgError:
        rotation_std = translation_std = math.inf
    terms = epipolar_terms(r_x, -r_x.T @ t_x / unit, np.asarray(data.rotation_b, float), np.asarray(data.t_b, float) / unit,
                           np.asarray(data.u, float), np.asarray(data.v, float), np.asarray(data.motion))
    residual_linf, chirality_ok = residual_and_chirality(terms)
    weighted = pose_residuals(x, g_inv, m_rot, m_t, unit) * weights
    refined = RefinedResult(
        cam_from_gripper=transform_from(r_x, t_x),
        residual="poses",
        residual_linf_rad=residual_linf,
        residual_rms_rad=rot_rms / correction,
        noise_rad=rot_rms,
        rotation_std_deg=rotation_std,
        translation_std=translation_std,
        chirality_ok=chirality_ok,
        iterations=int(solution.nfev),
        seconds=time.perf_counter() - start,
        converged=bool(solution.success) and bool(np.all(np.isfinite(weighted))),
    )
    logger.info("pose refinement: robot pose noise %.3g deg / %.3g units per axis, scale %.6g, 1-sigma %.3g deg / %.3g",
                math.degrees(rot_rms), t_rms * unit, math.exp(x[12]), rotation_std, translation_std)
    return PoseFit(refined, math.exp(x[12]), math.degrees(rot_rms), t_rms * unit)


@dataclass(frozen=True)
class RobotConsistency:
    """The nested F-test of the tracks' fit with cameras tied to the robot against the model's free cameras."""

    statistic: float  # F
    p_value: float
    rms_tied_rad: float  # bearing RMS with cam_k = X gripper_k_from_base
    rms_free_rad: float  # bearing RMS with the model's cameras
    consistent: bool  # p_value >= ROBOT_TEST_LEVEL or a misfit below MATERIAL_MISFIT: the robot's poses are fine


def _track_rss(rotations: np.ndarray, centers: np.ndarray, tracks: Tracks) -> tuple[float, int, int]:
    """(RSS of the bearing errors, residual count, points) after triangulating every track with these cameras."""
    pose, bearing = np.asarray(tracks.pose), np.asarray(tracks.bearing, float)
    _, point, counts = np.unique(np.asarray(tracks.point), return_inverse=True, return_counts=True)
    seen = counts[point] >= 2
    pose, bearing = pose[seen], bearing[seen]
    _, point = np.unique(point[seen], return_inverse=True)
    world_dirs = np.einsum("kji,kj->ki", rotations[pose], bearing)  # R_k^T b
    points, _ = triangulate_rays(centers[pose], world_dirs, point, int(point.max()) + 1)
    cam = np.einsum("kij,kj->ki", rotations[pose], points[point] - centers[pose])
    r = bearing_residuals(cam, bearing, tangent_bases(bearing))
    return float(np.sum(r**2)), r.size, int(point.max()) + 1


def robot_consistency(data: HandEyeData, tracks: Tracks, cam_from_gripper: np.ndarray) -> RobotConsistency:
    """Are the robot's poses as accurate as the tracks?  F = ((RSS_tied - RSS_free) / (6N - 13)) / (RSS_free / dof).

    Free: the model's N cameras (6N - 7 pose parameters beyond the similarity gauge); tied: cam_k =
    X gripper_k_from_base (6 parameters); the points are triangulated for each (3 per point in both,
    so they cancel from the difference).  RSS_tied is at ``cam_from_gripper`` (the bundle's X):
    the nested test of the upgrade's fit check (checks.py), at ROBOT_TEST_LEVEL, and, as there, only a
    material misfit (RSS_tied >= (1 + MATERIAL_MISFIT^2) RSS_free) counts.
    """
    free_rot = np.asarray(data.cam_from_world, float)[:, :, :3]
    free_centers = -np.einsum("kji,kj->ki", free_rot, np.asarray(data.cam_from_world, float)[:, :, 3])
    cam_from_base = np.einsum("ij,kjl->kil", np.asarray(cam_from_gripper, float),
                              np.linalg.inv(np.asarray(data.base_from_gripper, float)))
    tied_rot = cam_from_base[:, :3, :3]
    tied_centers = -np.einsum("kji,kj->ki", tied_rot, cam_from_base[:, :3, 3])
    rss_free, count, points = _track_rss(free_rot, free_centers, tracks)
    rss_tied, _, _ = _track_rss(tied_rot, tied_centers, tracks)
    n = len(free_rot)
    dof_difference, dof_free = max(6 * n - 13, 1), max(count - (6 * n - 7) - 3 * points, 1)
    statistic = max(rss_tied - rss_free, 0.0) / dof_difference / max(rss_free / dof_free, 1e-300)
    p_value = float(scipy.stats.f.sf(statistic, dof_difference, dof_free))
    material = rss_tied - rss_free >= MATERIAL_MISFIT**2 * rss_free and math.sqrt(rss_tied / count) > NUMERICAL_RMS_RAD
    result = RobotConsistency(statistic, p_value, math.sqrt(rss_tied / count), math.sqrt(rss_free / count),
                              p_value >= ROBOT_TEST_LEVEL or not material)
    logger.info("robot consistency: bearing RMS %.3g rad tied to the robot, %.3g with the model's cameras, F %.3g, p %.3g",
                result.rms_tied_rad, result.rms_free_rad, statistic, p_value)
    return result


# Points of the bundle with robot errors, a seeded random subset beyond: it runs only when the robot's errors
# dominate the cameras' (robot check), and 300 points fix each camera far better than a robot pose error
# (the dense Jacobian of 1,500 points and 14 poses would take gigabytes).
MAX_POINTS = 300
EM_ROUNDS = 3  # re-estimations of the robot's pose noise in :func:`bundle_with_robot_errors` (it settles in 2-3)


@threadpool_limits.wrap(limits=1, user_api="blas")  # small dense products: threads only contend
def bundle_with_robot_errors(
    data: HandEyeData, tracks: Tracks, cam_from_gripper: np.ndarray, bearing_noise: float,
    rotation_noise_rad: float, translation_noise: float, *, em_rounds: int = EM_ROUNDS,
) -> tuple[RefinedResult, float, float]:
    """Maximum likelihood X under pixel noise and robot pose noise: the bundle with each robot pose corrected.

    Cameras cam_k_from_base = X (G_k Exp(e_k))^-1, unknowns X, the points (base frame) and the
    corrections e_k (rotation vector, translation in the gripper frame) of each robot pose;
    residuals the bearing errors / ``bearing_noise`` and e_k / (rotation, translation noise).
    At most MAX_POINTS tracks (seeded random subset, the same for every start).  The robot's noise is
    re-estimated ``em_rounds`` - 1 times after the first fit (1: the given noise, so that the costs of several
    starts compare) (sigma^2 = (|e|^2 + trace Cov e) / 3N per component, the EM update of a variance component).
    Central-difference Jacobian by column groups (points and pose corrections touch disjoint rows:
    15 pairs of evaluations), Levenberg-Marquardt.
    Returns (X, rotation noise in rad, translation noise in robot units).
    """
    start = time.perf_counter()
    unit = float(np.median(np.linalg.norm(data.t_b, axis=1))) or 1.0
    g = np.asarray(data.base_from_gripper, float).copy()
    g[:, :3, 3] /= unit
    pose_all, bearing_all = np.asarray(tracks.pose), np.asarray(tracks.bearing, float)
    x0 = np.asarray(cam_from_gripper, float)
    r0, t0 = x0[:3, :3], x0[:3, 3] / unit
    cam_from_base = np.einsum("ij,kjl->kil", transform_from(r0, t0), np.linalg.inv(g))
    rot, centers = cam_from_base[:, :3, :3], -np.einsum("kji,kj->ki", cam_from_base[:, :3, :3], cam_from_base[:, :3, 3])
    _, point, counts = np.unique(np.asarray(tracks.point), return_inverse=True, return_counts=True)
    seen = counts[point] >= 2
    pose, bearing = pose_all[seen], bearing_all[seen]
    _, point = np.unique(point[seen], return_inverse=True)
    if point.max() + 1 > MAX_POINTS:
        chosen = np.random.default_rng(0).choice(point.max() + 1, size=MAX_POINTS, replace=False)
        keep = np.isin(point, chosen)
        pose, bearing = pose[keep], bearing[keep]
        _, point = np.unique(point[keep], return_inverse=True)
    n_points, n_poses = int(point.max()) + 1, len(g)
    points, _ = triangulate_rays(centers[pose], np.einsum("kji,kj->ki", rot[pose], bearing), point, n_points)
    basis = tangent_bases(bearing)
    sigmas = np.array([rotation_noise_rad, translation_noise / unit])

    def unpack(p):
        return p[:6], p[6:6 + 3 * n_points].reshape(-1, 3), p[6 + 3 * n_points:].reshape(n_poses, 6)

    def residuals(p):
        xp, pts, e = unpack(p)
        r_x, t_x = rotation_from_vector(xp[:3]) @ r0, t0 + xp[3:]
        e_rot = Rotation.from_rotvec(e[:, :3]).as_matrix()
        g_rot = np.einsum("kij,kjl->kil", g[:, :3, :3], e_rot)  # G Exp(e): rotation R_G R_e,
        g_t = np.einsum("kij,kj->ki", g[:, :3, :3], e[:, 3:]) + g[:, :3, 3]  # translation R_G t_e + t_G
        local = np.einsum("kji,kj->ki", g_rot[pose], pts[point] - g_t[pose])  # gripper_k_from_base P
        cam = local @ r_x.T + t_x
        obs = bearing_residuals(cam, bearing, basis) / bearing_noise
        return np.concatenate([obs.ravel(), (e / np.repeat(sigmas, 3)).ravel()])

    n_obs = len(pose)
    n_params = 6 + 3 * n_points + 6 * n_poses
    # Column groups whose columns touch disjoint rows (central differences per group, not per column):
    # each coordinate of X alone, coordinate c of all points at once, coordinate c of all pose corrections.
    groups = [np.array([c]) for c in range(6)]
    groups += [6 + 3 * np.arange(n_points) + c for c in range(3)]
    groups += [6 + 3 * n_points + 6 * np.arange(n_poses) + c for c in range(6)]
    row_point = np.concatenate([np.repeat(point, 2), np.full(6 * n_poses, -1)])
    row_pose = np.concatenate([np.repeat(pose, 2), np.repeat(np.arange(n_poses), 6)])
    def jacobian(p):
        jac = np.zeros((2 * n_obs + 6 * n_poses, n_params))
        step = 1e-6
        for group in groups:
            delta = np.zeros(n_params)
            delta[group] = step
            diff = (residuals(p + delta) - residuals(p - delta)) / (2 * step)
            first = group[0]
            if first < 6:
                jac[:, first] = diff
            elif first < 6 + 3 * n_points:
                rows = np.flatnonzero(row_point >= 0)
                jac[rows, 6 + 3 * row_point[rows] + (first - 6)] = diff[rows]
            else:
                c = (first - 6 - 3 * n_points) % 6
                rows = np.arange(2 * n_obs)
                jac[rows, 6 + 3 * n_points + 6 * row_pose[rows] + c] = diff[rows]
                prior = 2 * n_obs + 6 * np.arange(n_poses) + c
                jac[prior, 6 + 3 * n_points + 6 * np.arange(n_poses) + c] = diff[prior]
        return jac

    p = np.concatenate([np.zeros(6), points.ravel(), np.zeros(6 * n_poses)])
    covariance = None
    for _ in range(max(em_rounds, 1)):
        if covariance is not None:  # the EM update of the two variance components, from the previous fit
            e = unpack(p)[2]
            cov_e = np.diag(covariance)[6 + 3 * n_points:].reshape(n_poses, 6)
            sigmas = np.sqrt(np.array([np.sum(e[:, :3] ** 2 + cov_e[:, :3]),
                                       np.sum(e[:, 3:] ** 2 + cov_e[:, 3:])]) / (3 * n_poses))
            sigmas = np.maximum(sigmas, 1e-9)
        solution = least_squares(residuals, p, jac=jacobian, method="lm", xtol=1e-12, ftol=1e-12, gtol=1e-12,
                                 max_nfev=200)
        p = solution.x
        jac = solution.jac
        normal = jac.T @ jac
        covariance = np.linalg.inv(normal + 1e-12 * np.trace(normal) / len(normal) * np.eye(len(normal)))
    xp, _, e = unpack(p)
    r_x, t_x = rotation_from_vector(xp[:3]) @ r0, (t0 + xp[3:]) * unit
    terms = epipolar_terms(r_x, -r_x.T @ t_x / unit, np.asarray(data.rotation_b, float), np.asarray(data.t_b, float) / unit,
                           np.asarray(data.u, float), np.asarray(data.v, float), np.asarray(data.motion))
    residual_linf, chirality_ok = residual_and_chirality(terms)
    final = solution.fun[:2 * n_obs] * bearing_noise
    corrected_rot = np.einsum("kij,kjl->kil", g[:, :3, :3], Rotation.from_rotvec(e[:, :3]).as_matrix())
    corrected_t = np.einsum("kij,kj->ki", g[:, :3, :3], e[:, 3:]) + g[:, :3, 3]
    centers = (corrected_t + np.einsum("kij,j->ki", corrected_rot, -r_x.T @ t_x / unit)) * unit
    refined = RefinedResult(
        cam_from_gripper=transform_from(r_x, t_x),
        residual="bundle_robot_errors",
        residual_linf_rad=residual_linf,
        residual_rms_rad=float(np.sqrt(np.mean(final**2))),
        noise_rad=bearing_noise,
        rotation_std_deg=float(np.degrees(np.sqrt(max(np.trace(covariance[:3, :3]), 0.0) / 3))),
        translation_std=float(unit * np.sqrt(max(np.trace(covariance[3:6, 3:6]), 0.0))),
        chirality_ok=chirality_ok,
        iterations=int(solution.nfev),
        seconds=time.perf_counter() - start,
        converged=bool(solution.success),
        cost=float(np.sum(solution.fun**2)),
        model_scale=model_scale_from_centers(data.cam_from_world, centers),
    )
    logger.info("bundle with robot pose errors: robot noise %.3g deg / %.3g units per axis, %.2f s",
                math.degrees(sigmas[0]), sigmas[1] * unit, refined.seconds)
    return refined, float(sigmas[0]), float(sigmas[1] * unit)
