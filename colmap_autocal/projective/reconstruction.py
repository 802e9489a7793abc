"""Projective re-expression of a COLMAP model (normalized image coordinates)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ProjectiveReconstruction:
    """Cameras and points that reproject the normalized observations.

    ``cameras[0] == [I|0]``; every camera scaled to unit Frobenius norm (the
    modulus residual is homogeneous in that scale).  x_norm = T_i x_pix with
    ``normalization[i] = T_i``.  A metric reconstruction differs by H of eq. (4):
    P_i = P_i^metric H^-1, X = H X^metric.
    """

    cameras: np.ndarray  # (m, 3, 4)
    points: np.ndarray  # (n, 4) homogeneous, unit norm
    normalization: np.ndarray  # (m, 3, 3) pixel -> normalized image coordinates
    rms_normalized: float  # reprojection RMS after projective BA, normalized units
    rms_pixels: float  # the same in pixels
    input_rms_pixels: float  # reprojection RMS of the input model, pixels
    from_input: np.ndarray  # (4, 4) X_proj = from_input @ X_input (homogeneous points)
    seconds: float
