"""The chirality polytope in the search frame: vertices, bounds of linear forms, facets (Sect. 6).

From Chandraker, Agarwal, Kriegman, Belongie, "Globally optimal algorithms for
stratified autocalibration", IJCV 2010.  The chiral inequalities (Sect. 2.3) confine
the plane at infinity to a polytope {v: rows @ (v, 1) >= 0} of the quasi-affine
frame (Sect. 6.4).  Relaxation (21) needs, per box, the range of each linear form
a_j, b_j, c_j, d of (16)-(18) over the box intersected with that polytope (the
paper's 2 (3m + 1) LPs); here they come from the vertices of that small 3-D
polytope, exactly, in closed form when no chiral plane cuts the box.  Rows and box
faces are 4-vectors a meaning a @ (v, 1) >= 0.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
from scipy.optimize import linprog
from scipy.spatial import HalfspaceIntersection

from colmap_autocal.errors import AutocalError

# Vertices of box-and-polytope are accepted up to this violation (relative to the
# box size): accepting a slightly infeasible vertex only loosens the bounds.
_VERTEX_TOLERANCE = 1e-9
# Brute-force vertex enumeration tries all triples of planes; beyond this many chiral
# planes cutting a box, qhull is cheaper.
_MAX_BRUTE_FORCE_ROWS = 12
# Relative widening of every bound on a_j, b_j, c_j, d: absorbs rounding in the
# vertex computation so the bounds stay valid.
_BOUND_MARGIN = 1e-11
# Rows of the chiral inequalities per block of facet_rows' slack table (a few MB of it at a time).
_SLACK_BLOCK_ROWS = 4096


def _unit_rows(rows: np.ndarray) -> np.ndarray:
    return rows / np.linalg.norm(rows[:, :3], axis=1, keepdims=True)


def box_planes(lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """Rows a with a @ (v, 1) >= 0 for the six faces of the box."""
    eye = np.eye(3)
    return np.vstack([np.hstack([eye, -lower[:, None]]), np.hstack([-eye, upper[:, None]])])


def chebyshev_centre(halfspaces: np.ndarray) -> tuple[np.ndarray, float]:
    """Centre and radius of the largest ball in {v: a @ (v, 1) >= 0} (HiGHS)."""
    norms = np.linalg.norm(halfspaces[:, :3], axis=1)
    res = linprog(
        np.array([0.0, 0.0, 0.0, -1.0]),
        A_ub=np.hstack([-halfspaces[:, :3], norms[:, None]]),
        b_ub=halfspaces[:, 3],
        bounds=[(None, None)] * 3 + [(None, None)],
        method="highs",
    )
    if res.status != 0:
        return np.zeros(3), -math.inf
    return res.x[:3], float(res.x[3])


_TRIPLES: dict[int, np.ndarray] = {}


def _triples(count: int) -> np.ndarray:
    if count not in _TRIPLES:
        _TRIPLES[count] = np.array(list(itertools.combinations(range(count), 3)), dtype=np.int64)
    return _TRIPLES[count]


def polytope_vertices(rows: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """Vertices (q, 3) of {v in [lower, upper]: rows @ (v, 1) >= 0}; empty if that set is.

    Every triple of planes is intersected and the feasible points kept (a small,
    exact enumeration for the few planes that cut a box); beyond
    ``_MAX_BRUTE_FORCE_ROWS`` planes, qhull from the Chebyshev centre.
    """
    scale = 1.0 + float(np.max(np.abs(np.concatenate([lower, upper]))))
    planes = np.vstack([box_planes(lower, upper), _unit_rows(rows)]) if len(rows) else box_planes(lower, upper)
    tolerance = _VERTEX_TOLERANCE * scale
    if len(rows) <= _MAX_BRUTE_FORCE_ROWS:
        triples = _triples(len(planes))
        N = planes[triples, :3]  # (T, 3, 3)
        rhs = -planes[triples, 3]
        det = np.linalg.det(N)
        ok = np.abs(det) > 1e-12
        points = np.linalg.solve(N[ok], rhs[ok][..., None])[..., 0]
        feasible = np.all(points @ planes[:, :3].T + planes[:, 3] >= -tolerance, axis=1)
        return points[feasible]
    # qhull needs a strictly interior point: the box centre usually is one, and costs
    # no LP (the Chebyshev centre is the fallback).
    centre = 0.5 * (lower + upper)
    if not np.min(planes[:, :3] @ centre + planes[:, 3]) > 100.0 * tolerance:
        centre, radius = chebyshev_centre(planes)
        if not radius > tolerance:
            return np.zeros((0, 3))
    hs = HalfspaceIntersection(np.hstack([-planes[:, :3], -planes[:, 3:]]), centre)
    return hs.intersections


def _box_corners(lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """The eight corners (8, 3) of the box."""
    return np.array(list(itertools.product(*zip(lower, upper))), dtype=float)


def region_vertices(rows: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> np.ndarray | None:
    """Vertices (q, 3) of {v in [lower, upper]: rows @ (v, 1) >= 0}; None if that set is empty.

    Chiral planes that cannot cut the box (interval arithmetic) are dropped first; if
    none is left the vertices are the box's corners.
    """
    centre, half = 0.5 * (lower + upper), 0.5 * (upper - lower)
    cutting = rows
    if len(rows):
        mid = rows[:, :3] @ centre + rows[:, 3]
        spread = np.abs(rows[:, :3]) @ half
        if np.any(mid + spread <= 0.0):
            return None  # one chiral inequality fails on the whole box
        cutting = rows[mid - spread < 0.0]
    if len(cutting) == 0:
        return _box_corners(lower, upper)
    vertices = polytope_vertices(cutting, lower, upper)
    return vertices if len(vertices) else None


def linear_bounds(
    W: np.ndarray, rows: np.ndarray, lower: np.ndarray, upper: np.ndarray
) -> tuple[np.ndarray, np.ndarray] | None:
    """min and max of each W[k] @ (v, 1) over the box intersected with the polytope.

    Equivalent to the 2 len(W) LPs the paper mentions, but shared: the extremes of a
    linear form are at the vertices of :func:`region_vertices`.
    Returns None if the box misses the polytope.  The bounds are widened by a tiny
    margin so that rounding cannot make them invalid.
    """
    vertices = region_vertices(rows, lower, upper)
    return None if vertices is None else bounds_at_vertices(W, vertices)


def bounds_at_vertices(W: np.ndarray, vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """min and max of each W[k] @ (v, 1) over the vertices (q, 3), widened against rounding."""
    values = vertices @ W[:, :3].T + W[:, 3]
    low, high = values.min(axis=0), values.max(axis=0)
    margin = _BOUND_MARGIN * (1.0 + np.maximum(np.abs(low), np.abs(high)))
    return low - margin, high + margin


def facet_rows(rows: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """The chiral rows (unit normals) that are facets of polytope-and-box: the others are redundant.

    Raises AutocalError when the polytope has no interior in the box.
    """
    rows = _unit_rows(np.asarray(rows, dtype=float))
    planes = np.vstack([box_planes(lower, upper), rows])
    centre, radius = chebyshev_centre(planes)
    scale = 1.0 + float(np.max(np.abs(np.concatenate([lower, upper]))))
    if not radius > _VERTEX_TOLERANCE * scale:
        raise AutocalError(
            "the chirality polytope is empty or flat inside its box: the chiral inequalities are infeasible "
            "(corrupted reconstruction or outliers)"
        )
    hs = HalfspaceIntersection(np.hstack([-planes[:, :3], -planes[:, 3:]]), centre)
    vertices = hs.intersections
    # The (vertices, rows) slack table by blocks of rows: whole, it is 788 x 81,000 at 1000 views,
    # 0.5 GB and 4 s of page faults and memory traffic for 0.1 s of arithmetic.
    active = np.zeros(len(rows), bool)
    for start in range(0, len(rows), _SLACK_BLOCK_ROWS):
        block = rows[start : start + _SLACK_BLOCK_ROWS]
        slack = vertices @ block[:, :3].T + block[:, 3]
        active[start : start + len(block)] = np.sum(np.abs(slack) <= 1e-9 * scale, axis=0) >= 3
    return rows[active]


def d_sign(d_row: np.ndarray, facets: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> float:
    """The sign of d(v) = d_row @ (v, 1) on the chirality region; AutocalError if it changes.

    d does not depend on the cameras' scales: the check holds for every view scaling.
    """
    root = linear_bounds(d_row[None], facets, lower, upper)
    if root is None:
        raise AutocalError("the chirality box misses its own polytope (inconsistent quasi-affine frame)")
    d_low, d_high = root[0][-1], root[1][-1]
    # Rounding of d at the polytope's vertices is relative to the size of d's terms on the
    # box, not to d's range (which can be tiny when the region is thin in d).
    scale = float(np.abs(d_row[:3]) @ np.maximum(np.abs(lower), np.abs(upper)) + abs(d_row[3]))
    if d_low < -1e-8 * scale and d_high > 1e-8 * scale:
        raise AutocalError(
            f"d(v) = pi_inf,4 changes sign inside the chirality region (from {d_low:.3g} to {d_high:.3g}): "
            "the plane at infinity could pass through the first camera's centre, so the frame is not "
            "quasi-affine for the first camera (check the camera centre signs)"
        )
    # The closure reaches d = 0 (camera 1's centre on the plane), so the bound on the far side is
    # zero up to rounding: its sign means nothing, the side holding the range does.
    return 1.0 if d_high > -d_low else -1.0

