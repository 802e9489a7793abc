"""The views the upgrade uses: the largest part its tracks hold together (projective/linked_views.py)."""

import json
from dataclasses import replace

import numpy as np
import pytest

from colmap_autocal.io.model import observations_from_reconstruction
from colmap_autocal.projective.linked_views import MIN_SHARED_POINTS, linked_parts, linked_views
from colmap_autocal.reporting.json_report import upgrade_report
from colmap_autocal.stratified.upgrade import UpgradeOptions, upgrade_observations
from colmap_autocal.testing.synthetic import wrong_intrinsics_model

NUM_POINTS = 200
FIRST_PART = 8  # images 0-7 see points 0-119, images 8-11 points 120 on; the links are seen by 6, 7, 8 and 9


def _two_clusters(num_links: int, seed: int = 0):
    """12 views of 200 points cut into two clusters that share only the last ``num_links`` points."""
    model, scene = wrong_intrinsics_model(12, 0.1, seed=seed, num_points=NUM_POINTS)
    obs = observations_from_reconstruction(model)
    image, point = obs.obs_image, obs.obs_point
    links = point >= NUM_POINTS - num_links
    keep = (((point < 120) & (image < FIRST_PART)) | ((point >= 120) & ~links & (image >= FIRST_PART))
            | (links & np.isin(image, [6, 7, 8, 9])))
    return replace(obs, obs_image=image[keep], obs_point=point[keep], obs_xy=obs.obs_xy[keep]), scene


@pytest.mark.parametrize("num_links, parts", [(6, [0] * FIRST_PART + [1] * 4),
                                              (MIN_SHARED_POINTS, [0] * 12)])
def test_parts_are_cut_where_images_share_few_tracks(num_links, parts):
    cut, _ = _two_clusters(num_links)
    labels = linked_parts(cut.obs_image, cut.obs_point, cut.num_images, cut.num_points)
    np.testing.assert_array_equal(labels, parts)


def test_an_image_seeing_fewer_tracks_than_the_rule_joins_when_most_are_shared():
    """20 points in 6 views, each image sees them all: fewer than MIN_SHARED_POINTS, but every one of its own."""
    model, _ = wrong_intrinsics_model(6, 0.1, seed=2, num_points=20)
    obs = observations_from_reconstruction(model)
    same, linked = linked_views(obs, 3)
    assert same is obs and linked.num_parts == 1 and linked.left_out == ()


def test_an_image_seen_by_nothing_else_is_its_own_part():
    """Image 3 keeps only 8 points that no other image sees: it shares nothing, and is cut off."""
    model, _ = wrong_intrinsics_model(6, 0.1, seed=3, num_points=40)
    obs = observations_from_reconstruction(model)
    alone = ((obs.obs_image == 3) & (obs.obs_point >= 8)) | ((obs.obs_image != 3) & (obs.obs_point < 8))
    cut = replace(obs, obs_image=obs.obs_image[~alone], obs_point=obs.obs_point[~alone], obs_xy=obs.obs_xy[~alone])
    np.testing.assert_array_equal(linked_parts(cut.obs_image, cut.obs_point, 6, 40), [0, 0, 0, 1, 0, 0])


def test_the_upgrade_keeps_the_largest_part_and_names_the_images_left_out():
    """The 8-image cluster is upgraded alone; the 4 images tied to it by 6 tracks are named, with what they share,
    in the result, its warnings and the report; K is the truth's."""
    cut, scene = _two_clusters(6)
    result = upgrade_observations(cut, UpgradeOptions(affine_max_seconds=20.0, metric_max_seconds=10.0,
                                                      bundle_adjust=True))
    names = tuple(f"image{i:03d}.png" for i in range(FIRST_PART, 12))
    assert result.linked.num_parts == 2 and result.linked.left_out == names
    assert result.linked.shared_points == (6, 6, 0, 0)
    assert result.num_images == FIRST_PART and result.num_points == 120
    assert any("2 parts" in w and "image008.png (6 shared)" in w for w in result.warnings)
    K_true = scene.K
    assert result.certified
    assert abs(result.K_certified[0, 0] / K_true[0, 0] - 1) < 0.01
    assert abs(result.K[0, 0] / K_true[0, 0] - 1) < 0.002 and np.hypot(*(result.K[:2, 2] - K_true[:2, 2])) < 3.0
    report = json.loads(json.dumps(upgrade_report(result)))
    assert report["linked_views"]["parts"] == 2 and report["linked_views"]["images"] == 12
    assert [e["image"] for e in report["linked_views"]["left_out"]] == list(names)


