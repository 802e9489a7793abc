"""Depth signs by majority vote: the observations no sign choice puts in front of their camera."""

from __future__ import annotations

import numpy as np

from colmap_autocal.projective.signs import majority_signs, wrong_side

# 3 images, 4 points; every point seen by every image unless noted.
IMAGE = np.array([0, 1, 2, 0, 1, 2, 0, 1, 2, 0, 1])
POINT = np.array([0, 0, 0, 1, 1, 1, 2, 2, 2, 3, 3])


def test_signs_undo_flips_and_find_the_minority_depth():
    rng = np.random.default_rng(0)
    cam_flip, pt_flip = np.array([1.0, -1.0, 1.0]), np.array([-1.0, 1.0, 1.0, -1.0])
    depths = rng.uniform(0.5, 2.0, len(IMAGE)) * cam_flip[IMAGE] * pt_flip[POINT]
    s, t = majority_signs(depths, IMAGE, POINT, 3, 4)
    np.testing.assert_array_equal(s, cam_flip)
    np.testing.assert_array_equal(t, pt_flip)
    assert not wrong_side(depths, IMAGE, POINT, 3, 4).any()
    # One observation of point 2 (three views) on the wrong side: out-voted, and only it is flagged.
    depths[7] *= -1.0
    np.testing.assert_array_equal(np.flatnonzero(wrong_side(depths, IMAGE, POINT, 3, 4)), [7])


def test_a_two_view_track_split_in_sign_loses_the_view_against_the_first_image():
    depths = np.ones(len(IMAGE))
    depths[10] = -1.0  # point 3, seen by images 0 and 1, in front of image 0 only
    s, t = majority_signs(depths, IMAGE, POINT, 3, 4)
    # The vote spreads from the first image: point 3 takes image 0's side, image 1 its majority's.
    assert t[3] == 1.0 and np.all(s == 1.0)
    np.testing.assert_array_equal(np.flatnonzero(wrong_side(depths, IMAGE, POINT, 3, 4)), [10])
    # Seen by images 1 and 2 only, the split is a tie: both views are flagged.
    image, point = np.array([0, 1, 2, 0, 1, 2, 1, 2]), np.array([0, 0, 0, 1, 1, 1, 2, 2])
    depths = np.array([1.0, 1, 1, 1, 1, 1, 1, -1])
    s, t = majority_signs(depths, image, point, 3, 3)
    assert t[2] == 0.0
    np.testing.assert_array_equal(np.flatnonzero(wrong_side(depths, image, point, 3, 3)), [6, 7])


def test_an_image_not_reached_from_the_first_is_flagged_whole():
    image, point = np.array([0, 1, 2, 3]), np.array([0, 0, 1, 1])  # images 2, 3 see only point 1
    s, t = majority_signs(np.ones(4), image, point, 4, 2)
    np.testing.assert_array_equal(s, [1.0, 1.0, 0.0, 0.0])
    np.testing.assert_array_equal(wrong_side(np.ones(4), image, point, 4, 2), [False, False, True, True])
