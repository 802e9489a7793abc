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

PLANAR_ITERATIONS = 60  # bisection steps of planar_feasibility (the bracket shrinks 2^-60: to rounding)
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
    one: :func:`axis_problem`).  False is proven (Algorithm 1's pre-tests, :func:`planar_feasibility` or an
    infeasible LP); True is undecided.  ``witness`` (N, 3), NaN for none: a direction each cell's test is skipped
    for if it meets the cell's rows (its parent's), as it is for the pyramids' cone axis; keeping a cell is always
    valid.  Over a search of 20 poses with 1-degree robot errors they leave 47 % of the cells' tests (71,575 of
    152,428; the cone axes alone 51 %, the parents' witnesses alone 66 %), with the same verdicts, and
    planar_feasibility decides every one of those left (no LP).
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
    # The parent's witness, then the pyramids' cone axis itself (p = 0 below): a direction meeting the rows is a point
    # of the LP, and the cell needs no test.
    for candidate in ([] if witness is None else [witness]) + [axis]:
        met = pending & _meets_rows(normals, use, axis, candidate)
        found[met], pending = candidate[met], pending & ~met
    # Every direction the kept pyramids leave is within rho < pi/2 of m, so m . t = 1 loses none: t = m + E p.
    idx = np.flatnonzero(pending)
    m = axis[idx] / np.linalg.norm(axis[idx], axis=1, keepdims=True)
    e1 = np.cross(m, np.where((np.abs(m[:, 0]) < 0.9)[:, None], (1.0, 0.0, 0.0), (0.0, 1.0, 0.0)))
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    tangent = np.stack([e1, np.cross(m, e1)], axis=2)  # (K, 3, 2)
    rows = np.einsum("kfc,kcj->kfj", normals[idx], tangent)
    rhs = -np.einsum("kfc,kc->kf", normals[idx], m)
    # Cells are decided without HiGHS where planar_feasibility can (3x faster than 0.13 ms per LP of 3 columns,
    # mostly HiGHS's setup); the others get the LP.
    cos_idx = cos_rho[idx]
    verdict, planar = planar_feasibility(rows, rhs, use[idx], 2.0 * np.sqrt(1.0 - cos_idx**2) / cos_idx + 1.0)
    keep[idx[verdict < 0]] = False
    solved = verdict > 0
    found[idx[solved]] = m[solved] + np.einsum("kcj,kj->kc", tangent[solved], planar[solved])
    highs = problem.highs()
    for n, k in enumerate(idx):
        if verdict[n]:
            continue
        margin, p, _ = solve_max_margin(highs, rows[n][use[k]], rhs[n][use[k]])
        if margin < -LP_TOLERANCE:
            keep[k] = False
        elif margin >= 0 and math.isfinite(margin):
            found[k] = m[n] + tangent[n] @ p
    return keep, found


