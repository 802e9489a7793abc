"""The 1-sigma of the bundle-adjusted intrinsics, per camera, against truth the tests compute.

Two independent checks of stratified/uncertainty.py: a first-order covariance computed
with numpy (colmap_autocal/testing/first_order.py, no pycolmap) (analytic Jacobian of the PINHOLE projection, points eliminated by the
Schur complement, the gauge's null space dropped, noise estimated with the
degrees-of-freedom correction), and a Monte-Carlo spread of the estimates over seeded
noise, where the true K is known.
"""

from __future__ import annotations

import numpy as np
import pycolmap
import pytest

from colmap_autocal.io.model import observations_from_reconstruction
from colmap_autocal.reporting.html_report import cameras_and_submodels, intrinsics_section
from colmap_autocal.reporting.json_report import upgrade_report
from colmap_autocal.stratified.uncertainty import camera_std, refined_indices
from colmap_autocal.stratified.upgrade import (
    UpgradeOptions,
    bundle_adjust_model,
    bundle_adjustment_options,
    upgrade_observations,
)
from colmap_autocal.testing.first_order import first_order_std
from colmap_autocal.testing.multi_camera import multi_camera_model

pytestmark = pytest.mark.pycolmap_api

SIZE = (1024, 768)
K_A = np.array([[950.0, 0.0, 512.0], [0.0, 950.0, 384.0], [0.0, 0.0, 1.0]])
K_B = np.array([[1400.0, 0.0, 562.0], [0.0, 1400.0, 434.0], [0.0, 0.0, 1.0]])
K_START = np.array([[1100.0, 0.0, 512.0], [0.0, 1100.0, 384.0], [0.0, 0.0, 1.0]])


def _intrinsics(K: np.ndarray) -> np.ndarray:
    return np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2]])


def adjusted_model(seed: int, noise_pixels: float = 0.5):
    """A two-camera model, its cameras set to the truth, bundle-adjusted by bundle_adjust_model."""
    model = multi_camera_model([K_A, K_B], 8, noise_pixels, seed=seed, K_start=K_START, image_size=SIZE, num_points=60)
    for camera_id, K in zip((1, 2), (K_A, K_B)):
        model.camera(camera_id).params = _intrinsics(K)
    return model, bundle_adjust_model(model, refine_distortion=False)


def test_every_cameras_std_equals_the_first_order_covariance_computed_here():
    model, bundle = adjusted_model(seed=0)
    expected, sigma = first_order_std(model)
    assert [c.camera_id for c in bundle.cameras] == [1, 2]
    assert bundle.sigma_pixels == pytest.approx(sigma, rel=1e-9)
    for camera in bundle.cameras:
        # measured agreement ~1e-6; the tolerance covers pycolmap's 1e-8 damping and the solver's stopping point
        np.testing.assert_allclose(camera.K_std, expected[camera.camera_id], rtol=1e-4)
    np.testing.assert_allclose(bundle.K_std, bundle.cameras[0].K_std)
    # the noise estimate is the corrected one: the plain per-coordinate RMS is smaller by sqrt((n - p) / n)
    n, p = bundle.num_residuals, bundle.num_parameters
    assert bundle.rms_after == pytest.approx(sigma * np.sqrt((n - p) / n), rel=1e-6)


def test_the_std_matches_the_spread_of_the_estimates_over_seeded_noise():
    noise, z, variance_ratio = 0.5, [], []
    for seed in range(32):
        _, bundle = adjusted_model(seed=100 + seed, noise_pixels=noise)
        for camera, K in zip(bundle.cameras, (K_A, K_B)):
            z.append((_intrinsics(camera.K_after) - _intrinsics(K)) / camera.K_std)
        variance_ratio.append((bundle.sigma_pixels / noise) ** 2)
    z = np.array(z)
    # 64 estimates per parameter: the RMS of z is 1 within 0.25, ~3 standard errors (1 / sqrt(2 * 64))
    rms = np.sqrt(np.mean(z**2, axis=0))
    assert np.all((rms > 0.75) & (rms < 1.25)), rms
    assert np.all(np.abs(np.mean(z, axis=0)) < 3 / np.sqrt(len(z))), np.mean(z, axis=0)  # unbiased
    # the corrected sigma^2 is unbiased (within 2 %); the RMS^2 would be low by the factor (n - p) / n
    assert abs(np.mean(variance_ratio) - 1.0) < 0.02, np.mean(variance_ratio)


def test_the_report_gives_every_cameras_std():
    model = multi_camera_model([K_A, K_B], 8, 0.2, seed=5, K_start=K_START, image_size=SIZE)
    result = upgrade_observations(
        observations_from_reconstruction(model), UpgradeOptions(bundle_adjust=True, metric_max_seconds=5.0)
    )
    report = upgrade_report(result)
    for entry, camera, K_true in zip(report["cameras"], result.bundle_adjustment.cameras, (K_A, K_B)):
        assert entry["camera_id"] == camera.camera_id
        np.testing.assert_allclose(entry["bundle_adjustment"]["K_std_pixels"], camera.K_std)
        np.testing.assert_allclose(entry["K"], camera.K_after)
        assert np.all(np.abs(_intrinsics(camera.K_after) - _intrinsics(K_true)) < 5 * camera.K_std)
    page = cameras_and_submodels(report)  # the HTML report's cameras table: each K with its 1-sigma
    for camera in result.bundle_adjustment.cameras:
        assert f"{camera.K_after[0, 0]:.2f} &plusmn; {camera.K_std[0]:.2f}" in page
    # several cameras: the one-camera fields at the top level would describe only the first
    assert report["bundle_adjustment"]["K_std_pixels"] is None and report["image_size"] is None
    assert report["bundle_adjustment"]["sigma_pixels"] == pytest.approx(result.bundle_adjustment.sigma_pixels)


def test_camera_std_maps_any_camera_models_refined_block_to_fx_fy_cx_cy():
    simple = pycolmap.Camera(model="SIMPLE_PINHOLE", width=640, height=480, params=[500.0, 320.0, 240.0])
    assert refined_indices(simple, bundle_adjustment_options(True)) == [0, 1, 2]
    np.testing.assert_allclose(camera_std(simple, np.diag([4.0, 9.0, 16.0]), [0, 1, 2]), [2.0, 2.0, 3.0, 4.0])
    pinhole = pycolmap.Camera(model="PINHOLE", width=640, height=480, params=[500.0, 500.0, 320.0, 240.0])
    fixed_focal = bundle_adjustment_options(True)
    fixed_focal.refine_focal_length = False
    assert refined_indices(pinhole, fixed_focal) == [2, 3]
    np.testing.assert_allclose(camera_std(pinhole, np.diag([9.0, 16.0]), [2, 3]), [0.0, 0.0, 3.0, 4.0])  # held fixed


def test_the_html_report_gives_one_cameras_std_beside_its_K():
    K = [[520.0, 0.0, 338.0], [0.0, 521.0, 228.0], [0.0, 0.0, 1.0]]
    report = {"K": K, "K_certified": K, "cameras": [{"camera_id": 1}],
              "bundle_adjustment": {"K_after": K, "K_std_pixels": [1.25, 1.5, 2.75, 3.5]}}
    page = intrinsics_section(report)
    assert "1-sigma (bundle adjustment)" in page
    for value in ("1.25", "1.50", "2.75", "3.50"):
        assert f"<td>{value}</td>" in page
