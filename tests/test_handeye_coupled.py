"""The coupled LP of the hand-eye search (handeye/coupled.py: one turn d for all motions, W = d t'^T lifted, bounded
by its McCormick envelope and by the cones): valid by sampling, fails when the turn is left out, and it prunes."""

import numpy as np
import pytest

from colmap_autocal.handeye.algorithms import FeasibilityProblem
from colmap_autocal.handeye.baselines import solution_residual
from colmap_autocal.handeye.coupled import (
    box_norm_bounds,
    coupled_rows,
    mccormick_rows,
    t_prime_box,
)
from colmap_autocal.handeye.expansion import expansion_norms, second_order, symmetric_spectral_radius, third_order_bound
from colmap_autocal.handeye.geometry import (
    cube_rotation_radius,
    plane_angles,
    rotation_from_vector,
    vector_from_rotation,
)
from colmap_autocal.handeye.lp import quiet_highs
from colmap_autocal.handeye.outcome import hint_of, no_hints
from colmap_autocal.handeye.search import _polish
from colmap_autocal.testing.handeye_cases import narrow_ball_case, planar_case, pyramid_around, wide_ball_case


def _cone_around(t_a, rng):
    """Cones (axis (n, 3), cos rho (n,)) holding each true t_A, half-angles 0.01-0.4 rad, axes off by up to 0.8 rho."""
    rho = 10 ** rng.uniform(-2, -0.4, len(t_a))
    off = np.cross(t_a, rng.normal(size=(len(t_a), 3)))
    off /= np.linalg.norm(off, axis=1, keepdims=True)
    axis = t_a / np.linalg.norm(t_a, axis=1, keepdims=True) + np.tan(0.8 * rho * rng.uniform(0, 1, len(t_a)))[:, None] * off
    return axis / np.linalg.norm(axis, axis=1, keepdims=True), np.cos(rho)


@pytest.mark.parametrize("case", [planar_case, narrow_ball_case, wide_ball_case])
def test_rows_hold_at_every_sampled_rotation_of_the_cube(case):
    """At (R, t') in a cube (R at a corner: the largest |d|), with the one d of R and W = d t'^T, every row holds at
    eps = each correspondence's own residual, where they are tightest: with pyramids holding the centre's x and
    with cones holding the true t_A (dilated.py's), and the cone rows of W and the envelope too.  Some rows come
    within 1e-3 of binding, and the same rows built without the turn (sigma 0) fail at many samples.  A t' box
    holding t' (tighten_box's) bounds |x_i| in place of the pyramid where it is narrower: the rows hold too."""
    data, truth = case()
    problem = FeasibilityProblem(data)
    rng = np.random.default_rng(5)
    alpha = vector_from_rotation(truth[:3, :3])
    t_true = -truth[:3, :3].T @ truth[:3, 3] / problem.unit
    tightest, broken, samples = np.inf, 0, 30
    for _ in range(samples):
        sigma = 10 ** rng.uniform(-4, -1.3)
        center = alpha + rng.normal(0, 0.01, 3)
        rotation = rotation_from_vector(center + sigma * rng.choice([-1.0, 1.0], 3))
        r_c = rotation_from_vector(center)
        t_prime = t_true + rng.normal(0, 0.05, 3)
        residuals = plane_angles(problem.terms(rotation, t_prime))
        r_a = r_c @ problem.rotation_b @ r_c.T
        g, h = r_c @ (problem.rotation_b - np.eye(3)), problem.t_b @ r_c.T
        s = np.einsum("nij,j->ni", g, t_prime) + h
        d = r_c @ vector_from_rotation(r_c.T @ rotation)  # R = R_c exp([e]) = exp([d]) R_c, |d| <= sqrt(3) sigma
        assert np.linalg.norm(d) <= cube_rotation_radius(sigma) * (1 + 1e-12)
        t_a = s @ rotation_from_vector(d).T
        x = np.concatenate([t_prime, d, np.outer(d, t_prime).ravel()])
        half = rng.uniform(0, 0.1, 3)
        envelope, envelope_rhs = mccormick_rows(t_prime - half * rng.uniform(0, 1, 3),
                                                t_prime + half * rng.uniform(0, 1, 3), cube_rotation_radius(sigma))
        assert np.min(envelope @ x - envelope_rhs) >= -1e-12
        w = np.einsum("kab,kb->ka", r_a[problem.motion], problem.u)
        m, n = len(problem.motion), len(s)
        edges = np.array([pyramid_around(y / np.linalg.norm(y), 10 ** rng.uniform(-3, -0.5), rng) for y in s])
        no_edges = np.full_like(edges, np.nan)
        cone = _cone_around(t_a, rng)
        box = (t_prime - half * rng.uniform(0, 1, 3), t_prime + half * rng.uniform(0, 1, 3))  # holds t'
        for pyramids, cones, boxed in ((edges, None, None), (no_edges, cone, None), (edges, cone, None),
                                       (edges, None, box), (no_edges, cone, box)):
            found = coupled_rows(r_a, g, h, problem.v, w, problem.motion, pyramids, residuals, sigma, cones, boxed)
            assert len(found.rhs) == 2 * m and len(found.w_rhs) == 6 * n  # every motion has a pyramid or a cone
            slack = found.rows @ x - found.rhs
            assert np.min(slack) >= -1e-12
            assert np.min(found.w_rows @ x - found.w_rhs) >= -1e-12
            assert np.min(found.t_rows @ t_prime - found.t_rhs, initial=0.0) >= -1e-12  # x in its pyramid
            tightest = min(tightest, float(np.min(slack)))
        unturned = coupled_rows(r_a, g, h, problem.v, w, problem.motion, edges, residuals, 0.0, cone)
        broken += np.min(unturned.rows @ x - unturned.rhs) < -1e-12
    assert tightest < 1e-3  # some rows come close: the sampling probes the bound
    assert broken >= samples // 3  # and a bound without the turn is caught


