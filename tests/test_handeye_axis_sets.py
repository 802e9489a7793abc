"""The per-motion sets of camera rotation axes (handeye/axis_sets.py): valid by sampling, and they refute.

R_A_i = exp(theta_i [R_X b_i]_x) (Heller, Havlena, Pajdla, PAMI 2016, Sect. 2).  The bounds (axis_turn, the cells'
radii and tiling) are checked against sampled rotations and points; cells_feasible and AxisSets.prune against
axes and rotations whose residual is known: the truth's and the optimum's (a_i = R_X b_i and their t_A), and
sampled axes with the best t_A found for them.  Where the probes can be near the edge of the sets, a lower eps
must refute some, so that the probes are not vacuous.
"""

import functools
from dataclasses import replace

import numpy as np
import pytest
from scipy.optimize import minimize
from scipy.spatial.transform import Rotation

from colmap_autocal.handeye.algorithms import MAX_CONSTRAINTS, FeasibilityProblem
from colmap_autocal.handeye.axis_sets import (
    MIN_ANGLE,
    AxisSets,
    axis_problem,
    axis_turn,
    cell_geometry,
    cells_feasible,
    face_directions,
    unit_axis,
)
from colmap_autocal.handeye.geometry import (
    camera_translations,
    cube_meets_ball,
    cube_rotation_radius,
    rotation_from_vector,
    subdivide,
    vector_from_rotation,
)
from colmap_autocal.handeye.search import _polish, solve_branch_and_bound
from colmap_autocal.testing.handeye_cases import narrow_ball_case, planar_case, wide_ball_case

CASES = [planar_case, narrow_ball_case, wide_ball_case]
SLACK = 1 + 1e-9  # eps just above a residual: the LPs decide at 1e-9


def _units(rng, n):
    x = rng.normal(size=(n, 3))
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def _angle(a, b):
    """Angle (N,) between unit vectors (N, 3), stable at small angles (atan2, not arccos)."""
    return np.arctan2(np.linalg.norm(np.cross(a, b), axis=1), np.sum(a * b, axis=1))


def _face_xy(a):
    """Face (N,) and gnomonic point xy (N, 2) of unit vectors a (N, 3): the inverse of face_directions."""
    axis = np.argmax(np.abs(a), axis=1)
    rows = np.arange(len(a))
    face = 2 * axis + (a[rows, axis] < 0)
    scale = np.abs(a[rows, axis])[:, None]
    xy = np.stack([a[rows, (axis + 1) % 3], a[rows, (axis + 2) % 3]], axis=1) / scale
    return face, xy


@functools.cache
def _points(case):
    """The case's problem and two points (R_X, t'): the truth and the search's optimum polished from it."""
    data, truth = case()
    problem = FeasibilityProblem(data)
    rotation, t_true = truth[:3, :3], -truth[:3, :3].T @ truth[:3, 3] / problem.unit
    residual, chiral = problem.residuals(rotation, t_true)
    assert chiral
    return data, problem, ((rotation, t_true, residual), _polish(problem, rotation, t_true, residual))


def _motions(problem, rotation_x, t_prime):
    """Per motion with an axis: (i, theta, true axis a_i (3,), true t_A (3,), residual e_i of its correspondences)."""
    t_a = camera_translations(rotation_x, t_prime, problem.rotation_b, problem.t_b)
    out = []
    for i, rotation_b in enumerate(problem.rotation_b):
        theta = float(problem.beta[i])
        if theta < MIN_ANGLE:
            continue
        a = rotation_x @ unit_axis(rotation_b)
        assert np.allclose(rotation_from_vector(theta * a), rotation_x @ rotation_b @ rotation_x.T)  # R_A = exp(theta [a])
        e, chiral = _motion_residual(problem, i, theta, a, t_a[i])
        assert chiral
        out.append((i, theta, a, t_a[i], e))
    return out


def _motion_residual(problem, i, theta, a, t):
    """Max |e_ij| over motion i's correspondences at R_A = exp(theta [a]), t_A = t, and whether weak chirality holds."""
    w = rotation_from_vector(theta * a) @ problem._u_t[i]  # (3, m)
    v = problem._v_t[i]
    c = np.cross(v.T, w.T)
    t = t / np.linalg.norm(t)
    e = np.arcsin(np.clip(np.abs(c @ t) / np.linalg.norm(c, axis=1), 0.0, 1.0))
    return float(np.max(e)), bool(np.all((v - w).T @ t >= 0))


