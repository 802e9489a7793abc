"""The views the upgrade uses: the largest part of the model that its tracks hold together.

COLMAP's mapper joins an image to a model from 30 2D-3D inliers, but its final model can
hold images that share far fewer points with the rest: its bundle adjustment and filtering
thin the links, and a chain of images that each saw little (a narrow lens along a facade,
repeated structure) ends up tied to the rest by a handful of tracks.  A Euclidean model
survives such a link, which fixes only a similarity (7 dof) across it.  The projective
reconstruction does not: across the link it must fix a 3D homography (15 dof) from those few
points, noise is amplified into a projective distortion of the images beyond it, and the
modulus constraints between views on both sides no longer hold for any plane at infinity.

Measured on the castle-P19 photos cropped to their central 768 x 512 (a 31 degree field of
view, docs/design.md 5.13): COLMAP registers all 19 images, but images 12-18 share at most
13 verified tracks with images 0-11, and 13-18 are 14-103 degrees off the true rotations.
Upgraded whole, the model gives a focal 31 % off; images 0-11 alone give 0.15 %.

So the upgrade keeps the largest part in which every image shares at least
:data:`MIN_SHARED_POINTS` of its tracks with the others (or most of them, when it has fewer
than twice that), grown image by image from the image with most observations, as the mapper
grows a model; the images left out are named in the result, with the points they share with
the part kept.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import scipy.sparse

from colmap_autocal.io.model import Observations
from colmap_autocal.projective.outliers import consistent_subset, subset_observations

logger = logging.getLogger(__name__)

# COLMAP's mapper registers an image from this many 2D-3D inliers (abs_pose_min_num_inliers): an image
# that shares fewer tracks with a model would not join it today.
MIN_SHARED_POINTS = 30
# The fewest views whose modulus constraints with the first (3 pairs) fix a plane at infinity: a largest
# part smaller than this could not be upgraded, so the whole model is kept (and the weak links said).
MIN_PART_IMAGES = 4


@dataclass(frozen=True)
class LinkedViews:
    """Which images :func:`linked_views` kept; names and counts are of its input."""

    num_images: int
    num_parts: int  # parts the images fall into (1: the whole model is held together)
    left_out: tuple[str, ...]  # images outside the part kept
    shared_points: tuple[int, ...]  # for each image left out, its tracks seen in the part kept
    applied: bool = True  # False: the largest part has fewer than MIN_PART_IMAGES images, every image was kept


def _incidence(obs_image: np.ndarray, obs_point: np.ndarray, m: int, n: int) -> scipy.sparse.csr_matrix:
    """(m, n) image-by-point incidence, 1 where the image sees the point."""
    ones = np.ones(len(obs_image), np.int32)
    incidence = scipy.sparse.csr_matrix((ones, (obs_image, obs_point)), shape=(m, n))
    incidence.data[:] = 1  # an image that saw a point twice still shares one track
    return incidence


def linked_parts(obs_image: np.ndarray, obs_point: np.ndarray, m: int, n: int) -> np.ndarray:
    """Part label (m,) of every image: parts grown from the image with most points, largest first.

    An image joins a part when it sees at least MIN_SHARED_POINTS of the points the part's
    images see, or more than half of its own points when that is fewer (an image of a small
    scene is held by most of its tracks).  Joining only adds points, so each part is the closure of its
    first image whatever the order of growth; every observation's point is added once per part.
    """
    by_image = _incidence(obs_image, obs_point, m, n)
    by_point = by_image.T.tocsr()
    own = np.diff(by_image.indptr)
    need = np.minimum(MIN_SHARED_POINTS, own // 2 + 1)
    label = np.full(m, -1)
    for part in range(m):
        rest = np.flatnonzero(label < 0)
        if not rest.size:
            break
        seed = rest[np.argmax(own[rest])]
        label[seed] = part
        shared, point_in, frontier = np.zeros(m, np.int64), np.zeros(n, bool), [seed]
        while frontier:
            image = frontier.pop()
            points = by_image.indices[by_image.indptr[image]:by_image.indptr[image + 1]]
            points = points[~point_in[points]]
            point_in[points] = True
            seers = by_point[points].indices
            np.add.at(shared, seers, 1)
            joining = np.unique(seers[(label[seers] < 0) & (shared[seers] >= need[seers])])
            label[joining] = part
            frontier.extend(joining.tolist())
    sizes = np.bincount(label, minlength=label.max() + 1)
    order = np.argsort(-sizes, kind="stable")  # largest part first, ties in order of growth
    return np.argsort(order)[label]


def linked_views(observations: Observations, min_track_length: int) -> tuple[Observations, LinkedViews]:
    """``observations`` of the largest linked part only (module docstring), and which images were left out.

    Tracks left with fewer than ``min_track_length`` views in the part are dropped, as are
    images they starve (projective/outliers.consistent_subset).  The input is returned when
    the model is one part, or when its largest part has fewer than MIN_PART_IMAGES images
    (``applied`` False: nothing that could be upgraded would be left).
    """
    m, n = observations.num_images, observations.num_points
    labels = linked_parts(observations.obs_image, observations.obs_point, m, n)
    num_parts = int(labels.max()) + 1
    if num_parts == 1:
        return observations, LinkedViews(m, 1, (), ())
    largest = int(np.sum(labels == 0))
    if largest < MIN_PART_IMAGES:
        logger.warning("the model is held together by few tracks: it falls into %d parts, the largest of %d images, "
                       "too few to upgrade alone; every image is kept", num_parts, largest)
        return observations, LinkedViews(m, num_parts, (), (), applied=False)
    in_part = labels[observations.obs_image] == 0
    images, points, kept = consistent_subset(in_part, observations.obs_image, observations.obs_point, m, n,
                                             min_track_length=min_track_length)
    incidence = _incidence(observations.obs_image, observations.obs_point, m, n)
    part_points = np.zeros(n, np.int64)
    part_points[observations.obs_point[in_part]] = 1
    shared = incidence @ part_points
    left_out = np.setdiff1d(np.arange(m), images)
    result = LinkedViews(m, num_parts, tuple(observations.image_names[i] for i in left_out),
                         tuple(int(shared[i]) for i in left_out))
    logger.warning(
        "the model is held together by few tracks: it falls into %d parts; upgrading the largest, %d of %d images "
        "(an image joins when it shares %d of its tracks with the part); left out: %s", num_parts, len(images), m,
        MIN_SHARED_POINTS, describe_left_out(result))
    return subset_observations(observations, images, points, kept), result


def describe_left_out(linked: LinkedViews, limit: int = 8) -> str:
    """'name (k shared), ...' of the first ``limit`` images left out, and how many more."""
    named = [f"{name} ({shared} shared)" for name, shared in zip(linked.left_out[:limit], linked.shared_points)]
    more = len(linked.left_out) - limit
    return ", ".join(named) + (f" and {more} more" if more > 0 else "")
