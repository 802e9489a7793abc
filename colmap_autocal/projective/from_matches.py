"""A projective reconstruction from a COLMAP database alone (when COLMAP's mapper failed).

Reading.  The database is copied (SQLite's backup API, opened read-only) and the copy
is read through ``pycolmap.Database``: pycolmap rewrites a database it opens, and the
user's input is never modified.  Only verified pairs count: two-view geometries whose
configuration is a geometric model (not UNDEFINED, DEGENERATE or WATERMARK) with at
least ``min_num_matches`` inlier matches (COLMAP's mapper default, 15).  Tracks are the
connected components of the inlier-match graph over keypoints; a track holding two
keypoints of one image is contradictory and dropped whole, as are tracks seen in
fewer than two images.

Projective structure from motion, in normalized image coordinates (the project's
:func:`image_normalization`), no calibration assumed anywhere (Hartley & Zisserman,
"Multiple View Geometry", 2nd ed., ch. 9-10 and 18):

1. initial pair: among the pairs sharing the most tracks, the first whose fundamental
   matrix (RANSAC) explains clearly more matches than a homography (a homography
   explaining most of them means a plane or a pure rotation: F is then not
   determined);
2. canonical cameras P_1 = [I|0], P_2 = [[e']_x F | e'] (H&Z Result 9.14), linear
   triangulation (H&Z 12.2), projective bundle adjustment;
3. views added one by one, the one seeing the most triangulated tracks first, by
   projective resection: DLT on 3D-2D correspondences (H&Z 7.1) inside RANSAC, then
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
import shutil
import sqlite3
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import scipy.optimize
import scipy.sparse
import scipy.sparse.csgraph

from colmap_autocal.errors import AutocalError
from colmap_autocal.io.model import MIN_IMAGES, Observations, check_one_camera
from colmap_autocal.projective.bundle import projective_bundle_adjustment, reprojection_residuals, rms
from colmap_autocal.projective.normalization import image_normalization

logger = logging.getLogger(__name__)

REQUIRED_TABLES = frozenset({"cameras", "images", "keypoints", "two_view_geometries"})
Config = pycolmap.TwoViewGeometryConfiguration
# Configurations with a verified geometric model (COLMAP's TwoViewGeometry::ConfigurationType).
VERIFIED_CONFIGS = frozenset(
    int(c)
    for c in (
        Config.CALIBRATED,
        Config.UNCALIBRATED,
        Config.PLANAR,
        Config.PANORAMIC,
        Config.PLANAR_OR_PANORAMIC,
        Config.CALIBRATED_RIG,
        Config.MULTIPLE,
    )
)
MIN_RESECTION_SAMPLE = 6  # DLT resection: 11 dof, two equations per correspondence
MIN_POINTS = 8  # below this a reconstruction is refused (the bundle adjustment's gauge alone takes 4)
RANSAC_BATCH = 64  # hypotheses scored at once
RETRY_GROWTH = 1.2  # a view whose resection failed is retried once it sees this many times more points


@dataclass(frozen=True)
class SfmOptions:
    """Choices of the database reader and the projective structure from motion.

    Defaults are COLMAP's where COLMAP has the same notion: ``min_num_matches`` and
    ``max_error_px`` (``filter_max_reproj_error``) of its mapper, ``max_h_inlier_ratio``
    (``max_H_inlier_ratio``) of its two-view geometry.
    """

    min_num_matches: int = 15  # inlier matches for a pair to count (COLMAP's mapper)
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
class MatchTracks:
    """Tracks of a database's verified matches (pixels, COLMAP convention).

    Images are indexed 0..m-1 in ``image_ids`` order (every image of the database);
    observation k is track ``obs_track[k]`` at pixel ``obs_xy[k]`` in image
    ``obs_image[k]``.  ``pairs`` are the verified pairs (image indices) that
    survived the filters, ``pair_inliers`` their inlier-match counts.
    """

    image_ids: np.ndarray  # (m,)
    image_names: tuple[str, ...]
    camera_ids: np.ndarray  # (m,)
    image_sizes: np.ndarray  # (m, 2) width, height
    obs_image: np.ndarray  # (k,)
    obs_track: np.ndarray  # (k,)
    obs_xy: np.ndarray  # (k, 2)
    pairs: np.ndarray  # (p, 2)
    pair_inliers: np.ndarray  # (p,)
    num_conflicting_tracks: int
    source: Path | None = None

    @property
    def num_images(self) -> int:
        return len(self.image_ids)

    @property
    def num_tracks(self) -> int:
        return int(self.obs_track.max()) + 1 if len(self.obs_track) else 0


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


# ---------------------------------------------------------------------------------------
# Reading the database


def _check_database_file(copy: Path, path: Path) -> None:
    """Errors name the user's ``path``; only the private ``copy`` is opened."""
    try:
        connection = sqlite3.connect(f"{copy.resolve().as_uri()}?mode=ro", uri=True)
        try:
            tables = {row[0] for row in connection.execute("SELECT name FROM sqlite_master WHERE type='table'")}
        finally:
            connection.close()
    except sqlite3.DatabaseError as error:
        raise AutocalError(f"not a COLMAP database (not an SQLite file: {error})", path) from error
    missing = REQUIRED_TABLES - tables
    if missing:
        raise AutocalError(f"not a COLMAP database (no table {', '.join(sorted(missing))})", path)