def _feasible(problem, i, theta, centers, radius, eps):
    assert theta == problem.beta[i]
    return cells_feasible(problem, i, centers, radius, eps, MAX_CONSTRAINTS)[0]


def _axis_sets(problem):
    """AxisSets testing its cells in this process, as pool.Tester.test_cells does with one worker."""
    return AxisSets(problem, lambda i, centers, radius, eps, witness: cells_feasible(
        axis_problem(problem), i, centers, radius, eps, MAX_CONSTRAINTS, witness))


def test_axis_turn_bounds_the_angle_between_rotations_of_near_axes():
    """angle(exp(theta [a])^T exp(theta [a_c])) <= psi(theta, rho) for angle(a, a_c) <= rho, theta in (0, pi],
    and = psi at angle rho (where psi <= pi: beyond it the angle wraps and psi only bounds it)."""
    rng = np.random.default_rng(0)
    n = 4000
    theta = np.pi * (1 - rng.uniform(size=n))  # (0, pi]
    rho = 10 ** rng.uniform(-5, np.log10(np.pi / 2), n)
    a_c = _units(rng, n)
    off = np.cross(a_c, rng.normal(size=(n, 3)))
    off /= np.linalg.norm(off, axis=1, keepdims=True)
    at_rho = rng.uniform(size=n) < 0.3
    alpha = np.where(at_rho, rho, rho * rng.uniform(size=n))
    a = np.cos(alpha)[:, None] * a_c + np.sin(alpha)[:, None] * off
    turn = Rotation.from_rotvec(theta[:, None] * a).inv() * Rotation.from_rotvec(theta[:, None] * a_c)
    angle = turn.magnitude()
    psi = np.array([axis_turn(t, r) for t, r in zip(theta, rho)])
    assert np.all(angle <= psi + 1e-12)
    exact = at_rho & (psi <= np.pi - 1e-6)
    assert np.count_nonzero(exact) > 800
    assert np.allclose(angle[exact], psi[exact], rtol=1e-9, atol=1e-14)


def _levels(count):
    """The cells (face (N,), xy (N, 2), half) of the first ``count`` levels, split as AxisSets refines them."""
    face, xy, half = np.arange(6), np.zeros((6, 2)), 1.0
    corners = np.array([(-1.0, -1.0), (-1.0, 1.0), (1.0, -1.0), (1.0, 1.0)])
    out = [(face, xy, half)]
    for _ in range(count - 1):
        half /= 2
        face, xy = np.tile(face, 4), np.concatenate([xy + half * c for c in corners])
        out.append((face, xy, half))
    return out


@pytest.mark.parametrize("half", [1.0, 0.3, 1 / 16, 1 / 512])
def test_cell_radius_holds_every_point_of_the_cell(half):
    """Points at random in a cell's square (face_directions) lie within its radius of its centre, and a corner
    reaches it; the inverse gnomonic map of the test takes them back to their xy."""
    rng = np.random.default_rng(1)
    n, per = 200, 50
    face = rng.integers(0, 6, n)
    xy = rng.uniform(-1 + half, 1 - half, (n, 2)) if half < 1 else np.zeros((n, 2))
    centers, radius = cell_geometry(face, xy, half)
    assert np.allclose(np.linalg.norm(centers, axis=1), 1.0)
    offsets = np.vstack([np.array([(-1, -1), (-1, 1), (1, -1), (1, 1)]), rng.uniform(-1, 1, (per - 4, 2))])
    farthest = np.zeros(n)
    for offset in offsets:
        points = face_directions(face, xy + half * offset)
        angle = _angle(points, centers)
        assert np.all(angle <= radius + 1e-12)
        farthest = np.maximum(farthest, angle)
        back_face, back_xy = _face_xy(points)
        inside = np.all(np.abs(xy + half * offset) < 1 - 1e-9, axis=1)
        assert np.all(back_face[inside] == face[inside])
        assert np.allclose(back_xy[inside], (xy + half * offset)[inside])
    assert np.allclose(farthest, radius, rtol=1e-6)  # a corner reaches it


