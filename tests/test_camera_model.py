"""The final bundle adjustment's camera model: square pixels by default, the aspect ratio freed when the data demand it."""

from dataclasses import replace

import numpy as np
import pytest
import scipy.stats

from colmap_autocal.io.model import observations_from_reconstruction
from colmap_autocal.reporting.json_report import upgrade_report
from colmap_autocal.stratified.camera_model import nested_f_test
from colmap_autocal.stratified.upgrade import UpgradeOptions, upgrade_observations
from colmap_autocal.testing.synthetic import maximum_likelihood_intrinsics, wrong_intrinsics_model

VIEWS, POINTS = 10, 250
FAST = dict(affine_max_seconds=10.0, metric_max_seconds=5.0, bundle_adjust=True)


def _nested_fits(rng, n, effect):
    """RSS of y = a + b x (+ effect * z) + noise fitted without and with z, and the big model's residual dof."""
    A = np.column_stack([np.ones(n), rng.standard_normal(n)])
    z = rng.standard_normal(n)
    y = A @ [1.0, 2.0] + effect * z + rng.standard_normal(n)
    B = np.column_stack([A, z])
    rss = [np.sum((y - M @ np.linalg.lstsq(M, y, rcond=None)[0]) ** 2) for M in (A, B)]
    return rss[0], rss[1], n - B.shape[1]


def test_nested_f_test_has_its_null_distribution():
    """Linear least squares with Gaussian noise, the nested model true: p is uniform, so about 1 % of draws fall
    below 0.01; a real extra effect gives p far below it; a fit that gains nothing gives (0, 1)."""
    rng = np.random.default_rng(0)
    p_null = []
    for _ in range(3000):
        rss_small, rss_big, dof_residual = _nested_fits(rng, 60, 0.0)
        p_null.append(nested_f_test(rss_small, rss_big, 1, dof_residual)[1])
    assert 0.005 < np.mean(np.array(p_null) < 0.01) < 0.017
    assert scipy.stats.kstest(p_null, "uniform").pvalue > 1e-3
    rss_small, rss_big, dof_residual = _nested_fits(rng, 400, 0.5)
    assert nested_f_test(rss_small, rss_big, 1, dof_residual)[1] < 1e-6
    assert nested_f_test(100.0, 100.0, 1, 50) == (0.0, 1.0)


def _errors(K, K_true):
    return np.array([abs(K[0, 0] / K_true[0, 0] - 1), abs(K[1, 1] / K_true[1, 1] - 1),
                     np.hypot(*(K[:2, 2] - K_true[:2, 2]))])


def test_square_truth_keeps_square_pixels_and_is_no_less_accurate():
    """f = 1000 px both axes, noise 0.512 px: "auto" keeps one focal (SIMPLE_PINHOLE), its K is the square
    model's maximum-likelihood K, within 3 of its own 1-sigma of the truth, and over two scenes its focal error
    is no larger than the free model's (the mean of fx's and fy's).  Seeds 0 and 1, the first two: F-test
    p = 0.79 and 0.011 (the chi^2 form N ln(RSS ratio), with the variance biased low by the points' parameters,
    would give 0.0057 for seed 1 and free it).  The principal point is as well fixed by either model on such
    scenes (per scene either can be nearer); bench/bench_camera_model.py measures it over many."""
    square_errors, free_errors = [], []
    for seed in range(2):
        model, scene = wrong_intrinsics_model(VIEWS, 0.1, seed=seed, num_points=POINTS, principal_point_true=(530, 400))
        observations = observations_from_reconstruction(model)
        auto = upgrade_observations(observations, UpgradeOptions(**FAST))
        free = upgrade_observations(observations, UpgradeOptions(camera_model="free", **FAST))
        test = auto.bundle_adjustment.aspect_test
        assert auto.metric.camera_model == "square" and free.metric.camera_model == "free"
        assert test.chosen == "square" and test.p_value >= test.level
        assert auto.bundle_adjustment.camera_model == "SIMPLE_PINHOLE" and auto.K[0, 0] == auto.K[1, 1]
        assert free.bundle_adjustment.camera_model == "PINHOLE" and free.bundle_adjustment.aspect_test is None
        K_ml, _ = maximum_likelihood_intrinsics(scene.reconstruction, "square")
        assert np.max(np.abs(auto.K - K_ml)) < 0.05  # pixels: the local fit reached the square ML
        std = auto.bundle_adjustment.K_std  # fx, fy, cx, cy; one focal: fx's and fy's are equal
        assert std[0] == std[1] and np.all(std > 0)
        assert np.all(np.abs(auto.K[[0, 1, 0, 1], [0, 1, 2, 2]] - scene.K[[0, 1, 0, 1], [0, 1, 2, 2]]) < 3 * std)
        e_auto, e_free = _errors(auto.K, scene.K), _errors(free.K, scene.K)
        square_errors.append(e_auto[0])
        free_errors.append((e_free[0] + e_free[1]) / 2)
    assert np.mean(square_errors) <= np.mean(free_errors), (square_errors, free_errors)


