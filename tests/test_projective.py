"""Projective bundle adjustment and re-expression against scenes with known truth."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import scipy.linalg

from colmap_autocal.errors import AutocalError
from colmap_autocal.io.model import observations_from_reconstruction
from colmap_autocal.projective import schur
from colmap_autocal.projective.bundle import (
    camera_centre,
    orthonormal_complement,
    projective_bundle_adjustment,
    realign_gauge,
    reprojection_residuals,
    rms,
)
from colmap_autocal.projective.reconstruction import point_homography, projective_reconstruction
from colmap_autocal.reprojection import model_reprojection_rms
from colmap_autocal.testing.synthetic import grid_scene, random_scene, wrong_intrinsics_model


def expected_rms(noise: float, num_views: int, num_points: int, num_obs: int) -> float:
    """RMS of least-squares residuals at the optimum: sigma sqrt(1 - dof / #residuals).

    dof = 11 m + 3 n - 15 (the 15-dof projective gauge removed).
    """
    dof = 11 * num_views + 3 * num_points - 15
    return noise * np.sqrt(1.0 - dof / (2.0 * num_obs))


def wrong_start(scene, focal_factor=1.3, shift=(40.0, -30.0)):
    """The scene's observations with a wrong K (focal and principal point), true poses."""
    K = scene.observations.K.copy()
    K[:, 0, 0] *= focal_factor
    K[:, 1, 1] *= focal_factor
    K[:, 0, 2] += shift[0]
    K[:, 1, 2] += shift[1]
    return dataclasses.replace(scene.observations, K=K)


@pytest.mark.parametrize("generator", [random_scene, grid_scene])
@pytest.mark.parametrize("noise_percent", [0.0, 0.1, 1.0])
def test_projective_ba_reaches_the_noise_floor(generator, noise_percent):
    for seed in range(3):
        scene = generator(10, noise_percent, seed)
        observations = wrong_start(scene)
        result = projective_reconstruction(observations)
        # The wrong K makes the start tens of pixels off.
        assert result.input_rms_pixels > 20.0
        if noise_percent == 0.0:
            assert result.rms_normalized < 1e-8
            continue
        floor = expected_rms(
            scene.noise_normalized, scene.num_views, scene.num_points, len(observations.obs_image)
        )
        assert result.rms_normalized <= 1.5 * scene.noise_normalized
        # Reaching the optimum means the statistical floor, within a few percent
        # (the RMS of 2000 residuals fluctuates by ~1.6%).
        assert result.rms_normalized == pytest.approx(floor, rel=0.08)
        assert result.rms_pixels == pytest.approx(result.rms_normalized * 500.0, rel=1e-9)


def test_frame_conventions():
    scene = random_scene(6, 0.1, seed=4)
    result = projective_reconstruction(wrong_start(scene))
    np.testing.assert_array_equal(result.cameras[0], np.eye(3, 4))
    np.testing.assert_allclose(np.linalg.norm(result.cameras[1:], axis=(1, 2)), 1.0, rtol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(result.points, axis=1), 1.0, rtol=1e-12)
    # A COLMAP model has its points in front: the (positive) rescalings keep every depth positive.
    depths = np.einsum("kj,kj->k", result.cameras[result.obs_image, 2], result.points[result.obs_point])
    assert np.all(depths > 0)
    np.testing.assert_allclose(result.normalization[0] @ [500.0, 500.0, 1.0], [0.0, 0.0, 1.0])
    assert rms(result.residuals()) == pytest.approx(result.rms_normalized)


def test_from_input_maps_the_input_frame():
    """An exact metric input is already optimal: X_proj ~ from_input X_input, pi_inf stays (0,0,0,1)."""
    scene = random_scene(8, 0.0, seed=1)
    result = projective_reconstruction(scene.observations)
    X_input = np.hstack([scene.points, np.ones((scene.num_points, 1))])
    mapped = X_input @ result.from_input.T
    mapped /= np.linalg.norm(mapped, axis=1, keepdims=True)
    np.testing.assert_allclose(mapped, result.points, atol=1e-9)
    # World = first camera, so the projective frame is the metric one with K removed (p = 0).
    pi = np.linalg.solve(result.from_input.T, [0.0, 0.0, 0.0, 1.0])
    np.testing.assert_allclose(pi[:3] / pi[3], 0.0, atol=1e-9)
    # More: the frame is the metric one with K removed, X_proj ~ (c K_n x, 1) with one scale c.
    affine = result.points[:, :3] / result.points[:, 3:]
    expected = scene.points @ scene.K_normalized.T
    c = np.sum(affine * expected) / np.sum(expected**2)
    np.testing.assert_allclose(affine, c * expected, atol=1e-9 * np.abs(affine).max())


def test_wrong_intrinsics_model_is_reprojected_at_the_noise_level():
    model, scene = wrong_intrinsics_model(20, 0.1, seed=0)
    observations = observations_from_reconstruction(model)
    result = projective_reconstruction(observations)
    # The input RMS through pycolmap's own projection (same convention: over coordinates).
    assert result.input_rms_pixels == pytest.approx(model_reprojection_rms(model), rel=1e-6)
    assert result.input_rms_pixels > 5.0 * scene.noise_pixels
    floor = expected_rms(scene.noise_pixels, 20, scene.num_points, len(observations.obs_image))
    assert result.rms_pixels == pytest.approx(floor, rel=0.08)
    assert result.rms_pixels < scene.noise_pixels


def test_recovered_reconstruction_is_projectively_the_truth():
    """Without noise the BA output differs from the true scene by one homography (eq. 3)."""
    scene = grid_scene(7, 0.0, seed=3)
    result = projective_reconstruction(wrong_start(scene, focal_factor=0.7, shift=(-60.0, 25.0)))
    H = point_homography(np.hstack([scene.points, np.ones((scene.num_points, 1))]), result.points)
    mapped = np.hstack([scene.points, np.ones((scene.num_points, 1))]) @ H.T
    mapped /= np.linalg.norm(mapped, axis=1, keepdims=True) * np.sign(mapped[:, 3:] * result.points[:, 3:])
    np.testing.assert_allclose(mapped, result.points, atol=1e-8)


def test_bundle_from_perturbed_projective_truth(monkeypatch):
    scene = random_scene(10, 0.1, seed=7)
    rng = np.random.default_rng(0)
    P = scene.projective_cameras / np.linalg.norm(scene.projective_cameras, axis=(1, 2), keepdims=True)
    X = scene.projective_points / np.linalg.norm(scene.projective_points, axis=1, keepdims=True)
    P_start = P + 0.001 * rng.normal(size=P.shape)
    P_start[0] = P[0]
    X_start = X + 0.001 * rng.normal(size=X.shape)
    o = scene.observations
    result = projective_bundle_adjustment(P_start, X_start, o.obs_image, o.obs_point, scene.observations_normalized)
    assert result.rms_initial > 10 * scene.noise_normalized
    floor = expected_rms(scene.noise_normalized, 10, scene.num_points, len(o.obs_image))
    assert result.rms == pytest.approx(floor, rel=0.08)
    # Camera 0 is the gauge: untouched.
    np.testing.assert_allclose(result.cameras[0], P[0], atol=1e-15)
    residuals = reprojection_residuals(result.cameras, result.points, o.obs_image, o.obs_point,
                                       scene.observations_normalized)
    assert rms(residuals) == pytest.approx(result.rms)
    # The sparse factorization of the reduced system (large models) gives the same optimum as the dense one.
    monkeypatch.setattr(schur, "DENSE_SOLVE_LIMIT", 0)
    sparse = projective_bundle_adjustment(P_start, X_start, o.obs_image, o.obs_point, scene.observations_normalized)
    assert sparse.rms == pytest.approx(result.rms, rel=1e-9)
    np.testing.assert_allclose(sparse.points, result.points, atol=1e-9)


def test_gauge_helpers():
    rng = np.random.default_rng(1)
    v = rng.normal(size=(20, 5))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    B = orthonormal_complement(v)
    np.testing.assert_allclose(np.einsum("nji,nj->ni", B, v), 0.0, atol=1e-14)
    np.testing.assert_allclose(np.einsum("nji,njk->nik", B, B), np.broadcast_to(np.eye(4), (20, 4, 4)), atol=1e-14)
    P = rng.normal(size=(3, 4))
    np.testing.assert_allclose(P @ camera_centre(P), 0.0, atol=1e-14)
    points = rng.normal(size=(30, 4))
    with pytest.raises(AutocalError, match="at least 4 points"):
        projective_bundle_adjustment(np.stack([P, P + 0.1]), points[:3], np.array([0, 1]), np.array([0, 0]),
                                     np.zeros((2, 2)))


def test_realign_gauge_undoes_a_gauge_motion():
    """The gauge H = I + c0 h^T keeps camera 0 and every reprojection; realigning finds the start's frame again."""
    scene = random_scene(6, 0.0, seed=2)
    o = scene.observations
    P = scene.projective_cameras / np.linalg.norm(scene.projective_cameras, axis=(1, 2), keepdims=True)
    X = scene.projective_points / np.linalg.norm(scene.projective_points, axis=1, keepdims=True)
    c0 = camera_centre(P[0])
    H = np.eye(4) + np.outer(c0, [0.05, -0.08, 0.03, 0.1])
    moved_P = P @ np.linalg.inv(H)
    moved_P[0] = P[0]
    moved_X = X @ H.T
    moved_X /= np.linalg.norm(moved_X, axis=1, keepdims=True)
    before = reprojection_residuals(P, X, o.obs_image, o.obs_point, scene.observations_normalized)
    moved = reprojection_residuals(moved_P, moved_X, o.obs_image, o.obs_point, scene.observations_normalized)
    np.testing.assert_allclose(moved, before, atol=1e-12)  # a gauge motion indeed
    cameras, points = realign_gauge(moved_P, moved_X, X, c0)
    np.testing.assert_allclose(points, X, atol=1e-12)
    np.testing.assert_array_equal(cameras[0], P[0])
    np.testing.assert_allclose(cameras, P, atol=1e-12)  # positive rescalings: no sign flips


def test_camera_pair_blocks_form_the_schur_complement():
    """U - sum_j W_j V_j^-1 W_j^T from the pair blocks equals the dense product, both triangles."""
    rng = np.random.default_rng(3)
    num_cameras, num_points = 7, 40
    tracks = [np.sort(rng.choice(num_cameras, size=rng.integers(2, 6), replace=False)) for _ in range(num_points)]
    camera = np.concatenate(tracks)
    point = np.repeat(np.arange(num_points), [len(t) for t in tracks])
    order = np.lexsort((point, camera))
    camera, point = camera[order], point[order]
    W_t = rng.normal(size=(len(camera), 3, 11))
    A = rng.normal(size=(num_points, 3, 3))
    V_inv = A @ A.transpose(0, 2, 1) + np.eye(3)
    U = rng.normal(size=(num_cameras, 11, 11))
    U = U @ U.transpose(0, 2, 1)
    pairs = schur.CameraPairs.of(camera, point, num_cameras, num_points)
    S = pairs.reduced_matrix(U, pairs.products(V_inv[point] @ W_t, W_t)).toarray()
    W = np.zeros((11 * num_cameras, 3 * num_points))
    for k, (c, j) in enumerate(zip(camera, point)):
        W[11 * c : 11 * c + 11, 3 * j : 3 * j + 3] = W_t[k].T
    V_inv_dense = scipy.linalg.block_diag(*V_inv)
    expected = scipy.linalg.block_diag(*U) - W @ V_inv_dense @ W.T
    np.testing.assert_allclose(S, expected, atol=1e-10 * np.abs(expected).max())
