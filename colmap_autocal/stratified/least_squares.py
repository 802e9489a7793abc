"""The ranges' free fit, continued from the held fit by Gauss-Newton, and the covariance of K, in numpy.

The ranges (stratified/ranges.py) need three things of the metric least-squares fit of the
tracks: the RSS with the written K held (pycolmap's bundle adjustment of poses and points,
``ranges.held_fit``), the fit with the intrinsics free (its K and RSS), and the covariance of
that K.  From the held fit the free one is a small move of K (the certified K is within a few
sigma of the fitted one on data that fix K), so instead of a second pycolmap adjustment and
pycolmap's covariance estimator (which inverts the whole pose block, 6 m unknowns, for 3-4
intrinsics) this module takes Gauss-Newton steps whose one factorization gives both.

Residual of observation k: pix(K_g, R_i X_j + t_i) - xy_k, PINHOLE (fx x/z + cx, fy y/z + cy;
square pixels: fx = fy = f).  Unknowns: per image a left rotation increment w (R <- exp([w]x) R)
and t, per point X, per camera (f, cx, cy) or (fx, fy, cx, cy).  The normal equations over
(poses, points, intrinsics) with the 3x3 point blocks eliminated (Triggs et al. 2000, Sect. 6.1;
the camera-pair blocks of projective/schur.py, 6x6 here) leave the reduced system S over poses
and intrinsics.  The similarity gauge (7) is fixed by dropping the first pose and one
translation coordinate (the largest of the scale direction), which changes nothing gauge
invariant (K, the RSS, the marginal covariance of K).  One factorization of S gives

- the Gauss-Newton step d = -H^-1 g (g = J^T r), whose predicted decrease of the RSS,
  g^T H^-1 g, over the noise variance is the chi^2 distance of the quadratic model's minimum:
  the fit has converged when it is below the resolution the ranges ask (FIT_CHI2_RESOLUTION
  of ranges.py, the same that stopped pycolmap's free fit), and the K reported is then the
  current one, with its actual RSS;
- (S^-1)_KK, the marginal covariance of the intrinsics for a unit noise (the first-order
  covariance pycolmap's estimator gives, stratified/uncertainty.py, scaled the same way by
  sigma^2 = RSS / (2 k - p), p = 6 m + 3 n + intrinsics - 7).

When a step does not lower the RSS, an observation lies behind its camera, or the fit has not
converged after MAX_STEPS, :func:`continued_free_fit` returns None and the caller runs
pycolmap's free fit instead (the former path, which handles those cases as before).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np
import pycolmap
import scipy.sparse
from scipy.spatial.transform import Rotation
from threadpoolctl import threadpool_limits

from colmap_autocal.io.model import Observations
from colmap_autocal.projective.schur import CameraPairs, factorize_reduced, group_by, sum_by, sum_rows
from colmap_autocal.stratified.camera_model import BundleAdjustment
from colmap_autocal.stratified.uncertainty import GAUGE_DOF, POSE_DOF, CameraAdjustment

logger = logging.getLogger(__name__)

# Intrinsic unknowns per camera and the pycolmap model of each camera model of the fit.
INTRINSICS = {"square": 3, "free": 4}
PYCOLMAP_MODELS = {"square": "SIMPLE_PINHOLE", "free": "PINHOLE"}
# Gauss-Newton steps before giving up to pycolmap's free fit.  From the held fit two steps reach
# the chi^2 resolution on the orbits of bench/bench_scale.py (quadratic convergence: 24, 6.4,
# then 1e-7 chi^2 left); weak scenes whose certified K is 2-25 % off take 3-7 with halved
# steps, or do not converge (15 px noise), and go to pycolmap.
MAX_STEPS = 8
# Halvings of a Gauss-Newton step that does not lower the RSS before giving up (_descent).
HALVINGS = 4
# Two steps in a row after which the predicted decrease stays above this fraction of the one
# before give up too: the steps are then mostly wasted (ill-conditioned directions) and
# pycolmap's trust region gets there sooner.  Measured, predicted chi^2 decreases: the orbits of
# bench/bench_scale.py 24 -> 6.4 -> 1e-7 (50 images) and 126 -> 84 -> 6e-6 (100: one slow step,
# then converged); the castle photos' near-critical walk 960 -> 238 -> 159 -> 128 -> 107 ...,
# ten steps for a tenth of the way (given up after three).
SLOW = 0.5


@dataclass(frozen=True)
class Tracks:
    """The observations of a metric model sorted by (image, point), with the index structure of the normal equations."""

    obs_image: np.ndarray  # (k,)
    obs_point: np.ndarray  # (k,)
    obs_xy: np.ndarray  # (k, 2) pixels
    obs_camera: np.ndarray  # (k,) camera index 0..G-1 of each observation's image
    rows: np.ndarray  # (m + 1,) image i's observations at rows[i]:rows[i+1]
    by_point: tuple[np.ndarray, np.ndarray, np.ndarray]  # projective/schur.group_by of obs_point
    free_by_point: tuple[np.ndarray, np.ndarray, np.ndarray]  # the same over the images 1.. (the free poses)
    pairs: CameraPairs  # pose-pair blocks of the images 1..m-1
    num_images: int
    num_points: int
    num_cameras: int

    @staticmethod
    def of(obs_image: np.ndarray, obs_point: np.ndarray, obs_xy: np.ndarray, image_camera: np.ndarray,
           num_points: int, num_cameras: int) -> Tracks:
        """From (k,) images, points, (k, 2) pixels and each image's camera index (m,)."""
        order = np.lexsort((obs_point, obs_image))
        obs_image, obs_point, obs_xy = obs_image[order], obs_point[order], np.asarray(obs_xy, float)[order]
        m = len(image_camera)
        rows = np.searchsorted(obs_image, np.arange(m + 1))
        free = slice(rows[1], None)
        return Tracks(
            obs_image=obs_image, obs_point=obs_point, obs_xy=obs_xy, obs_camera=np.asarray(image_camera)[obs_image],
            rows=rows, by_point=group_by(obs_point, num_points), free_by_point=group_by(obs_point[free], num_points),
            pairs=CameraPairs.of(obs_image[free] - 1, obs_point[free], m - 1, num_points),
            num_images=m, num_points=num_points, num_cameras=num_cameras,
        )


