"""Incremental projective structure from motion from a COLMAP database alone (when
COLMAP's mapper failed, or there is no model): the tracks of the database's verified
matches (:func:`colmap_autocal.io.database.read_database`) become projective cameras
and points, ready for the stratified upgrade of Chandraker et al. (IJCV 2010), which
starts from a projective reconstruction in the frame P_1 = [I|0].

Projective structure from motion, in normalized image coordinates (the project's
:func:`image_normalization`), no calibration assumed anywhere (Hartley & Zisserman,
"Multiple View Geometry", 2nd ed., ch. 9-10 and 18):

1. initial pair: among the pairs sharing the most tracks, the first whose fundamental
   matrix (RANSAC, H&Z Algorithm 11.4) explains clearly more matches than a homography (a homography
   explaining most of them means a plane or a pure rotation: F is then not
   determined);
2. canonical cameras P_1 = [I|0], P_2 = [[e']_x F | e'] (H&Z Result 9.14), linear
   triangulation (H&Z 12.2), projective bundle adjustment; the primitives are
   :mod:`colmap_autocal.projective.multiview`;
3. views added one by one, the one seeing the most triangulated tracks first, by
   projective resection: DLT on 3D-2D correspondences (H&Z 7.1, Algorithm 7.1) inside RANSAC, then
   tracks seen by ``min_track_views`` (3) registered views are triangulated; a
   projective bundle adjustment (:func:`projective_bundle_adjustment`) runs whenever
   the number of registered views has grown by ``ba_growth`` and at the end;
4. observations reprojecting worse than ``max_error_px`` (COLMAP's
   ``filter_max_reproj_error``, 4 px) or with a negative projective depth are dropped
   after every adjustment, then points with too few observations (two while views are
   added, ``min_track_views`` in the end).

Why three views per point.  Without calibration there is no triangulation angle to
judge a two-view point by, and any two epipolar-consistent keypoints triangulate to a
point that reprojects exactly: a wrong match survives in two views (about one in a
hundred random pairs does, at 4 px in a 1000 px image), and a single such point at a
false depth can violate the chiral inequalities of the true plane at infinity and
cut the truth out of the chirality box.  A third view verifies the point.

Depth signs.  Every camera and point is signed so that all projective depths
(P_i X_j)_3 are positive (Hartley 1998: for a real scene such signs exist; an
observation that contradicts them is an outlier).  The bundle adjustment keeps the
signs, so the result is ready for the chirality stage.

The result feeds the unchanged pipeline as :class:`Observations` with
``model_frame=False``: there is no input model, hence no input frame, no poses and no
Euclidean points (``cam_from_world`` and ``points_xyz`` are NaN, ``K`` is T^-1, the
calibration whose normalized form is the identity, only a neutral placeholder) and
``projective_start`` holds the cameras and points found here.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import scipy.sparse

from colmap_autocal.errors import AutocalError
from colmap_autocal.io.database import MIN_NUM_MATCHES, MatchTracks, is_database, read_database
from colmap_autocal.io.model import MIN_IMAGES, Observations, read_model
from colmap_autocal.projective.bundle import projective_bundle_adjustment, reprojection_residuals, rms
from colmap_autocal.projective.multiview import canonical_cameras, epipolar_inliers, robust_resection, triangulate
from colmap_autocal.projective.normalization import image_normalization

logger = logging.getLogger(__name__)

MIN_POINTS = 8  # below this a reconstruction is refused (the bundle adjustment's gauge alone takes 4)
RETRY_GROWTH = 1.2  # a view whose resection failed is retried once it sees this many times more points


@dataclass(frozen=True)
class SfmOptions:
    """Choices of the database reader and the projective structure from motion.

    Defaults are COLMAP's where COLMAP has the same notion: ``min_num_matches`` and
    ``max_error_px`` (``filter_max_reproj_error``) of its mapper, ``max_h_inlier_ratio``
    (``max_H_inlier_ratio``) of its two-view geometry.
    """

    min_num_matches: int = MIN_NUM_MATCHES  # inlier matches for a pair to count (COLMAP's mapper)
    max_error_px: float = 4.0  # reprojection error above which an observation is an outlier
    min_pair_tracks: int = 30  # F inliers the initial pair needs
    max_h_inlier_ratio: float = 0.8  # homography / F inliers above which a pair cannot start
    init_candidates: int = 10  # pairs (most shared tracks first) tried as the initial pair
    min_resection_inliers: int = 15  # 3D-2D inliers to register a view
    min_track_views: int = 3  # views a point needs to be triangulated and kept (see the module docstring)
    ransac_confidence: float = 0.9999
    ransac_max_iterations: int = 2000
    ba_growth: float = 1.25  # bundle-adjust when the registered views grew by this factor
    ba_max_iterations: int = 50
    ignore_watermarks: bool = True
    seed: int = 0


@dataclass(frozen=True)
class ProjectiveSfm:
    """A projective reconstruction of the registered views of a database.

    ``images`` index :class:`MatchTracks` images (sorted), ``tracks`` its tracks;
    ``cameras[i]`` belongs to ``images[i]``, ``points[j]`` to ``tracks[j]``;
    observations index these arrays; coordinates are normalized (x = T x_pix).
    Signs: every projective depth is positive.
    """

    cameras: np.ndarray  # (m, 3, 4) unit Frobenius norm
    points: np.ndarray  # (n, 4) unit norm
    images: np.ndarray  # (m,) image indices into the tracks
    tracks: np.ndarray  # (n,) track indices
    obs_image: np.ndarray  # (k,)
    obs_point: np.ndarray  # (k,)
    obs_normalized: np.ndarray  # (k, 2)
    obs_xy: np.ndarray  # (k, 2) pixels
    rms_normalized: float
    rms_pixels: float
    initial_pair: tuple[int, int]  # image indices into the tracks
    unregistered: tuple[str, ...]  # names of the images left out
    seconds: float


class _State:
    """Registered cameras, triangulated tracks and the active observations."""

    def __init__(self, tracks: MatchTracks, normalized: np.ndarray, threshold: np.ndarray):
        self.tracks = tracks
        self.xy = normalized  # (k, 2) normalized observations of all tracks
        self.threshold = threshold  # (k,) outlier threshold, normalized units
        self.cameras = np.full((tracks.num_images, 3, 4), np.nan)
        self.registered: list[int] = []
        self.points = np.full((tracks.num_tracks, 4), np.nan)
        self.triangulated = np.zeros(tracks.num_tracks, bool)
        self.active = np.zeros(len(normalized), bool)
        self.rejected = np.zeros(len(normalized), bool)  # never re-admitted
        self.is_registered = np.zeros(tracks.num_images, bool)

    def errors(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        t = self.tracks
        y = np.einsum("kij,kj->ki", self.cameras[t.obs_image[rows]], self.points[t.obs_track[rows]])
        with np.errstate(divide="ignore", invalid="ignore"):
            errors = np.linalg.norm(y[:, :2] / y[:, 2:] - self.xy[rows], axis=1)
        return np.where(np.isfinite(errors), errors, np.inf), y[:, 2]

    def register(self, image: int, P: np.ndarray) -> None:
        self.cameras[image] = P / np.linalg.norm(P)
        self.registered.append(image)
        self.is_registered[image] = True

    def triangulate_new(self, min_views: int) -> int:
        """Triangulate the tracks seen by >= ``min_views`` registered views; returns how many were added."""
        t = self.tracks
        rows = np.flatnonzero(self.is_registered[t.obs_image] & ~self.triangulated[t.obs_track] & ~self.rejected)
        if len(rows) == 0:
            return 0
        counts = np.bincount(t.obs_track[rows], minlength=t.num_tracks)
        rows = rows[counts[t.obs_track[rows]] >= min_views]
        added = 0
        for _ in range(2):  # triangulate, drop the bad observations, triangulate the rest again
            if len(rows) == 0:
                break
            candidates, local = np.unique(t.obs_track[rows], return_inverse=True)
            X = triangulate(self.cameras, t.obs_image[rows], local, self.xy[rows], len(candidates))
            y = np.einsum("kij,kj->ki", self.cameras[t.obs_image[rows]], X[local])
            votes = np.zeros(len(candidates))
            np.add.at(votes, local, np.sign(y[:, 2]))
            X *= np.where(votes >= 0, 1.0, -1.0)[:, None]
            self.points[candidates] = X
            errors, depths = self.errors(rows)
            good = (errors < self.threshold[rows]) & (depths > 0)
            good_count = np.bincount(local[good], minlength=len(candidates))
            complete = (good_count >= min_views) & (np.bincount(local, minlength=len(candidates)) == good_count)
            done_rows = complete[local]
            self.active[rows[done_rows]] = True
            self.triangulated[candidates[complete]] = True
            added += int(complete.sum())
            retry = ~done_rows & good & (good_count[local] >= min_views)
            self.rejected[rows[~done_rows & ~good]] = True
            rows = rows[retry]
        return added

    def filter(self, min_views: int = 2) -> int:
        """Drop active observations that reproject badly or lie behind, then points seen < ``min_views`` times.

        Returns the number of observations dropped."""
        rows = np.flatnonzero(self.active)
        errors, depths = self.errors(rows)
        bad = rows[(errors >= self.threshold[rows]) | (depths <= 0)]
        self.active[bad] = False
        self.rejected[bad] = True
        t = self.tracks
        counts = np.bincount(t.obs_track[self.active], minlength=t.num_tracks)
        lost = self.triangulated & (counts < min_views)
        self.triangulated[lost] = False
        orphan = self.active & lost[t.obs_track]
        self.active[orphan] = False
        self.rejected[orphan] = True
        return len(bad) + int(orphan.sum())

    def subset(self):
        """The active part as arrays for the bundle adjustment (cameras in registration order)."""
        t = self.tracks
        rows = np.flatnonzero(self.active)
        images = np.array(self.registered)
        camera_index = np.full(t.num_images, -1)
        camera_index[images] = np.arange(len(images))
        tracks = np.flatnonzero(self.triangulated)
        point_index = np.full(t.num_tracks, -1)
        point_index[tracks] = np.arange(len(tracks))
        return rows, images, tracks, camera_index[t.obs_image[rows]], point_index[t.obs_track[rows]]

    def bundle_adjust(self, max_iterations: int) -> float:
        rows, images, tracks, obs_camera, obs_point = self.subset()
        if len(tracks) < MIN_POINTS:
            raise AutocalError(
                f"only {len(tracks)} points of {len(images)} registered views survive; a projective "
                f"reconstruction needs at least {MIN_POINTS}",
                self.tracks.source,
            )
        result = projective_bundle_adjustment(
            self.cameras[images], self.points[tracks], obs_camera, obs_point, self.xy[rows],
            max_iterations=max_iterations,
        )
        self.cameras[images] = result.cameras
        self.points[tracks] = result.points
        return result.rms


def _initial_pair(tracks: MatchTracks, options: SfmOptions):
    """(i, j, F normalized, F inlier tracks) of the first pair that determines F well, or None."""
    t = tracks
    # Tracks shared by each verified pair: V^T V with V the (track x image) incidence.
    V = scipy.sparse.csr_matrix(
        (np.ones(len(t.obs_track)), (t.obs_track, t.obs_image)), shape=(t.num_tracks, t.num_images)
    )
    common = (V.T @ V).tocsr()
    shared = {(int(min(i, j)), int(max(i, j))): int(common[i, j]) for i, j in t.pairs}
    ranked = sorted(shared.items(), key=lambda item: -item[1])[: options.init_candidates]
    sizes = t.image_sizes.astype(float)
    for (i, j), count in ranked:
        if count < options.min_pair_tracks:
            break
        rows_i = np.flatnonzero(t.obs_image == i)
        rows_j = np.flatnonzero(t.obs_image == j)
        common, ia, ja = np.intersect1d(t.obs_track[rows_i], t.obs_track[rows_j], return_indices=True)
        ri, rj = rows_i[ia], rows_j[ja]
        F_px, inliers, h_inliers = epipolar_inliers(
            t.obs_xy[ri], t.obs_xy[rj], options.max_error_px,
            confidence=options.ransac_confidence, max_iterations=options.ransac_max_iterations,
        )
        if F_px is None or inliers.sum() < options.min_pair_tracks:
            logger.debug("initial pair %d-%d: F not found", i, j)
            continue
        ratio = h_inliers / inliers.sum()
        if ratio > options.max_h_inlier_ratio:
            logger.debug("initial pair %d-%d: a homography explains %.0f%% of the F inliers", i, j, 100 * ratio)
            continue
        Ti = image_normalization(*sizes[i])
        Tj = image_normalization(*sizes[j])
        F = np.linalg.inv(Tj).T @ F_px @ np.linalg.inv(Ti)
        logger.info(
            "initial pair: images %s and %s, %d shared tracks, %d F inliers, homography ratio %.2f",
            t.image_names[i], t.image_names[j], count, int(inliers.sum()), ratio,
        )
        return i, j, F / np.linalg.norm(F), ri[inliers], rj[inliers]
    return None


def projective_sfm(tracks: MatchTracks, options: SfmOptions = SfmOptions()) -> ProjectiveSfm:
    """Incremental projective structure from motion on the tracks (see the module docstring)."""
    start = time.perf_counter()
    t = tracks
    rng = np.random.default_rng(options.seed)
    cv2.setRNGSeed(options.seed)
    T = np.array([image_normalization(float(w), float(h)) for w, h in t.image_sizes])
    Tk = T[t.obs_image]
    normalized = np.einsum("kij,kj->ki", Tk[:, :2, :2], t.obs_xy) + Tk[:, :2, 2]
    scale_px = 0.5 * np.max(t.image_sizes, axis=1).astype(float)
    threshold = options.max_error_px / scale_px[t.obs_image]

    pair = _initial_pair(t, options)
    if pair is None:
        raise AutocalError(
            f"no image pair has {options.min_pair_tracks} matches that determine a fundamental matrix "
            "(all pairs too few, planar or pure rotation)",
            t.source,
        )
    i, j, F, rows_i, rows_j = pair
    state = _State(t, normalized, threshold)
    P1, P2 = canonical_cameras(F)
    state.register(i, P1)
    state.register(j, P2)
    pair_rows = np.concatenate([rows_i, rows_j])
    # Triangulate the F inliers only: the other shared tracks of the pair wait for more views.
    local_tracks, local = np.unique(t.obs_track[pair_rows], return_inverse=True)
    X = triangulate(state.cameras, t.obs_image[pair_rows], local, normalized[pair_rows], len(local_tracks))
    # Sign: P1 = [I|0] gives the depth X_3 in view 1; P2's sign follows the majority.
    X *= np.where(X[:, 2] >= 0, 1.0, -1.0)[:, None]
    depth2 = (X @ state.cameras[j].T)[:, 2]
    if np.sum(depth2 < 0) > np.sum(depth2 > 0):
        state.cameras[j] *= -1.0
    state.points[local_tracks] = X
    state.triangulated[local_tracks] = True
    state.active[pair_rows] = True
    state.filter()
    if state.triangulated.sum() < options.min_pair_tracks:
        raise AutocalError("the initial pair's points do not survive triangulation (degenerate pair)", t.source)
    state.bundle_adjust(options.ba_max_iterations)
    state.filter()
    last_ba = 2

    failed_at = np.zeros(t.num_images)  # correspondences a view had when its resection failed
    while True:
        seen = np.bincount(
            t.obs_image[state.triangulated[t.obs_track] & ~state.rejected], minlength=t.num_images
        ).astype(float)
        seen[state.is_registered | (seen < RETRY_GROWTH * failed_at)] = -1
        image = int(np.argmax(seen))
        if seen[image] < options.min_resection_inliers:
            break
        rows = np.flatnonzero((t.obs_image == image) & state.triangulated[t.obs_track] & ~state.rejected)
        found = robust_resection(
            state.points[t.obs_track[rows]], normalized[rows], threshold[rows], rng,
            min_inliers=options.min_resection_inliers, confidence=options.ransac_confidence,
            max_iterations=options.ransac_max_iterations,
        )
        if found is None:
            logger.debug("image %s: resection failed (%d correspondences)", t.image_names[image], len(rows))
            failed_at[image] = len(rows)
            continue
        P, inliers = found
        state.register(image, P)
        state.active[rows[inliers]] = True
        state.rejected[rows[~inliers]] = True
        added = state.triangulate_new(options.min_track_views)
        logger.debug(
            "registered %s: %d/%d inliers, %d new points", t.image_names[image], int(inliers.sum()), len(rows), added
        )
        if len(state.registered) >= options.ba_growth * last_ba:
            state.bundle_adjust(options.ba_max_iterations)
            state.filter()
            last_ba = len(state.registered)

    unregistered = tuple(t.image_names[k] for k in range(t.num_images) if not state.is_registered[k])
    if unregistered:
        logger.warning("%d image(s) could not be registered and are left out: %s", len(unregistered),
                       ", ".join(unregistered[:10]) + (" ..." if len(unregistered) > 10 else ""))
    if len(state.registered) < MIN_IMAGES:
        raise AutocalError(
            f"only {len(state.registered)} image(s) could be registered from the matches; "
            f"self-calibration needs at least {MIN_IMAGES}",
            t.source,
        )
    state.bundle_adjust(4 * options.ba_max_iterations)
    for _ in range(3):  # until nothing is filtered any more
        if state.filter(options.min_track_views) == 0:
            break
        state.bundle_adjust(4 * options.ba_max_iterations)

    # Output in image order (sorted ids); the frame stays that of the initial pair.
    images = np.sort(np.array(state.registered))
    camera_index = np.full(t.num_images, -1)
    camera_index[images] = np.arange(len(images))
    kept_tracks = np.flatnonzero(state.triangulated)
    point_index = np.full(t.num_tracks, -1)
    point_index[kept_tracks] = np.arange(len(kept_tracks))
    rows = np.flatnonzero(state.active)
    rows = rows[np.lexsort((t.obs_track[rows], camera_index[t.obs_image[rows]]))]
    cameras = state.cameras[images]
    points = state.points[kept_tracks]
    obs_image, obs_point = camera_index[t.obs_image[rows]], point_index[t.obs_track[rows]]
    residuals = reprojection_residuals(cameras, points, obs_image, obs_point, normalized[rows])
    result = ProjectiveSfm(
        cameras=cameras,
        points=points,
        images=images,
        tracks=kept_tracks,
        obs_image=obs_image,
        obs_point=obs_point,
        obs_normalized=normalized[rows],
        obs_xy=t.obs_xy[rows],
        rms_normalized=rms(residuals),
        rms_pixels=rms(residuals * scale_px[t.obs_image[rows]][:, None]),
        initial_pair=(int(i), int(j)),
        unregistered=unregistered,
        seconds=time.perf_counter() - start,
    )
    logger.info(
        "projective SfM: %d of %d images registered, %d points, %d observations, RMS %.3f px, %.2f s",
        len(images), t.num_images, len(points), len(rows), result.rms_pixels, result.seconds,
    )
    return result


def observations_from_database(
    path: str | Path, *, single_camera: bool = False, options: SfmOptions = SfmOptions()
) -> Observations:
    """:class:`Observations` of the views a projective SfM registers from a COLMAP database.

    ``model_frame`` is False and ``projective_start`` holds the SfM's cameras and
    points (normalized coordinates), which :func:`projective_reconstruction` starts
    from.  Point ids are 1-based track numbers of the registered points.
    """
    tracks = read_database(
        path, single_camera=single_camera, min_num_matches=options.min_num_matches,
        ignore_watermarks=options.ignore_watermarks,
    )
    sfm = projective_sfm(tracks, options)
    m, n = len(sfm.images), len(sfm.tracks)
    sizes = tracks.image_sizes[sfm.images]
    return Observations(
        image_ids=tracks.image_ids[sfm.images],
        image_names=tuple(tracks.image_names[k] for k in sfm.images),
        camera_ids=tracks.camera_ids[sfm.images],
        image_sizes=sizes,
        point_ids=np.arange(1, n + 1, dtype=np.int64),
        obs_image=sfm.obs_image,
        obs_point=sfm.obs_point,
        obs_xy=sfm.obs_xy,
        cam_from_world=np.full((m, 3, 4), np.nan),
        K=np.array([np.linalg.inv(image_normalization(float(w), float(h))) for w, h in sizes]),
        points_xyz=np.full((n, 3), np.nan),
        source=Path(path),
        model_frame=False,
        projective_start=(sfm.cameras, sfm.points),
    )


def read_input(path: str | Path, *, single_camera: bool = False) -> Observations:
    """:class:`Observations` of a COLMAP model folder (:func:`read_model`) or of a ``database.db``.

    A database (by its ``.db`` suffix or its SQLite header) has no model: its views are
    registered by :func:`observations_from_database` (``model_frame=False``).
    """
    path = Path(path)
    if is_database(path):
        return observations_from_database(path, single_camera=single_camera)
    if path.is_file():
        raise AutocalError("neither a COLMAP model folder (cameras, images, points3D) nor an SQLite database", path)
    return read_model(path, single_camera=single_camera)
