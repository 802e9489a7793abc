import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from colmap_autocal.errors import AutocalError
from colmap_autocal.stratified.diac_relaxation import DiacRelaxation
from colmap_autocal.stratified.intrinsics import (
    IntrinsicsBounds,
    diac_box,
    diac_matrix,
    diac_min_eigenvalue,
    diac_vector,
    normalize_intrinsics,
)
from colmap_autocal.stratified.metric import diac_objective, metric_upgrade, normalize_homographies
from colmap_autocal.testing.linear_diac import linear_diac
from colmap_autocal.testing.reference_solvers import diac_relaxation_reference as relaxation_reference

IMAGE = (1024, 768)
K_TRUE = np.array([[1000.0, 2.0, 540.0], [0.0, 1020.0, 370.0], [0.0, 0.0, 1.0]])


def homographies(rng, m, K=K_TRUE, noise=0.0, rotations=None):
    """H_inf^i = s_i K_n R_i K_n^-1 (R_1 = I, arbitrary scales s_i), entries perturbed by
    ``noise`` relative to each matrix's RMS entry."""
    Kn = normalize_intrinsics(K, IMAGE)
    if rotations is None:
        rotations = [np.eye(3)] + [Rotation.random(random_state=rng).as_matrix() for _ in range(m - 1)]
    H = np.array([rng.uniform(0.3, 3.0) * rng.choice([-1, 1]) * Kn @ R @ np.linalg.inv(Kn) for R in rotations])
    rms = np.linalg.norm(H, axis=(1, 2)) / 3.0
    return H + noise * rms[:, None, None] * rng.standard_normal(H.shape)


def feasible_samples(rng, lower, upper, eps, n):
    """Points of the box with omega >= eps I (the domain D), by rejection."""
    out = []
    while len(out) < n:
        w = rng.uniform(lower, upper)
        if np.linalg.eigvalsh(diac_matrix(w))[0] >= eps:
            out.append(w)
    return np.array(out)


def random_box(rng, centre, lower, upper, size):
    lo = np.maximum(centre - size * rng.uniform(0.2, 1.0, 5) * (upper - lower), lower)
    hi = np.minimum(centre + size * rng.uniform(0.2, 1.0, 5) * (upper - lower), upper)
    return lo, hi


@pytest.mark.parametrize("m, seed", [(5, 0), (10, 1), (3, 2)])
def test_noise_free_gives_K_certified(m, seed):
    rng = np.random.default_rng(seed)
    result = metric_upgrade(homographies(rng, m), IMAGE, camera_model="free")
    assert result.certified and result.stop_reason == "gap"
    assert result.lower_bound <= result.upper_bound + 1e-12
    np.testing.assert_allclose(result.K, K_TRUE, rtol=1e-5, atol=1e-5 * 1000)
    assert result.message == ""


def test_noisy_is_certified_and_beats_the_truth():
    rng = np.random.default_rng(4)
    H = homographies(rng, 6, noise=1e-3)
    result = metric_upgrade(H, IMAGE, camera_model="free")
    assert result.certified
    assert result.gap <= 1e-5
    Kn = normalize_intrinsics(K_TRUE, IMAGE)
    true_value = diac_objective(Kn @ Kn.T, normalize_homographies(H))
    # the certified optimum is no worse than the ground truth, and the truth is no
    # better than the certified lower bound
    assert result.upper_bound <= true_value + 1e-12
    assert result.lower_bound <= true_value
    assert abs(result.K[0, 0] / K_TRUE[0, 0] - 1) < 0.01
    assert np.abs(result.K[:2, 2] - K_TRUE[:2, 2]).max() < 10.0
    assert 0 < result.focal_uncertainty < 0.1


@pytest.mark.parametrize("lifted", [True, False])
def test_relaxation_never_exceeds_the_objective(lifted):
    rng = np.random.default_rng(5)
    bounds = IntrinsicsBounds()
    lower, upper = diac_box(bounds, IMAGE)
    eps = diac_min_eigenvalue(bounds, IMAGE)
    H = normalize_homographies(homographies(rng, 4, noise=3e-3))
    relaxation = DiacRelaxation(H, eps, lifted_equality=lifted)
    Kn = normalize_intrinsics(K_TRUE, IMAGE)
    centres = [diac_vector(Kn @ Kn.T)] + list(feasible_samples(rng, lower, upper, eps, 3))
    for centre in centres:
        for size in (0.5, 0.05, 0.002):
            lo, hi = random_box(rng, centre, lower, upper, size)
            value, _, _ = relaxation.lower_bound(lo, hi)
            samples = feasible_samples(rng, lo, hi, eps, 60)
            objective = np.array([diac_objective(diac_matrix(w), H) for w in samples])
            assert value <= objective.min() + 1e-9, (value, objective.min(), size)