def _meets_rows(normals: np.ndarray, use: np.ndarray, axis: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """Which cells' rows n . t >= 0 (normals (K, F, 3), use (K, F)) the directions t (K, 3; NaN: none) meet, on the
    side of the cone axis m (K, 3) where the LP's t lies (m . t > 0, scaled to m . t = 1): (K,) bool."""
    t = np.nan_to_num(direction)
    return (np.all(np.isfinite(direction), axis=1) & (np.einsum("kc,kc->k", axis, t) > 0)
            & np.all((np.einsum("kfc,kc->kf", normals, t) >= 0) | ~use, axis=1))


def planar_feasibility(rows: np.ndarray, rhs: np.ndarray, use: np.ndarray, reach: np.ndarray,
                       iterations: int = PLANAR_ITERATIONS) -> tuple[np.ndarray, np.ndarray]:
    """Whether {p : rows p >= rhs - LP_TOLERANCE} is empty, for K planar problems at once, without an LP.

    rows (K, F, 2), rhs (K, F), use (K, F) bool, reach (K,) > 0 the half-width of the bracket searched for x = p_1.
    For fixed x the rows bound p_2 between lines, so the problem is feasible iff g(x) = min of the upper lines - max
    of the lower ones is >= 0 somewhere; g is concave, and a bisection on the sign of its supergradient brackets its
    maximum.  Two points x_l < x_r with supergradients s_l >= 0 >= s_r bound g everywhere by
    min(g_l + s_l (x - x_l), g_r + s_r (x - x_r)), whose largest value below 0 proves the rows infeasible.  Rows
    nearly parallel to p_2 (|a_2| < 1e-6 |a|) are left out of g (fewer rows: a relaxation, still a proof).
    Returns (verdict (K,): -1 proven infeasible, 1 a point p (K, 2) meets every row, 0 undecided (ask the LP)).
    """
    k_cells = len(rows)
    verdict, point = np.zeros(k_cells, int), np.full((k_cells, 2), np.nan)
    if k_cells == 0:
        return verdict, point
    a1, a2, b = rows[..., 0], rows[..., 1], rhs - LP_TOLERANCE
    steep = use & (np.abs(a2) >= 1e-6 * np.hypot(a1, a2))
    upper, lower = steep & (a2 < 0), steep & (a2 > 0)
    safe = np.where(steep, a2, 1.0)
    slope, offset = -a1 / safe, b / safe  # the line of each row: p_2 = offset + slope x (>= for lower, <= for upper)

    def evaluate(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """g (K,), a supergradient (K,) and the middle p_2 (K,) at x (K,)."""
        line = offset + slope * x[:, None]
        up = np.where(upper, line, np.inf)
        low = np.where(lower, line, -np.inf)
        iu, il = np.argmin(up, axis=1), np.argmax(low, axis=1)
        top, bottom = up[np.arange(k_cells), iu], low[np.arange(k_cells), il]
        grad = np.where(np.isfinite(top), slope[np.arange(k_cells), iu], 0.0) - np.where(
            np.isfinite(bottom), slope[np.arange(k_cells), il], 0.0)
        # One side open: a unit inside the other side's line, clear of the rows' tolerance.
        middle = np.where(np.isfinite(top) & np.isfinite(bottom), (top + bottom) / 2,
                          np.where(np.isfinite(top), top - 1.0, np.where(np.isfinite(bottom), bottom + 1.0, 0.0)))
        return top - bottom, grad, middle

    lo, hi = -reach.astype(float), reach.astype(float)
    g_lo, s_lo, m_lo = evaluate(lo)
    g_hi, s_hi, m_hi = evaluate(hi)
    bracketed = (s_lo >= 0) & (s_hi <= 0)
    for x, g, middle in ((lo, g_lo, m_lo), (hi, g_hi, m_hi)):
        found = (g >= 0) & np.isnan(point[:, 0])
        point[found] = np.column_stack([x, middle])[found]
    for _ in range(iterations):
        open_ = bracketed & np.isnan(point[:, 0])
        if not np.any(open_):
            break
        x = (lo + hi) / 2
        g, grad, middle = evaluate(x)
        found = open_ & (g >= 0)
        point[found] = np.column_stack([x, middle])[found]
        rising = open_ & (grad > 0)
        lo, g_lo, s_lo = np.where(rising, x, lo), np.where(rising, g, g_lo), np.where(rising, grad, s_lo)
        falling = open_ & ~rising
        hi, g_hi, s_hi = np.where(falling, x, hi), np.where(falling, g, g_hi), np.where(falling, grad, s_hi)
    # The two supporting lines cross at x_c; their common value there bounds g everywhere.  (g is +inf only where
    # a point was found: those cells are not refuted, whatever inf - inf gives.)
    spread = s_lo - s_hi
    with np.errstate(invalid="ignore"):
        cross = np.where(spread > 0, (g_hi - g_lo + s_lo * lo - s_hi * hi) / np.where(spread > 0, spread, 1.0), lo)
        bound = np.where(spread > 0, g_lo + s_lo * (cross - lo), np.minimum(g_lo, g_hi))
    scale = 1.0 + np.max(np.where(steep, np.abs(offset) + np.abs(slope) * reach[:, None], 0.0), axis=1)
    verdict[bracketed & np.isnan(point[:, 0]) & (bound < -1e-12 * scale)] = -1
    # A point counts only if it meets every row used, the nearly parallel ones too (as the LP's margin >= 0 would).
    has = np.isfinite(point[:, 0])
    meets = np.all((np.einsum("kfc,kc->kf", rows, np.nan_to_num(point)) >= rhs) | ~use, axis=1)
    verdict[has & meets] = 1
    return verdict, point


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
