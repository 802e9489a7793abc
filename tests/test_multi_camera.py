"""Several physical cameras in one model (stratified/groups.py): one plane at infinity, one K each."""

from __future__ import annotations

import numpy as np
import pycolmap
import pytest

from colmap_autocal.errors import AutocalError
from colmap_autocal.io.model import observations_from_reconstruction
from colmap_autocal.projective.normalization import image_normalization
from colmap_autocal.reporting.html_report import cameras_and_submodels
from colmap_autocal.reporting.json_report import upgrade_report
from colmap_autocal.stratified.groups import camera_groups, first_view_calibration
from colmap_autocal.stratified.modulus import (
    frame_forms,
    frame_jacobian,
    frame_residuals,
    modulus_coefficients,
    modulus_residuals,
    pair_modulus_coefficients,
    scale_views,
)
from colmap_autocal.stratified.upgrade import UpgradeOptions, upgrade_observations
from colmap_autocal.testing.multi_camera import multi_camera_model
from colmap_autocal.testing.synthetic import random_scene
from colmap_autocal_cli.main import main

# .ci/run runs these again at the lowest supported pycolmap
pytestmark = pytest.mark.pycolmap_api

SIZE = (1024, 768)
K_A = np.array([[950.0, 0.0, 512.0], [0.0, 950.0, 384.0], [0.0, 0.0, 1.0]])
K_B = np.array([[1400.0, 0.0, 562.0], [0.0, 1400.0, 434.0], [0.0, 0.0, 1.0]])  # principal point 50 px away
K_START = np.array([[1100.0, 0.0, 512.0], [0.0, 1100.0, 384.0], [0.0, 0.0, 1.0]])  # one guess for both


def test_pair_coefficients_reduce_to_the_papers_and_vanish_at_the_true_plane():
    scene = random_scene(6, 0.0, seed=2)
    P, q = scene.projective_cameras, scene.plane_at_infinity[:3]
    star = pair_modulus_coefficients(P, np.array([[0, j] for j in range(1, 6)]))
    paper = modulus_coefficients(P)
    for name in ("alpha", "beta", "gamma"):
        np.testing.assert_allclose(getattr(star, name), getattr(paper, name), atol=1e-10)
    # pairs not through the first view: H_j H_r^-1 is conjugate to a rotation at the true plane only
    pairs = pair_modulus_coefficients(P, np.array([[2, 3], [2, 5], [4, 1]]))
    assert np.max(np.abs(modulus_residuals(pairs, q))) < 1e-9
    assert np.min(np.abs(modulus_residuals(pairs, q + 0.05))) > 1e-3


def test_pair_residuals_in_a_search_frame_equal_those_in_p_and_their_jacobian_is_exact():
    scene = random_scene(7, 0.0, seed=3)
    pairs = np.array([[0, 1], [0, 2], [3, 4], [3, 5], [6, 2]])
    coefficients = scale_views(pair_modulus_coefficients(scene.projective_cameras, pairs), scene.plane_at_infinity[:3] + 0.02)
    rng = np.random.default_rng(0)
    H_qa = np.linalg.qr(rng.normal(size=(4, 4)))[0] + np.eye(4)  # any invertible change of the search variable
    forms, v = frame_forms(coefficients, H_qa), 0.1 * rng.normal(size=3)
    pi = H_qa.T @ np.append(v, 1.0)
    np.testing.assert_allclose(frame_residuals(forms, v), modulus_residuals(coefficients, pi[:3] / pi[3]), atol=1e-12)
    step = 1e-6
    numeric = np.array([(frame_residuals(forms, v + step * e) - frame_residuals(forms, v - step * e)) / (2 * step)
                        for e in np.eye(3)]).T
    np.testing.assert_allclose(frame_jacobian(forms, v), numeric, atol=1e-6 * np.abs(numeric).max())


def test_two_cameras_with_one_starting_guess_are_calibrated_each():
    model = multi_camera_model([K_A, K_B], 10, 0.15, seed=0, K_start=K_START, image_size=SIZE)
    result = upgrade_observations(
        observations_from_reconstruction(model), UpgradeOptions(bundle_adjust=True, metric_max_seconds=10.0)
    )
    assert [c.group.camera_id for c in result.cameras] == [1, 2]
    assert result.affine.certified and all(c.certified for c in result.cameras) and result.certified
    assert sorted(result.reconstruction.cameras) == [1, 2]
    for K_true, K_written in zip((K_A, K_B), result.K_written):
        fx, fy, cx, cy = K_written[0, 0], K_written[1, 1], K_written[0, 2], K_written[1, 2]
        assert abs(fx / K_true[0, 0] - 1) < 5e-3 and abs(fy / K_true[1, 1] - 1) < 5e-3
        assert abs(cx - K_true[0, 2]) < 2.0 and abs(cy - K_true[1, 2]) < 2.0
    images = result.reconstruction.images.values()
    assert all(im.camera_id == (1 if im.name.startswith("cam1/") else 2) for im in images)