def test_lambda_bounds_hold_at_feasible_points():
    rng = np.random.default_rng(6)
    bounds = IntrinsicsBounds()
    lower, upper = diac_box(bounds, IMAGE)
    eps = diac_min_eigenvalue(bounds, IMAGE)
    H = normalize_homographies(homographies(rng, 5))
    relaxation = DiacRelaxation(H, eps)
    for size in (1.0, 0.1, 0.01):  # large boxes need the SDPs, small ones use the corners
        lo, hi = random_box(rng, feasible_samples(rng, lower, upper, eps, 1)[0], lower, upper, size)
        L, U, _ = relaxation.lambda_bounds(lo, hi)
        for w in feasible_samples(rng, lo, hi, eps, 100):
            lam = 1.0 / np.einsum("ij,jk,ik->i", H[:, 2], diac_matrix(w), H[:, 2])
            assert np.all(L <= lam) and np.all(lam <= U)


@pytest.mark.parametrize("lifted", [True, False])
def test_clarabel_matrices_match_the_cvxpy_reference(lifted):
    rng = np.random.default_rng(7)
    bounds = IntrinsicsBounds(fx=(500, 3000), fy=(500, 3000))
    lower, upper = diac_box(bounds, IMAGE)
    eps = diac_min_eigenvalue(bounds, IMAGE)
    H = normalize_homographies(homographies(rng, 3, noise=5e-3))
    relaxation = DiacRelaxation(H, eps, lifted_equality=lifted)
    for centre, size in zip(feasible_samples(rng, lower, upper, eps, 3), (1.0, 0.2, 0.03)):
        lo, hi = random_box(rng, centre, lower, upper, size)
        fast, _, _ = relaxation.lower_bound(lo, hi)
        reference = relaxation_reference(H, lo, hi, eps, lifted_equality=lifted)
        # equal up to solver tolerance and the fast path's 1e-6 widening of L_i, U_i
        assert fast == pytest.approx(reference, rel=1e-6, abs=1e-7)


def test_infeasible_box_is_pruned():
    eps = 0.1
    H = normalize_homographies(homographies(np.random.default_rng(8), 3))
    relaxation = DiacRelaxation(H, eps)
    # w12 = 2 with w11 = w22 = 1 cannot be positive semidefinite
    value, w, _ = relaxation.lower_bound(np.array([0.9, 1.9, -0.1, 0.9, -0.1]), np.array([1.0, 2.0, 0.1, 1.0, 0.1]))
    assert value == math.inf and w is None


def test_rotations_about_one_axis_are_rejected():
    rng = np.random.default_rng(9)
    axis = np.array([0.2, 1.0, 0.1])
    axis = axis / np.linalg.norm(axis)
    rotations = [Rotation.from_rotvec(angle * axis).as_matrix() for angle in (0.0, 0.3, -0.5, 0.8, 1.1)]
    with pytest.raises(AutocalError, match="do not fix the calibration"):
        metric_upgrade(homographies(rng, 5, rotations=rotations), IMAGE, camera_model="free")


def test_pure_translation_is_rejected():
    H = np.array([s * np.eye(3) for s in (1.0, 2.0, 0.5, 1.5)])
    with pytest.raises(AutocalError, match="do not fix the calibration"):
        metric_upgrade(H, IMAGE, camera_model="free")


def test_nearly_critical_motion_under_noise_is_answered_with_a_message():
    # The stage no longer decides a weak calibration (the tracks' ranges do, stratified/ranges.py): it
    # returns its optimum and says that (24) barely fixes the focal length.
    rng = np.random.default_rng(10)
    axis = np.array([0.0, 1.0, 0.0])
    rotations = [Rotation.from_rotvec(angle * axis).as_matrix() for angle in (0.0, 0.3, -0.5, 0.8, 1.1, 0.6)]
    result = metric_upgrade(homographies(rng, 6, noise=1e-3, rotations=rotations), IMAGE, max_nodes=300, camera_model="free")
    assert result.focal_uncertainty > 0.1
    assert "barely fixes the focal length" in result.message


@pytest.mark.parametrize(
    "H",
    [np.zeros((3, 3, 3)), np.full((2, 3, 3), np.nan), np.eye(3), np.array([np.eye(3), np.diag([1.0, 1.0, 0.0])])],
)
def test_bad_homographies_raise(H):
    with pytest.raises(AutocalError):
        metric_upgrade(H, IMAGE)


def test_node_limit_is_not_certified():
    H = homographies(np.random.default_rng(11), 5, noise=1e-2)
    result = metric_upgrade(H, IMAGE, max_nodes=3, refine=False, tighten=False, camera_model="free")
    assert not result.certified
    assert result.stop_reason == "node_limit"
    assert result.gap > 1e-5
    assert "not certified" in result.message