@dataclass(frozen=True)
class PoseState:
    """Poses, points and intrinsics of a metric model: (m, 3, 3), (m, 3), (n, 3), (G, q)."""

    rotations: np.ndarray
    translations: np.ndarray
    points: np.ndarray
    intrinsics: np.ndarray  # (G, 3) f, cx, cy (square) or (G, 4) fx, fy, cx, cy (free)


@dataclass(frozen=True)
class GaussNewton:
    """One linearization: RSS, the least depth, the Gauss-Newton step and the covariance of the intrinsics."""

    rss: float  # pixels^2
    min_depth: float
    decrease: float  # predicted RSS decrease of the step, pixels^2
    step: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]  # d rotation (m, 3), d t (m, 3), d X (n, 3), d K (G, q)
    covariance: np.ndarray  # (G q, G q) of the intrinsics for a unit noise (NaN when S is singular)


def pixel_intrinsics(intrinsics: np.ndarray, model: str) -> np.ndarray:
    """(G, 4) fx, fy, cx, cy of (G, q) intrinsics in ``model``."""
    if model == "square":
        return np.column_stack([intrinsics[:, 0], intrinsics[:, 0], intrinsics[:, 1], intrinsics[:, 2]])
    return np.asarray(intrinsics, float)


def residuals(tracks: Tracks, state: PoseState, model: str) -> tuple[np.ndarray, np.ndarray]:
    """((k, 2) residuals pix - xy in pixels, (k,) depths) of ``state``."""
    cam = np.einsum("kij,kj->ki", state.rotations[tracks.obs_image], state.points[tracks.obs_point])
    cam += state.translations[tracks.obs_image]
    K = pixel_intrinsics(state.intrinsics, model)[tracks.obs_camera]
    z = cam[:, 2]
    return np.stack([K[:, 0] * cam[:, 0] / z + K[:, 2], K[:, 1] * cam[:, 1] / z + K[:, 3]], 1) - tracks.obs_xy, z