def test_merging_happens_only_with_single_camera():
    model = multi_camera_model([K_A, K_B], 8, 0.15, seed=1, K_start=K_START, image_size=SIZE)
    observations = observations_from_reconstruction(model)
    assert len(camera_groups(observations, single_camera=False)) == 2
    merged = camera_groups(observations_from_reconstruction(model, single_camera=True), single_camera=True)
    assert len(merged) == 1 and merged[0].input_camera_ids == (1, 2)


def test_a_camera_with_too_few_views_keeps_its_input_K():
    model = multi_camera_model([K_A, K_B], 8, 0.1, seed=3, K_start=K_START, image_size=SIZE)
    for image_id in (11, 12, 13, 14, 15, 16):  # camera 2 keeps two views
        model.deregister_frame(model.image(image_id).frame_id)
    result = upgrade_observations(observations_from_reconstruction(model), UpgradeOptions(metric_max_seconds=5.0))
    first, second = result.cameras
    assert first.certified and second.metric is None and not result.certified
    np.testing.assert_allclose(second.K, K_START)
    assert any(w.startswith("camera 2: 2 view(s)") for w in result.warnings)
    assert abs(first.K[0, 0] / K_A[0, 0] - 1) < 0.02


def test_first_view_calibration_transfers_another_cameras_diac():
    scene = random_scene(5, 0.0, seed=4)
    T = image_normalization(*scene.image_size)
    H_inf = scene.projective_cameras[:, :, :3] - scene.projective_cameras[:, :, 3:] * scene.plane_at_infinity[:3]

    class Calibrated:  # a calibrated group whose reference is view 2, and an uncalibrated first group
        def __init__(self, views, metric):
            self.group = type("G", (), {"views": np.array(views), "camera_id": views[0]})()
            self.metric, self.K_normalized, self.message = metric, T @ scene.K, "too few views"

    K1 = first_view_calibration((Calibrated([0, 1], None), Calibrated([2, 3, 4], object())), H_inf)
    np.testing.assert_allclose(K1, scene.K_normalized / scene.K_normalized[2, 2], atol=1e-9)
    with pytest.raises(AutocalError, match="no camera"):
        first_view_calibration((Calibrated([0, 1], None),), H_inf)


def test_the_report_lists_every_camera():
    model = multi_camera_model([K_A, K_B], 8, 0.1, seed=5, K_start=K_START, image_size=SIZE)
    result = upgrade_observations(observations_from_reconstruction(model), UpgradeOptions(metric_max_seconds=5.0))
    cameras = upgrade_report(result)["cameras"]
    assert [c["camera_id"] for c in cameras] == [1, 2] and [c["num_images"] for c in cameras] == [8, 8]
    for entry, K_true in zip(cameras, (K_A, K_B)):
        assert entry["certified"] and abs(entry["K"][0][0] / K_true[0, 0] - 1) < 0.02


def test_cli_keeps_the_cameras_apart_unless_single_camera(tmp_path, capsys):
    model = multi_camera_model([K_A, K_B], 8, 0.1, seed=6, K_start=K_START, image_size=SIZE)
    (tmp_path / "in").mkdir()
    model.write_binary(str(tmp_path / "in"))
    assert main(["upgrade", str(tmp_path / "in"), str(tmp_path / "out"), "--max-seconds", "5"]) == 0
    out = capsys.readouterr().out
    assert "2 cameras" in out and "camera 1 (8 images)" in out and "camera 2 (8 images)" in out
    assert len(pycolmap.Reconstruction(str(tmp_path / "out")).cameras) == 2
    main(["upgrade", str(tmp_path / "in"), str(tmp_path / "merged"), "--single-camera", "--max-seconds", "2"])
    assert len(pycolmap.Reconstruction(str(tmp_path / "merged")).cameras) == 1


def test_the_html_report_tables_the_cameras():
    model = multi_camera_model([K_A, K_B], 8, 0.1, seed=5, K_start=K_START, image_size=SIZE)
    result = upgrade_observations(observations_from_reconstruction(model), UpgradeOptions(metric_max_seconds=5.0))
    page = cameras_and_submodels(upgrade_report(result))
    assert "Cameras (one K each" in page and page.count("certified</span>") == 2
    for c in result.cameras:
        assert f"{c.K[0, 0]:.2f}" in page
