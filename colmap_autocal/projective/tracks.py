"""The tracks the upgrade uses: those seen in three or more images, which a residual can verify.

A track seen in two images constrains its pair of observations only through the epipolar
geometry: the point slides along both rays, so a wrong match that lies on (or near) the
epipolar line reprojects as well as a right one, and no residual test can find it
(repeated structure, the windows of a facade, gives such matches by the hundred). A third
view transfers the point and exposes the wrong match; this is why COLMAP's two-view
verification is followed by track building, and why the database SfM of this project
(:mod:`colmap_autocal.projective.incremental`) keeps only tracks verified in 3 views.

Measured on the castle-P19 photos (docs/design.md 5.12): a COLMAP model keeps 872 two-view
tracks of 11,068 (8 %).  With them the modulus objective (13) at its optimum is 1.0e-3 and
the final fit's fy is -0.33 % off, with an aspect ratio the wrong side of 1; without them
1.5e-5, and fy -0.01 % (five COLMAP models: -0.02 to 0.00 %).  Dropping them is the default (``min_track_length`` 3); it is
skipped (the two-view tracks kept, and said so) when it would starve an image, whose pose
would then rest on nothing.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from colmap_autocal.io.model import Observations
from colmap_autocal.projective.outliers import consistent_subset, subset_observations

logger = logging.getLogger(__name__)

MIN_VERIFIED_TRACK_LENGTH = 3  # the fewest views in which a wrong match can show in a residual


@dataclass(frozen=True)
class TrackSelection:
    """Which tracks :func:`verified_tracks` kept; counts are of the input."""

    min_track_length: int  # tracks seen in fewer images are dropped (when ``applied``)
    num_points: int
    num_points_dropped: int
    num_observations_dropped: int
    applied: bool  # False: dropping them would have starved an image, every track was kept


def verified_tracks(observations: Observations, min_track_length: int = MIN_VERIFIED_TRACK_LENGTH
                    ) -> tuple[Observations, TrackSelection]:
    """``observations`` without the tracks seen in fewer than ``min_track_length`` images, and what was dropped.

    Images and points are renumbered.  Nothing is dropped when that would leave an image
    with fewer than :data:`colmap_autocal.projective.outliers.MIN_IMAGE_OBSERVATIONS`
    observations (the image would be lost): the input is returned, ``applied`` False.
    """
    k, m, n = len(observations.obs_image), observations.num_images, observations.num_points
    images, points, kept = consistent_subset(
        np.ones(k, bool), observations.obs_image, observations.obs_point, m, n, min_track_length=min_track_length)
    if len(kept) == k:
        return observations, TrackSelection(min_track_length, n, 0, 0, True)
    if len(images) < m:
        logger.warning(
            "tracks seen in fewer than %d images are kept (they cannot be verified): without them %d of %d images "
            "would lose their pose", min_track_length, m - len(images), m)
        return observations, TrackSelection(min_track_length, n, 0, 0, False)
    logger.info("dropped %d of %d tracks seen in fewer than %d images (%d observations)",
                n - len(points), n, min_track_length, k - len(kept))
    selection = TrackSelection(min_track_length, n, n - len(points), k - len(kept), True)
    return subset_observations(observations, images, points, kept), selection
