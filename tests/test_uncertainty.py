"""The 1-sigma of the bundle-adjusted intrinsics (pycolmap's BA covariance, scaled by the residual RMS)."""

from __future__ import annotations

import numpy as np
import pytest
from test_api import TRUE_PARAMS, uncalibrated_reconstruction

import colmap_autocal
from colmap_autocal.reporting.json_report import upgrade_report
from colmap_autocal.stratified.upgrade import UpgradeOptions


def bundle_adjusted(noise_px: float) -> colmap_autocal.UpgradeResult:
    return colmap_autocal.upgrade(uncalibrated_reconstruction(noise_px), UpgradeOptions(bundle_adjust=True))


def estimate(result: colmap_autocal.UpgradeResult) -> np.ndarray:
    K = result.bundle_adjustment.K_after
    return np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2]])


@pytest.fixture(scope="module")
def results() -> dict[float, colmap_autocal.UpgradeResult]:
    return {noise: bundle_adjusted(noise) for noise in (0.25, 0.5, 1.0)}


def test_the_true_intrinsics_lie_within_four_sigma(results):
    result = results[0.5]
    std = result.bundle_adjustment.K_std
    assert std.shape == (4,) and np.all(np.isfinite(std)) and np.all(std > 0)
    assert np.all(np.abs(estimate(result) - np.asarray(TRUE_PARAMS)) < 4 * std)


def test_the_std_scales_with_the_noise(results):
    ratio = results[1.0].bundle_adjustment.K_std / results[0.25].bundle_adjustment.K_std
    assert np.all((ratio > 3.0) & (ratio < 5.0))


def test_the_report_carries_the_std(results):
    result = results[0.5]
    entry = upgrade_report(result)["bundle_adjustment"]
    assert np.allclose(entry["K_std_pixels"], result.bundle_adjustment.K_std)