def test_expansion_bounds_hold_on_the_sphere_of_turns():
    """F(d) = (Q^T v) x R (Q^T u), Q = exp([d]), |d| = r: its first- and second-order terms and the bounds of
    coupled.py (||F1|| r, h2 r^2, the third-order tail) hold, and the second-order bound comes within 2x of
    the largest sampled value (it is not loose by orders)."""
    rng = np.random.default_rng(3)
    worst_ratio = 0.0
    for _ in range(60):
        v = rng.normal(size=3)
        v /= np.linalg.norm(v)
        rot = rotation_from_vector(rng.normal(size=3) * rng.uniform(0.05, 1.5))
        w = rotation_from_vector(rng.normal(size=3) * 0.1) @ v  # a bearing near v, as with small parallax
        u = rot.T @ w
        r = 10 ** rng.uniform(-3, np.log10(0.3))
        first, second = expansion_norms(v[None], w[None], rot[None])
        c = np.cross(v, w)
        for _ in range(40):
            d = rng.normal(size=3)
            d *= r / np.linalg.norm(d)
            q = rotation_from_vector(d)
            f = np.cross(q.T @ v, rot @ (q.T @ u))
            f1 = -np.cross(np.cross(d, v), w) - np.cross(v, np.cross(rot @ d, w))
            h2 = second_order(d[None], v[None], w[None], rot[None])[0]
            assert np.linalg.norm(f1) <= first[0] * r * (1 + 1e-9)
            assert np.linalg.norm(h2) <= second[0] * r**2 * (1 + 1e-9)
            assert np.linalg.norm(f - c - f1 - h2) <= third_order_bound(r) + 1e-15
            worst_ratio = max(worst_ratio, np.linalg.norm(h2) / (second[0] * r**2))
    assert worst_ratio > 0.5


