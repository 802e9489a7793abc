"""Outlier observations: the robust projective BA rejects them and the upgrade stays certified.

Outliers are observations moved to uniform random pixels of the image, put into a user's
uncalibrated COLMAP model (true geometry, COLMAP's wrong K guess) before its bundle
adjustment with the intrinsics held fixed, as COLMAP would have fitted them.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from colmap_autocal.io.model import observations_from_reconstruction
from colmap_autocal.projective.bundle import inlier_threshold, robust_sigma
from colmap_autocal.projective.outliers import OUTLIER_ALPHA, consistent_subset
from colmap_autocal.projective.reconstruction import projective_reconstruction
from colmap_autocal.reporting.json_report import upgrade_report
from colmap_autocal.stratified.upgrade import UpgradeOptions, upgrade_observations
from colmap_autocal.testing.outliers import with_random_pixel_outliers
from colmap_autocal.testing.synthetic import wrong_intrinsics_model

# The metric stage's incumbent comes in its first nodes; the test stops it on time (as
# tests/test_upgrade.py does) and requires both certificates at that budget.
FAST = dict(affine_max_seconds=10.0, metric_max_seconds=5.0)


def with_outliers(fraction: float, seed: int = 1, views: int = 20):
    """(COLMAP model with ``fraction`` of its observations moved to random pixels, true scene, count)."""
    model, scene = wrong_intrinsics_model(views, 0.1, seed=seed)
    corrupted, injected = with_random_pixel_outliers(model, fraction, np.random.default_rng(seed + 100))
    return corrupted, scene, injected


@pytest.mark.parametrize("fraction", [0.05, 0.10, 0.20])
def test_upgrade_with_outliers_is_certified_and_counts_them(fraction):
    model, scene, injected = with_outliers(fraction)
    result = upgrade_observations(observations_from_reconstruction(model), UpgradeOptions(**FAST))
    assert result.affine.certified and result.metric.certified
    K, K_true = result.K_certified, scene.K
    assert abs(K[0, 0] / K_true[0, 0] - 1.0) < 0.01 and abs(K[1, 1] / K_true[1, 1] - 1.0) < 0.01
    assert np.all(np.abs(K[:2, 2] - K_true[:2, 2]) < 3.0)
    report = upgrade_report(result)["outliers"]
    # An outlier landing within the threshold of its true pixel is indistinguishable from an inlier.
    assert injected * 0.97 <= report["outliers"] <= injected * 1.03 + 1
    assert report["observations"] == result.num_observations == len(scene.observations.obs_image)
    # The noise estimate is the inliers' residual sigma: below the injected noise by the BA's dof only.
    assert 0.8 * scene.noise_pixels < report["noise_sigma_pixels"] < 1.05 * scene.noise_pixels
    # The model written out holds the kept tracks only, consistently.
    kept = report["observations"] - report["observations_dropped"]
    assert sum(len(p.track.elements) for p in result.reconstruction.points3D.values()) == kept
    assert result.reconstruction.num_reg_images() == result.num_images == 20 - report["images_dropped"]


def test_clean_model_rejects_nothing_and_keeps_every_track():
    model, scene = wrong_intrinsics_model(10, 0.1, seed=2)
    rec = projective_reconstruction(observations_from_reconstruction(model))
    assert rec.outliers.num_outliers == rec.outliers.num_dropped_observations == 0
    assert rec.num_points == scene.num_points and len(rec.obs_image) == len(scene.observations.obs_image)


def test_robust_sigma_and_threshold_match_gaussian_statistics():
    rng = np.random.default_rng(0)
    residuals = rng.normal(0.0, 0.7, size=(200_000, 2))
    residuals[:40_000] = rng.uniform(-300.0, 300.0, size=(40_000, 2))  # 20 % gross outliers
    sigma = robust_sigma(np.linalg.norm(residuals, axis=1)[40_000:])
    assert sigma == pytest.approx(0.7, rel=0.01)
    # A clean set of k residuals loses any with probability alpha: estimated over many sets.
    k, trials = 1000, 2000
    norms = np.linalg.norm(rng.normal(0.0, 1.0, size=(trials, k, 2)), axis=2)
    lost = np.mean(np.any(norms > inlier_threshold(1.0, k, OUTLIER_ALPHA), axis=1))
    assert lost == pytest.approx(OUTLIER_ALPHA, abs=0.006)


def test_consistent_subset_drops_short_tracks_and_thin_images_together():
    # 4 images; image 3 sees only points 0..6 (7 observations); point 7 is seen by images 0, 1.
    obs_image = np.array([i for i in range(3) for _ in range(8)] + [3] * 7)
    obs_point = np.array([j for _ in range(3) for j in range(8)] + list(range(7)))
    inliers = np.ones(len(obs_image), bool)
    inliers[[7, 15]] = False  # point 7 keeps one view (image 2): the track goes
    inliers[-2:] = False  # image 3 keeps 5 < 6 observations: the image goes
    images, points, kept = consistent_subset(inliers, obs_image, obs_point, 4, 8)
    assert images.tolist() == [0, 1, 2] and points.tolist() == list(range(7))
    assert np.all(obs_image[kept] < 3) and np.all(obs_point[kept] < 7) and len(kept) == 21


def test_a_point_on_the_edge_of_a_principal_plane_is_an_outlier_from_the_start():
    # A mapper's BA of gross outliers can leave a point next to a camera's principal plane: its
    # observation there reprojects ~1e9 px off and would dominate least squares.
    model, scene = wrong_intrinsics_model(10, 0.1, seed=3)
    observations = observations_from_reconstruction(model)
    first = int(np.flatnonzero(observations.obs_image == 0)[0])
    j = int(observations.obs_point[first])
    pose = observations.cam_from_world[0]
    in_camera = pose[:, :3] @ observations.points_xyz[j] + pose[:, 3]
    in_camera[2] = 1e-9 * np.linalg.norm(in_camera)
    points_xyz = observations.points_xyz.copy()
    points_xyz[j] = pose[:, :3].T @ (in_camera - pose[:, 3])
    rec = projective_reconstruction(dataclasses.replace(observations, points_xyz=points_xyz))
    kept = rec.outliers.kept_observations
    assert first not in kept and rec.outliers.num_outliers >= 1
    # Everything else is explained as in the clean model: the noise estimate is the scene's.
    assert rec.outliers.num_dropped_observations < 0.01 * len(observations.obs_image)
    assert 0.8 * scene.noise_pixels < rec.outliers.sigma_pixels < 1.05 * scene.noise_pixels