def test_the_cells_of_a_level_tile_the_sphere():
    """Every random unit vector lies in exactly one cell of each level (inside the four great circles through
    consecutive corners), and the level's cells' solid angles sum to 4 pi."""
    rng = np.random.default_rng(2)
    points = _units(rng, 3000)
    cyclic = np.array([(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)])
    for face, xy, half in _levels(4):
        corners = np.stack([face_directions(face, xy + half * c) for c in cyclic], axis=1)  # (N, 4, 3)
        centers, _ = cell_geometry(face, xy, half)
        inside = np.ones((len(points), len(face)), bool)
        for k in range(4):
            normal = np.cross(corners[:, k], corners[:, (k + 1) % 4])  # (N, 3)
            side = np.sign(np.sum(normal * centers, axis=1))
            inside &= (points @ normal.T) * side >= 0
        assert np.all(np.count_nonzero(inside, axis=1) == 1)
        # Solid angle of the spherical quadrilateral: two triangles (Van Oosterom and Strackee).
        total = 0.0
        for p, q, r in ((0, 1, 2), (0, 2, 3)):
            a, b, c = corners[:, p], corners[:, q], corners[:, r]
            num = np.abs(np.sum(a * np.cross(b, c), axis=1))
            den = 1 + np.sum(a * b, axis=1) + np.sum(b * c, axis=1) + np.sum(c * a, axis=1)
            total += np.sum(2 * np.arctan2(num, den))
        assert total == pytest.approx(4 * np.pi, rel=1e-12)


def _best_translation(problem, i, theta, a, t0):
    """A t_A (3,) that locally minimizes motion i's max |e_ij| at R_A = exp(theta [a]) with weak chirality (SLSQP
    from t0: min z subject to |c_j . t| <= z |c_j|, t . (v_j - w_j) >= 0, |t| = 1), and that residual."""
    w = rotation_from_vector(theta * a) @ problem._u_t[i]
    v = problem._v_t[i]
    c = np.cross(v.T, w.T)
    c /= np.linalg.norm(c, axis=1, keepdims=True)
    b = (v - w).T
    rows = np.vstack([np.column_stack([-c, np.ones(len(c))]), np.column_stack([c, np.ones(len(c))]),
                      np.column_stack([b, np.zeros(len(b))])])
    t0 = t0 / np.linalg.norm(t0)
    found = minimize(lambda x: x[3], np.r_[t0, np.max(np.abs(c @ t0))], jac=lambda x: np.r_[0.0, 0.0, 0.0, 1.0],
                     method="SLSQP", options={"maxiter": 100, "ftol": 1e-15},
                     constraints=[{"type": "ineq", "fun": lambda x: rows @ x, "jac": lambda x: rows},
                                  {"type": "eq", "fun": lambda x: x[:3] @ x[:3] - 1.0, "jac": lambda x: np.r_[2 * x[:3], 0.0]}])
    candidates = [t0, found.x[:3]] if found.success else [t0]
    scored = [(*_motion_residual(problem, i, theta, a, t), t) for t in candidates]
    chiral = [s for s in scored if s[1]]
    best = min(chiral, key=lambda s: s[0]) if chiral else scored[0]
    return best[2], best[0], best[1]


def _least_squares_direction(problem, i, theta, a):
    """The unit t (3,) minimizing sum_j (c_j . t)^2 over motion i's unit normals at R_A = exp(theta [a]), on the
    side of weak chirality for most correspondences: a start for :func:`_best_translation` far from the truth."""
    w = rotation_from_vector(theta * a) @ problem._u_t[i]
    v = problem._v_t[i]
    c = np.cross(v.T, w.T)
    t = np.linalg.svd(c / np.linalg.norm(c, axis=1, keepdims=True))[2][-1]
    return t if np.sum((v - w).T @ t) >= 0 else -t


@pytest.mark.parametrize("case", CASES)
def test_cells_holding_the_true_axis_are_kept_at_its_motion_residual(case):
    """At the truth and at the optimum, cells (radius 0.3 to 0.002) whose square holds a motion's axis a_i = R_X b_i
    anywhere are kept at eps = that motion's own residual e_i (its t_A meets every band and weak chirality)."""
    _, problem, points = _points(case)
    rng = np.random.default_rng(3)
    radii = []
    for rotation_x, t_prime, _ in points:
        for i, theta, a, _, e in _motions(problem, rotation_x, t_prime):
            face, xy = _face_xy(a[None])
            for half in np.geomspace(0.25, 0.0015, 5):
                cells = xy + half * rng.uniform(-1, 1, (4, 2))
                centers, radius = cell_geometry(np.repeat(face, 4), cells, half)
                assert np.all(_angle(np.broadcast_to(a, centers.shape), centers) <= radius)
                assert np.all(_feasible(problem, i, theta, centers, radius, e * SLACK)), (i, half, e)
                radii.append(np.max(radius))
    assert max(radii) > 0.25 and min(radii) < 0.003


