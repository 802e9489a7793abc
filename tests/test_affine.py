"""The affine stage (Sect. 6): exact coefficients, bounds, relaxation validity, recovery, bad input."""

import math

import numpy as np
import pytest
from scipy.optimize import linprog

from colmap_autocal.errors import AutocalError
from colmap_autocal.projective.chirality import QuasiAffineFrame, quasi_affine_frames
from colmap_autocal.projective.reconstruction import ProjectiveReconstruction, projective_reconstruction
from colmap_autocal.stratified import affine as AF
from colmap_autocal.stratified import modulus as MO
from colmap_autocal.stratified import modulus_relaxation as MR
from colmap_autocal.stratified import polytope as PO
from colmap_autocal.testing import reference_solvers as RS
from colmap_autocal.testing.baselines import lm_affine_upgrade
from colmap_autocal.testing.metrics import delta_p
from colmap_autocal.testing.synthetic import random_scene


def scene_frame_reconstruction(scene) -> ProjectiveReconstruction:
    """The scene's own projective frame (true plane (p, 1) known), cameras scaled as the contract says."""
    P = scene.projective_cameras.copy()
    P[0] = P[0] / P[0][0, 0]
    P[1:] /= np.linalg.norm(P[1:], axis=(1, 2), keepdims=True)
    X = scene.projective_points / np.linalg.norm(scene.projective_points, axis=1, keepdims=True)
    obs = scene.observations
    m = len(P)
    return ProjectiveReconstruction(
        cameras=P, points=X, normalization=np.repeat(scene.normalization[None], m, axis=0), rms_normalized=0.0,
        rms_pixels=0.0, input_rms_pixels=0.0, from_input=np.eye(4), seconds=0.0, input_rms_normalized=0.0,
        obs_image=obs.obs_image, obs_point=obs.obs_point, obs_normalized=scene.observations_normalized,
    )


@pytest.fixture(scope="module")
def noisy():
    scene = random_scene(8, 0.5, 3)
    rec = projective_reconstruction(scene.observations)
    frames = quasi_affine_frames(rec)
    problem = AF.FrameProblem(MO.modulus_coefficients(rec.cameras), frames[0], refine=True)
    return rec, frames, problem


def test_coefficients_are_exactly_affine():
    rng = np.random.default_rng(0)
    cameras = np.concatenate([np.eye(3, 4)[None], rng.normal(size=(4, 3, 4))])
    coefficients = MO.modulus_coefficients(cameras)
    for _ in range(5):
        p = rng.normal(size=3)
        q = np.append(p, 1.0)
        for i, P in enumerate(cameras[1:]):
            H = P[:, :3] - np.outer(P[:, 3], p)
            poly = np.poly(H)  # lambda^3 - alpha lambda^2 + beta lambda - gamma
            assert coefficients.alpha[i] @ q == pytest.approx(-poly[1], rel=1e-10, abs=1e-10)
            assert coefficients.beta[i] @ q == pytest.approx(poly[2], rel=1e-10, abs=1e-10)
            assert coefficients.gamma[i] @ q == pytest.approx(-poly[3], rel=1e-10, abs=1e-10)


def test_frame_objective_is_13_and_jacobian(noisy):
    rec, frames, problem = noisy
    frame = frames[0]
    coefficients = MO.modulus_coefficients(rec.cameras)
    rng = np.random.default_rng(1)
    for _ in range(5):
        v = rng.uniform(frame.box_lower, frame.box_upper)
        p = MO.plane_from_v(frame.H_qa, v)[:3]
        assert MO.frame_objective(problem.forms, v) == pytest.approx(MO.modulus_objective(coefficients, p), rel=1e-9)
        J = MO.frame_jacobian(problem.forms, v)
        h = 1e-6
        numeric = np.stack(
            [(MO.frame_residuals(problem.forms, v + h * e) - MO.frame_residuals(problem.forms, v - h * e)) / (2 * h)
             for e in np.eye(3)], axis=1)
        assert np.allclose(J, numeric, rtol=1e-5, atol=1e-7)