def _private_copy(path: Path, folder: Path) -> Path:
    """A byte copy of the database (and of its write-ahead log, if any) in ``folder``.

    Even a read-only SQLite connection to a WAL-mode database creates ``-shm`` and
    ``-wal`` files beside it, and pycolmap rewrites a database it opens: the user's
    file is therefore never opened, only copied.
    """
    if not path.exists():
        raise AutocalError("no such database file", path)
    if not path.is_file():
        raise AutocalError("not a file; expected a COLMAP database (database.db)", path)
    copy = folder / "database.db"
    try:
        shutil.copyfile(path, copy)
        wal = path.with_name(path.name + "-wal")
        if wal.is_file():
            shutil.copyfile(wal, folder / "database.db-wal")
    except OSError as error:
        raise AutocalError(f"cannot read the database ({error})", path) from error
    return copy


def track_components(
    num_keypoints: np.ndarray, pairs: np.ndarray, matches: list[np.ndarray]
) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Tracks as connected components of the match graph (union-find over keypoints).

    ``num_keypoints[i]`` keypoints in image i; ``matches[p]`` (q, 2) keypoint indices
    of pair ``pairs[p] = (i, j)``.  Returns (obs_image, obs_keypoint, obs_track,
    number of contradictory tracks dropped): tracks with two keypoints in one image
    are dropped, tracks are renumbered 0..n-1 and sorted by (track, image).
    """
    offsets = np.concatenate([[0], np.cumsum(num_keypoints)])
    if not matches or sum(len(m) for m in matches) == 0:
        return (np.zeros(0, np.int64),) * 3 + (0,)
    a = np.concatenate([offsets[i] + m[:, 0] for (i, _), m in zip(pairs, matches)])
    b = np.concatenate([offsets[j] + m[:, 1] for (_, j), m in zip(pairs, matches)])
    total = int(offsets[-1])
    graph = scipy.sparse.coo_matrix((np.ones(len(a)), (a, b)), shape=(total, total))
    _, labels = scipy.sparse.csgraph.connected_components(graph, directed=False)
    nodes = np.unique(np.concatenate([a, b]))
    node_image = np.searchsorted(offsets, nodes, side="right") - 1
    node_track = labels[nodes]
    order = np.lexsort((node_image, node_track))
    nodes, node_image, node_track = nodes[order], node_image[order], node_track[order]
    same = (np.diff(node_track) == 0) & (np.diff(node_image) == 0)
    conflicting = np.unique(node_track[1:][same])
    keep = ~np.isin(node_track, conflicting)
    nodes, node_image, node_track = nodes[keep], node_image[keep], node_track[keep]
    # Matched keypoints are in tracks of >= 2 images unless a conflict removed the rest; no conflict
    # is left, so a track's length is its number of images.
    _, renumbered, lengths = np.unique(node_track, return_inverse=True, return_counts=True)
    long_enough = lengths[renumbered] >= 2
    _, renumbered = np.unique(node_track[long_enough], return_inverse=True)
    return (
        node_image[long_enough].astype(np.int64),
        (nodes - offsets[node_image])[long_enough].astype(np.int64),
        renumbered.astype(np.int64),
        len(conflicting),
    )


def read_database(path: str | Path, *, single_camera: bool = False, options: SfmOptions = SfmOptions()) -> MatchTracks:
    """Images, cameras and tracks of the verified inlier matches of a COLMAP database.

    The one-physical-camera rule of :func:`read_model` applies (several differing
    cameras need ``single_camera``).  The file is only read.
    """
    path = Path(path)
    with tempfile.TemporaryDirectory(prefix="colmap-autocal-db-") as folder:
        copy = _private_copy(path, Path(folder))
        _check_database_file(copy, path)
        try:
            database = pycolmap.Database.open(str(copy))
        except Exception as error:  # pycolmap raises RuntimeError with C++ context
            raise AutocalError(f"cannot open the database ({error})", path) from error
        try:
            images = sorted(database.read_all_images(), key=lambda im: int(im.image_id))
            cameras = {int(c.camera_id): c for c in database.read_all_cameras()}
            keypoints = {
                int(im.image_id): np.asarray(database.read_keypoints(int(im.image_id)), float) for im in images
            }
            pair_ids, geometries = database.read_two_view_geometries()
        except Exception as error:
            raise AutocalError(f"cannot read the database ({error})", path) from error
        finally:
            database.close()
    if len(images) == 0:
        raise AutocalError("the database holds no images (run feature extraction and matching first)", path)
    if len(images) < MIN_IMAGES:
        raise AutocalError(
            f"the database holds {len(images)} image(s); self-calibration needs at least {MIN_IMAGES}", path
        )
    missing = sorted({int(im.camera_id) for im in images} - set(cameras))
    if missing:
        raise AutocalError(f"the database's images refer to missing camera(s) {missing}", path)
    used = {int(im.camera_id): cameras[int(im.camera_id)] for im in images}
    check_one_camera(used, path, single_camera)

    index_of = {int(im.image_id): k for k, im in enumerate(images)}
    num_keypoints = np.array([len(keypoints[int(im.image_id)]) for im in images], dtype=np.int64)
    pairs, matches, skipped = [], [], {"unverified": 0, "watermark": 0, "few": 0}
    for pair_id, geometry in zip(pair_ids, geometries):
        id1, id2 = (int(v) for v in pycolmap.pair_id_to_image_pair(int(pair_id)))
        config = int(geometry.config)
        inliers = np.asarray(geometry.inlier_matches, dtype=np.int64).reshape(-1, 2)
        if id1 not in index_of or id2 not in index_of:
            continue
        if options.ignore_watermarks and config == int(Config.WATERMARK):
            skipped["watermark"] += 1
            continue
        if config not in VERIFIED_CONFIGS:
            skipped["unverified"] += 1
            continue
        if len(inliers) < options.min_num_matches:
            skipped["few"] += 1
            continue
        i, j = index_of[id1], index_of[id2]
        if inliers.min() < 0 or np.any(inliers[:, 0] >= num_keypoints[i]) or np.any(inliers[:, 1] >= num_keypoints[j]):
            raise AutocalError(f"matches of images {id1} and {id2} name keypoints that do not exist", path)
        pairs.append((i, j))
        matches.append(inliers)
    logger.info(
        "database: %d images, %d verified pairs used (%d unverified, %d watermark, %d with < %d inliers skipped)",
        len(images), len(pairs), skipped["unverified"], skipped["watermark"], skipped["few"], options.min_num_matches,
    )
    if len(pairs) < MIN_IMAGES - 1:
        raise AutocalError(
            f"the database has {len(pairs)} verified image pair(s) with at least {options.min_num_matches} inlier "
            f"matches; a reconstruction of {MIN_IMAGES} views needs at least {MIN_IMAGES - 1} "
            "(run matching and geometric verification)",
            path,
        )
    pairs = np.array(pairs, dtype=np.int64).reshape(-1, 2)
    obs_image, obs_keypoint, obs_track, conflicting = track_components(num_keypoints, pairs, matches)
    if conflicting:
        logger.info("dropped %d tracks that hold two keypoints of one image", conflicting)
    obs_xy = np.zeros((len(obs_image), 2))
    for k, im in enumerate(images):
        rows = obs_image == k
        obs_xy[rows] = keypoints[int(im.image_id)][obs_keypoint[rows], :2]
    return MatchTracks(
        image_ids=np.array([int(im.image_id) for im in images], dtype=np.int64),
        image_names=tuple(im.name for im in images),
        camera_ids=np.array([int(im.camera_id) for im in images], dtype=np.int64),
        image_sizes=np.array([[used[int(im.camera_id)].width, used[int(im.camera_id)].height] for im in images]),
        obs_image=obs_image,
        obs_track=obs_track,
        obs_xy=obs_xy,
        pairs=pairs,
        pair_inliers=np.array([len(m) for m in matches], dtype=np.int64),
        num_conflicting_tracks=conflicting,
        source=path,
    )


# ---------------------------------------------------------------------------------------
# Projective geometry (small pure functions)


def skew(v: np.ndarray) -> np.ndarray:
    """[v]_x with [v]_x w = v x w."""
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def canonical_cameras(F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """P = [I|0], P' = [[e']_x F | e'] for x'^T F x = 0 (H&Z Result 9.14), e' with F^T e' = 0."""
    e2 = np.linalg.svd(F.T)[2][-1]
    return np.eye(3, 4), np.hstack([skew(e2) @ F, e2[:, None]])


def triangulate(
    cameras: np.ndarray, obs_camera: np.ndarray, obs_point: np.ndarray, xy: np.ndarray, n: int
) -> np.ndarray:
    """(n, 4) unit points by the linear DLT (H&Z 12.2), all points at once.

    Observation k gives the rows x P^3 - P^1, y P^3 - P^2 of point obs_point[k]
    in camera cameras[obs_camera[k]]; each pair of rows is scaled to unit norm so
    that no view dominates, and X is the least eigenvector of the 4x4 sum A^T A.
    """
    P = cameras[obs_camera] / np.linalg.norm(cameras[obs_camera], axis=(1, 2), keepdims=True)
    rows = np.stack([xy[:, :1] * P[:, 2] - P[:, 0], xy[:, 1:] * P[:, 2] - P[:, 1]], axis=1)  # (k, 2, 4)
    rows /= np.linalg.norm(rows, axis=(1, 2), keepdims=True)
    normal = np.zeros((n, 4, 4))
    np.add.at(normal, obs_point, np.einsum("kai,kaj->kij", rows, rows))
    return np.linalg.eigh(normal)[1][:, :, 0]


def whitening(X: np.ndarray) -> np.ndarray:
    """4x4 W making the unit rows of X W^T have second moment I (homogeneous Hartley normalization)."""
    X = X / np.linalg.norm(X, axis=1, keepdims=True)
    values, vectors = np.linalg.eigh(X.T @ X / len(X))
    return (vectors / np.sqrt(np.maximum(values, 1e-12 * values[-1]))) @ vectors.T


def _dlt_rows(X: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """The 2k x 12 DLT system of x ~ P X (H&Z (7.2)), for X (..., k, 4) and x (..., k, 2)."""
    zeros = np.zeros_like(X)
    return np.concatenate(
        [
            np.concatenate([zeros, -X, xy[..., 1:] * X], axis=-1),
            np.concatenate([X, zeros, -xy[..., :1] * X], axis=-1),
        ],
        axis=-2,
    )


def resection_dlt(X: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """P (3, 4) with x ~ P X by the DLT (H&Z 7.1, Algorithm 7.1), X whitened first."""
    W = whitening(X)
    Xw = X @ W.T
    Xw /= np.linalg.norm(Xw, axis=1, keepdims=True)
    P = np.linalg.svd(_dlt_rows(Xw, xy), full_matrices=False)[2][-1].reshape(3, 4) @ W
    return P / np.linalg.norm(P)


def camera_errors(P: np.ndarray, X: np.ndarray, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Reprojection error norms (k,) and projective depths (k,) of points X (k, 4) in P."""
    y = X @ P.T
    with np.errstate(divide="ignore", invalid="ignore"):
        errors = np.linalg.norm(y[:, :2] / y[:, 2:] - xy, axis=1)
    return np.where(np.isfinite(errors), errors, np.inf), y[:, 2]