@pytest.mark.parametrize("case", CASES)
def test_cells_keep_every_sampled_axis_at_its_best_translation(case):
    """Cells (half-side 0.003 to 0.03) 0.02 to 0.3 rad from a motion's true axis, and axes a in them (the corner
    nearest a_i, where the residual is lowest, and one at random): where the best t_A found for a (SLSQP) has
    residual r, the cell is kept at eps = r.  On every 5th correspondence (12 per motion, fewer than
    max_constraints: Algorithm 1 takes every pair and is nearly exact) the probes are near the edge of A(eps):
    at 0.7 r some cells are refuted."""
    data, full, points = _points(case)
    pick = np.concatenate([np.arange(a, b, 5) for a, b in zip(full.bounds[:-1], full.bounds[1:])])
    problem = FeasibilityProblem(replace(data, u=full.u[pick], v=full.v[pick], motion=full.motion[pick]))
    rotation_x, t_prime, _ = points[1]
    rng = np.random.default_rng(4)
    probes = refuted = 0
    for i, theta, a_i, t_a, _ in _motions(problem, rotation_x, t_prime):
        for _ in range(4):
            distance = 10 ** rng.uniform(-1.7, -0.5)
            off = np.cross(a_i, rng.normal(size=3))
            a_c = np.cos(distance) * a_i + np.sin(distance) * off / np.linalg.norm(off)
            half = 10 ** rng.uniform(-2.5, -1.5)
            face, xy = _face_xy(a_c[None])
            centers, radius = cell_geometry(face, xy, half)
            corners = face_directions(np.repeat(face, 4), xy + half * np.array([(-1, -1), (-1, 1), (1, -1), (1, 1)]))
            nearest = corners[np.argmax(corners @ a_i)]
            for axis in (nearest, face_directions(face, xy + half * rng.uniform(-1, 1, (1, 2)))[0]):
                found = [_best_translation(problem, i, theta, axis, start)
                         for start in (t_a, _least_squares_direction(problem, i, theta, axis))]
                residuals = [r for _, r, chiral in found if chiral]
                if not residuals:
                    continue
                r = min(residuals)
                assert _feasible(problem, i, theta, centers, radius, r * SLACK)[0], (i, half, distance, r)
                probes += 1
                refuted += not _feasible(problem, i, theta, centers, radius, 0.7 * r)[0]
    assert probes >= 30 and refuted >= 3, (probes, refuted)


def _nested_prune(problem, point, eps, rng, sigmas):
    """Prunes cubes of half-sides ``sigmas`` (decreasing) around ``point`` (3,) at eps, as the search does: each
    level the children of the last level's kept cubes (those within two half-sides of the point); the first holds
    the point off-centre.  Returns, per level down to the first that refutes the point's cube, (whether the cube
    holding the point was kept, cubes, refuted)."""
    axes = _axis_sets(problem)
    centers = (point + sigmas[0] * rng.uniform(-1, 1, 3))[None]
    out = []
    for k, sigma in enumerate(sigmas):
        keep = axes.prune(centers, sigma, eps)
        holding = np.all(np.abs(centers - point) <= sigma, axis=1)
        assert np.count_nonzero(holding) >= 1
        out.append((bool(np.all(keep[holding])), len(centers), int(np.count_nonzero(~keep))))
        if not out[-1][0]:
            break
        if k + 1 < len(sigmas):
            children = subdivide(centers[keep], sigma)
            centers = children[np.max(np.abs(children - point), axis=1) <= 2 * sigmas[k + 1]]
    return out


@pytest.mark.parametrize("case", CASES)
def test_prune_keeps_the_cubes_holding_the_truth_and_the_optimum(case):
    """Nested cubes of half-side 0.2 down to 0.002 holding the true R_X (off-centre) are kept at eps = its residual,
    and so are those holding the optimum at its (lower) residual."""
    _, problem, points = _points(case)
    rng = np.random.default_rng(5)
    for rotation_x, _, residual in points:
        levels = _nested_prune(problem, vector_from_rotation(rotation_x), residual * SLACK, rng,
                               0.2 / 2.0 ** np.arange(7))
        assert all(kept for kept, _, _ in levels), levels


