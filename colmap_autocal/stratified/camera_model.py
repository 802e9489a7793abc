"""The final bundle adjustment and its camera model: square pixels unless the data demand an aspect ratio.

Real cameras have square pixels and no skew, and on 10-20 views freeing fx and fy at
once trades focal accuracy for principal point accuracy; so the final bundle adjustment
fits one focal length (pycolmap SIMPLE_PINHOLE, or RADIAL with distortion) by default.
With ``camera_model="auto"`` it then refits the same tracks from that optimum with fx
and fy apart (PINHOLE; OPENCV with distortion, which also frees the tangential terms
p1, p2) and keeps the free fit only when the data demand it.  The test is the F form of
the likelihood-ratio test of nested least-squares fits under Gaussian pixel noise of
unknown variance:

    F = ((RSS_square - RSS_free) / k) / (RSS_free / (N - p))  ~  F(k, N - p)

under the square model, N the number of residual coordinates, k the parameters the free
model adds (1 per camera, 3 with distortion) and p the free fit's parameters (3 per
point, 6 per image, the intrinsics, less the 7 of the similarity gauge).  The plain
likelihood ratio N ln(RSS_square / RSS_free) ~ chi^2(k) divides by the maximum-likelihood
variance RSS / N, which a bundle adjustment biases low by (N - p) / N (Neyman-Scott: the
points are parameters that grow with the data; 0.6 on real tracks, which would inflate
the statistic by 1.6); the F form uses the unbiased variance.  The free fit is kept when
p < ``TEST_LEVEL``.  The test is local (both fits are local optima of bundle
adjustment), like the bundle adjustment itself: no certificate is claimed for it.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, replace

import numpy as np
import pycolmap
import scipy.stats

from colmap_autocal.projective.outliers import FLOAT32_ROUNDING
from colmap_autocal.reprojection import model_reprojection_rms, model_residuals
from colmap_autocal.stratified.uncertainty import CameraAdjustment, camera_adjustments

logger = logging.getLogger(__name__)

CAMERA_MODELS = ("auto", "square", "free")  # the user's choice (--camera-model)
TEST_LEVEL = 0.01  # significance level at which the aspect ratio is freed
# pycolmap camera model of each fit, without and with distortion
SQUARE_MODELS = {False: "SIMPLE_PINHOLE", True: "RADIAL"}
FREE_MODELS = {False: "PINHOLE", True: "OPENCV"}
PARAMETER_COUNT = {"SIMPLE_PINHOLE": 3, "RADIAL": 5, "PINHOLE": 4, "OPENCV": 8}


@dataclass(frozen=True)
class AspectTest:
    """The F-test between the square and the free bundle adjustment (module docstring)."""

    statistic: float  # F = ((RSS_square - RSS_free) / dof) / (RSS_free / dof_residual)
    dof: int  # k, parameters the free model adds
    dof_residual: int  # N - p of the free fit
    p_value: float  # P(F(dof, dof_residual) >= statistic)
    level: float  # the free model is kept when p_value < level
    rss_square: float  # pixels^2
    rss_free: float
    num_residuals: int  # N, residual coordinates
    K_square: np.ndarray  # (3, 3) the square fit's K (first camera)
    K_free: np.ndarray  # (3, 3) the free fit's K (first camera)
    chosen: str  # "square" or "free"


@dataclass(frozen=True)
class BundleAdjustment:
    """pycolmap bundle adjustment of the metric model (intrinsics refined), its figures.

    ``K_before``, ``K_after`` and ``K_std`` are the first view's camera's; ``cameras``
    has every camera's (:mod:`colmap_autocal.stratified.uncertainty`).
    """

    rms_before: float  # pixels
    rms_after: float  # pixels
    K_before: np.ndarray  # (3, 3)
    K_after: np.ndarray  # (3, 3)
    distortion: tuple[float, ...]  # k1, k2 (RADIAL) or k1, k2, p1, p2 (OPENCV) when refined, else ()
    camera_model: str
    seconds: float
    K_std: np.ndarray  # (4,) 1-sigma of fx, fy, cx, cy in pixels (NaN when unknown)
    aspect_test: AspectTest | None = None  # camera_model "auto": square against free fit
    cameras: tuple[CameraAdjustment, ...] = ()  # every camera's K before, after and 1-sigma
    sigma_pixels: float = float("nan")  # the residual noise the 1-sigma are scaled by (dof corrected)
    num_residuals: int = 0
    num_parameters: int = 0


def pycolmap_model(camera_model: str, refine_distortion: bool) -> str:
    """The pycolmap camera model of the fit: "square" or "free" (``auto`` fits both)."""
    return (SQUARE_MODELS if camera_model == "square" else FREE_MODELS)[refine_distortion]


def set_camera_model(reconstruction: pycolmap.Reconstruction, model_name: str) -> None:
    """Give every camera ``model_name``, keeping its K (square: the mean focal) and its radial terms.

    Modifies ``reconstruction`` in place.  Distortion terms the new model has and the
    old one lacked start at zero.
    """
    for camera in reconstruction.cameras.values():
        K = camera.calibration_matrix()
        fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
        params = np.asarray(camera.params, float)
        radial = {"RADIAL": params[3:5], "OPENCV": params[4:6]}.get(camera.model_name, np.zeros(2))
        f = 0.5 * (fx + fy)
        camera.model = getattr(pycolmap.CameraModelId, model_name)
        camera.params = {
            "SIMPLE_PINHOLE": [f, cx, cy],
            "RADIAL": [f, cx, cy, *radial],
            "PINHOLE": [fx, fy, cx, cy],
            "OPENCV": [fx, fy, cx, cy, *radial, 0.0, 0.0],
        }[model_name]


def residual_sum_of_squares(residuals: np.ndarray) -> tuple[float, int]:
    """(RSS in pixels^2, number of residual coordinates) of (k, 2) reprojection residuals."""
    residuals = np.asarray(residuals, float)
    return float(np.sum(residuals**2)), int(residuals.size)


def free_fit_parameters(reconstruction: pycolmap.Reconstruction) -> int:
    """p of a bundle adjustment of ``reconstruction``: 3 per point, 6 per registered image, every camera's
    parameters, less the 7 of the similarity gauge."""
    intrinsics = sum(PARAMETER_COUNT[camera.model_name] for camera in reconstruction.cameras.values())
    return 3 * reconstruction.num_points3D() + 6 * reconstruction.num_reg_images() + intrinsics - 7


def nested_f_test(rss_square: float, rss_free: float, dof: int, dof_residual: int) -> tuple[float, float]:
    """(F, p-value) of nested least-squares fits (module docstring); (0, 1) when the free fit gains nothing."""
    if not (rss_free > 0.0 and rss_square > rss_free and dof > 0 and dof_residual > 0):
        return 0.0, 1.0
    statistic = (rss_square - rss_free) / dof / (rss_free / dof_residual)
    return statistic, float(scipy.stats.f.sf(statistic, dof, dof_residual))


def bundle_adjustment_options(refine_intrinsics: bool, refine_distortion: bool = False) -> pycolmap.BundleAdjustmentOptions:
    """pycolmap options refining poses and points, the focal lengths and principal point with
    ``refine_intrinsics``, the distortion with ``refine_distortion``; no summary printed."""
    options = pycolmap.BundleAdjustmentOptions()
    options.refine_focal_length = options.refine_principal_point = refine_intrinsics
    options.refine_extra_params = refine_distortion
    options.print_summary = False
    return options


def canonical_from_world(reconstruction: pycolmap.Reconstruction) -> pycolmap.Sim3d:
    """The similarity to the gauge of eq. (4): the first registered camera at the origin, unaligned, points at median depth 1.

    pycolmap's bundle adjustment is not gauge invariant in practice: measured on 3 views of
    pycolmap's synthetic scene, from the same certified K the square fit stops at RMS 5.35 px
    (fx 158) in the input's frame and reaches the maximum-likelihood fit (0.303 px, fx 501) in
    this one (docs/design.md 5.10).
    """
    image = reconstruction.image(min(i for i, im in reconstruction.images.items() if im.has_pose))
    pose = image.cam_from_world()
    points = np.array([p.xyz for p in reconstruction.points3D.values()]).reshape(-1, 3)
    depth = np.median(np.linalg.norm(points @ pose.rotation.matrix().T + pose.translation, axis=1)) if len(points) else 1.0
    scale = 1.0 / depth if np.isfinite(depth) and depth > 0 else 1.0
    return pycolmap.Sim3d(scale, pose.rotation, scale * np.asarray(pose.translation, float))


def adjust_in_canonical_gauge(reconstruction: pycolmap.Reconstruction, options: pycolmap.BundleAdjustmentOptions) -> None:
    """pycolmap.bundle_adjustment of ``reconstruction`` in the gauge of :func:`canonical_from_world`, in place.

    The model is moved back to its own frame afterwards: poses and points as the adjustment
    leaves them, up to that similarity, which changes no reprojection or intrinsic.
    """
    canonical = canonical_from_world(reconstruction)
    reconstruction.transform(canonical)
    pycolmap.bundle_adjustment(reconstruction, options)
    reconstruction.transform(canonical.inverse())


def bundle_adjust_model(
    reconstruction: pycolmap.Reconstruction,
    refine_distortion: bool,
    camera_model: str = "free",
    *,
    first_camera_id: int | None = None,
    covariance: bool = True,
    function_tolerance: float = 0.0,
) -> BundleAdjustment:
    """pycolmap bundle adjustment refining poses, points, focal length(s) and principal points.

    ``camera_model`` "square": one focal length (SIMPLE_PINHOLE, RADIAL with
    ``refine_distortion``); "free": fx and fy (PINHOLE, OPENCV with k1, k2, p1, p2).
    Distortion terms the cameras lack start from zero (a RADIAL fit's k1, k2 are kept
    into OPENCV).  Every camera is refined and, with ``covariance``, gets its 1-sigma
    (:mod:`colmap_autocal.stratified.uncertainty`; about as costly as the adjustment
    itself, NaN without); the top-level figures are ``first_camera_id``'s (default: the
    smallest id).  ``function_tolerance`` is Ceres' (relative cost change to stop at;
    pycolmap's 0 runs on to its gradient tolerance).  Modifies ``reconstruction`` in place.
    """
    start = time.perf_counter()
    rms_before = model_reprojection_rms(reconstruction)
    camera_id = min(reconstruction.cameras.keys()) if first_camera_id is None else first_camera_id
    K_before = {cid: camera.calibration_matrix() for cid, camera in reconstruction.cameras.items()}
    set_camera_model(reconstruction, pycolmap_model(camera_model, refine_distortion))
    options = bundle_adjustment_options(True, refine_distortion)
    options.ceres.solver_options.function_tolerance = function_tolerance
    adjust_in_canonical_gauge(reconstruction, options)
    camera = reconstruction.camera(camera_id)
    params = np.asarray(camera.params, float)
    first_extra = 3 if camera_model == "square" else 4
    unknown = np.full(4, np.nan)
    result = BundleAdjustment(
        rms_before=rms_before,
        rms_after=model_reprojection_rms(reconstruction),
        K_before=K_before[camera_id],
        K_after=camera.calibration_matrix(),
        distortion=tuple(float(v) for v in params[first_extra:]) if refine_distortion else (),
        camera_model=camera.model_name,
        K_std=unknown,
        seconds=time.perf_counter() - start,
        cameras=tuple(
            CameraAdjustment(cid, K_before[cid], reconstruction.camera(cid).calibration_matrix(), unknown)
            for cid in sorted(reconstruction.cameras)
        ),
    )
    if covariance:
        result = with_uncertainty(reconstruction, result, refine_distortion, camera_id)
    logger.info(
        "bundle adjustment (%s): reprojection RMS %.4f px -> %.4f px, fx %.2f -> %.2f",
        result.camera_model, result.rms_before, result.rms_after, result.K_before[0, 0], result.K_after[0, 0],
    )
    return result


def with_uncertainty(
    reconstruction: pycolmap.Reconstruction, bundle: BundleAdjustment, refine_distortion: bool, camera_id: int
) -> BundleAdjustment:
    """``bundle`` with every camera's 1-sigma at ``reconstruction``, the optimum it describes."""
    K_before = {c.camera_id: c.K_before for c in bundle.cameras}
    canonical = canonical_from_world(reconstruction)  # the gauge the adjustment ran in (intrinsics are invariant)
    reconstruction.transform(canonical)
    cameras, uncertainty = camera_adjustments(reconstruction, K_before, bundle_adjustment_options(True, refine_distortion))
    reconstruction.transform(canonical.inverse())
    first = next(c for c in cameras if c.camera_id == camera_id)
    return replace(
        bundle, K_std=first.K_std, cameras=cameras, sigma_pixels=uncertainty.sigma,
        num_residuals=uncertainty.num_residuals, num_parameters=uncertainty.num_parameters,
    )


