"""The ranges' free fit by Gauss-Newton from the held fit (stratified/least_squares.py), against pycolmap and numpy.

Truth the test computes: pycolmap's free bundle adjustment of the same held model run to its
default tolerance (the fit the Gauss-Newton steps replace), and the dense first-order
covariance of colmap_autocal/testing/first_order.py at that optimum (no pycolmap, no
sparsity): the continued fit must reach the same K, RSS and 1-sigma.
"""

from __future__ import annotations

import numpy as np
import pycolmap
import pytest

from colmap_autocal.io.model import observations_from_reconstruction
from colmap_autocal.reprojection import model_reprojection_rms
from colmap_autocal.stratified.camera_model import bundle_adjust_model, set_camera_model
from colmap_autocal.stratified.least_squares import continued_free_fit
from colmap_autocal.stratified.ranges import FIT_CHI2_RESOLUTION, held_fit
from colmap_autocal.stratified.upgrade import UpgradeOptions, upgrade_observations
from colmap_autocal.testing.first_order import first_order_std
from colmap_autocal.testing.multi_camera import multi_camera_model

pytestmark = pytest.mark.pycolmap_api

SIZE = (1024, 768)
K_A = np.array([[950.0, 0.0, 512.0], [0.0, 950.0, 384.0], [0.0, 0.0, 1.0]])
K_B = np.array([[1400.0, 0.0, 562.0], [0.0, 1400.0, 434.0], [0.0, 0.0, 1.0]])


def _held_model(K_true: list[np.ndarray], seed: int, offset: float):
    """A model of ``K_true`` cameras whose written K is off by ``offset`` (relative focal, px x 100 principal
    point), fitted with that K held as the ranges' copy is."""
    model = multi_camera_model(K_true, 8, 0.5, seed=seed, K_start=K_A, image_size=SIZE, num_points=80)
    for camera_id, K in zip(sorted(model.cameras), K_true):
        f = K[0, 0] * (1 + offset)
        model.camera(camera_id).params = [f, f, K[0, 2] + 100 * offset, K[1, 2] - 100 * offset]
    held_fit(model)
    return model


@pytest.mark.parametrize("model_name, K_true", [("free", [K_A, K_B]), ("square", [K_B])])
def test_the_continued_fit_is_pycolmaps_free_fit_with_the_first_order_std(model_name, K_true):
    held = _held_model(K_true, seed=3, offset=0.004)
    observations = observations_from_reconstruction(held)
    fit = continued_free_fit(held, observations, model_name, 1, FIT_CHI2_RESOLUTION)
    assert fit is not None
    assert fit.rms_before == pytest.approx(model_reprojection_rms(held), rel=1e-12)  # held is left as it is
    reference = pycolmap.Reconstruction(held)
    expected = bundle_adjust_model(reference, False, model_name, first_camera_id=1, covariance=False)
    assert fit.camera_model == expected.camera_model
    assert [c.camera_id for c in fit.cameras] == sorted(held.cameras)
    set_camera_model(reference, "PINHOLE")  # the numpy reference's model (fx, fy apart: the free fit's std)
    std, sigma = first_order_std(reference)
    assert fit.sigma_pixels == pytest.approx(sigma, rel=1e-3)
    # the RSS to the chi^2 resolution asked (in units of sigma^2 over 2 k residuals)
    chi2 = (fit.rms_after**2 - expected.rms_after**2) * fit.num_residuals / sigma**2
    assert abs(chi2) <= FIT_CHI2_RESOLUTION, chi2
    for camera, camera_expected in zip(fit.cameras, expected.cameras):
        values = np.array([camera.K_after[0, 0], camera.K_after[1, 1], camera.K_after[0, 2], camera.K_after[1, 2]])
        truth = camera_expected.K_after[[0, 1, 0, 1], [0, 1, 2, 2]]
        assert np.all(camera.K_before == held.camera(camera.camera_id).calibration_matrix())
        assert not np.allclose(values, camera.K_before[[0, 1, 0, 1], [0, 1, 2, 2]], atol=0.5)  # K moved
        np.testing.assert_allclose(values, truth, atol=0.02 * np.min(camera.K_std))  # within 0.02 sigma
        if model_name == "free":  # the numpy reference frees fx and fy: compare the free fit's std
            np.testing.assert_allclose(camera.K_std, std[camera.camera_id], rtol=1e-3)
        else:  # one focal length: its std is below the free model's, the principal point's about the same
            assert camera.K_std[0] == camera.K_std[1] < std[camera.camera_id][0]
            np.testing.assert_allclose(camera.K_std[2:], std[camera.camera_id][2:], rtol=0.2)


def test_a_point_behind_its_camera_leaves_the_fit_to_pycolmap():
    held = _held_model([K_B], seed=4, offset=0.004)
    observations = observations_from_reconstruction(held)
    point_id = int(observations.point_ids[0])
    image = held.image(int(observations.image_ids[observations.obs_image[observations.obs_point == 0][0]]))
    pose = image.cam_from_world().matrix()
    centre = -pose[:, :3].T @ pose[:, 3]
    held.point3D(point_id).xyz = 2 * centre - held.point3D(point_id).xyz  # mirrored through the camera centre
    assert continued_free_fit(held, observations, "square", 1, FIT_CHI2_RESOLUTION) is None


def test_the_metric_models_rms_from_the_arrays_is_pycolmaps():
    """restarts.metric_model reads the RMS off its arrays (skew dropped, observations in front): the written
    model without bundle adjustment (the metric model moved by a similarity) has that RMS through pycolmap."""
    model = multi_camera_model([K_A, K_B], 6, 0.5, seed=2, K_start=K_A, image_size=SIZE, num_points=60)
    result = upgrade_observations(observations_from_reconstruction(model), UpgradeOptions(metric_max_seconds=5.0))
    assert result.bundle_adjustment is None
    assert result.rms_metric == pytest.approx(model_reprojection_rms(result.reconstruction), rel=1e-9)
    # the ranges came from the continued fit, and say so (the report's intrinsics_ranges.fit)
    assert "Gauss-Newton" in result.ranges.fit
    assert result.least_squares.sigma_pixels == pytest.approx(0.5, rel=0.15)  # the noise the model was made with
