"""The 1-sigma of the bundle-adjusted intrinsics, per camera, against truth the tests compute.

Two independent checks of stratified/uncertainty.py: a first-order covariance computed
here with numpy (analytic Jacobian of the PINHOLE projection, points eliminated by the
Schur complement, the gauge's null space dropped, noise estimated with the
degrees-of-freedom correction), and a Monte-Carlo spread of the estimates over seeded
noise, where the true K is known.
"""

from __future__ import annotations

import numpy as np
import pycolmap
import pytest

from colmap_autocal.io.model import observations_from_reconstruction
from colmap_autocal.reporting.html_report import cameras_and_submodels
from colmap_autocal.reporting.json_report import upgrade_report
from colmap_autocal.stratified.upgrade import UpgradeOptions, bundle_adjust_model, upgrade_observations
from colmap_autocal.testing.multi_camera import multi_camera_model

pytestmark = pytest.mark.pycolmap_api

SIZE = (1024, 768)
K_A = np.array([[950.0, 0.0, 512.0], [0.0, 950.0, 384.0], [0.0, 0.0, 1.0]])
K_B = np.array([[1400.0, 0.0, 562.0], [0.0, 1400.0, 434.0], [0.0, 0.0, 1.0]])
K_START = np.array([[1100.0, 0.0, 512.0], [0.0, 1100.0, 384.0], [0.0, 0.0, 1.0]])


def _skew(v: np.ndarray) -> np.ndarray:
    S = np.zeros(v.shape[:-1] + (3, 3))
    S[..., 0, 1], S[..., 0, 2], S[..., 1, 2] = -v[..., 2], v[..., 1], -v[..., 0]
    return S - np.swapaxes(S, -1, -2)


def first_order_std(reconstruction: pycolmap.Reconstruction) -> tuple[dict[int, np.ndarray], float]:
    """camera_id -> (4,) first-order std of fx, fy, cx, cy of a PINHOLE model at its BA optimum, and sigma.

    Residual pix(K, R, t, X) - xy; parameters: per image a left rotation increment and t,
    per point X, per camera fx, fy, cx, cy.  sigma^2 = sum r^2 / (2k - (p - 7)).
    """
    image_ids, point_ids, camera_ids = (sorted(x) for x in (
        reconstruction.reg_image_ids(), reconstruction.points3D, reconstruction.cameras))
    image_of = {i: k for k, i in enumerate(image_ids)}
    point_of = {p: k for k, p in enumerate(point_ids)}
    camera_of = {c: g for g, c in enumerate(camera_ids)}
    obs = [(image_of[i], point_of[p.point3D_id], p.xy) for i in image_ids
           for p in reconstruction.image(i).points2D if p.has_point3D()]
    oi, op = np.array([o[0] for o in obs]), np.array([o[1] for o in obs])
    xy = np.array([o[2] for o in obs])
    m, n, G, k = len(image_ids), len(point_ids), len(camera_ids), len(obs)
    poses = np.array([reconstruction.image(i).cam_from_world().matrix() for i in image_ids])
    X = np.array([reconstruction.point3D(p).xyz for p in point_ids])
    params = np.array([reconstruction.camera(c).params for c in camera_ids])
    og = np.array([camera_of[reconstruction.image(i).camera_id] for i in image_ids])[oi]
    R, RX = poses[oi, :, :3], np.einsum("kij,kj->ki", poses[oi, :, :3], X[op])
    xc = RX + poses[oi, :, 3]
    u, v = xc[:, 0] / xc[:, 2], xc[:, 1] / xc[:, 2]
    fx, fy = params[og, 0], params[og, 1]
    residual = np.stack([fx * u + params[og, 2], fy * v + params[og, 3]], 1) - xy
    D = np.zeros((k, 2, 3))
    D[:, 0, 0], D[:, 0, 2] = fx / xc[:, 2], -fx * u / xc[:, 2]
    D[:, 1, 1], D[:, 1, 2] = fy / xc[:, 2], -fy * v / xc[:, 2]
    # camera-side Jacobian (k, 2, 6m + 4G) dense, point-side (k, 2, 3) per observation
    num_cam = 6 * m + 4 * G
    Jc = np.zeros((k, 2, num_cam))
    rows = np.arange(k)[:, None]
    Jc[rows, :, 6 * oi[:, None] + np.arange(3)] = np.swapaxes(D @ -_skew(RX), 1, 2)
    Jc[rows, :, 6 * oi[:, None] + 3 + np.arange(3)] = np.swapaxes(D, 1, 2)
    intr = 6 * m + 4 * og
    Jc[np.arange(k), 0, intr], Jc[np.arange(k), 1, intr + 1] = u, v
    Jc[np.arange(k), 0, intr + 2], Jc[np.arange(k), 1, intr + 3] = 1.0, 1.0
    Jp = D @ R
    Jc2 = Jc.reshape(2 * k, num_cam)
    S = Jc2.T @ Jc2
    Hpp = np.zeros((n, 3, 3))
    np.add.at(Hpp, op, np.swapaxes(Jp, 1, 2) @ Jp)
    Hcp = np.zeros((n, num_cam, 3))
    np.add.at(Hcp, op, np.swapaxes(Jc, 1, 2) @ Jp)
    S -= np.einsum("nca,nab,ndb->cd", Hcp, np.linalg.inv(Hpp), Hcp)
    w, V = np.linalg.eigh(S)
    covariance = (V[:, 7:] / w[7:]) @ V[:, 7:].T  # the 7 gauge directions dropped
    dof = 2 * k - (6 * m + 3 * n + 4 * G - 7)
    sigma = float(np.sqrt(np.sum(residual**2) / dof))
    diag = np.diag(covariance)
    return {c: sigma * np.sqrt(diag[6 * m + 4 * g: 6 * m + 4 * g + 4]) for c, g in camera_of.items()}, sigma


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