def test_search_with_and_without_axis_sets_bounds_what_both_find(monkeypatch):
    """The wide ball from the truth, on a prior cube of half-side 0.05 around it (off-centre), down to sigma_min
    4e-3: with and without the axis sets the search finds residuals <= the truth's, the lower bound proven with
    them is <= both residuals, and they refute cubes (fewer cube tests)."""
    monkeypatch.setattr("colmap_autocal.handeye.search.LOWER_BOUND_MIN_SECONDS", 0.5)  # speed only
    data, problem, points = _points(wide_ball_case)
    rotation_x, t_prime, truth_residual = points[0]
    truth = np.eye(4)
    truth[:3, :3], truth[:3, 3] = rotation_x, -rotation_x @ t_prime * problem.unit
    center = vector_from_rotation(rotation_x) + np.random.default_rng(6).uniform(-0.025, 0.025, 3)
    found = {flag: solve_branch_and_bound(data, initial=truth, workers=1, root_center=center, root_half_side=0.05,
                                          sigma_min=4e-3, axis_sets=flag, lower_bound=flag) for flag in (True, False)}
    for result in found.values():
        assert result.stopped_by == "sigma_min"
        assert result.residual_linf_rad <= truth_residual
    assert 0 < found[True].lower_bound_rad <= min(r.residual_linf_rad for r in found.values()) * (1 + 1e-12)
    assert found[True].axis_rejected > 0 and found[False].axis_rejected == 0
    assert found[True].nodes < found[False].nodes


def test_axis_sets_refute_most_coarse_cubes_of_the_ball_and_none_near_the_optimum():
    """The planar target at half-side 0.098 over the whole ball of rotations (subdivided from [-pi, pi]^3 as
    search.py does), eps = 1.2 x the optimum's residual: prune refutes over 90 % of the cubes (98.9 % measured),
    keeps the cube holding the optimum and every cube whose centre is within 0.1 rad + the cube's radius of it
    (14 cubes; the nearest refuted is 0.44 rad away)."""
    _, problem, points = _points(planar_case)
    rotation_x, _, residual = points[1]
    centers, sigma = _ball_cubes(0.1)
    keep = _axis_sets(problem).prune(centers, sigma, 1.2 * residual)
    assert np.count_nonzero(~keep) > 0.9 * len(centers)
    alpha = vector_from_rotation(rotation_x)
    assert np.all(keep[np.all(np.abs(centers - alpha) <= sigma, axis=1)])
    distance = Rotation.from_rotvec(centers).inv() * Rotation.from_matrix(rotation_x)
    near = distance.magnitude() <= 0.1 + cube_rotation_radius(sigma)
    assert np.count_nonzero(near) >= 10 and np.all(keep[near])


def _ball_cubes(largest):
    """Centres (K, 3) and half-side of the first level of cubes of half-side <= ``largest`` that meet the ball of
    rotations, subdivided from [-pi, pi]^3 as search.py does."""
    centers, sigma = np.zeros((1, 3)), np.pi
    while sigma > largest:
        centers = subdivide(centers, sigma)
        sigma /= 2
        centers = centers[cube_meets_ball(centers, sigma)]
    return centers, sigma


def _containing_cells(axes, half):
    """Face (N,) and centre xy (N, 2) of the cells of half-side ``half`` (a level of the quadtree) holding ``axes``."""
    face, xy = _face_xy(axes)
    index = np.clip(np.floor((xy + 1) / (2 * half)), 0, round(1 / half) - 1)
    return face, -1 + half * (2 * index + 1)


def _one_motion(data, full, i, step=1):
    """The problem of motion i alone, on every ``step``-th of its correspondences (``full`` the case's problem)."""
    sel = np.flatnonzero(full.motion == i)[::step]
    return FeasibilityProblem(replace(data, rotation_b=data.rotation_b[[i]], t_b=data.t_b[[i]],
                                      rotation_a=data.rotation_a[[i]], t_a=data.t_a[[i]], u=full.u[sel], v=full.v[sel],
                                      motion=np.zeros(len(sel), int), pairs=data.pairs[[i]]))


