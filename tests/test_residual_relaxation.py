"""The whole-residual relaxation of the affine stage: valid by sampling, lifting where (21) does not.

Scenes: sample_scenes/robot_arm's true cameras and planar targets (a 28 degree lens,
points on a few planes: the narrow, near-planar data on which (21) stays at zero), a
wide Table 1 scene, and pairs of views of two cameras (the residual's second term then
relaxed too).  The ground truth of every check is the objective (13) itself, sampled
densely and refined locally inside each box.
"""

import math
from pathlib import Path

import numpy as np
import pytest

from colmap_autocal.io.model import observations_from_reconstruction
from colmap_autocal.projective.chirality import input_frame_delta, quasi_affine_frames
from colmap_autocal.projective.reconstruction import projective_reconstruction
from colmap_autocal.stratified import affine as AF
from colmap_autocal.stratified import modulus as MO
from colmap_autocal.stratified import residual_relaxation as RR
from colmap_autocal.stratified.frame_problem import _volume_ratio
from colmap_autocal.stratified.polytope import region_vertices
from colmap_autocal.testing.sample_models import sample_scene_model
from colmap_autocal.testing.synthetic import random_scene

ROBOT_ARM = Path(__file__).resolve().parents[1] / "sample_scenes" / "robot_arm"


def _problem(rec, frames, pairs=None):
    coefficients = MO.modulus_coefficients(rec.cameras) if pairs is None else MO.pair_modulus_coefficients(
        rec.cameras, pairs)
    coefficients = MO.scale_views(coefficients, AF.reference_plane(frames[0])[:3])
    return AF.FrameProblem(coefficients, frames[0], refine=True)


@pytest.fixture(scope="module")
def narrow():
    """(problem, optimum v, optimum value) of the robot arm's lab model (28 degree lens, planar targets)."""
    rec = projective_reconstruction(observations_from_reconstruction(
        sample_scene_model(ROBOT_ARM, points_per_plane=40)))
    frames = quasi_affine_frames(rec, delta=input_frame_delta(rec))
    result = AF.affine_upgrade(rec, frames)
    assert result.certified
    return _problem(rec, frames), result.v, result.upper_bound


@pytest.fixture(scope="module")
def wide():
    rec = projective_reconstruction(random_scene(8, 0.5, 3).observations)
    frames = quasi_affine_frames(rec)
    return _problem(rec, frames)


@pytest.fixture(scope="module")
def paired():
    rec = projective_reconstruction(random_scene(10, 0.2, 5).observations)
    frames = quasi_affine_frames(rec)
    pairs = np.array([(0, j) for j in range(1, 5)] + [(5, j) for j in range(6, 10)])
    return _problem(rec, frames, pairs)


def _box_around(problem, centre, fraction):
    half = fraction * 0.5 * (problem.upper - problem.lower)
    return np.maximum(centre - half, problem.lower), np.minimum(centre + half, problem.upper)


def _sampled_minimum(problem, lower, upper, rng, count=300):
    """The least objective found in the box: dense samples, then local refinement of the best."""
    samples = rng.uniform(lower, upper, size=(count, 3))
    feasible = samples[np.all(problem.facets[:, :3] @ samples.T + problem.facets[:, 3:] > 0, axis=0)]
    if len(feasible) == 0:
        return math.inf, feasible, np.zeros(0)
    values = np.array([MO.frame_objective(problem.forms, v) for v in feasible])
    refined = problem.local_refine(feasible[np.argmin(values)], lower, upper)
    best = min(values.min(), MO.frame_objective(problem.forms, refined) if problem.feasible(refined) else math.inf)
    return best, feasible, values


def _boxes(problem, centre, rng):
    """Boxes about the optimum and off it, from 1e-3 to 0.3 of the root box, plus random ones."""
    for fraction in (1e-3, 3e-3, 1e-2, 3e-2, 0.1, 0.3):
        yield _box_around(problem, centre, fraction)
        offset = rng.uniform(-1.0, 1.0, 3) * fraction * 0.5 * (problem.upper - problem.lower)
        yield _box_around(problem, centre + offset, fraction)
    for _ in range(6):
        yield _box_around(problem, rng.uniform(problem.lower, problem.upper), rng.uniform(0.01, 0.3))


def _check_valid(problem, boxes, rng):
    """The relaxation's bound never exceeds the objective sampled in any box; returns how many boxes it bounded."""
    bounded = 0
    for lower, upper in boxes:
        vertices = region_vertices(problem.facets, lower, upper)
        if vertices is None:
            continue
        box = problem.residual.prepare(vertices, lower, upper)
        if box is None:
            continue
        bound, _, _ = problem.residual.solve(box)
        minimum, _, _ = _sampled_minimum(problem, lower, upper, rng)
        if math.isnan(bound):
            continue
        assert bound <= minimum + 1e-12 + 1e-7 * abs(minimum), (lower, upper, bound, minimum)
        bounded += 1
    return bounded


