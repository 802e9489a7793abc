"""Projective bundle adjustment in normalized image coordinates (Sect. 8, real data).

Minimizes sum_ij ||x_ij - pi(P_i X_j)||^2 over cameras P_i (3x4) and homogeneous
points X_j (4) by Levenberg-Marquardt with the points eliminated (Schur
complement on 3x3 point blocks, Triggs et al. 2000), an analytic sparse Jacobian
and Marquardt's diagonal scaling (the analogue of scipy's x_scale="jac"), each step
corrected by geodesic acceleration (Transtrum & Sethna 2012, :mod:`colmap_autocal.projective.geodesic`):
along the curved valley of a long orbit (1000 views, tracks of 3-8) the plain steps crept
at a constant damping, 48 iterations against 19 with the correction, to the same cost.

Why not scipy.optimize.least_squares: its sparse trust-region mode ("trf" with
lsmr and jac_sparsity, x_scale="jac") reaches the same optimum but crawls near
it: from a 40 px start (same charts and gauge, random scenes at 0.1% noise) it
needed 39 evaluations for 10 views and had not stopped after 100 for 40 views,
about 3x the time of this solver, which stops after 7-8 iterations.
The reduced camera system (11 (m-1))^2 is formed and solved in :mod:`colmap_autocal.projective.schur`.

Robust loss. With ``robust_scale`` c the cost is Cauchy's, sum_k c^2/2 log(1 + ||r_k||^2 / c^2),
minimized by iteratively reweighted least squares inside the same LM: every
linearization weighs observation k by w_k = rho'(s_k) = 1 / (1 + s_k / c^2), s_k =
||r_k||^2 (Triggs et al. 2000, Sect. 3.3, without the second-order correction).  rho is
concave in s, so the weighted quadratic model majorizes the robust cost around the
current point (the classical IRLS argument) and accepted steps lower the true cost.

Parametrization. A camera is a point of the unit sphere of R^12 and moves in the
chart P(d) = q / ||q||, q = P0 + B d, where the columns of B (12x11) are an
orthonormal basis of P0's orthogonal complement: 11 dof, no scale freedom, and the
sign of P (hence of every projective depth) never changes. Points likewise:
X(d) = q / ||q||, q = X0 + B d, B (4x3). The charts are re-centred after every
accepted step.

Gauge. The projective ambiguity has 15 dof. Camera 0 is held fixed (11 dof). What
is left is H = I + c0 h^T (c0 the centre of camera 0, h in R^4): it keeps P_0 and
slides every point along its ray through c0, X -> X + c0 (h^T X). These 4 directions
are left free: the cost does not change along them, and its gradient has no component
there. The damped normal equations get a small "gauge damping" instead, a penalty on
each point's step along its ray through c0 (GAUGE_DAMPING of the point block's mean
diagonal), which makes them regular and, like any damping, leaves the optimum as it is.
Why not a minimal gauge (four "anchor" points that lose the c0 direction, as before):
the reconstruction is then tied to its frame through four points only, the directions
near the gauge are stiffened by their residuals alone, and Levenberg-Marquardt crawls
along them (the gauge's action on the sphere charts is curved). Measured on the orbit
of bench/bench_scale.py (200 images, tracks of 3-8): 28 iterations with anchors, 15
free, to the same cost (0.0602142855). After the last step, the frame is moved back by
the one gauge transformation H = I + c0 h^T that brings the points closest (least
squares over the unit points) to the start (:func:`realign_gauge`). It changes no
reprojection, and the result stays in the input's frame (no gauge drift), which is what
lets the caller map planes back to the input model.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np
from threadpoolctl import threadpool_limits

from colmap_autocal.errors import AutocalError
from colmap_autocal.projective.geodesic import geodesic_acceleration
from colmap_autocal.projective.schur import (
    CAMERA_DOF,
    POINT_DOF,
    CameraPairs,
    factorize_reduced,
    group_by,
    sum_by,
    sum_rows,
)

logger = logging.getLogger(__name__)

# The least-squares fits of the tracks stop once an accepted step changes chi^2 (the cost in
# units of the noise variance) by less than this: the parameters are then within about
# sqrt(2 x 1e-3) = 0.045 sigma of where the steps lead (stratified/ranges.py's free fit uses
# the same resolution).  Measured on the orbits of bench/bench_scale.py: the last step the
# former ftol of 1e-10 took changed the cost by 5.6e-13 relative (50 images), a chi^2 of 2.5e-8.
CHI2_RESOLUTION = 1e-3


def chi2_ftol(num_observations: int) -> float:
    """The relative cost reduction worth CHI2_RESOLUTION of chi^2 over ``num_observations`` (2 residuals each).

    The cost, half the sum of squares, is about num_observations sigma^2 at the optimum, and
    chi^2 = 2 cost / sigma^2.
    """
    return CHI2_RESOLUTION / (2.0 * max(num_observations, 1))

# A projective frame (15 dof) is fixed by 5 points; fewer than 4 cannot fix the 4 gauge
# directions of :func:`realign_gauge`.
MIN_POINTS = 4
# Weight of the gauge damping relative to a point block's mean diagonal: enough to keep
# the reduced camera system regular (its gauge eigenvalues ~1e-9 of the rest, far from
# rounding), too small to slow the points' real motion along their rays through c0.  It damps
# those motions like a Levenberg-Marquardt damping that never decreases, so it must stay below
# the softest real modes, which soften as 1 / m^2 along an orbit of m views: 1e-6 made the
# 1000-image orbit of bench/bench_scale.py converge linearly in its last steps (19 iterations,
# the last six each changing chi^2 by 5x less), 1e-9 quadratically (15, to a lower cost);
# 1e-2 had slowed 200 images, 1e-4 a little.
GAUGE_DAMPING = 1e-9
# Cauchy scale in units of the noise sigma: 95 % asymptotic efficiency at the Gaussian
# (Holland & Welsch 1977).
CAUCHY_EFFICIENCY_SCALE = 2.3849


@dataclass(frozen=True)
class BundleResult:
    """Cameras and points after projective BA; RMS over coordinates, normalized units."""

    cameras: np.ndarray  # (m, 3, 4) unit Frobenius norm, cameras[0] as given (scaled to unit norm)
    points: np.ndarray  # (n, 4) unit norm
    rms_initial: float
    rms: float
    iterations: int  # LM iterations (accepted or not)
    seconds: float
    message: str


def orthonormal_complement(v: np.ndarray) -> np.ndarray:
    """(N, d, d-1) orthonormal bases of the complements of the unit vectors v (N, d).

    Columns 2..d of the Householder reflection that maps v to +-e_1.
    """
    N, d = v.shape
    sign = np.where(v[:, 0] >= 0.0, 1.0, -1.0)
    u = v.copy()
    u[:, 0] += sign
    reflection = np.eye(d)[None] - 2.0 * u[:, :, None] * u[:, None, :] / np.einsum("ni,ni->n", u, u)[:, None, None]
    return reflection[:, :, 1:]


def camera_centre(P: np.ndarray) -> np.ndarray:
    """The right null vector of one camera (3, 4), unit norm (sign arbitrary)."""
    return np.linalg.svd(P)[2][-1]


def realign_gauge(
    cameras: np.ndarray, points: np.ndarray, start_points: np.ndarray, centre0: np.ndarray, rounds: int = 3
) -> tuple[np.ndarray, np.ndarray]:
    """The reconstruction moved by the gauge H = I + c0 h^T that brings its points closest to the start.

    ``cameras`` (m, 3, 4) with cameras[0] c0 = 0, ``points`` and ``start_points`` (n, 4)
    unit, ``centre0`` (4,) unit.  H keeps camera 0 exactly and changes no reprojection:
    P_i -> P_i H^-1, X -> H X (rescaled to unit norm, by positive factors while
    1 + h^T c0 > 0).  h minimizes sum_j ||X_j(h) - X_j^start||^2, X_j(h) the unit H X_j,
    by Gauss-Newton from h = 0 (dX_j/dh = (I - X_j X_j^T) c0 X_j^T); the problem is
    nearly linear, ``rounds`` steps reach rounding.
    """
    for _ in range(rounds):
        tangent = centre0[None, :] - points * (points @ centre0)[:, None]  # (n, 4): (I - X X^T) c0
        weight = np.einsum("ni,ni->n", tangent, tangent)
        normal = np.einsum("n,ni,nj->ij", weight, points, points)
        rhs = np.einsum("ni,n->i", points, np.einsum("ni,ni->n", tangent, start_points - points))
        h = np.linalg.lstsq(normal, rhs, rcond=None)[0]
        if not 1.0 + h @ centre0 > 0.0:  # a gauge that would flip depths: keep the frame
            break
        H = np.eye(4) + np.outer(centre0, h)
        points = points @ H.T
        points /= np.linalg.norm(points, axis=1, keepdims=True)
        moved = cameras[1:] @ np.linalg.inv(H)
        cameras = np.concatenate([cameras[:1], moved / np.linalg.norm(moved, axis=(1, 2), keepdims=True)])
    return cameras, points


def reprojection_residuals(
    cameras: np.ndarray, points: np.ndarray, obs_image: np.ndarray, obs_point: np.ndarray, obs_xy: np.ndarray
) -> np.ndarray:
    """(k, 2) pi(P_i X_j) - x_ij, eq. (2) as a residual."""
    y = np.einsum("kij,kj->ki", cameras[obs_image], points[obs_point])
    return y[:, :2] / y[:, 2:] - obs_xy


def rms(residuals: np.ndarray) -> float:
    """RMS over image coordinates (comparable to a per-coordinate noise std)."""
    return float(np.sqrt(np.mean(residuals**2)))


def robust_sigma(residual_norms: np.ndarray) -> float:
    """Noise sigma per coordinate from the norms (k,) of 2D residuals, robust to outliers.

    The 2D analogue of the MAD: for isotropic Gaussian noise ||r||^2 / sigma^2 is
    chi-square with 2 dof, whose median is 2 ln 2, so sigma = median ||r|| / sqrt(2 ln 2).
    Up to half the observations may be outliers (breakdown point 50 %).
    """
    return float(np.median(residual_norms) / np.sqrt(2.0 * np.log(2.0)))


def inlier_threshold(sigma: float | np.ndarray, count: int, alpha: float) -> float | np.ndarray:
    """Residual norm above which one of ``count`` Gaussian 2D residuals is an outlier.

    The chi-square 2-dof tail is exp(-x / 2); at level alpha / count (Bonferroni) a
    clean set of ``count`` observations loses any observation with probability <= alpha:
    threshold^2 = sigma^2 * 2 ln(count / alpha).
    """
    return sigma * np.sqrt(2.0 * np.log(max(count, 1) / alpha))


def tail_threshold(residual_norms: np.ndarray, count: int, alpha: float, floor: float) -> float:
    """Residual norm above which one of ``count`` residuals is an outlier, for heavy-tailed noise.

    Real keypoints are not Gaussian: their localization error grows with the detection
    scale, and a clean COLMAP model's residual norms reach 10x their median (the
    sample scene corner: median 0.28 px, 99 % quantile 2.4 px, maximum 4.2 px), so the
    Gaussian test (:func:`inlier_threshold`) rejects a tenth of them.  The tail here is
    Weibull's, P(||r|| > t) = exp(-(t / lambda)^kappa), through the quartiles of the
    norms (k,) (breakdown point 25 %): kappa = 2 is the Gaussian (Rayleigh) case, where
    the threshold is :func:`inlier_threshold`'s; kappa is capped at 2 (never a lighter tail
    than the Gaussian).  Bonferroni at level alpha / count as there:
    threshold = lambda ln(count / alpha)^(1 / kappa).  Norms are floored at ``floor`` > 0
    (the coordinates' rounding), so a noise-free model keeps its observations.
    """
    t1, t2 = np.quantile(np.maximum(residual_norms, floor), [0.25, 0.75])
    z1, z2 = np.log(-np.log(0.75)), np.log(-np.log(0.25))  # Weibull's log-log quantile levels
    spread = np.log(t2 / t1)
    kappa = 2.0 if spread <= 0.0 else min(2.0, (z2 - z1) / spread)
    scale = t1 / np.exp(z1 / kappa)
    return float(scale * np.log(max(count, 1) / alpha) ** (1.0 / kappa))


def _cost(residuals: np.ndarray, robust_scale: float | np.ndarray | None) -> float:
    """0.5 sum ||r||^2, or Cauchy's 0.5 sum c^2 log(1 + ||r||^2 / c^2) when a scale c is given."""
    if robust_scale is None:
        return 0.5 * float(np.sum(residuals**2))
    c2 = np.asarray(robust_scale, float) ** 2
    return 0.5 * float(np.sum(c2 * np.log1p(np.sum(residuals**2, axis=1) / c2)))


def _irls_weights(residuals: np.ndarray, robust_scale: float | np.ndarray) -> np.ndarray:
    """(k,) sqrt of Cauchy's IRLS weights rho'(s) = 1 / (1 + s / c^2), s = ||r||^2."""
    c2 = np.asarray(robust_scale, float) ** 2
    return 1.0 / np.sqrt(1.0 + np.sum(residuals**2, axis=1) / c2)


def _retract(origin: np.ndarray, bases: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """The chart q/||q||, q = origin + B delta (rows)."""
    q = origin + np.einsum("nij,nj->ni", bases, delta)
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def _camera_gram(J: np.ndarray, r: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per camera c of the camera-sorted observations rows[c]:rows[c+1]: (J^T J, J^T r), one GEMM each."""
    m = len(rows) - 1
    U, g = np.zeros((m, CAMERA_DOF, CAMERA_DOF)), np.zeros((m, CAMERA_DOF))
    for c in range(m):
        A = J[rows[c] : rows[c + 1]].reshape(-1, CAMERA_DOF)
        U[c], g[c] = A.T @ A, A.T @ r[rows[c] : rows[c + 1]].ravel()
    return U, g


def _moved(cameras: np.ndarray, points: np.ndarray, lin: _Linearization, d_cam: np.ndarray, d_pt: np.ndarray
           ) -> tuple[np.ndarray, np.ndarray]:
    """Cameras (m, 3, 4) and points (n, 4) after the chart step d_cam (11 (m-1),), d_pt (n, 3); camera 0 stays."""
    m = len(cameras)
    new_cameras = cameras.copy()
    if m > 1:
        new_cameras[1:] = _retract(
            cameras[1:].reshape(m - 1, 12), lin.cam_bases[1:], d_cam.reshape(m - 1, CAMERA_DOF)
        ).reshape(m - 1, 3, 4)
    return new_cameras, _retract(points, lin.pt_bases, d_pt)


def _gradient(Jc: np.ndarray, Jp: np.ndarray, r: np.ndarray, camera_rows: np.ndarray,
              by_point: tuple[np.ndarray, np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """J^T r: cameras 1.. (11 (m-1),) and points (n, 3), for residuals r (k, 2) sorted by camera.

    ``camera_rows`` (m,): camera c + 1's observations at camera_rows[c]:camera_rows[c + 1].
    """
    g_cam = sum_rows(np.einsum("kij,ki->kj", Jc, r), camera_rows)
    return g_cam, sum_by(np.einsum("kij,ki->kj", Jp, r), by_point, len(by_point[2]))


class _Linearization:
    """Residuals and Jacobian blocks at the centre of the current charts.

    The observations are sorted by camera, camera c's at rows[c]:rows[c+1], so that each
    camera's Jacobian blocks come from one GEMM with its chart basis.  With y = P X and
    (u, v) = (y1, y2) / y3, d(u, v)/dP has rows (X, 0, -u X) / y3 and (0, X, -v X) / y3
    over P's rows, so J_cam's rows are (X B_1 - u X B_3) / y3 and (X B_2 - v X B_3) / y3,
    B_r the camera basis' 4 rows for P's row r: one (k_c, 4) x (4, 33) product per camera,
    never the (k, 2, 12) derivative (the former construction, 0.7 of 1.0 s at 441 k observations).
    """

    def __init__(self, cameras, points, obs_image, obs_point, obs_xy, rows):
        m = len(cameras)
        self.cam_bases = orthonormal_complement(cameras.reshape(m, 12))
        self.pt_bases = orthonormal_complement(points)
        P = cameras[obs_image]
        X = points[obs_point]
        y = np.einsum("kij,kj->ki", P, X)
        inv = 1.0 / y[:, 2]
        uv = y[:, :2] * inv[:, None]
        self.residuals = uv - obs_xy
        # At the chart centre d(q/||q||) = B (P0, X0 unit and B orthogonal to them).
        XB = np.empty((len(y), 3, CAMERA_DOF))
        XB[: rows[1]] = 0.0  # camera 0 is the gauge: its blocks stay 0
        row_bases = self.cam_bases.reshape(m, 3, 4, CAMERA_DOF).transpose(0, 2, 1, 3).reshape(m, 4, 3 * CAMERA_DOF)
        for c in range(1, m):
            s, e = rows[c], rows[c + 1]
            np.dot(X[s:e], row_bases[c], out=XB[s:e].reshape(e - s, 3 * CAMERA_DOF))
        # In place: at 441 k observations each (k, 2, 11) temporary costs more than its arithmetic.
        self.J_cam = np.multiply(uv[:, :, None], XB[:, 2:])
        np.subtract(XB[:, :2], self.J_cam, out=self.J_cam)
        self.J_cam *= inv[:, None, None]
        dr_dX = (P[:, :2] - uv[:, :, None] * P[:, 2:]) * inv[:, None, None]  # (k, 2, 4)
        self.J_pt = dr_dX @ self.pt_bases[obs_point]


# The reduced camera systems are a few hundred unknowns: one BLAS thread solves them
# several times faster than a threaded BLAS fighting for two busy cores.
@threadpool_limits.wrap(limits=1, user_api="blas")
def projective_bundle_adjustment(
    cameras: np.ndarray,
    points: np.ndarray,
    obs_image: np.ndarray,
    obs_point: np.ndarray,
    obs_xy: np.ndarray,
    *,
    max_iterations: int = 100,
    ftol: float = 1e-10,
    xtol: float = 1e-12,
    robust_scale: float | np.ndarray | None = None,
) -> BundleResult:
    """Projective BA (reprojection error in the units of ``obs_xy``), gauge fixed as above.

    ``robust_scale`` (a float or one per observation, units of ``obs_xy``) switches the
    squared loss to Cauchy's with that scale (see the module's docstring).

    ``cameras`` (m, 3, 4) and ``points`` (n, 4) are the start; camera 0 is held
    fixed. Every projective depth keeps its sign. Stops when an accepted step
    lowers the cost by less than ``ftol`` (relative), when the step is below
    ``xtol`` (relative to the unit-norm unknowns), or after ``max_iterations``.
    """
    start = time.perf_counter()
    cameras = np.asarray(cameras, float)
    points = np.asarray(points, float)
    obs_xy = np.asarray(obs_xy, float)
    cameras = cameras / np.linalg.norm(cameras, axis=(1, 2), keepdims=True)
    points = points / np.linalg.norm(points, axis=1, keepdims=True)
    m, n = len(cameras), len(points)
    if n < MIN_POINTS:
        raise AutocalError(f"projective bundle adjustment needs at least {MIN_POINTS} points, the model has {n}")
    start_points = points
    centre0 = camera_centre(cameras[0])
    # Observations sorted once by (camera, point): camera c's are rows[c]:rows[c+1], the free
    # ones (cameras 1..) a contiguous tail (the rows of W and of the reduced camera system).
    sort = np.lexsort((obs_point, obs_image))
    obs_image, obs_point, obs_xy = obs_image[sort], obs_point[sort], obs_xy[sort]
    if robust_scale is not None and np.ndim(robust_scale) > 0:
        robust_scale = np.asarray(robust_scale, float)[sort]
    rows = np.searchsorted(obs_image, np.arange(m + 1))
    by_point = group_by(obs_point, n)
    free = slice(rows[1], None)
    free_point = obs_point[free]
    free_rows = rows[1:] - rows[1]  # camera c + 1's free observations at free_rows[c]:free_rows[c + 1]
    free_camera = obs_image[free] - 1
    free_by_point = group_by(free_point, n)
    pairs = CameraPairs.of(free_camera, free_point, m - 1, n)

    def linearize(cameras: np.ndarray, points: np.ndarray) -> _Linearization:
        return _Linearization(cameras, points, obs_image, obs_point, obs_xy, rows)

    lin = linearize(cameras, points)
    if not np.all(np.isfinite(lin.residuals)):
        raise AutocalError("the start of the projective bundle adjustment has points on a camera's principal plane")
    residuals = lin.residuals
    cost = _cost(residuals, robust_scale)
    rms_initial = rms(residuals)
    damping, growth = 1e-4, 2.0
    iterations, message = 0, f"stopped after {max_iterations} iterations"
    while iterations < max_iterations:
        iterations += 1
        r, Jc, Jp = lin.residuals, lin.J_cam, lin.J_pt
        if robust_scale is not None:
            root_w = _irls_weights(r, robust_scale)
            r, Jc, Jp = r * root_w[:, None], Jc * root_w[:, None, None], Jp * root_w[:, None, None]
        Jp_t = Jp.transpose(0, 2, 1)
        U, g_cam = _camera_gram(Jc, r, rows[1:])
        g_cam = g_cam.ravel()
        V = sum_by(Jp_t @ Jp, by_point, n)
        g_pt = sum_by((Jp_t @ r[:, :, None])[:, :, 0], by_point, n).ravel()
        W_t = Jp_t[free] @ Jc[free]  # (k', 3, 11) blocks W^T, contiguous for the pair products' gathers
        U_diag = np.maximum(np.einsum("mii->mi", U), 1e-12 * max(1.0, float(np.max(U, initial=0.0))))
        V_diag = np.maximum(np.einsum("nii->ni", V), 1e-12)
        # The gauge damping: each point's step along its ray through c0, u = B^T c0 in its chart.
        ray = np.einsum("nij,i->nj", lin.pt_bases, centre0)
        gauge_weight = GAUGE_DAMPING * np.sum(V_diag, axis=1) / POINT_DOF
        if not np.isfinite(g_cam).all() or not np.isfinite(g_pt).all():
            raise AutocalError("the projective bundle adjustment diverged (non-finite gradient)")
        if max(np.max(np.abs(g_cam), initial=0.0), np.max(np.abs(g_pt))) == 0.0:
            message = "zero gradient"
            break

        # Solve [[U, W], [W^T, V]] + damping * diag = -g with the points eliminated.
        Vd = V + damping * np.einsum("ni,ij->nij", V_diag, np.eye(POINT_DOF))
        Vd += gauge_weight[:, None, None] * ray[:, :, None] * ray[:, None, :]
        V_inv = np.linalg.inv(Vd)
        Y_t = V_inv[free_point] @ W_t  # (k', 3, 11) blocks (W V^-1)^T
        Ud = U + damping * np.einsum("mi,ij->mij", U_diag, np.eye(CAMERA_DOF))
        try:
            factor = factorize_reduced(pairs.reduced_matrix(Ud, pairs.products(Y_t, W_t)))
        except np.linalg.LinAlgError:
            damping *= growth
            growth *= 2.0
            continue

        def solve(g_cam: np.ndarray, g_pt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            """The damped system's solution (d_cam (11 (m-1),), d_pt (n, 3)) for the gradient g; g_pt (n, 3)."""
            rhs = -g_cam + sum_rows(np.einsum("kji,kj->ki", Y_t, g_pt[free_point]), free_rows)
            d_cam = factor(rhs)
            W_t_d = np.einsum("kij,kj->ki", W_t, d_cam.reshape(m - 1, CAMERA_DOF)[free_camera])
            return d_cam, (V_inv @ (-g_pt - sum_by(W_t_d, free_by_point, n))[:, :, None])[:, :, 0]

        d_cam, d_pt = solve(g_cam, g_pt.reshape(n, POINT_DOF))
        step = np.concatenate([d_cam, d_pt.ravel()])

        def weighted_residuals(d_cam: np.ndarray, d_pt: np.ndarray) -> np.ndarray:
            moved = _moved(cameras, points, lin, d_cam, d_pt)
            r_moved = reprojection_residuals(*moved, obs_image, obs_point, obs_xy)
            return r_moved if robust_scale is None else r_moved * root_w[:, None]

        accel_cam, accel_pt = geodesic_acceleration(
            weighted_residuals, lambda r_vv: _gradient(Jc, Jp, r_vv, rows[1:], by_point), solve,
            r, Jc, Jp, (d_cam, d_pt), obs_image, obs_point, np.sqrt(np.concatenate([U_diag.ravel(), V_diag.ravel()])),
        )
        new_cameras, new_points = _moved(cameras, points, lin, d_cam + 0.5 * accel_cam, d_pt + 0.5 * accel_pt)
        new_residuals = reprojection_residuals(new_cameras, new_points, obs_image, obs_point, obs_xy)
        new_cost = _cost(new_residuals, robust_scale) if np.all(np.isfinite(new_residuals)) else np.inf
        gradient = np.concatenate([g_cam, g_pt])
        damped = damping * np.concatenate([U_diag.ravel(), V_diag.ravel()]) * step
        predicted = 0.5 * float(step @ (damped - gradient) + gauge_weight @ np.einsum("nj,nj->n", ray, d_pt) ** 2)
        logger.debug("LM iteration %d: cost %.12g -> %.12g (predicted decrease %.3g), damping %.3g, |step| %.3g",
                     iterations, cost, new_cost, predicted, damping, np.linalg.norm(step))
        if new_cost < cost and predicted > 0:
            rho = (cost - new_cost) / predicted
            damping *= max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
            growth = 2.0
            reduction = (cost - new_cost) / cost
            cameras, points, cost, residuals = new_cameras, new_points, new_cost, new_residuals
            if reduction < ftol:
                message = "relative cost reduction below ftol"
                break
            if np.linalg.norm(step) < xtol * np.sqrt(m + n):
                message = "step below xtol"
                break
            lin = linearize(cameras, points)  # only when the loop goes on: 0.5 s at 441 k observations
        else:
            damping *= growth
            growth *= 2.0
            if np.linalg.norm(step) < xtol * np.sqrt(m + n):
                message = "step below xtol"
                break

    cameras, points = realign_gauge(cameras, points, start_points, centre0)
    seconds = time.perf_counter() - start
    result = BundleResult(
        cameras=cameras,
        points=points,
        rms_initial=rms_initial,
        rms=rms(residuals),
        iterations=iterations,
        seconds=seconds,
        message=message,
    )
    logger.info(
        "projective BA: %d cameras, %d points, RMS %.3g -> %.3g (normalized) in %d iterations, %.2f s (%s)",
        m, n, result.rms_initial, result.rms, iterations, seconds, message,
    )
    return result