def test_non_square_truth_frees_the_aspect_ratio_and_recovers_both_focals():
    """fx 1000, fy 1030 px (3 %): the certified square K sits between them; the test frees fy (PINHOLE) and the
    final fx, fy are within 0.3 % of the truth; the report carries the test."""
    model, scene = wrong_intrinsics_model(VIEWS, 0.1, seed=5, num_points=POINTS, fy_true=1030.0)
    result = upgrade_observations(observations_from_reconstruction(model), UpgradeOptions(**FAST))
    test = result.bundle_adjustment.aspect_test
    assert test.chosen == "free" and test.p_value < test.level and test.dof == 1
    assert test.statistic > 100 and test.rss_square > test.rss_free
    assert result.bundle_adjustment.camera_model == "PINHOLE"
    e = _errors(result.K, scene.K)
    assert e[0] < 3e-3 and e[1] < 3e-3 and e[2] < 5.0, e
    assert 1000 < result.K_certified[0, 0] == result.K_certified[1, 1] < 1030
    K_ml, _ = maximum_likelihood_intrinsics(scene.reconstruction, "free")
    assert np.max(np.abs(result.K - K_ml)) < 0.05
    report = upgrade_report(result)["bundle_adjustment"]["aspect_test"]
    assert report["chosen"] == "free" and report["statistic"] == pytest.approx(test.statistic)


def test_affine_reweighting_reaches_a_fixed_point_of_its_own_weights():
    """UpgradeOptions.affine_reweight: the last search's views are scaled at the previous search's plane, which
    the returned plane equals to the tolerance (a fixed point); each pass certified; K as accurate as without."""
    model, scene = wrong_intrinsics_model(8, 0.1, seed=3, num_points=150)
    observations = observations_from_reconstruction(model)
    plain = upgrade_observations(observations, UpgradeOptions(camera_model="square"))
    result = upgrade_observations(observations, UpgradeOptions(camera_model="square", affine_reweight=True))
    affine = result.affine
    assert plain.affine.passes == 1 and affine.passes >= 2 and affine.certified
    p = affine.plane_at_infinity[:3] / affine.plane_at_infinity[3]
    assert np.linalg.norm(p - affine.view_reference) <= 1e-4 * max(1.0, np.linalg.norm(p)) or affine.passes == 4
    assert not np.allclose(affine.view_reference, plain.affine.view_reference)  # not the Chebyshev centre's weights
    assert affine.nodes > plain.affine.nodes  # the nodes of every pass
    for r in (plain, result):
        assert abs(r.K_certified[0, 0] / 1000 - 1) < 0.01 and np.hypot(*(r.K_certified[:2, 2] - scene.K[:2, 2])) < 10
    assert upgrade_report(result)["affine"]["passes"] == affine.passes


def _radially_distorted(observations, K, k1):
    """``observations`` with the pixels moved by radial distortion x_d = x (1 + k1 |x|^2), x = K^-1 pixel (pinhole)."""
    focal, centre = np.diag(K)[:2], K[:2, 2]
    x = (observations.obs_xy - centre) / focal
    return replace(observations, obs_xy=x * (1.0 + k1 * np.sum(x**2, axis=1, keepdims=True)) * focal + centre)


@pytest.mark.parametrize("k1", [-0.02, 0.05])
def test_radial_distortion_is_not_taken_for_an_aspect_ratio_when_modelled(k1):
    """Square truth (f 1000, principal point (530, 400)) whose pixels carry radial distortion k1: with the
    distortion refined (RADIAL against OPENCV, 3 dof) the test keeps square pixels, the fitted k1 is the truth's
    within 0.01 and the focal within 0.05 %; a fy = 1030 truth with the same distortion is still freed, both
    focals within 0.15 %.  Without a distortion model the pinhole test is judged against the wrong model: at
    k1 = -0.02 it freed the aspect ratio of seed 1 (p = 0.006, fx +0.11 %), so the distortion is refined here."""
    model, scene = wrong_intrinsics_model(VIEWS, 0.1, seed=1, num_points=POINTS, principal_point_true=(530, 400))
    observations = _radially_distorted(observations_from_reconstruction(model), scene.K, k1)
    square = upgrade_observations(observations, UpgradeOptions(refine_distortion=True, **FAST))
    test = square.bundle_adjustment.aspect_test
    assert test.chosen == "square" and test.dof == 3 and square.bundle_adjustment.camera_model == "RADIAL"
    assert abs(square.bundle_adjustment.distortion[0] - k1) < 0.01
    assert _errors(square.K, scene.K)[0] < 5e-4
    model, scene = wrong_intrinsics_model(VIEWS, 0.1, seed=5, num_points=POINTS, fy_true=1030.0)
    observations = _radially_distorted(observations_from_reconstruction(model), scene.K, k1)
    free = upgrade_observations(observations, UpgradeOptions(refine_distortion=True, **FAST))
    assert free.bundle_adjustment.aspect_test.chosen == "free" and free.bundle_adjustment.camera_model == "OPENCV"
    e = _errors(free.K, scene.K)
    assert e[0] < 1.5e-3 and e[1] < 1.5e-3, e