def test_bound_is_valid_on_narrow_planar_data(narrow):
    problem, v_opt, _ = narrow
    rng = np.random.default_rng(0)
    assert _check_valid(problem, list(_boxes(problem, v_opt, rng)), rng) >= 10


def test_bound_is_valid_on_a_wide_scene(wide):
    rng = np.random.default_rng(1)
    centre = 0.5 * (wide.lower + wide.upper)
    assert _check_valid(wide, list(_boxes(wide, centre, rng)), rng) >= 10


def test_bound_is_valid_for_pairs_of_views_of_two_cameras(paired):
    rng = np.random.default_rng(2)
    assert not np.all(np.isin(np.arange(paired.residual.num_views, 2 * paired.residual.num_views),
                              paired.residual.exact_terms))  # the second terms are relaxed here
    centre = 0.5 * (paired.lower + paired.upper)
    assert _check_valid(paired, list(_boxes(paired, centre, rng)), rng) >= 10


def test_taylor_remainder_bounds_the_term():
    rng = np.random.default_rng(3)
    x_row, y_row = rng.normal(size=(5, 4)), rng.normal(size=(5, 4))
    x_row[:, 3] += 4.0  # x away from 0 near p = 0
    p0 = rng.normal(scale=0.05, size=3)
    hull = p0 + rng.uniform(-0.2, 0.2, size=(8, 3))
    constant, gradient, quadratic, remainder = RR.taylor_terms(x_row, y_row, p0, hull)
    assert np.all(np.isfinite(remainder))
    weights = rng.dirichlet(np.ones(len(hull)), size=200)
    for p in weights @ hull:
        q, delta = np.append(p, 1.0), p - p0
        exact = np.cbrt(x_row @ q) * (y_row @ q)
        model = constant + gradient @ delta + np.einsum("tij,i,j->t", quadratic, delta, delta)
        assert np.all(np.abs(exact - model) <= remainder)
    # and the form is second order exact: the remainder shrinks with the cube of the box
    small = RR.taylor_terms(x_row, y_row, p0, p0 + 0.1 * (hull - p0))[3]
    assert np.all(small <= 1.01e-3 * remainder)


def test_tightened_box_keeps_every_point_below_the_cap(narrow):
    problem, v_opt, value = narrow
    rng = np.random.default_rng(4)
    for fraction in (3e-3, 1e-2):
        lower, upper = _box_around(problem, v_opt + 0.2 * fraction * (problem.upper - problem.lower), fraction)
        box = problem.residual_cap.prepare(region_vertices(problem.facets, lower, upper), lower, upper)
        _, feasible, values = _sampled_minimum(problem, lower, upper, rng, count=2000)
        cap = float(np.quantile(values, 0.2))
        tightened = problem.residual_cap.tighten(box, cap)
        assert tightened is not None
        v_low, v_high, _ = tightened
        kept = feasible[values <= cap]
        assert len(kept) > 0
        assert np.all(kept >= v_low - 1e-12) and np.all(kept <= v_high + 1e-12)
        assert np.prod(np.minimum(v_high, upper) - np.maximum(v_low, lower)) < np.prod(upper - lower)


def test_it_lifts_where_the_papers_relaxation_stays_at_zero(narrow):
    """About the optimum of the narrow scene, the residual relaxation's bound nears the optimum; (21)'s does not."""
    problem, v_opt, value = narrow
    lower, upper = _box_around(problem, v_opt, 3e-3)
    box = problem.residual.prepare(region_vertices(problem.facets, lower, upper), lower, upper)
    residual, _, _ = problem.residual.solve(box)
    paper = problem.relaxation.solve(lower, upper, problem.bounds(lower, upper)).lower_bound
    assert residual <= value + 1e-12
    assert residual >= 0.5 * value
    assert paper <= 0.1 * value


def test_the_fallback_to_papers_tightening_keeps_every_point_below_the_cap(wide):
    """(21)'s tightening after a residual round that gains little (or instead of one without Taylor rows) keeps the sublevel set."""
    problem = wide
    rng = np.random.default_rng(1)
    narrowed = 0
    for fraction in (0.1, 0.3):
        for _ in range(4):
            lower, upper = _box_around(problem, rng.uniform(problem.lower, problem.upper), fraction)
            vertices = region_vertices(problem.facets, lower, upper)
            box = None if vertices is None else problem.residual_cap.prepare(vertices, lower, upper)
            if box is None:
                continue
            _, feasible, values = _sampled_minimum(problem, lower, upper, rng, count=2000)
            if len(values) == 0:
                continue
            cap = float(np.quantile(values, 0.2))
            plain = problem._tighten(lower, upper, box, cap)
            nested = problem._tighten(lower, upper, box, cap, fall_back=True)
            assert plain is not None and nested is not None
            kept = feasible[values <= cap]
            assert np.all(kept >= nested[0] - 1e-12) and np.all(kept <= nested[1] + 1e-12)
            narrowed += _volume_ratio(lower, upper, *nested[:2]) < _volume_ratio(lower, upper, *plain[:2])
    assert narrowed >= 1  # the fallback ran on a round the residual relaxation left wide, and narrowed it