def test_symmetric_spectral_radius_bounds_eigvalsh_within_rounding():
    rng = np.random.default_rng(5)
    a = rng.normal(size=(2000, 3, 3))
    u = rng.normal(size=(200, 3))
    cases = [a + a.transpose(0, 2, 1), u[:, :, None] * u[:, None, :], -(a @ a.transpose(0, 2, 1)) * 1e-9,
             np.array([np.eye(3), np.diag([1.0, 1.0, -3.0]), np.diag([2.0, 2.0, 1.0]), np.diag([0.0, -5.0, 5.0])])]
    for m in cases:
        exact = np.abs(np.linalg.eigvalsh(m)).max(axis=-1)
        bound = symmetric_spectral_radius(m)
        assert np.all(bound >= exact)
        np.testing.assert_allclose(bound, exact, rtol=1e-6)


def test_box_norm_bound_holds_over_the_box_and_is_second_order():
    """|x| <= m . x + q at sampled t' of the box (and at its corners, where it is loosest); q shrinks as the box's
    half-side squared."""
    rng = np.random.default_rng(3)
    g, h = rng.normal(size=(4, 3, 3)), rng.normal(size=(4, 3)) * 5
    centre = rng.normal(size=3)
    offsets = []
    for half in (0.1, 0.01):
        lower, upper = centre - half, centre + half
        axis, offset, _ = box_norm_bounds(g, h, lower, upper)
        corners = np.array(np.meshgrid(*zip(lower, upper))).reshape(3, -1).T
        for t in np.vstack([rng.uniform(lower, upper, (200, 3)), corners]):
            x = np.einsum("nab,b->na", g, t) + h
            assert np.all(np.linalg.norm(x, axis=1) <= np.einsum("na,na->n", axis, x) + offset + 1e-12)
        offsets.append(offset)
    assert np.all(np.isfinite(offsets[1])) and np.all(offsets[1] < 0.011 * offsets[0])


def test_t_prime_box_holds_every_point_of_the_polytope_and_is_tight():
    """A simplex {t : t >= -1, sum t <= 1} among redundant rows: box [-1, 3] per axis, and every sampled point inside."""
    rng = np.random.default_rng(4)
    rows = np.vstack([np.eye(3), -np.ones((1, 3)) / np.sqrt(3)])
    rhs = np.r_[-np.ones(3), -1 / np.sqrt(3)]
    extra = rng.normal(size=(40, 3))
    extra /= np.linalg.norm(extra, axis=1, keepdims=True)
    # redundant rows: each at least 0.1 below its minimum over the simplex (the minimum of a linear form is at a vertex)
    vertices = np.array([[-1, -1, -1], [3, -1, -1], [-1, 3, -1], [-1, -1, 3]], float)
    rows, rhs = np.vstack([rows, extra]), np.r_[rhs, (extra @ vertices.T).min(axis=1) - 0.1]
    status, lower, upper, lps, _ = t_prime_box(quiet_highs(), rows, rhs)
    assert status == "bounded" and lps == 6
    assert np.allclose(lower, -1, atol=1e-9) and np.allclose(upper, 3, atol=1e-9)
    points = rng.dirichlet(np.ones(4), 500) @ vertices
    assert np.all(points >= lower) and np.all(points <= upper)


def test_envelope_fails_outside_its_box():
    """The envelope is what makes Y = d t'^T: a t' outside the box violates it (the box must hold every t')."""
    rng = np.random.default_rng(2)
    r, t_prime, d = 0.01, rng.normal(size=3), np.array([0.01, -0.01, 0.01]) / np.sqrt(3) * 1.7
    x = np.concatenate([t_prime, d, np.outer(d, t_prime).ravel()])
    inside = mccormick_rows(t_prime - 0.1, t_prime + 0.1, r)
    outside = mccormick_rows(t_prime + 0.1, t_prime + 0.2, r)
    assert np.min(inside[0] @ x - inside[1]) >= -1e-12
    assert np.min(outside[0] @ x - outside[1]) < -1e-6