def test_bounds_over_box_and_polytope_match_lps(noisy):
    _, frames, problem = noisy
    rng = np.random.default_rng(2)
    lower, upper = problem.lower, problem.upper
    W = problem.forms.W
    for _ in range(6):
        a, b = rng.uniform(lower, upper), rng.uniform(lower, upper)
        lo, hi = np.minimum(a, b), np.maximum(a, b)
        bounds = PO.linear_bounds(W, problem.facets, lo, hi)
        A_ub, b_ub = -frames[0].inequalities[:, :3], frames[0].inequalities[:, 3]
        for k in (0, len(W) // 2, len(W) - 1):
            res = linprog(W[k, :3], A_ub=A_ub, b_ub=b_ub, bounds=list(zip(lo, hi)), method="highs")
            if bounds is None:
                assert res.status == 2  # both say infeasible
                break
            assert res.status == 0
            assert bounds[0][k] <= res.fun + W[k, 3] + 1e-9
            assert bounds[0][k] == pytest.approx(res.fun + W[k, 3], abs=1e-7)


def _boxes(problem, rng, count):
    lower, upper = problem.lower, problem.upper
    for _ in range(count):
        centre = rng.uniform(lower, upper)
        half = rng.uniform(0.02, 0.4) * (upper - lower)
        yield np.maximum(centre - half, lower), np.minimum(centre + half, upper)


def test_lower_bound_never_exceeds_the_objective(noisy):
    _, frames, problem = noisy
    rng = np.random.default_rng(3)
    checked = 0
    for lo, hi in list(_boxes(problem, rng, 12)) + [(problem.lower, problem.upper)]:
        node = problem.bound(lo, hi)
        samples = rng.uniform(lo, hi, size=(400, 3))
        feasible = samples[np.all(problem.facets[:, :3] @ samples.T + problem.facets[:, 3:] > 0, axis=0)]
        if node.lower_bound == math.inf:
            assert len(feasible) == 0
            continue
        values = np.array([MO.frame_objective(problem.forms, v) for v in feasible])
        assert np.all(node.lower_bound <= values + 1e-9)
        if node.point is not None:
            assert node.lower_bound <= node.value + 1e-9
            assert np.all(node.point >= lo) and np.all(node.point <= hi)
        checked += len(feasible)
    assert checked > 500


@pytest.mark.parametrize("exact_halves", [False, True])
def test_clarabel_matrices_equal_the_cvxpy_reference(noisy, exact_halves):
    _, _, problem = noisy
    relaxation = MR.ModulusRelaxation(problem.forms, problem.facets, exact_halves=exact_halves)
    rng = np.random.default_rng(4)
    for lo, hi in list(_boxes(problem, rng, 3)) + [(problem.lower, problem.upper)]:
        bounds = problem.bounds(lo, hi)
        if bounds is None:
            continue
        fast = relaxation.solve(lo, hi, bounds)
        reference, _ = RS.modulus_relaxation_reference(problem.forms, problem.facets, lo, hi, bounds, exact_halves)
        assert fast.lower_bound == pytest.approx(reference, rel=1e-5, abs=1e-9)


@pytest.mark.parametrize("m", [10, 20])
def test_noise_free_scenes_recover_the_plane(m):
    for seed in range(2):
        scene = random_scene(m, 0.0, seed)
        rec = scene_frame_reconstruction(scene)
        result = AF.affine_upgrade(rec, quasi_affine_frames(rec))
        assert result.certified and result.stop_reason == "gap"
        assert result.upper_bound - result.lower_bound <= 1e-7
        assert delta_p(result.plane_at_infinity, scene.plane_at_infinity) < 1e-5


def test_noisy_scene_certified_and_not_beaten_by_lm(noisy):
    rec, frames, _ = noisy
    # both objectives: unit-norm cameras first, then the default determinant scaling
    result = AF.affine_upgrade(rec, frames, refine=True, max_seconds=60, view_scaling="unit")
    assert result.certified
    lm = lm_affine_upgrade(rec, frames, restarts=10, seed=0, view_scaling="unit")
    # LM ignores chirality: only its chirality-feasible minima compete with the global one
    assert lm.feasible_plane is not None
    assert result.upper_bound <= lm.feasible_objective + 1e-7
    assert result.lower_bound <= result.upper_bound
    coefficients = MO.modulus_coefficients(rec.cameras)
    assert MO.modulus_objective(coefficients, result.plane_at_infinity[:3]) == pytest.approx(result.upper_bound)
    # the default objective (determinant scaling): its certified value is its own (13), below LM's plane too
    default = AF.affine_upgrade(rec, frames, refine=True, max_seconds=60)
    assert default.certified and default.view_scaling == "determinant"
    scaled = MO.scale_views(coefficients, AF.reference_plane(frames[0])[:3])
    assert MO.modulus_objective(scaled, default.plane_at_infinity[:3]) == pytest.approx(default.upper_bound)
    assert default.upper_bound <= MO.modulus_objective(scaled, lm.feasible_plane[:3] / lm.feasible_plane[3]) + 1e-7
    lm_default = lm_affine_upgrade(rec, frames, restarts=10, seed=0)
    assert lm_default.feasible_plane is not None
    assert lm_default.feasible_objective == pytest.approx(
        MO.modulus_objective(scaled, lm_default.feasible_plane[:3]), rel=1e-9
    )
    assert default.upper_bound <= lm_default.feasible_objective + 1e-7


def test_scale_views_is_the_objective_of_scaled_cameras(noisy):
    rec, frames, _ = noisy
    p_hat = AF.reference_plane(frames[0])[:3]
    assert frames[0].contains(frames[0].plane_in_frame(np.append(p_hat, 1.0)))
    scaled = MO.scale_views(MO.modulus_coefficients(rec.cameras), p_hat)
    H = rec.cameras[1:, :, :3] - rec.cameras[1:, :, 3:] * p_hat
    s = np.abs(np.linalg.det(H)) ** (-1.0 / 3.0)
    cameras = rec.cameras.copy()
    cameras[1:] *= s[:, None, None]
    explicit = MO.modulus_coefficients(cameras)
    for name in ("alpha", "beta", "gamma"):
        assert np.allclose(getattr(scaled, name), getattr(explicit, name), rtol=1e-10, atol=1e-12)
    assert np.allclose(np.abs(scaled.gamma @ np.append(p_hat, 1.0)), 1.0)
    with pytest.raises(AutocalError, match="camera centre"):
        MO.scale_views(MO.modulus_coefficients(rec.cameras), _plane_through_centre(rec.cameras[1]))


def _plane_through_centre(P):
    """p with the plane (p, 1) through the centre of P (so det(A - a p^T) = 0)."""
    C = np.linalg.svd(P)[2][-1]
    C = C / C[3]
    p = np.zeros(3)
    k = int(np.argmax(np.abs(C[:3])))
    p[k] = -1.0 / C[k]
    return p


def test_determinant_scaling_is_gauge_free(noisy):
    """A change of projective frame keeping P_1 = [I|0] leaves the default objective unchanged.

    G = [[I, 0], [w^T, c]] sends P_i to P_i G (renormalized to unit norm, as a new projective
    bundle adjustment would) and (p, 1) to ((p + w) / c, 1): the infinite homographies are the
    same, so the determinant-scaled residuals are too; the unit-norm ones are not.
    """
    rec, frames, _ = noisy
    rng = np.random.default_rng(7)
    G = np.eye(4)
    w, c = rng.normal(size=3), 2.7
    G[3, :3], G[3, 3] = w, c
    moved = rec.cameras @ G
    moved[1:] /= np.linalg.norm(moved[1:], axis=(1, 2), keepdims=True)
    p_hat = AF.reference_plane(frames[0])[:3]
    original = MO.scale_views(MO.modulus_coefficients(rec.cameras), p_hat)
    transformed = MO.scale_views(MO.modulus_coefficients(moved), (p_hat + w) / c)
    for _ in range(3):
        p = p_hat + 0.05 * rng.normal(size=3)
        r = MO.modulus_residuals(original, p)
        assert np.allclose(MO.modulus_residuals(transformed, (p + w) / c), r, rtol=1e-7, atol=1e-12)
        unit = MO.modulus_residuals(MO.modulus_coefficients(moved), (p + w) / c)
        ratios = unit / MO.modulus_residuals(MO.modulus_coefficients(rec.cameras), p)
        assert np.ptp(ratios) > 0.1 * np.max(np.abs(ratios))  # unit norm reweights the views


def test_node_limit_is_uncertified_with_the_gap(noisy):
    rec, frames, _ = noisy
    result = AF.affine_upgrade(rec, frames, max_nodes=3)
    assert not result.certified and result.stop_reason == "node_limit"
    assert result.gap > 1e-7


def _frame(H, rows, lower, upper):
    return QuasiAffineFrame(H_qa=H, delta=1, inequalities=np.asarray(rows, float),
                            box_lower=np.asarray(lower, float), box_upper=np.asarray(upper, float))


def test_d_changing_sign_is_refused(noisy):
    rec, _, _ = noisy
    H = np.eye(4)[[3, 1, 2, 0]]  # h_4 = e1, so d(v) = v1 on a box around v1 = 0
    frame = _frame(H, [[0.0, 0.0, 1.0, 2.0]], [-1, -1, -1], [1, 1, 1])
    with pytest.raises(AutocalError, match="changes sign"):
        AF.affine_upgrade(rec, [frame])


def test_infeasible_chirality_is_refused(noisy):
    rec, _, _ = noisy
    frame = _frame(np.eye(4), [[1.0, 0, 0, -0.5], [-1.0, 0, 0, -0.5]], [-1, -1, -1], [1, 1, 1])
    with pytest.raises(AutocalError, match="infeasible"):
        AF.affine_upgrade(rec, [frame])
    with pytest.raises(AutocalError, match="no quasi-affine frame"):
        AF.affine_upgrade(rec, [])


def test_bounds_tightening_keeps_every_point_below_the_cap(noisy):
    _, _, problem = noisy
    relaxation = MR.ModulusRelaxation(problem.forms, problem.facets, cap=True)
    rng = np.random.default_rng(5)
    kept, shrunk, emptied = 0, 0, 0
    for lo, hi in list(_boxes(problem, rng, 10)) + [(problem.lower, problem.upper)]:
        bounds = problem.bounds(lo, hi)
        if bounds is None:
            continue
        samples = rng.uniform(lo, hi, size=(400, 3))
        feasible = samples[np.all(problem.facets[:, :3] @ samples.T + problem.facets[:, 3:] > 0, axis=0)]
        if len(feasible) < 10:
            continue
        values = np.array([MO.frame_objective(problem.forms, v) for v in feasible])
        for quantile in (0.02, 0.3):
            cap = float(np.quantile(values, quantile))
            result = relaxation.tighten(lo, hi, bounds, cap)
            below = feasible[values <= cap]
            assert len(below) > 0
            assert result is not None  # a sampled point reaches the cap
            new_lo, new_hi, _ = result
            assert np.all(new_lo >= lo) and np.all(new_hi <= hi)
            assert np.all(below >= new_lo - 1e-12) and np.all(below <= new_hi + 1e-12)
            kept += len(below)
            shrunk += int(np.prod((new_hi - new_lo) / (hi - lo)) < 0.9)
        low_cap = 0.5 * float(values.min())  # may or may not be reached elsewhere in the box
        if relaxation.tighten(lo, hi, bounds, low_cap) is None:
            emptied += 1
    assert kept > 100 and shrunk >= 3


def test_node_bound_with_tightening_holds_for_the_whole_box(noisy):
    _, _, problem = noisy
    rng = np.random.default_rng(6)
    saved = problem.best_value
    tightened = 0
    try:
        for lo, hi in _boxes(problem, rng, 8):
            samples = rng.uniform(lo, hi, size=(300, 3))
            feasible = samples[np.all(problem.facets[:, :3] @ samples.T + problem.facets[:, 3:] > 0, axis=0)]
            if len(feasible) < 10:
                continue
            values = np.array([MO.frame_objective(problem.forms, v) for v in feasible])
            problem.best_value = float(np.quantile(values, 0.1))  # an incumbent the box can beat
            node = problem.bound(lo, hi)
            assert np.all(node.lower_bound <= values + 1e-9)
            if node.box_lower is not None:
                tightened += 1
                # the box keeps every point below the incumbent the search then holds
                assert problem.best_value <= node.value
                below = feasible[values <= problem.best_value]
                assert np.all(below >= node.box_lower - 1e-12) and np.all(below <= node.box_upper + 1e-12)
    finally:
        problem.best_value = saved
    assert tightened >= 3


def test_tightening_finds_the_same_optimum_with_fewer_nodes(noisy):
    rec, frames, _ = noisy
    plain = AF.affine_upgrade(rec, frames, tighten=False, max_seconds=60)
    tight = AF.affine_upgrade(rec, frames, tighten=True, max_seconds=60)
    assert plain.certified and tight.certified
    assert tight.upper_bound == pytest.approx(plain.upper_bound, abs=1e-7)
    assert tight.lower_bound <= plain.upper_bound + 1e-9 and plain.lower_bound <= tight.upper_bound + 1e-9
    assert tight.nodes < plain.nodes


def test_later_frames_inherit_the_incumbent(noisy):
    """A region holding no optimum only has to be proved above the incumbent, in either order."""
    import dataclasses

    rec, frames, _ = noisy
    frame = frames[0]
    alone = AF.affine_upgrade(rec, [frame], view_scaling="unit", max_seconds=60)
    assert alone.certified
    # a sub-box of the chirality region well away from the optimum: its own minimum is far higher
    v, lower, upper = alone.v, frame.box_lower.copy(), frame.box_upper.copy()
    axis = int(np.argmax(np.maximum(upper - v, v - lower)))
    if upper[axis] - v[axis] > v[axis] - lower[axis]:
        lower[axis] = v[axis] + 0.25 * (upper[axis] - v[axis])
    else:
        upper[axis] = v[axis] - 0.25 * (v[axis] - lower[axis])
    far = dataclasses.replace(frame, box_lower=lower, box_upper=upper)
    far_alone = AF.affine_upgrade(rec, [far], view_scaling="unit", max_nodes=60)
    assert far_alone.upper_bound > 5 * alone.upper_bound
    for far_index in (0, 1):
        pair = [far, frame] if far_index == 0 else [frame, far]
        result = AF.affine_upgrade(rec, pair, view_scaling="unit", max_seconds=60)
        assert result.certified
        assert result.frame_index == 1 - far_index
        assert result.upper_bound == pytest.approx(alone.upper_bound, rel=1e-6)
        assert delta_p(result.plane_at_infinity, alone.plane_at_infinity) < 1e-4
        # the certificate's lower bound still holds for both regions
        assert result.lower_bound <= alone.upper_bound
        assert result.upper_bound - result.lower_bound <= 1e-7
        searches = {s.frame_index: s.result for s in result.frame_searches}
        far_search = searches[far_index]
        assert far_search.nodes < far_alone.nodes
        assert far_search.lower_bound >= alone.upper_bound - 1e-7
