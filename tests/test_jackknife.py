"""The ranges' jackknife over images (stratified/jackknife.py): its estimator, and what it adds to the covariance."""

import dataclasses
import json

import numpy as np
import pytest

from colmap_autocal.reporting.json_report import upgrade_report
from colmap_autocal.stratified.jackknife import MAX_AUTO_IMAGES, frame_groups, jackknife_std, skipped
from colmap_autocal.stratified.ranges import camera_ranges
from colmap_autocal.stratified.upgrade import UpgradeOptions, upgrade_observations
from colmap_autocal.testing.weak_scenes import IMAGE_SIZE, pycolmap_scene, true_K

SEEDS = range(4)
VIEWS = 8


def test_the_jackknife_of_a_mean_is_its_standard_error():
    """Leaving each value out of a mean and spreading the means by the jackknife's rule gives s / sqrt(n) exactly."""
    values = np.random.default_rng(0).normal(3.0, 2.0, (12, 2))
    left_out = np.array([np.delete(values, i, axis=0).mean(axis=0) for i in range(len(values))])
    np.testing.assert_allclose(jackknife_std(left_out), values.std(axis=0, ddof=1) / np.sqrt(len(values)), rtol=1e-12)


def test_refits_that_failed_are_left_out_and_too_few_give_no_spread():
    estimates = np.array([[1.0, 2.0], [np.nan, 2.0], [3.0, 2.0], [2.0, 2.0]])
    np.testing.assert_allclose(jackknife_std(estimates), [np.sqrt(2 / 3 * 2.0), 0.0])
    assert np.all(np.isnan(jackknife_std(estimates[:2])))


def test_frames_are_dealt_round_robin_into_at_most_ten_groups():
    groups = frame_groups(list(range(23, 0, -1)))
    assert len(groups) == 10 and sorted(sum(groups, [])) == list(range(1, 24))
    assert groups[0] == [1, 11, 21] and groups[9] == [10, 20]
    assert frame_groups([5, 3, 4]) == [[3], [4], [5]]


def test_auto_runs_on_small_models_only_and_on_and_off_decide():
    assert skipped("auto", MAX_AUTO_IMAGES) == "" and skipped("on", 10 * MAX_AUTO_IMAGES) == ""
    assert "--jackknife on" in skipped("auto", MAX_AUTO_IMAGES + 1) and skipped("off", 5).startswith("off")


def test_the_ranges_take_the_larger_sigma_and_keep_an_unknown_covariance_unknown():
    ranges = camera_ranges(1, true_K(), np.array([1.0, 1.0, 2.0, np.nan]), std_jackknife=np.array([3.0, 0.5, np.nan, 4.0]))
    np.testing.assert_array_equal(ranges.std[:3], [3.0, 1.0, 2.0])
    assert np.isnan(ranges.std[3]) and np.isnan(ranges.high[3])


def _upgrade(seed: int, focal_off: float, jackknife: str = "auto"):
    """8 views of pycolmap's scene at 0.5 px, image 2's keypoints scaled by 1 + ``focal_off`` about the image centre
    (that image saw another focal length); bundle-adjusted, fx and fy free."""
    obs = pycolmap_scene(0.5, seed, views=VIEWS, points=150)
    centre = np.array(IMAGE_SIZE) / 2
    xy = obs.obs_xy.copy()
    odd = obs.obs_image == 2
    xy[odd] = centre + (1 + focal_off) * (xy[odd] - centre)
    options = UpgradeOptions(bundle_adjust=True, camera_model="free", affine_max_seconds=20.0,
                             metric_max_seconds=10.0, jackknife=jackknife)
    return upgrade_observations(dataclasses.replace(obs, obs_xy=xy), options)


@pytest.mark.pycolmap_api
@pytest.mark.parametrize("focal_off", [0.0, 0.04])
def test_the_jackknife_sees_an_image_the_one_camera_model_does_not_fit(focal_off):
    """Without the odd image the jackknife's fx sigma is the covariance's, give or take its 7 degrees of freedom; with
    image 2 at a focal 4 % off it is over twice it (2.2-2.7x at pycolmap 4.0.3-4.2.1, whose scenes differ), and the
    widened ranges hold the true K on every seed."""
    K = true_K()
    ratios = []
    for seed in SEEDS:
        ranges = _upgrade(seed, focal_off).ranges
        assert ranges.jackknife.num_groups == VIEWS
        camera = ranges.cameras[0]
        ratios.append(camera.std_jackknife[0] / camera.std_covariance[0])
        assert np.all(camera.contains(K))
    if focal_off:
        assert np.mean(ratios) > 2.0
    else:
        assert 0.5 < np.mean(ratios) < 2.0


@pytest.mark.pycolmap_api
def test_off_keeps_the_covariance_and_the_report_says_what_ran():
    result = _upgrade(0, 0.04, jackknife="off")
    camera = result.ranges.cameras[0]
    np.testing.assert_array_equal(camera.std, camera.std_covariance)
    block = json.loads(json.dumps(upgrade_report(result)))["intrinsics_ranges"]
    assert block["jackknife"]["groups"] == 0 and block["jackknife"]["reason"].startswith("off")
    assert block["cameras"][0]["std_jackknife"] == [None] * 4
    assert block["cameras"][0]["std"] == block["cameras"][0]["std_covariance"]