def scale_gauge(state: PoseState) -> int:
    """Index among the free poses' unknowns (images 1.., 6 each: w, t) of the translation coordinate dropped for the scale.

    Scaling the scene about the first camera's centre C0 moves t_i along R_i (C0 - C_i); the
    coordinate of largest motion is dropped.
    """
    centre0 = -state.rotations[0].T @ state.translations[0]
    motion = state.translations[1:] + np.einsum("mij,j->mi", state.rotations[1:], centre0)
    image, axis = np.unravel_index(int(np.argmax(np.abs(motion))), motion.shape)
    return POSE_DOF * int(image) + 3 + int(axis)


@threadpool_limits.wrap(limits=1, user_api="blas")
def gauss_newton(tracks: Tracks, state: PoseState, model: str) -> GaussNewton:
    """The linearization of ``state``: its RSS, Gauss-Newton step and covariance of the intrinsics (module docstring)."""
    oi, op = tracks.obs_image, tracks.obs_point
    m, n, (G, q) = tracks.num_images, tracks.num_points, state.intrinsics.shape
    k = len(oi)
    R = state.rotations[oi]
    RX = np.einsum("kij,kj->ki", R, state.points[op])
    cam = RX + state.translations[oi]
    z = cam[:, 2]
    u, v = cam[:, 0] / z, cam[:, 1] / z
    K = pixel_intrinsics(state.intrinsics, model)[tracks.obs_camera]
    r = np.stack([K[:, 0] * u + K[:, 2], K[:, 1] * v + K[:, 3]], 1) - tracks.obs_xy
    D = np.zeros((k, 2, 3))  # d pix / d cam
    D[:, 0, 0], D[:, 0, 2] = K[:, 0] / z, -K[:, 0] * u / z
    D[:, 1, 1], D[:, 1, 2] = K[:, 1] / z, -K[:, 1] * v / z
    # (k, 2, 6): d cam / d w = -[R X]x, whose rows against D are (R X) x D_a; d cam / d t = I
    Jc = np.concatenate([np.cross(RX[:, None, :], D), D], axis=2)
    Jp = np.stack([D[:, 0, 0, None] * R[:, 0] + D[:, 0, 2, None] * R[:, 2],
                   D[:, 1, 1, None] * R[:, 1] + D[:, 1, 2, None] * R[:, 2]], axis=1)  # D R, D's zeros skipped
    Jk = np.zeros((k, 2, q))
    if model == "square":
        Jk[:, 0, 0], Jk[:, 1, 0], Jk[:, 0, 1], Jk[:, 1, 2] = u, v, 1.0, 1.0
    else:
        Jk[:, 0, 0], Jk[:, 1, 1], Jk[:, 0, 2], Jk[:, 1, 3] = u, v, 1.0, 1.0

    def times_intrinsics(J: np.ndarray) -> np.ndarray:
        """(k, d, q) J^T Jk of (k, 2, d) J, from Jk's few non-zero entries (u, v, ones)."""
        first, second = J[:, 0], J[:, 1]
        if model == "square":
            return np.stack([first * u[:, None] + second * v[:, None], first, second], axis=2)
        return np.stack([first * u[:, None], second * v[:, None], first, second], axis=2)

    Jp_t = Jp.transpose(0, 2, 1)
    rows, free = tracks.rows, slice(tracks.rows[1], None)
    free_rows = rows[1:] - rows[1]
    # Point blocks, then the point side of every product: Y = W V^-1 per observation (as 3x6 Y^T).
    V = sum_by(Jp_t @ Jp, tracks.by_point, n)
    g_p = sum_by((Jp_t @ r[:, :, None])[:, :, 0], tracks.by_point, n)
    V_inv = np.linalg.inv(V)  # LinAlgError for a point block that is exactly singular
    W_t = Jp_t[free] @ Jc[free]  # (k', 3, 6)
    Y_t = V_inv[op[free]] @ W_t
    # Pose blocks and gradient (images 1..), one GEMM each; the pose-pair blocks of S.
    U, g_c = np.zeros((m - 1, POSE_DOF, POSE_DOF)), np.zeros((m - 1, POSE_DOF))
    Jc_free, r_free = Jc[free], r[free]
    for i in range(m - 1):
        A = Jc_free[free_rows[i]:free_rows[i + 1]].reshape(-1, POSE_DOF)
        U[i], g_c[i] = A.T @ A, A.T @ r_free[free_rows[i]:free_rows[i + 1]].ravel()
    S_cc = tracks.pairs.reduced_matrix(U, tracks.pairs.products(Y_t, W_t))
    # Intrinsic columns: each camera's q unknowns are shared by its images.
    Z = np.zeros((n, 3, G * q))  # sum over a point's observations of Jp^T Jk, by camera
    H_KK, g_K = np.zeros((G * q, G * q)), np.zeros(G * q)
    A_cK = np.zeros((m - 1, POSE_DOF, G * q))  # per free image, the sum of its Jc^T Jk in its camera's columns
    point_side, pose_side = times_intrinsics(Jp), times_intrinsics(Jc)  # (k, 3, q), (k, 6, q)
    for g in range(G):
        mine = None if G == 1 else tracks.obs_camera == g  # one camera: every observation, no copies
        cols = slice(g * q, (g + 1) * q)

        def of_camera(blocks: np.ndarray, mine: np.ndarray | None = mine) -> np.ndarray:
            return blocks if mine is None else np.where(mine.reshape((-1,) + (1,) * (blocks.ndim - 1)), blocks, 0.0)

        Jk_g = of_camera(Jk)
        Z[:, :, cols] = sum_by(of_camera(point_side), tracks.by_point, n)
        H_KK[cols, cols] = np.einsum("kai,kaj->ij", Jk_g, Jk_g)
        g_K[cols] = np.einsum("kai,ka->i", Jk_g, r)
        A_cK[:, :, cols] = sum_rows(of_camera(pose_side)[free], free_rows).reshape(m - 1, POSE_DOF, q)
    V_inv_Z = V_inv @ Z  # (n, 3, G q)
    S_cK = A_cK - sum_rows(Y_t.transpose(0, 2, 1) @ Z[op[free]], free_rows).reshape(m - 1, POSE_DOF, G * q)
    S_KK = H_KK - np.einsum("nai,naj->ij", Z, V_inv_Z)
    V_inv_g = (V_inv @ g_p[:, :, None])[:, :, 0]
    rhs_c = -g_c.ravel() + sum_rows(np.einsum("kji,kj->ki", Y_t, g_p[op[free]]), free_rows)
    rhs_K = -g_K + np.einsum("nai,na->i", Z, V_inv_g)
    # The reduced system over (poses of images 1.., intrinsics), less the scale coordinate.
    S_cK = S_cK.reshape(POSE_DOF * (m - 1), G * q)
    S = scipy.sparse.bmat([[S_cc, scipy.sparse.csr_matrix(S_cK)], [scipy.sparse.csr_matrix(S_cK.T), S_KK]]).tocsr()
    keep = np.ones(S.shape[0], bool)
    keep[scale_gauge(state)] = False
    S = S[keep][:, keep]
    rhs = np.concatenate([rhs_c, rhs_K])[keep]
    diagonal = S.diagonal()
    units = np.zeros((len(rhs), G * q))
    units[-G * q:] = np.eye(G * q)
    solution = np.full((len(rhs), 1 + G * q), np.nan)  # S singular or not finite: no step, no covariance
    if np.all(diagonal > 0) and np.all(np.isfinite(S.data)) and np.all(np.isfinite(rhs)):
        scale = 1.0 / np.sqrt(diagonal)  # Jacobi scaling: pose and intrinsic unknowns in one range
        D_scale = scipy.sparse.diags(scale)
        try:
            solve = factorize_reduced(D_scale @ S @ D_scale)
            solution = scale[:, None] * solve(scale[:, None] * np.column_stack([rhs, units]))
        except np.linalg.LinAlgError:
            pass
    d_a = np.zeros(len(keep))
    d_a[keep] = solution[:, 0]
    d_c, d_K = d_a[: POSE_DOF * (m - 1)].reshape(m - 1, POSE_DOF), d_a[POSE_DOF * (m - 1):]
    W_d = np.einsum("kij,kj->ki", W_t, d_c[oi[free] - 1])
    d_p = (V_inv @ (-g_p - sum_by(W_d, tracks.free_by_point, n))[:, :, None])[:, :, 0] - V_inv_Z @ d_K
    decrease = -float(g_c.ravel() @ d_c.ravel() + g_p.ravel() @ d_p.ravel() + g_K @ d_K)
    d_pose = np.vstack([np.zeros((1, POSE_DOF)), d_c])
    return GaussNewton(
        rss=float(np.sum(r**2)), min_depth=float(np.min(z)), decrease=decrease,
        step=(d_pose[:, :3], d_pose[:, 3:], d_p, d_K.reshape(G, q)), covariance=solution[-G * q:, 1:],
    )