@pytest.mark.parametrize("case", [planar_case, narrow_ball_case, wide_ball_case])
def test_search_test_keeps_cubes_holding_a_point_at_its_residual(case):
    """Problem 5 with both first-order LPs never rejects a cube that holds (R, t') at eps = its residual, and the t'
    box it leaves its children holds t'."""
    data, truth = case()
    problem = FeasibilityProblem(data)
    rng = np.random.default_rng(9)
    alpha = vector_from_rotation(truth[:3, :3])
    t_true = -truth[:3, :3].T @ truth[:3, 3] / problem.unit
    ran = boxed = 0
    for sigma in (3e-3, 1e-3, 3e-4):
        for _ in range(6):
            point = alpha + rng.normal(0, 2 * sigma, 3)
            t_prime = t_true + rng.normal(0, 1e-3, 3)
            eps, chiral = problem.residuals(rotation_from_vector(point), t_prime)
            if not chiral:
                continue
            center = point + rng.uniform(-sigma, sigma, 3)
            outcome = problem.test(center, sigma, eps * (1 + 1e-9))
            assert outcome.feasible, (sigma, eps)
            ran += outcome.coupled_lps > 0
            # Its child holding the point, with the box the parent leaves it (outcome.hint_of), at eps.
            child = center + sigma / 2 * np.where(point >= center, 1.0, -1.0)
            hint = hint_of(outcome, no_hints(1)[0])
            if outcome.box is not None:  # the box (tightened by the coupled rows) holds the point's t'
                boxed += 1
                assert np.all(outcome.box[:3] <= t_prime) and np.all(t_prime <= outcome.box[3:6]), (sigma, eps)
            assert problem.test(child, sigma / 2, eps * (1 + 1e-9), hint).feasible, (sigma, eps)
    assert ran >= 6 and boxed >= 6  # the coupled LP ran, and left boxes to the children


def test_coupled_proves_near_the_optimum_where_first_order_alone_cannot():
    """The wide ball at 0.98 of its best known residual (the true X polished by the search's L-inf descent):
    cubes of half-side 5e-4 around that rotation are all kept by Problem 5 with first_order.py's LP (each
    motion its own rotation) and all rejected with the coupled one (one rotation for all motions)."""
    data, truth = wide_ball_case()
    problem = FeasibilityProblem(data)
    t_true = -truth[:3, :3].T @ truth[:3, 3] / problem.unit
    rotation, _, residual = _polish(problem, truth[:3, :3], t_true, solution_residual(data, truth)[0])
    centers = vector_from_rotation(rotation) + np.random.default_rng(1).uniform(-5e-4, 5e-4, (6, 3))
    alone = FeasibilityProblem(data, coupled=False, common_turn=False).test_batch(centers, 5e-4, 0.98 * residual)
    both = problem.test_batch(centers, 5e-4, 0.98 * residual)
    assert all(o.feasible for o in alone)
    assert not any(o.feasible for o in both) and all(o.coupled_lps > 0 for o in both)


def test_cubes_without_a_t_prime_box_get_the_coupled_lp_and_keep_the_truth():
    """On the narrow ball at half-side 0.025 Problem 5's t' polytope is unbounded (no box, no envelope): the coupled
    LP with the pyramids' bound of W alone refutes cubes around the truth (none before), and never one holding it."""
    data, truth = narrow_ball_case()
    problem = FeasibilityProblem(data)
    eps = solution_residual(data, truth)[0] * (1 + 1e-9)
    alpha = vector_from_rotation(truth[:3, :3])
    rng = np.random.default_rng(0)
    sigma = 0.025
    around = problem.test_batch(alpha + rng.normal(0, 3 * sigma, (60, 3)), sigma, eps)
    assert all(o.box is None for o in around if o.feasible)  # no cube had a bounded t' polytope
    assert sum(not o.feasible for o in around) >= 5
    holding = problem.test_batch(alpha + rng.uniform(-sigma, sigma, (12, 3)), sigma, eps)
    assert all(o.feasible for o in holding)