def test_two_view_tracks_that_only_the_part_left_out_needed_are_dropped():
    """The 4 images beyond the 6 links see their own points in two views each, so dropping two-view tracks would
    starve them and every track was kept; once they are left out, the part's two-view tracks go: points 0-9 and
    the 6 links, which the part sees in images 6 and 7 only."""
    cut, _ = _two_clusters(6)
    own_b = (cut.obs_point >= 120) & (cut.obs_point < NUM_POINTS - 6)
    pair = np.where(cut.obs_point % 2 == 0, 8, 10)  # even points in images 8, 9; odd ones in 10, 11
    in_pair = (cut.obs_image == pair) | (cut.obs_image == pair + 1)
    # And two-view tracks in the part kept: points 0-9 seen by images 0 and 1 only.
    short_a = (cut.obs_point < 10) & (cut.obs_image > 1)
    keep = ~(own_b & ~in_pair) & ~short_a
    thin = replace(cut, obs_image=cut.obs_image[keep], obs_point=cut.obs_point[keep], obs_xy=cut.obs_xy[keep])
    result = upgrade_observations(thin, UpgradeOptions(affine_max_seconds=20.0, metric_max_seconds=10.0))
    assert result.linked.left_out == tuple(f"image{i:03d}.png" for i in range(FIRST_PART, 12))
    assert result.tracks.applied and result.tracks.num_points_dropped == 16 and result.num_points == 110
    assert not any("are kept" in w for w in result.warnings)


def test_a_ring_whose_neighbours_share_most_of_their_few_tracks_is_one_part():
    """6 views around a ring, each seeing 3 bands of 10 points, each band in 3 consecutive views: an image shares
    20 of its 30 points with each neighbour, fewer than MIN_SHARED_POINTS but most of its own."""
    model, _ = wrong_intrinsics_model(6, 0.1, seed=4, num_points=60)
    obs = observations_from_reconstruction(model)
    band = obs.obs_point // 10
    seen = (obs.obs_image == band) | (obs.obs_image == (band + 1) % 6) | (obs.obs_image == (band + 2) % 6)
    ring = replace(obs, obs_image=obs.obs_image[seen], obs_point=obs.obs_point[seen], obs_xy=obs.obs_xy[seen])
    np.testing.assert_array_equal(linked_parts(ring.obs_image, ring.obs_point, 6, 60), np.zeros(6))


def test_a_model_whose_largest_part_is_too_small_to_upgrade_is_kept_whole():
    """Images 0-2 see points 0-29, images 3-5 points 30-59, and 6 links are seen by images 2, 3 and 4: two parts
    of 3 images, too few to upgrade alone, so every image is kept, and the result says so."""
    model, _ = wrong_intrinsics_model(6, 0.1, seed=4, num_points=66)
    obs = observations_from_reconstruction(model)
    image, point = obs.obs_image, obs.obs_point
    seen = (((point < 30) & (image < 3)) | ((point >= 30) & (point < 60) & (image >= 3))
            | ((point >= 60) & np.isin(image, [2, 3, 4])))
    cut = replace(obs, obs_image=image[seen], obs_point=point[seen], obs_xy=obs.obs_xy[seen])
    np.testing.assert_array_equal(linked_parts(cut.obs_image, cut.obs_point, 6, 66), [0, 0, 0, 1, 1, 1])
    same, linked = linked_views(cut, 3)
    assert same is cut and not linked.applied and linked.num_parts == 2 and linked.left_out == ()