def test_estimate_on_the_bounds_is_reported():
    """True fx 1000, fy 1020 above the ranges: the K returned is inside them (the optimum of the DIAC box,
    fx 931, skew -0.027, is not a K of the ranges), its (24) is the upper bound, and the lower bound is
    below (24) at every sampled K of the ranges."""
    H = homographies(np.random.default_rng(12), 5)
    bounds = IntrinsicsBounds(fx=(600, 900), fy=(600, 900))
    result = metric_upgrade(H, IMAGE, bounds, max_nodes=300, camera_model="free")
    K = result.K
    assert 600 * (1 - 1e-9) <= K[0, 0] <= 900 * (1 + 1e-9) and 600 * (1 - 1e-9) <= K[1, 1] <= 900 * (1 + 1e-9)
    assert abs(K[0, 1] / K[0, 0]) <= 0.01 * (1 + 1e-9)
    assert result.upper_bound == pytest.approx(diac_objective(result.omega, normalize_homographies(H)), rel=1e-12)
    rng = np.random.default_rng(5)
    for _ in range(200):
        fx, fy, cx, cy, skew = rng.uniform([600, 600, 256, 192, -0.01], [900, 900, 768, 576, 0.01])
        omega = diac_matrix(diac_vector(_diac_of(np.array([[fx, skew * fx, cx], [0, fy, cy], [0, 0, 1]]))))
        assert result.lower_bound <= diac_objective(omega, normalize_homographies(H)) + 1e-9
    assert not result.certified and result.stop_reason == "node_limit"  # the gap 0.3 is reported, not hidden
    assert "fx" in result.message and "fy" in result.message and "not certified" in result.message
    assert "fx [600, 900]" in result.scope


def _diac_of(K_pix):
    Kn = normalize_intrinsics(K_pix, IMAGE)
    return Kn @ Kn.T


def test_linear_diac_noise_free_and_projection():
    rng = np.random.default_rng(13)
    exact = linear_diac(homographies(rng, 5), IMAGE)
    assert not exact.psd_projected
    np.testing.assert_allclose(exact.K, K_TRUE, rtol=1e-7, atol=1e-6)
    # heavy noise on 3 views: some draws give an indefinite least squares DIAC
    projected = [linear_diac(homographies(rng, 3, noise=0.5), IMAGE) for _ in range(40)]
    hits = [r for r in projected if r.psd_projected]
    assert hits, "no indefinite linear DIAC in 40 noisy draws"
    for r in hits:
        assert r.min_eigenvalue < 0
        assert np.linalg.eigvalsh(r.omega)[0] >= -1e-12 and r.omega[2, 2] == pytest.approx(1.0)


def test_from_synthetic_scene():
    synthetic = pytest.importorskip("colmap_autocal.testing.synthetic")
    K = np.array([[1100.0, 0.0, 530.0], [0.0, 1080.0, 360.0], [0.0, 0.0, 1.0]])
    scene = synthetic.random_scene(6, 0.0, seed=3, image_size=IMAGE, K=K)
    pi = scene.plane_at_infinity
    p = pi[:3] / pi[3]
    P = scene.projective_cameras
    H_inf = P[:, :, :3] - P[:, :, 3:4] * p[None, None, :]
    result = metric_upgrade(H_inf, scene.image_size, camera_model="free")
    assert result.certified
    np.testing.assert_allclose(result.K, K, rtol=1e-5, atol=1e-5 * 1000)


def test_tightening_keeps_every_point_below_the_value_bound():
    rng = np.random.default_rng(14)
    bounds = IntrinsicsBounds(fx=(500, 3000), fy=(500, 3000))
    lower, upper = diac_box(bounds, IMAGE)
    eps = diac_min_eigenvalue(bounds, IMAGE)
    H = normalize_homographies(homographies(rng, 4, noise=1e-2))
    relaxation = DiacRelaxation(H, eps)
    Kn = normalize_intrinsics(K_TRUE, IMAGE)
    lo, hi = random_box(rng, diac_vector(Kn @ Kn.T), lower, upper, 0.05)
    samples = feasible_samples(rng, lo, hi, eps, 400)
    values = np.array([diac_objective(diac_matrix(w), H) for w in samples])
    value_bound = np.quantile(values, 0.2)
    new_lo, new_hi, _ = relaxation.tighten(lo, hi, value_bound)
    assert np.all(new_lo >= lo) and np.all(new_hi <= hi)
    assert np.any(new_hi - new_lo < 0.9 * (hi - lo)), "tightening did nothing"
    kept = samples[values <= value_bound]
    assert len(kept) > 50
    assert np.all(kept >= new_lo) and np.all(kept <= new_hi)


def test_known_principal_point_and_zero_skew():
    K = np.array([[1000.0, 0.0, 512.0], [0.0, 1020.0, 384.0], [0.0, 0.0, 1.0]])
    H = homographies(np.random.default_rng(15), 5, K=K, noise=1e-3)
    bounds = IntrinsicsBounds(cx=(512, 512), cy=(384, 384), skew=(0, 0))
    result = metric_upgrade(H, IMAGE, bounds, camera_model="free")
    assert result.certified
    assert result.K[0, 2] == pytest.approx(512) and result.K[1, 2] == pytest.approx(384)
    assert result.K[0, 1] == pytest.approx(0, abs=1e-9)
    assert abs(result.K[0, 0] / 1000 - 1) < 0.01 and abs(result.K[1, 1] / 1020 - 1) < 0.01
