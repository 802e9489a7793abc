"""Image normalization: the project's one convention for normalized image coordinates."""

from __future__ import annotations

import numpy as np


def image_normalization(width: float, height: float) -> np.ndarray:
    """T with x_norm = T x_pix: centre of the image to 0, half the larger side to 1.

    COLMAP puts pixel centres at +0.5, so the image centre is (width/2, height/2).
    Bounds on K map through the same T (K_norm = T K), as docs/design.md (5.1) asks.
    """
    scale = 0.5 * max(width, height)
    return np.array(
        [[1.0 / scale, 0.0, -0.5 * width / scale], [0.0, 1.0 / scale, -0.5 * height / scale], [0.0, 0.0, 1.0]]
    )
