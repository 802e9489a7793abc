"""The papers' error measures (Sect. 8, eqs. 29-32 and Table 2), as small pure functions.

Intrinsics are compared as the paper does, in normalized image coordinates
(K_norm = T K with T from ``image_normalization``, so f ~ 1): Delta f is a ratio
and does not care, but Delta uv and Delta s are absolute and would be in pixels
if pixel K were passed. :func:`normalized_intrinsics` converts.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from colmap_autocal.projective.normalization import image_normalization

if TYPE_CHECKING:
    from colmap_autocal.testing.synthetic import GridLines


def normalized_intrinsics(K_pixels: np.ndarray, image_size: tuple[float, float]) -> np.ndarray:
    """T K scaled to K[2, 2] = 1: the units of Table 1."""
    K = image_normalization(*image_size) @ np.asarray(K_pixels, float)
    return K / K[2, 2]


def _plane_p(plane: np.ndarray) -> np.ndarray:
    plane = np.asarray(plane, float)
    return plane[:3] / plane[3] if plane.shape == (4,) else plane


def delta_p(p: np.ndarray, p_true: np.ndarray) -> float:
    """Eq. (29): sqrt(sum_i (p_i / p_i^0 - 1)^2); planes (p, 1) or their 4-vectors up to scale."""
    return float(np.sqrt(np.sum((_plane_p(p) / _plane_p(p_true) - 1.0) ** 2)))


def _unit(K: np.ndarray) -> np.ndarray:
    K = np.asarray(K, float)
    return K / K[2, 2]


def delta_f(K: np.ndarray, K_true: np.ndarray) -> float:
    """Eq. (30): |f1/f1^0 - 1| + |f2/f2^0 - 1|."""
    K, K0 = _unit(K), _unit(K_true)
    return float(abs(K[0, 0] / K0[0, 0] - 1.0) + abs(K[1, 1] / K0[1, 1] - 1.0))


def delta_uv(K: np.ndarray, K_true: np.ndarray) -> float:
    """Eq. (31): |u - u^0| + |v - v^0|, in the units of K (normalized, see module docstring)."""
    K, K0 = _unit(K), _unit(K_true)
    return float(abs(K[0, 2] - K0[0, 2]) + abs(K[1, 2] - K0[1, 2]))


def delta_s(K: np.ndarray, K_true: np.ndarray) -> float:
    """Eq. (32): |s - s^0|, in the units of K (normalized, see module docstring)."""
    K, K0 = _unit(K), _unit(K_true)
    return float(abs(K[0, 1] - K0[0, 1]))


def _euclidean(points: np.ndarray) -> np.ndarray:
    points = np.asarray(points, float)
    return points[:, :3] / points[:, 3:] if points.shape[1] == 4 else points


def affine_points(points: np.ndarray, plane_at_infinity: np.ndarray) -> np.ndarray:
    """(n, 3) points in an affine frame of ``plane_at_infinity``: X[:3] / (pi . X).

    This is X_affine = H_a X with H_a = [[I, 0], [pi^T]] (pi_4 != 0 assumed), the frame
    where the plane is (0, 0, 0, 1); parallelism there is the affine upgrade's (Table 2).
    """
    X = np.asarray(points, float)
    return X[:, :3] / (X @ np.asarray(plane_at_infinity, float))[:, None]


def line_direction(points: np.ndarray) -> np.ndarray:
    """Unit direction of the least-squares line through ``points`` (k, 3)."""
    centred = points - points.mean(axis=0)
    return np.linalg.svd(centred, full_matrices=False)[2][0]


def plane_normal(points: np.ndarray) -> np.ndarray:
    """Unit normal of the least-squares plane through ``points`` (k, 3)."""
    centred = points - points.mean(axis=0)
    return np.linalg.svd(centred, full_matrices=False)[2][2]


def angle_between_lines_deg(d1: np.ndarray, d2: np.ndarray) -> float:
    """Angle in [0, 90] degrees between two undirected lines."""
    cosine = abs(float(np.dot(d1, d2))) / (np.linalg.norm(d1) * np.linalg.norm(d2))
    return float(np.degrees(np.arccos(min(1.0, cosine))))


def _grid_line_directions(points: np.ndarray, grid: GridLines) -> np.ndarray:
    X = _euclidean(points)
    return np.array([line_direction(X[idx]) for idx in grid.point_indices])


def parallelism_deviation_deg(points: np.ndarray, grid: GridLines) -> float:
    """Table 2 "parallel": mean angle between reconstructed grid lines that should be parallel.

    Over all pairs of lines with the same true direction (in the same grid or in
    the two other grids that hold that direction). Affine invariant, so it measures
    the affine upgrade. ``points`` (n, 3) or homogeneous (n, 4), in the scene's order.
    """
    d = _grid_line_directions(points, grid)
    angles = [
        angle_between_lines_deg(d[a], d[b])
        for a in range(len(d))
        for b in range(a + 1, len(d))
        if grid.direction_axis[a] == grid.direction_axis[b]
    ]
    return float(np.mean(angles))


def orthogonality_deviation_deg(points: np.ndarray, grid: GridLines) -> float:
    """Table 2 "perpendicular": mean |angle - 90 deg| between lines that should be perpendicular.

    Over all pairs of lines with different true directions; a metric (not affine)
    property, so it measures the metric upgrade.
    """
    d = _grid_line_directions(points, grid)
    deviations = [
        90.0 - angle_between_lines_deg(d[a], d[b])
        for a in range(len(d))
        for b in range(a + 1, len(d))
        if grid.direction_axis[a] != grid.direction_axis[b]
    ]
    return float(np.mean(deviations))


def plane_orthogonality_deviation_deg(points: np.ndarray, grid: GridLines) -> float:
    """Mean |angle - 90 deg| between the normals of the three grids (pairwise)."""
    X = _euclidean(points)
    normals = [plane_normal(X[idx]) for idx in grid.plane_point_indices]
    return float(
        np.mean([90.0 - angle_between_lines_deg(normals[a], normals[b]) for a, b in ((0, 1), (0, 2), (1, 2))])
    )