def stepped(state: PoseState, step: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]) -> PoseState:
    """``state`` moved by a Gauss-Newton ``step`` (rotations by exp([w]x) on the left)."""
    d_w, d_t, d_X, d_K = step
    return PoseState(
        rotations=Rotation.from_rotvec(d_w).as_matrix() @ state.rotations, translations=state.translations + d_t,
        points=state.points + d_X, intrinsics=state.intrinsics + d_K,
    )


def _descent(tracks: Tracks, state: PoseState, linear: GaussNewton, model: str) -> PoseState | None:
    """``state`` moved along the Gauss-Newton step, halved until the RSS falls (at most HALVINGS times); None if it never does.

    A start far from the fit (the certified K of a weak scene, 2-25 % off) overshoots with the
    full step; along its direction the RSS still falls (damped Gauss-Newton).
    """
    for halving in range(HALVINGS + 1):
        fraction = 0.5**halving
        candidate = stepped(state, tuple(fraction * d for d in linear.step))
        r, depth = residuals(tracks, candidate, model)
        if np.all(depth > 0) and float(np.sum(r**2)) < linear.rss:
            return candidate
    return None


def read_state(
    reconstruction: pycolmap.Reconstruction, observations: Observations, camera_ids: tuple[int, ...], model: str
) -> PoseState | None:
    """The poses, points and intrinsics of a PINHOLE ``reconstruction`` built on ``observations``' tracks
    (image i = observations.image_ids[i], point j = point_ids[j]); None when it is not that model."""
    images, points = reconstruction.images, reconstruction.points3D
    if (len(images) != observations.num_images or len(points) != observations.num_points
            or reconstruction.compute_num_observations() != len(observations.obs_image)):
        return None
    poses = np.array([images[int(i)].cam_from_world().matrix() for i in observations.image_ids])
    xyz = np.array([points[int(j)].xyz for j in observations.point_ids], float).reshape(-1, 3)
    K = np.array([reconstruction.camera(c).calibration_matrix() for c in camera_ids])
    if model == "square":
        intrinsics = np.column_stack([(K[:, 0, 0] + K[:, 1, 1]) / 2, K[:, 0, 2], K[:, 1, 2]])
    else:
        intrinsics = np.column_stack([K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2]])
    return PoseState(poses[:, :, :3].copy(), poses[:, :, 3].copy(), xyz, intrinsics)


