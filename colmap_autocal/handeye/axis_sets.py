"""Per-motion sets of camera rotation axes: a test of whole levels of the hand-eye search (ours).

The camera motion of Problem 1 (Heller, Havlena, Pajdla, PAMI 2016, Sect. 2) is
R_A_i = R_X R_B_i R_X^T = exp(theta_i [R_X b_i]_x), theta_i and b_i the angle and unit axis of R_B_i:
R_X fixes the axis a_i = R_X b_i of R_A_i, and nothing else of it.  For each motion, the axes a of the
sphere for which some translation t_A meets every eps-epipolar constraint of that motion (with weak
chirality) form a set A_i(eps).  A rotation cube of half-side sigma around R_c turns b_i by at most
r = sqrt(3) sigma (geometry.cube_rotation_radius), so its axes a_i lie in the cap of radius r around
R_c b_i: a cube whose cap misses A_i(eps) for one motion has no rotation with a residual <= eps.

A_i(eps) is covered by cells of a 2D branch and bound on the sphere (the six faces of a cube, each a
quadtree of squares, mapped to the sphere by normalization).  A cell of angular radius rho around a_c
holds rotations exp(theta [a]) within psi = 4 asin(sin(theta / 2) sin(rho / 2)) of exp(theta [a_c]) (two
rotations of angle theta with axes alpha apart are 4 asin(sin(theta/2) sin(alpha/2)) apart): it is
Problem 4 for that motion alone, with bands widened by the plane's turn for psi and no turn of t_A
(t_A is free), decided by Algorithm 1's pyramids (algorithm1.select_constraints with sigma 0) and
their LP over the direction of t_A (normalized by the pyramids' cone axis m: m . t = 1).

Why it prunes where Problem 5 does not: Problem 5 widens every band by the turn of R_A over the
whole cube (about theta r) and of t_A (r), so on narrow fields of view and planar targets no coarse
cube is refuted.  Here the band widening is set by the cells, refined in 2D, independently of the
cube size; the cube size only enters as the radius of a cap.  The cells are refined lazily: only
those that meet the cap of a cube being tested (the caps of a cube's children lie inside its own),
to radius r / 2, at the current eps (cells refuted at a larger eps stay refuted: A_i shrinks with eps).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from colmap_autocal.handeye.algorithm1 import select_constraints
from colmap_autocal.handeye.algorithms import LP_TOLERANCE
from colmap_autocal.handeye.geometry import cube_rotation_radius, rotation_from_vector, vector_from_rotation
from colmap_autocal.handeye.lp import solve_max_margin

MIN_ANGLE = 1e-6  # rad: a robot rotation below this has no axis; its motion takes no part
# (axis, first tangent, second tangent, sign) of the six faces of the cube that tiles the sphere
_FACES = ((0, 1, 2, 1.0), (0, 1, 2, -1.0), (1, 2, 0, 1.0), (1, 2, 0, -1.0), (2, 0, 1, 1.0), (2, 0, 1, -1.0))
_CORNERS = np.array([(-1.0, -1.0), (-1.0, 1.0), (1.0, -1.0), (1.0, 1.0)])


def face_directions(face: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Unit directions (N, 3) of the points xy (N, 2) of the cube faces ``face`` (N,) (gnomonic map)."""
    spec = np.array([f[:3] for f in _FACES])[face]
    sign = np.array([f[3] for f in _FACES])[face]
    out = np.zeros((len(xy), 3))
    rows = np.arange(len(xy))
    out[rows, spec[:, 0]] = sign
    out[rows, spec[:, 1]] = xy[:, 0]
    out[rows, spec[:, 2]] = xy[:, 1]
    return out / np.linalg.norm(out, axis=1, keepdims=True)


def cell_geometry(face: np.ndarray, xy: np.ndarray, half: float) -> tuple[np.ndarray, np.ndarray]:
    """Centre directions (N, 3) and angular radii (N,) of the square cells of half-side ``half`` around xy.

    The gnomonic map sends the square's sides to great circles, so the cell is a convex spherical
    quadrilateral (smaller than a hemisphere) and its farthest point from the centre is a corner.
    """
    centers = face_directions(face, xy)
    radius = np.zeros(len(xy))
    for corner in _CORNERS:
        corner_dir = face_directions(face, xy + half * corner)
        radius = np.maximum(radius, np.arccos(np.clip(np.sum(centers * corner_dir, axis=1), -1.0, 1.0)))
    return centers, radius


def axis_turn(theta: float, rho: np.ndarray | float) -> np.ndarray:
    """psi = 4 asin(sin(theta / 2) sin(rho / 2)): the largest angle between exp(theta [a]) and exp(theta [a_c])
    when angle(a, a_c) <= rho (quaternions: cos(psi / 2) = 1 - 2 sin^2(theta / 2) sin^2(rho / 2))."""
    return 4.0 * np.arcsin(np.clip(math.sin(theta / 2) * np.sin(np.minimum(rho, np.pi) / 2), 0.0, 1.0))


