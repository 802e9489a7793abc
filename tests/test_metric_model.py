"""The linear DIAC baseline of Sect. 7.1 and the metric model of eq. (4), against generated truth."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from colmap_autocal.errors import AutocalError
from colmap_autocal.stratified.intrinsics import normalize_intrinsics
from colmap_autocal.stratified.metric import normalize_homographies
from colmap_autocal.stratified.metric_model import (
    infinite_homographies,
    metric_points,
    metric_poses,
    metric_upgrade_transform,
)
from colmap_autocal.testing.linear_diac import least_squares_diac, linear_diac, linear_system
from colmap_autocal.testing.synthetic import random_scene

IMAGE = (1024, 768)
K_TRUE = np.array([[1000.0, 2.0, 540.0], [0.0, 1020.0, 370.0], [0.0, 0.0, 1.0]])


def rotation_homographies(rng: np.random.Generator, m: int, noise: float = 0.0) -> np.ndarray:
    """s_i K_n R_i K_n^-1 with random scales and signs, iid noise relative to each matrix's RMS entry."""
    Kn = normalize_intrinsics(K_TRUE, IMAGE)
    H = np.array([Kn @ Rotation.random(random_state=rng).as_matrix() @ np.linalg.inv(Kn) for _ in range(m)])
    H *= (rng.uniform(0.3, 3.0, m) * rng.choice([-1, 1], m))[:, None, None]
    return H + noise * (np.linalg.norm(H, axis=(1, 2)) / 3.0)[:, None, None] * rng.standard_normal(H.shape)


def objective_23(omega: np.ndarray, H: np.ndarray) -> float:
    """sum_i ||omega - H_i omega H_i^T||_F^2, written out independently of linear_system."""
    return float(sum(np.sum((omega - Hi @ omega @ Hi.T) ** 2) for Hi in H))


def test_least_squares_diac_minimizes_23_with_omega33_fixed():
    rng = np.random.default_rng(0)
    H = normalize_homographies(rotation_homographies(rng, 5, noise=0.02))
    assert np.allclose(np.linalg.det(H), 1.0)  # (22)
    omega = least_squares_diac(H)
    assert omega[2, 2] == 1.0 and np.allclose(omega, omega.T)
    best = objective_23(omega, H)
    for _ in range(200):
        E = rng.normal(size=(3, 3)) * 1e-3
        E = E + E.T
        E[2, 2] = 0.0
        assert objective_23(omega + E, H) > best
    # linear_system is the same map as the written-out objective, stationary in the five free entries
    # (the unit-norm SVD solution of the homogeneous system is not: its gradient is ~1e-2 here)
    A = linear_system(H)
    x = np.array([omega[j, k] for j, k in ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))])
    assert np.sum((A @ x) ** 2) == pytest.approx(best, rel=1e-10)
    assert np.linalg.norm(A[:, :5].T @ (A @ x)) < 1e-10 * np.linalg.norm(A[:, :5]) * np.linalg.norm(A @ x)


def test_linear_diac_ignores_the_scale_and_sign_of_each_homography():
    rng = np.random.default_rng(1)
    H = rotation_homographies(rng, 6, noise=0.01)
    rescaled = H * (rng.uniform(0.1, 10.0, 6) * rng.choice([-1, 1], 6))[:, None, None]
    np.testing.assert_allclose(linear_diac(rescaled, IMAGE).K, linear_diac(H, IMAGE).K, rtol=1e-9)


def test_linear_diac_noise_free_gives_K_and_its_cholesky_factor():
    result = linear_diac(rotation_homographies(np.random.default_rng(2), 4), IMAGE)
    assert not result.psd_projected and result.min_eigenvalue > 0
    np.testing.assert_allclose(result.K, K_TRUE, rtol=1e-8, atol=1e-6)
    Kn = result.K_normalized
    assert np.allclose(np.tril(Kn, -1), 0.0) and np.all(np.diag(Kn) > 0)
    np.testing.assert_allclose(Kn @ Kn.T, result.omega, atol=1e-12)


def test_indefinite_least_squares_diac_is_projected_by_dropping_negative_eigenvalues():
    rng = np.random.default_rng(3)
    hits = 0
    for _ in range(60):
        H = rotation_homographies(rng, 3, noise=0.5)
        result = linear_diac(H, IMAGE)
        if not result.psd_projected:
            continue
        hits += 1
        omega_ls = least_squares_diac(normalize_homographies(H))
        e, V = np.linalg.eigh(omega_ls)
        assert e[0] == pytest.approx(result.min_eigenvalue) and e[0] < 0
        nearest = (V * np.maximum(e, 0.0)) @ V.T
        np.testing.assert_allclose(result.omega, nearest / nearest[2, 2], atol=1e-12)
    assert hits > 0, "no indefinite least squares DIAC in 60 heavily noisy 3-view draws"


def test_pure_translation_does_not_fix_the_linear_diac():
    with pytest.raises(AutocalError, match="fix only"):
        linear_diac(np.tile(np.eye(3), (4, 1, 1)), IMAGE)


def test_metric_model_of_the_true_plane_and_K_is_the_true_scene():
    scene = random_scene(6, 0.0, seed=4, image_size=IMAGE, K=K_TRUE)
    p = scene.plane_at_infinity[:3] / scene.plane_at_infinity[3]
    H_inf = infinite_homographies(scene.projective_cameras, p)
    Kn = scene.K_normalized
    for Hi, pose in zip(H_inf, scene.cam_from_world):  # H_inf^i ~ K R_i K^-1 (eq. 5)
        M = Kn @ pose[:, :3] @ np.linalg.inv(Kn)
        np.testing.assert_allclose(Hi / np.cbrt(np.linalg.det(Hi)), M, atol=1e-9)
    H = metric_upgrade_transform(Kn, p)
    np.testing.assert_allclose(H, scene.projective_transform, atol=1e-12)
    np.testing.assert_allclose(metric_points(scene.projective_points, H), scene.points, atol=1e-8)
    np.testing.assert_allclose(metric_poses(-scene.projective_cameras, H, Kn), scene.cam_from_world, atol=1e-8)