def _calibration(values: np.ndarray) -> np.ndarray:
    """3x3 K of fx, fy, cx, cy."""
    return np.array([[values[0], 0.0, values[2]], [0.0, values[1], values[3]], [0.0, 0.0, 1.0]])


def continued_free_fit(
    held: pycolmap.Reconstruction, observations: Observations, model: str, first_camera_id: int, resolution: float,
) -> BundleAdjustment | None:
    """The free fit of the intrinsics in ``model`` ("square", "free") from the ``held`` fit, with every camera's 1-sigma.

    Gauss-Newton steps (module docstring) until the predicted chi^2 decrease is below
    ``resolution``; ``held`` is left as it is.  None when the steps fail or do not converge
    within MAX_STEPS, an observation lies behind its camera, or ``held`` is not the model of
    ``observations``' tracks: the caller then runs pycolmap's free fit.
    """
    start = time.perf_counter()
    camera_ids = tuple(sorted(held.cameras))
    state = read_state(held, observations, camera_ids, model)
    if state is None:
        return None
    camera_index = {c: g for g, c in enumerate(camera_ids)}
    image_camera = np.array([camera_index[held.images[int(i)].camera_id] for i in observations.image_ids])
    tracks = Tracks.of(observations.obs_image, observations.obs_point, observations.obs_xy, image_camera,
                       observations.num_points, len(camera_ids))
    k = len(tracks.obs_image)
    q = INTRINSICS[model]
    num_parameters = POSE_DOF * tracks.num_images + 3 * tracks.num_points + q * len(camera_ids) - GAUGE_DOF
    dof = 2 * k - num_parameters
    K_before = {c: held.camera(c).calibration_matrix() for c in camera_ids}
    def linearized(state: PoseState) -> GaussNewton | None:
        try:
            return gauss_newton(tracks, state, model)
        except np.linalg.LinAlgError:  # a point's block is singular
            return None

    linear = linearized(state)
    if linear is None:
        return None
    rss_held = linear.rss
    slow = 0  # consecutive steps after which the predicted decrease fell by less than SLOW
    for steps in range(MAX_STEPS + 1):
        if not (linear.min_depth > 0 and np.isfinite(linear.decrease) and dof > 0):
            return None
        if linear.decrease <= resolution * linear.rss / dof:  # chi^2 left to gain, in units of the noise variance
            break
        if steps == MAX_STEPS:
            return None
        candidate = _descent(tracks, state, linear, model)
        if candidate is None:
            return None
        previous = linear.decrease
        state, linear = candidate, linearized(candidate)
        if linear is None:
            return None
        slow = slow + 1 if linear.decrease > SLOW * previous else 0
        if linear.decrease > resolution * linear.rss / dof and slow == 2:
            return None  # not converged, and two steps in a row converged too slowly
    sigma = float(np.sqrt(linear.rss / dof))
    pixel = pixel_intrinsics(state.intrinsics, model)
    variances = np.diag(linear.covariance).reshape(len(camera_ids), q)
    # fx, fy, cx, cy: one focal length's variance for both in the square model
    variances = variances[:, [0, 0, 1, 2]] if model == "square" else variances
    std = sigma * np.sqrt(np.where(variances >= 0, variances, np.nan))
    cameras = tuple(CameraAdjustment(c, K_before[c], _calibration(pixel[g]), std[g]) for g, c in enumerate(camera_ids))
    first = camera_index[first_camera_id]
    fit = BundleAdjustment(
        rms_before=float(np.sqrt(rss_held / (2 * k))), rms_after=float(np.sqrt(linear.rss / (2 * k))),
        K_before=K_before[first_camera_id], K_after=_calibration(pixel[first]), distortion=(),
        camera_model=PYCOLMAP_MODELS[model], seconds=time.perf_counter() - start, K_std=std[first], cameras=cameras,
        sigma_pixels=sigma, num_residuals=2 * k, num_parameters=num_parameters,
    )
    logger.info("free fit (Gauss-Newton from the held fit, %s): RMS %.4f px -> %.4f px, fx %.2f -> %.2f, %.2f s",
                fit.camera_model, fit.rms_before, fit.rms_after, fit.K_before[0, 0], fit.K_after[0, 0], fit.seconds)
    return fit
