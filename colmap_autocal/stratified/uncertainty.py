"""1-sigma of the bundle-adjusted intrinsics, per camera, from pycolmap's BA covariance.

pycolmap's covariance is the inverse Gauss-Newton Hessian (J^T J)^-1 of the
reprojection residuals in pixels, i.e. for a unit noise.  It is scaled by the residual
variance of the final model with the degrees-of-freedom correction of least squares,

    sigma^2 = sum r^2 / (n_residuals - n_parameters),

n_residuals = 2 per observation and n_parameters = 6 per pose + 3 per point + the refined
intrinsics - 7 (the similarity gauge of a metric model).  The uncorrected per-coordinate
RMS^2 = sum r^2 / n_residuals underestimates sigma^2 by the factor (n - p) / n, which is
~10 % in sigma on a 10-view, 200-point model.  Poses and points are eliminated by the
Schur complement, so the camera blocks are the marginal covariances.  The gauge is fixed
minimally (pycolmap's TWO_CAMS_FROM_WORLD: 7 dof); fixing three points instead
over-constrains 2 dof of the structure and shrinks the intrinsics' covariance slightly.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import pycolmap

from colmap_autocal.reprojection import model_residuals

logger = logging.getLogger(__name__)

GAUGE_DOF = 7  # a metric model is fixed up to a similarity
POSE_DOF = 6


@dataclass(frozen=True)
class IntrinsicsUncertainty:
    """The 1-sigma of every camera's fx, fy, cx, cy after a bundle adjustment."""

    std: dict[int, np.ndarray]  # camera_id -> (4,) pixels; 0 for a parameter held fixed, NaN when unknown
    sigma: float  # the residual noise estimate per coordinate, pixels (degrees-of-freedom corrected)
    num_residuals: int
    num_parameters: int  # free parameters net of the gauge


@dataclass(frozen=True)
class CameraAdjustment:
    """One camera's intrinsics before and after the bundle adjustment, with their 1-sigma."""

    camera_id: int
    K_before: np.ndarray  # (3, 3)
    K_after: np.ndarray  # (3, 3)
    K_std: np.ndarray  # (4,) 1-sigma of fx, fy, cx, cy in pixels (NaN when unknown)


def refined_indices(camera: pycolmap.Camera, options: pycolmap.BundleAdjustmentOptions) -> list[int]:
    """Indices into ``camera.params`` that the bundle adjustment refines, ascending (the covariance block's order)."""
    indices = []
    if options.refine_focal_length:
        indices += list(camera.focal_length_idxs())
    if options.refine_principal_point:
        indices += list(camera.principal_point_idxs())
    if options.refine_extra_params:
        indices += list(camera.extra_params_idxs())
    return sorted(int(i) for i in indices)


def residual_sigma(
    reconstruction: pycolmap.Reconstruction, options: pycolmap.BundleAdjustmentOptions
) -> tuple[float, int, int]:
    """(sigma, n_residuals, n_parameters): sqrt(sum r^2 / (n_residuals - n_parameters)) in pixels.

    n_parameters counts 6 per registered image (trivial rigs), 3 per point and the refined
    intrinsics of every camera, less the 7 gauge dof.  NaN when the model has no redundancy.
    """
    residuals = model_residuals(reconstruction)
    num_residuals = int(residuals.size)
    num_intrinsics = sum(len(refined_indices(c, options)) for c in reconstruction.cameras.values())
    num_parameters = (
        POSE_DOF * reconstruction.num_reg_images() + 3 * reconstruction.num_points3D() + num_intrinsics - GAUGE_DOF
    )
    dof = num_residuals - num_parameters
    sigma = float(np.sqrt(np.sum(residuals**2) / dof)) if dof > 0 else float("nan")
    return sigma, num_residuals, num_parameters


def camera_std(camera: pycolmap.Camera, block: np.ndarray, refined: list[int]) -> np.ndarray:
    """(4,) std of fx, fy, cx, cy from the covariance ``block`` of the refined parameters ``refined``.

    A model with one focal length (SIMPLE_PINHOLE, SIMPLE_RADIAL) gives it for fx and fy;
    a parameter held fixed has std 0.
    """
    position = {index: k for k, index in enumerate(refined)}
    focal, principal = list(camera.focal_length_idxs()), list(camera.principal_point_idxs())
    wanted = [focal[0], focal[-1], principal[0], principal[1]]
    variance = np.diag(block)
    return np.array([np.sqrt(max(variance[position[i]], 0.0)) if i in position else 0.0 for i in wanted])


def intrinsics_uncertainty(
    reconstruction: pycolmap.Reconstruction, options: pycolmap.BundleAdjustmentOptions
) -> IntrinsicsUncertainty:
    """The 1-sigma of every camera's fx, fy, cx, cy in pixels (NaN where pycolmap fails).

    ``reconstruction`` should be at the optimum of a bundle adjustment with ``options``
    (the linearisation point and the parameterisation).
    """
    sigma, num_residuals, num_parameters = residual_sigma(reconstruction, options)
    config = pycolmap.BundleAdjustmentConfig()
    for image_id in reconstruction.reg_image_ids():
        config.add_image(image_id)
    # the intrinsics are gauge invariant; a minimal gauge keeps the Hessian regular and changes nothing else
    config.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
    adjuster = pycolmap.create_default_ceres_bundle_adjuster(options, config, reconstruction)
    covariance = pycolmap.estimate_ba_covariance(pycolmap.BACovarianceOptions(), reconstruction, adjuster)
    unknown = np.full(4, np.nan)
    if covariance is None:
        logger.warning("pycolmap could not estimate the bundle adjustment covariance; intrinsics std unknown")
        return IntrinsicsUncertainty({c: unknown for c in reconstruction.cameras}, sigma, num_residuals, num_parameters)
    stds = {}
    for camera_id, camera in reconstruction.cameras.items():
        refined = refined_indices(camera, options)
        # the lookup is by the address of the camera's parameter block, as the adjuster holds it
        block = covariance.get_other_params_cov(camera.params) if refined else np.zeros((0, 0))
        if block is None or block.shape[0] != len(refined):
            logger.warning("no covariance for camera %d's intrinsics", camera_id)
            stds[camera_id] = unknown
            continue
        stds[camera_id] = sigma * camera_std(camera, block, refined)
    return IntrinsicsUncertainty(stds, sigma, num_residuals, num_parameters)


def camera_adjustments(
    reconstruction: pycolmap.Reconstruction, K_before: dict[int, np.ndarray], options: pycolmap.BundleAdjustmentOptions
) -> tuple[tuple[CameraAdjustment, ...], IntrinsicsUncertainty]:
    """Every camera's K before (``K_before``, camera_id -> (3, 3)) and after a bundle adjustment with
    ``options`` that ``reconstruction`` is the optimum of, with its 1-sigma, by camera id."""
    uncertainty = intrinsics_uncertainty(reconstruction, options)
    cameras = tuple(
        CameraAdjustment(cid, K_before[cid], reconstruction.camera(cid).calibration_matrix(), uncertainty.std[cid])
        for cid in sorted(reconstruction.cameras)
    )
    return cameras, uncertainty