def _ransac_iterations(inlier_ratio: float, sample: int, confidence: float, cap: int) -> int:
    if inlier_ratio <= 0:
        return cap
    if inlier_ratio >= 1:
        return 1
    return int(min(cap, np.ceil(np.log(1.0 - confidence) / np.log(1.0 - inlier_ratio**sample))))


def refine_camera(P: np.ndarray, X: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """P minimizing the reprojection error of fixed points (Levenberg-Marquardt on the 12 entries)."""
    def residuals(p):
        y = X @ p.reshape(3, 4).T
        return (y[:, :2] / y[:, 2:] - xy).ravel()

    def jacobian(p):
        y = X @ p.reshape(3, 4).T
        J = np.zeros((len(X), 2, 3, 4))
        J[:, 0, 0] = J[:, 1, 1] = X / y[:, 2:]
        J[:, :, 2] = -(y[:, :2] / y[:, 2:] ** 2)[:, :, None] * X[:, None, :]
        return J.reshape(2 * len(X), 12)

    result = scipy.optimize.least_squares(residuals, P.ravel(), jac=jacobian, method="lm", max_nfev=100)
    refined = result.x.reshape(3, 4)
    return refined / np.linalg.norm(refined)


def robust_resection(
    X: np.ndarray, xy: np.ndarray, threshold: np.ndarray, rng: np.random.Generator, options: SfmOptions
) -> tuple[np.ndarray, np.ndarray] | None:
    """RANSAC over 6-point DLT resections (in batches), then DLT and LM on the inliers.

    Inliers reproject within ``threshold`` (per correspondence) with a positive
    depth once P is signed by the majority.  Returns (P signed, inlier mask) or None.
    """
    k = len(X)
    if k < max(MIN_RESECTION_SAMPLE, options.min_resection_inliers):
        return None
    W = whitening(X)  # one conditioning for every hypothesis
    Xw = X @ W.T
    Xw /= np.linalg.norm(Xw, axis=1, keepdims=True)
    best, best_count, iterations, done = None, 0, options.ransac_max_iterations, 0
    while done < iterations:
        batch = min(RANSAC_BATCH, iterations - done)
        done += batch
        samples = np.argsort(rng.random((batch, k)), axis=1)[:, :MIN_RESECTION_SAMPLE]
        P = np.linalg.svd(_dlt_rows(Xw[samples], xy[samples]))[2][:, -1].reshape(batch, 3, 4)
        y = np.einsum("bij,kj->bki", P, Xw)
        with np.errstate(divide="ignore", invalid="ignore"):
            errors = np.linalg.norm(y[:, :, :2] / y[:, :, 2:] - xy, axis=2)
        good = errors < threshold
        positive = np.sum(good & (y[:, :, 2] > 0), axis=1)
        negative = np.sum(good & (y[:, :, 2] < 0), axis=1)
        sign = np.where(positive >= negative, 1.0, -1.0)
        inliers = good & (sign[:, None] * y[:, :, 2] > 0)
        counts = inliers.sum(axis=1)
        b = int(np.argmax(counts))
        if counts[b] > best_count:
            best, best_count = inliers[b], int(counts[b])
            iterations = _ransac_iterations(best_count / k, MIN_RESECTION_SAMPLE, options.ransac_confidence,
                                            options.ransac_max_iterations)
    if best_count < options.min_resection_inliers:
        return None
    inliers = best
    for _ in range(2):  # re-estimate on the inliers, then re-select them once
        P = refine_camera(resection_dlt(X[inliers], xy[inliers]), X[inliers], xy[inliers])
        errors, depths = camera_errors(P, X, xy)
        sign = 1.0 if np.sum(depths[inliers] > 0) >= np.sum(depths[inliers] < 0) else -1.0
        P = sign * P
        inliers = (errors < threshold) & (sign * depths > 0)
        if inliers.sum() < options.min_resection_inliers:
            return None
    return P, inliers


def _epipolar_inliers(x1: np.ndarray, x2: np.ndarray, threshold_px: float, options: SfmOptions):
    """(F in pixels, F inlier mask, number of homography inliers) by OpenCV's RANSAC."""
    F, mask = cv2.findFundamentalMat(
        x1, x2, cv2.FM_RANSAC, threshold_px, options.ransac_confidence, options.ransac_max_iterations
    )
    if F is None or F.shape != (3, 3):
        return None, None, 0
    H, h_mask = cv2.findHomography(x1, x2, cv2.RANSAC, threshold_px, maxIters=options.ransac_max_iterations,
                                   confidence=options.ransac_confidence)
    return F, mask.ravel().astype(bool), 0 if H is None else int(h_mask.sum())


# ---------------------------------------------------------------------------------------
# Incremental projective SfM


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
        F_px, inliers, h_inliers = _epipolar_inliers(t.obs_xy[ri], t.obs_xy[rj], options.max_error_px, options)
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
        found = robust_resection(state.points[t.obs_track[rows]], normalized[rows], threshold[rows], rng, options)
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
    tracks = read_database(path, single_camera=single_camera, options=options)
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
