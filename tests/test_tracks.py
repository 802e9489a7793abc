"""The tracks the upgrade uses: two-view tracks, which no residual can verify, are dropped (projective/tracks.py)."""

from dataclasses import replace

import numpy as np
import pytest

from colmap_autocal.errors import AutocalError
from colmap_autocal.io.model import observations_from_reconstruction
from colmap_autocal.projective.tracks import verified_tracks
from colmap_autocal.reporting.json_report import upgrade_report
from colmap_autocal.stratified.upgrade import UpgradeOptions, upgrade_observations
from colmap_autocal.testing.mismatches import with_repeated_structure_matches
from colmap_autocal.testing.synthetic import wrong_intrinsics_model

FAST = dict(affine_max_seconds=10.0, metric_max_seconds=5.0, bundle_adjust=True)


def _focal_error(K, K_true):
    return max(abs(K[0, 0] / K_true[0, 0] - 1), abs(K[1, 1] / K_true[1, 1] - 1))


def test_two_view_tracks_are_dropped_and_counted():
    """8 views, 40 points in all; points 0-9 cut to two views: those ten tracks go, the rest is untouched."""
    model, _ = wrong_intrinsics_model(8, 0.1, seed=0, num_points=40)
    observations = observations_from_reconstruction(model)
    cut = (observations.obs_point < 10) & (observations.obs_image >= 2)
    short = replace(observations, obs_image=observations.obs_image[~cut], obs_point=observations.obs_point[~cut],
                    obs_xy=observations.obs_xy[~cut])
    kept, selection = verified_tracks(short)
    assert selection.applied and selection.num_points == 40 and selection.num_points_dropped == 10
    assert selection.num_observations_dropped == 20 and kept.num_points == 30 and kept.num_images == 8
    np.testing.assert_array_equal(kept.point_ids, observations.point_ids[10:])
    np.testing.assert_array_equal(kept.obs_xy, short.obs_xy[short.obs_point >= 10])
    assert np.all(np.bincount(kept.obs_point) == 8)
    same, selection = verified_tracks(observations)  # every track in 8 views: nothing to drop
    assert same is observations and selection.num_points_dropped == 0
    two, selection = verified_tracks(short, 2)
    assert two is short and selection.num_points_dropped == 0


def test_an_image_that_only_two_view_tracks_hold_keeps_them():
    """Image 7 sees only points 0-9, each in image 7 and one other: dropping them would lose its pose, so every
    track is kept and the selection says it was not applied."""
    model, _ = wrong_intrinsics_model(8, 0.1, seed=0, num_points=40)
    obs = observations_from_reconstruction(model)
    drop = ((obs.obs_image == 7) & (obs.obs_point >= 10)) | ((obs.obs_point < 10) & ~np.isin(obs.obs_image, [0, 7]))
    thin = replace(obs, obs_image=obs.obs_image[~drop], obs_point=obs.obs_point[~drop], obs_xy=obs.obs_xy[~drop])
    kept, selection = verified_tracks(thin)
    assert kept is thin and not selection.applied and selection.num_points_dropped == 0
    result = upgrade_observations(thin, UpgradeOptions(affine_max_seconds=10.0, metric_max_seconds=5.0))
    assert not result.tracks.applied and result.num_points == 40
    assert any("cannot be verified" in w for w in result.warnings)
    with pytest.raises(AutocalError, match="min_track_length"):
        UpgradeOptions(min_track_length=1)


def test_wrong_two_view_matches_of_repeated_structure_no_longer_bias_K():
    """10 views, 250 points in all of them, plus 300 two-view tracks whose second view sees the next copy of a
    repeated structure (the point moved 0.2 of a 20-unit cube along x; the outlier test passes almost all):
    by default they are dropped, and the upgrade is that of the clean tracks alone, to the digit, within 0.1 %
    of the truth.  On views spread this well the wrong matches move the final focal little and either way (4
    seeds: 0.01-0.16 % with them, 0.02-0.09 % without); on the castle's walk, near-critical for fy, they moved
    fy by 0.3 % (docs/design.md 5.8, bench/bench_real.py)."""
    mismatched, clean, scene = with_repeated_structure_matches(10, 0.1, 0, 250, 300, np.array([0.2, 0.0, 0.0]))
    kept = upgrade_observations(mismatched, UpgradeOptions(min_track_length=2, **FAST))
    default = upgrade_observations(mismatched, UpgradeOptions(**FAST))
    reference = upgrade_observations(clean, UpgradeOptions(**FAST))
    assert default.tracks.num_points_dropped == 300 and default.num_points == 250
    np.testing.assert_allclose(default.K, reference.K, rtol=1e-9)
    np.testing.assert_allclose(default.K_certified, reference.K_certified, rtol=1e-9)
    assert _focal_error(default.K, scene.K) < 1e-3
    assert kept.tracks.num_points_dropped == 0 and kept.num_points > 250  # the option keeps them
    report = upgrade_report(default)["tracks"]
    assert report == {"min_track_length": 3, "points": 550, "points_dropped": 300,
                      "observations_dropped": 600, "applied": True}