@pytest.mark.parametrize("case", CASES)
def test_prune_keeps_the_cubes_holding_a_rotation_at_its_axis_best_residual(case):
    """One motion alone, on every 5th correspondence (as above: Algorithm 1 nearly exact), rotations R = Q R_X that
    turn its true axis by 0.1 to 0.3 rad: nested cubes (half-side 0.2 to 0.003) holding R are kept at eps = the
    best residual r found for the axis R b (SLSQP).  At 0.7 r the cube holding R is refuted at some level for
    some R: the probes are near the edge of the sets."""
    data, full, points = _points(case)
    rotation_x, t_prime, _ = points[1]
    rng = np.random.default_rng(9)
    probes = refuted = 0
    for i, theta, a_i, t_a, _ in _motions(full, rotation_x, t_prime)[:2]:
        one = _one_motion(data, full, i, 5)
        for _ in range(2):
            off = np.cross(a_i, rng.normal(size=3))
            turn = rotation_from_vector(10 ** rng.uniform(-1, -0.5) * off / np.linalg.norm(off))
            axis = turn @ a_i
            found = [_best_translation(one, 0, theta, axis, start)
                     for start in (t_a, _least_squares_direction(one, 0, theta, axis))]
            residuals = [r for _, r, chiral in found if chiral]
            if not residuals:
                continue
            point, sigmas = vector_from_rotation(turn @ rotation_x), 0.2 / 2.0 ** np.arange(7)
            levels = _nested_prune(one, point, min(residuals) * SLACK, rng, sigmas)
            assert all(kept for kept, _, _ in levels), levels
            probes += 1
            refuted += not all(kept for kept, _, _ in _nested_prune(one, point, 0.7 * min(residuals), rng, sigmas))
    assert probes >= 3 and refuted >= 2, (probes, refuted)


def test_cubes_refuted_by_one_motion_have_no_axis_in_its_cap_that_a_cell_keeps():
    """One motion (the wide ball's largest rotation) alone, eps 1.2 x the optimum's residual, the cubes of half-side
    0.098 of the ball: for the 12 refuted cubes nearest the live cells, 300 axes at random in each cap of radius
    sqrt(3) sigma around R_c b lie each in some cell (of a level the quadtree went through) that cells_feasible,
    run on that cell alone, refutes at eps.  So the refutation is justified by the cells, whatever prune's
    shortcuts (nearest centres, reach, lazy refinement)."""
    data, full, points = _points(wide_ball_case)
    one = _one_motion(data, full, int(np.argmax(full.beta)))
    eps = 1.2 * points[1][2]
    centers, sigma = _ball_cubes(0.1)
    axes = _axis_sets(one)
    keep = axes.prune(centers, sigma, eps)
    cells = axes._motions[0]
    theta, b = cells.theta, cells.axis_b
    r = cube_rotation_radius(sigma)
    caps = rotation_from_vector(centers[~keep]) @ b
    # How far each refuted cap is from meeting the nearest cell (its own radius): never below 0.
    gap = np.min(np.arccos(np.clip(caps @ cells.centers.T, -1, 1)) - cells.radius, axis=1) - r
    assert 0.5 * len(centers) < np.count_nonzero(~keep) < 0.95 * len(centers)  # 82.7 % measured: both kinds to check
    assert np.all(gap > -1e-9)
    rng = np.random.default_rng(8)
    halves = 2.0 ** -np.arange(1, round(-np.log2(cells.half)) + 1)
    for cap in caps[np.argsort(gap)[:12]]:
        off = np.cross(cap, rng.normal(size=(300, 3)))
        off /= np.linalg.norm(off, axis=1, keepdims=True)
        angle = r * np.sqrt(rng.uniform(size=300))
        samples = np.cos(angle)[:, None] * cap + np.sin(angle)[:, None] * off
        excluded = np.zeros(len(samples), bool)
        for half in halves:
            face, xy = _containing_cells(samples, half)
            for f, x in {(int(f), tuple(x)) for f, x in zip(face, xy)}:
                c, rad = cell_geometry(np.array([f]), np.array([x]), half)
                if not _feasible(one, 0, theta, c, rad, eps)[0]:
                    excluded |= (face == f) & np.all(xy == x, axis=1)
        assert np.all(excluded), np.count_nonzero(~excluded)