def cells_feasible(problem, motion: int, centers: np.ndarray, radius: np.ndarray, eps: float,
                   max_constraints: int, witness: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Whether each cell (centres (N, 3), radii (N,)) may hold an axis of A(eps) of one motion: (N,) bool, and a
    direction t_A (N, 3) that meets the cell's rows (NaN where none is known).

    ``problem`` is the FeasibilityProblem whose correspondences are tested (its screening subset where it has
    one: :func:`axis_problem`).  False is proven (Algorithm 1's pre-tests or an infeasible LP); True is undecided.
    ``witness`` (N, 3), NaN for none: a direction each cell's LP is skipped for if it meets the cell's rows (its
    parent's), as it is for the pyramids' cone axis; keeping a cell is always valid.  Over a search of 20 poses
    with 1-degree robot errors they leave 47 % of the cells' LPs (71,575 of 152,428; the cone axes alone 51 %, the
    parents' witnesses alone 66 %), with the same verdicts.
    """
    keep = np.ones(len(centers), bool)
    found = np.full((len(centers), 3), np.nan)
    if len(centers) == 0:
        return keep, found
    theta = float(problem.beta[motion])
    u_t, v_t, cross_map = problem.motion_bearings(motion)
    psi = float(np.max(axis_turn(theta, radius)))
    r_a = rotation_from_vector(centers * theta).reshape(-1, 3, 3)
    infeasible, normals, use, _, cone = select_constraints(r_a, u_t, v_t, cross_map, 0.0, eps, psi, max_constraints)
    keep &= ~infeasible
    if normals is None or cone is None:
        return keep, found
    axis, cos_rho = cone
    pending = keep & np.any(use, axis=1) & (cos_rho > 0)
    if witness is not None:
        # The rows are n . t >= 0 (t scaled to m . t = 1 in the LP): a witness meeting them is that LP's point.
        met = pending & np.all((np.einsum("kfc,kc->kf", normals, np.nan_to_num(witness)) >= 0) | ~use, axis=1)
        met &= np.all(np.isfinite(witness), axis=1) & (np.einsum("kc,kc->k", axis, np.nan_to_num(witness)) > 0)
        found[met], pending = witness[met], pending & ~met
    # The pyramids' cone axis itself (p = 0 below) often meets every row: no LP either.
    central = pending & np.all((np.einsum("kfc,kc->kf", normals, axis) >= 0) | ~use, axis=1)
    found[central], pending = axis[central], pending & ~central
    # Every direction the kept pyramids leave is within rho < pi/2 of m, so m . t = 1 loses none: t = m + E p.
    idx = np.flatnonzero(pending)
    m = axis[idx] / np.linalg.norm(axis[idx], axis=1, keepdims=True)
    e1 = np.cross(m, np.where((np.abs(m[:, 0]) < 0.9)[:, None], (1.0, 0.0, 0.0), (0.0, 1.0, 0.0)))
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    tangent = np.stack([e1, np.cross(m, e1)], axis=2)  # (K, 3, 2)
    rows = np.einsum("kfc,kcj->kfj", normals[idx], tangent)
    rhs = -np.einsum("kfc,kc->kf", normals[idx], m)
    highs = problem.highs()
    for n, k in enumerate(idx):
        margin, p, _ = solve_max_margin(highs, rows[n][use[k]], rhs[n][use[k]])
        if margin < -LP_TOLERANCE:
            keep[k] = False
        elif margin >= 0 and math.isfinite(margin):
            found[k] = m[n] + tangent[n] @ p
    return keep, found


def axis_problem(problem):
    """The FeasibilityProblem the cells are tested on: the screening subset where there is one (algorithms.py).

    Fewer rows are a relaxation too, and a cell's test costs in proportion to the correspondences.
    """
    return problem if problem.screen is None else problem.screen


# cells_feasible (motion, centres, radii, eps, witnesses) -> (feasible, witnesses)
CellTest = Callable[[int, np.ndarray, np.ndarray, float, np.ndarray], tuple[np.ndarray, np.ndarray]]


@dataclass
class _MotionCells:
    """The live cells of one motion: all of half-side ``half`` on their face."""

    motion: int
    theta: float
    axis_b: np.ndarray  # (3,) unit axis b of R_B
    face: np.ndarray  # (N,)
    xy: np.ndarray  # (N, 2)
    half: float
    centers: np.ndarray  # (N, 3)
    radius: np.ndarray  # (N,)
    witness: np.ndarray  # (N, 3): a direction t_A meeting the cell's rows at its last test, NaN for none


class AxisSets:
    """The cells of A_i(eps) for every motion of a FeasibilityProblem, refined as the search needs them.

    Lives in the search's process; :meth:`prune` is called once per level, before the cubes go to the workers.
    """

    def __init__(self, problem, test_cells: CellTest) -> None:
        """``problem`` the search's FeasibilityProblem, ``test_cells`` :func:`cells_feasible` of its
        :func:`axis_problem` (pool.Tester.test_cells runs it in the workers)."""
        problem = axis_problem(problem)
        self._test_cells = test_cells
        self._motions: list[_MotionCells] = []
        self.cell_tests = 0
        self.seconds = 0.0  # wall time in prune
        self.active = True  # False once they stop paying (search.py): prune then keeps every cube
        for i, rotation_b in enumerate(problem.rotation_b):
            theta = float(problem.beta[i])
            if theta < MIN_ANGLE or problem.bounds[i + 1] - problem.bounds[i] < 2:
                continue
            face, xy = np.arange(6), np.zeros((6, 2))
            centers, radius = cell_geometry(face, xy, 1.0)
            self._motions.append(_MotionCells(i, theta, unit_axis(rotation_b), face, xy, 1.0, centers, radius,
                                              np.full((6, 3), np.nan)))
        # The motions with the largest rotations first: their axes move most with R_X, so they refute most.
        self._motions.sort(key=lambda cells: -cells.theta)

    def prune(self, centers: np.ndarray, sigma: float, eps: float) -> np.ndarray:
        """Which cubes (centres (K, 3) rotation vectors, half-side sigma) may hold a residual <= eps: (K,) bool."""
        alive = np.ones(len(centers), bool)
        if eps >= np.pi / 2 or len(centers) == 0 or not self.active:
            return alive
        start = time.perf_counter()
        r = cube_rotation_radius(sigma)
        rotation_c = rotation_from_vector(centers).reshape(-1, 3, 3)
        for cells in self._motions:
            idx = np.flatnonzero(alive)
            if len(idx) == 0:
                break
            caps = rotation_c[idx] @ cells.axis_b
            self._refine(cells, caps, r, eps)
            if len(cells.centers) == 0:
                alive[:] = False
                break
            alive[idx[~_meets_a_cell(cells, caps, r)]] = False
        self.seconds += time.perf_counter() - start
        return alive

    def _refine(self, cells: _MotionCells, caps: np.ndarray, r: float, eps: float) -> None:
        """Keeps the cells that meet a cap (radius r around ``caps`` (K, 3)), split until their radius is <= r / 2."""
        tree = cKDTree(caps)
        while True:
            reach = 2.0 * np.sin(np.minimum((r + cells.radius) / 2.0, np.pi / 2))  # chord of r + rho
            self._keep(cells, tree.query_ball_point(cells.centers, reach, return_length=True) > 0)
            if len(cells.centers) == 0 or np.max(cells.radius) <= r / 2:
                return
            half = cells.half / 2
            cells.face = np.tile(cells.face, 4)
            cells.xy = np.concatenate([cells.xy + half * corner for corner in _CORNERS])
            cells.half = half
            cells.centers, cells.radius = cell_geometry(cells.face, cells.xy, half)
            feasible, cells.witness = self._test_cells(cells.motion, cells.centers, cells.radius, eps,
                                                       np.tile(cells.witness, (4, 1)))
            self.cell_tests += len(feasible)
            self._keep(cells, feasible)

    @staticmethod
    def _keep(cells: _MotionCells, mask: np.ndarray) -> None:
        cells.face, cells.xy, cells.centers, cells.radius = cells.face[mask], cells.xy[mask], cells.centers[mask], cells.radius[mask]
        cells.witness = cells.witness[mask]


def _meets_a_cell(cells: _MotionCells, caps: np.ndarray, r: float) -> np.ndarray:
    """Whether each cap (radius r around ``caps`` (K, 3)) meets a cell: angle(cap, centre) <= r + that cell's radius
    for some cell, (K,) bool.  The cells' radii differ by up to 3x over a face (the gnomonic map), so each is its own."""
    tree = cKDTree(cells.centers)
    distance, nearest = tree.query(caps)
    angle = 2.0 * np.arcsin(np.minimum(distance / 2.0, 1.0))
    meets = angle <= r + cells.radius[nearest]
    # Past the nearest centre, only a cell within r + the largest radius can meet the cap.
    reach = 2.0 * np.sin(np.minimum((r + float(np.max(cells.radius))) / 2.0, np.pi / 2))
    for k in np.flatnonzero(~meets & (angle <= r + float(np.max(cells.radius)))):
        near = np.asarray(tree.query_ball_point(caps[k], reach), dtype=np.int64)
        gap = 2.0 * np.arcsin(np.minimum(np.linalg.norm(cells.centers[near] - caps[k], axis=1) / 2.0, 1.0))
        meets[k] = bool(np.any(gap <= r + cells.radius[near]))
    return meets


def unit_axis(rotation: np.ndarray) -> np.ndarray:
    """Unit rotation axis (3,) of a rotation of angle in (0, pi]."""
    vector = vector_from_rotation(rotation)
    return vector / np.linalg.norm(vector)
