"""Chirality: signs, quasi-affine frame and the LP box on the plane at infinity (Sect. 2.3)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class QuasiAffineFrame:
    """The centred quasi-affine frame of a projective reconstruction.

    X_qa = H_qa @ X (points), so planes map as v = H_qa^-T pi and
    pi_inf = H_qa^T (v, 1) (Sect. 6.4: p_i = h_i^T v / h_4^T v with h_i the columns
    of H_qa).  ``inequalities @ (v1, v2, v3, 1) > 0`` is the chirality polytope
    (points and signed camera centres in the centred quasi-affine frame), and
    [box_lower, box_upper] its bounding box from the six LPs (8).
    """

    H_qa: np.ndarray  # (4, 4)
    delta: int  # +1 or -1: the sign of the camera centres in the chiral inequalities
    inequalities: np.ndarray  # (k, 4) rows a with a @ (v, 1) > 0
    box_lower: np.ndarray  # (3,)
    box_upper: np.ndarray  # (3,)