def test_witnesses_spare_lps_and_change_no_verdict(monkeypatch):
    """prune over the search's levels (cubes of half-side 0.2 to 0.05 meeting the ball, eps 1.2 x the optimum's
    residual) of the planar case with the parents' witnesses and without: the same cubes kept at every level, and
    cell tests spared (3.5 % measured, beside the cone axes' 40 %).  A cell's witnesses, tested again, decide it
    without a test."""
    import colmap_autocal.handeye.axis_sets as axis_sets

    _, problem, points = _points(planar_case)
    eps = 1.2 * points[1][2]
    lps = []  # the cells tested (planar_feasibility, then the LP where it does not decide): those a witness spares
    original, planar = axis_sets.solve_max_margin, axis_sets.planar_feasibility
    monkeypatch.setattr(axis_sets, "solve_max_margin", lambda *args: lps.append(1) or original(*args))
    monkeypatch.setattr(axis_sets, "planar_feasibility", lambda rows, *args: lps.extend([1] * len(rows)) or planar(rows, *args))
    screen = axis_problem(problem)
    blind = AxisSets(problem, lambda i, c, r, e, w: cells_feasible(screen, i, c, r, e, MAX_CONSTRAINTS))
    seeing = _axis_sets(problem)
    counts = {"blind": 0, "seeing": 0}
    for largest in (0.2, 0.1, 0.05):
        centers, sigma = _ball_cubes(largest)
        for name, axes in (("blind", blind), ("seeing", seeing)):
            lps.clear()
            keep = axes.prune(centers, sigma, eps)
            counts[name] += len(lps)
            if name == "blind":
                expected = keep
        np.testing.assert_array_equal(keep, expected)
        assert 0 < np.count_nonzero(~keep) < len(keep)
    assert counts["seeing"] < counts["blind"], counts
    cells = max(seeing._motions, key=lambda c: np.count_nonzero(np.all(np.isfinite(c.witness), axis=1)))
    has = np.all(np.isfinite(cells.witness), axis=1)
    lps.clear()
    kept, found = cells_feasible(screen, cells.motion, cells.centers[has], cells.radius[has], eps, MAX_CONSTRAINTS,
                                 cells.witness[has])
    assert np.all(kept) and len(lps) == 0 and np.count_nonzero(has) > 10
    np.testing.assert_array_equal(found, cells.witness[has])


def test_planar_feasibility_agrees_with_highs():
    """Random planar row sets (12 rows; feasible, empty, unbounded, with rows parallel to p_2 and duplicated): where
    planar_feasibility decides, HiGHS's margin LP agrees (refuted: margin < -1e-9; feasible: its point meets every
    row), and it decides nearly all those without rows on p_1 alone."""
    from colmap_autocal.handeye.axis_sets import planar_feasibility
    from colmap_autocal.handeye.lp import margin_lp_highs, solve_max_margin

    rng = np.random.default_rng(12)
    k, f = 600, 12
    rows = rng.normal(size=(k, f, 2))
    rows[:100, :3, 1] = 0.0  # rows on p_1 alone
    rows[100:150, 3] = rows[100:150, 4]  # duplicates
    rows[150:200, 5, 1] = 1e-9  # nearly parallel to p_2
    anchor = rng.normal(size=(k, 2)) * rng.choice([0.1, 1.0, 10.0], size=(k, 1))
    # rhs below / above the rows' values at an anchor point: feasible sets of every size, and empty ones
    rhs = np.einsum("kfc,kc->kf", rows, anchor) + rng.normal(scale=0.5, size=(k, f)) - rng.choice([0.0, 0.3], size=(k, 1))
    use = rng.uniform(size=(k, f)) < 0.9
    use[200:250, :] = False
    use[200:250, :2] = True  # two rows only: unbounded
    verdict, point = planar_feasibility(rows, rhs, use, np.full(k, 50.0))
    highs = margin_lp_highs()
    margins = np.array([solve_max_margin(highs, rows[n][use[n]], rhs[n][use[n]])[0] for n in range(k)])
    assert np.all(margins[verdict < 0] < -1e-9)
    feasible = verdict > 0
    assert np.all((np.einsum("kfc,kc->kf", rows[feasible], point[feasible]) >= rhs[feasible]) | ~use[feasible])
    assert np.all(margins[feasible] >= -1e-9)
    assert np.count_nonzero(verdict < 0) > 50 and np.count_nonzero(feasible) > 50  # both verdicts occur
    # Undecided: the LP's optimum lies outside the bracket (|p_1| > 50) or at the tolerance's edge.
    # Undecided (the LP then decides): mostly the sets with rows on p_1 alone, which g leaves out.
    assert np.count_nonzero(verdict[100:] == 0) <= 0.02 * k, np.flatnonzero(verdict == 0)
