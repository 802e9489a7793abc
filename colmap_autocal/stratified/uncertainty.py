"""1-sigma of the bundle-adjusted intrinsics from pycolmap's BA covariance.

pycolmap's covariance is the inverse Gauss-Newton Hessian of the reprojection
residuals in pixels, i.e. for a unit noise; it is scaled by the residual variance
estimated from the final model (per-coordinate RMS squared).  Poses and points are
eliminated by the Schur complement, so the camera blocks are the marginal covariances.
"""

from __future__ import annotations

import logging

import numpy as np
import pycolmap

from colmap_autocal.reprojection import model_reprojection_rms

logger = logging.getLogger(__name__)

NUM_INTRINSICS = 4  # fx, fy, cx, cy: the figures reported, whatever the camera model


def covariance_options(refine_distortion: bool) -> pycolmap.BundleAdjustmentOptions:
    """The parameterisation of the final bundle adjustment, so its Hessian is the one linearised."""
    options = pycolmap.BundleAdjustmentOptions()
    options.refine_focal_length = options.refine_principal_point = True
    options.refine_extra_params = refine_distortion
    options.print_summary = False
    return options


def intrinsics_std(reconstruction: pycolmap.Reconstruction, refine_distortion: bool = False) -> dict[int, np.ndarray]:
    """camera_id -> (4,) standard deviations of fx, fy, cx, cy in pixels; NaN where pycolmap fails.

    ``reconstruction`` should be at a bundle adjustment optimum (the linearisation point).
    """
    config = pycolmap.BundleAdjustmentConfig()
    for image_id in reconstruction.reg_image_ids():
        config.add_image(image_id)
    # the intrinsics are gauge invariant; fixing the gauge keeps the Hessian regular
    config.fix_gauge(pycolmap.BundleAdjustmentGauge.THREE_POINTS)
    adjuster = pycolmap.create_default_ceres_bundle_adjuster(covariance_options(refine_distortion), config, reconstruction)
    covariance = pycolmap.estimate_ba_covariance(pycolmap.BACovarianceOptions(), reconstruction, adjuster)
    unknown = np.full(NUM_INTRINSICS, np.nan)
    if covariance is None:
        logger.warning("pycolmap could not estimate the bundle adjustment covariance; intrinsics std unknown")
        return {camera_id: unknown for camera_id in reconstruction.cameras}
    sigma = model_reprojection_rms(reconstruction)
    stds = {}
    for camera_id, camera in reconstruction.cameras.items():
        # the lookup is by the address of the camera's parameter block, as the adjuster holds it
        block = covariance.get_other_params_cov(camera.params)
        # fx, fy, cx, cy among the model's parameters (SIMPLE_PINHOLE and RADIAL: one focal for both)
        focal, principal = list(camera.focal_length_idxs()), list(camera.principal_point_idxs())
        if block is None or block.shape[0] < len(camera.params) or not focal or len(principal) != 2:
            logger.warning("no covariance for camera %d's intrinsics", camera_id)
            stds[camera_id] = unknown
            continue
        stds[camera_id] = sigma * np.sqrt(np.diag(block)[[focal[0], focal[-1], *principal]])
    return stds