def final_bundle_adjustment(
    reconstruction: pycolmap.Reconstruction, refine_distortion: bool, camera_model: str, first_camera_id: int | None = None
) -> tuple[pycolmap.Reconstruction, BundleAdjustment]:
    """The final bundle adjustment in ``camera_model`` ("auto", "square", "free"): (model, its figures).

    "auto" fits the square model in place, then the free one on a copy started from it,
    and returns the free fit only when the F-test of
    :mod:`colmap_autocal.stratified.camera_model` rejects square pixels at TEST_LEVEL;
    the figures then carry the test (``aspect_test``) and the chosen fit's 1-sigma
    (``first_camera_id`` as in :func:`bundle_adjust_model`).  Whatever the fit, the
    returned model's cameras are PINHOLE (OPENCV with distortion; fx = fy after a square
    fit), the cameras of the output contract (docs/design.md 3.1).
    """
    if camera_model != "auto":
        bundle = bundle_adjust_model(reconstruction, refine_distortion, camera_model, first_camera_id=first_camera_id)
        set_camera_model(reconstruction, FREE_MODELS[refine_distortion])
        return reconstruction, bundle
    start = time.perf_counter()
    camera_id = min(reconstruction.cameras.keys()) if first_camera_id is None else first_camera_id
    square = bundle_adjust_model(reconstruction, refine_distortion, "square", first_camera_id=camera_id, covariance=False)
    free_model = pycolmap.Reconstruction(reconstruction)
    free = bundle_adjust_model(free_model, refine_distortion, "free", first_camera_id=camera_id, covariance=False)
    rss_square, num_residuals = residual_sum_of_squares(model_residuals(reconstruction))
    rss_free, _ = residual_sum_of_squares(model_residuals(free_model))
    dof = len(reconstruction.cameras) * (PARAMETER_COUNT[free.camera_model] - PARAMETER_COUNT[square.camera_model])
    dof_residual = num_residuals - free_fit_parameters(free_model)
    # A square fit that reproduces the observations to the rounding of float32 keypoints (COLMAP's)
    # leaves the free one nothing to explain: F would be a ratio of rounding errors (noise-free
    # scenes: F = 0 or 29 by the last bits of the start).
    size = max(max(c.width, c.height) for c in reconstruction.cameras.values())
    exact = rss_square <= num_residuals * (FLOAT32_ROUNDING * size) ** 2
    statistic, p_value = (0.0, 1.0) if exact else nested_f_test(rss_square, rss_free, dof, dof_residual)
    # A square fit with a non-finite RSS failed (the test cannot prefer it): measured on an orbit, in the input's frame.
    failed = not np.isfinite(rss_square) and np.isfinite(rss_free)
    chosen = "free" if p_value < TEST_LEVEL or failed else "square"
    test = AspectTest(
        statistic=statistic, dof=dof, dof_residual=dof_residual, p_value=p_value, level=TEST_LEVEL,
        rss_square=rss_square, rss_free=rss_free, num_residuals=num_residuals, K_square=square.K_after,
        K_free=free.K_after, chosen=chosen,
    )
    logger.info(
        "aspect ratio test: F = %.4g on (%d, %d) dof, p = %.3g: %s (fx/fy of the free fit %.5f)",
        statistic, dof, dof_residual, p_value, "freed" if chosen == "free" else "square pixels kept",
        free.K_after[0, 0] / free.K_after[1, 1],
    )
    model, bundle = (free_model, free) if chosen == "free" else (reconstruction, square)
    bundle = replace(bundle, rms_before=square.rms_before, K_before=square.K_before, aspect_test=test)
    if chosen == "free":  # every camera's K before is the square fit's start
        starts = {c.camera_id: c.K_before for c in square.cameras}
        bundle = replace(bundle, cameras=tuple(replace(c, K_before=starts[c.camera_id]) for c in bundle.cameras))
    bundle = with_uncertainty(model, bundle, refine_distortion, camera_id)  # in the fitted parameterization
    set_camera_model(model, FREE_MODELS[refine_distortion])
    return model, replace(bundle, seconds=time.perf_counter() - start)
