"""COLMAP databases, read in one place: private copies, and tracks from verified matches.

Copies.  A database is never opened in place: pycolmap rewrites a database it merely
opens, and even a read-only SQLite connection to a database in WAL mode creates
``-shm`` and ``-wal`` files beside it.  Every reader therefore works on a byte copy
taken together with the ``-wal`` file, where committed pages may still wait before a
checkpoint moves them into the main file (a copy without it reads stale data).
:func:`private_copy` gives such a copy in a temporary folder; :func:`copy_database`
puts one where a mapper works on it.

Tracks.  Only verified pairs count: two-view geometries whose configuration is a
geometric model (not UNDEFINED, DEGENERATE or WATERMARK) with at least
``min_num_matches`` inlier matches (COLMAP's mapper default, 15).  Tracks are the
connected components of the inlier-match graph over keypoints; a track holding two
keypoints of one image is contradictory and dropped whole, as are tracks seen in fewer
than two images.  The projective structure from motion that registers views from
these tracks is :mod:`colmap_autocal.projective.incremental`.
"""

from __future__ import annotations

import contextlib
import logging
import shutil
import sqlite3
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pycolmap
import scipy.sparse
import scipy.sparse.csgraph

from colmap_autocal.errors import AutocalError
from colmap_autocal.io.model import MIN_IMAGES, check_cameras

logger = logging.getLogger(__name__)

DATABASE_FILE = "database.db"
# SQLite's companions of a database file; -shm is only an index of -wal, rebuilt from it.
WAL_SUFFIX, SHM_SUFFIX = "-wal", "-shm"
SQLITE_HEADER = b"SQLite format 3\x00"
MIN_NUM_MATCHES = 15  # inlier matches for a pair to count (COLMAP's mapper)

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


def is_database(path: Path) -> bool:
    """A database by name (``.db``) or by content (a file with SQLite's 16-byte header)."""
    if path.suffix == ".db":
        return True
    try:
        with open(path, "rb") as file:
            return file.read(16) == SQLITE_HEADER
    except OSError:  # a folder, or unreadable: not a database file
        return False


def _companion(path: Path, suffix: str) -> Path:
    return path.with_name(path.name + suffix)


def copy_database(path: Path, destination: Path) -> Path:
    """Byte copy of the database ``path`` and of its ``-wal`` file (if any) to ``destination``.

    Companions left at ``destination`` by an earlier copy are removed first: SQLite
    would replay a stale ``-wal`` into the new copy.  Errors name ``path``, the
    user's file.  Returns ``destination``.
    """
    if not path.exists():
        raise AutocalError("no such database file", path)
    if not path.is_file():
        raise AutocalError("not a file; expected a COLMAP database (database.db)", path)
    try:
        for suffix in (WAL_SUFFIX, SHM_SUFFIX):
            _companion(destination, suffix).unlink(missing_ok=True)
        shutil.copyfile(path, destination)
        wal = _companion(path, WAL_SUFFIX)
        if wal.is_file():
            shutil.copyfile(wal, _companion(destination, WAL_SUFFIX))
    except OSError as error:
        raise AutocalError(f"cannot read the database ({error.strerror or error})", path) from error
    return destination


@contextlib.contextmanager
def private_copy(path: str | Path) -> Iterator[Path]:
    """A private copy of the database ``path`` (with its ``-wal``) in a temporary folder, removed on exit."""
    with tempfile.TemporaryDirectory(prefix="colmap-autocal-db-") as folder:
        yield copy_database(Path(path), Path(folder) / DATABASE_FILE)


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


def read_database(
    path: str | Path,
    *,
    single_camera: bool = False,
    min_num_matches: int = MIN_NUM_MATCHES,
    ignore_watermarks: bool = True,
) -> MatchTracks:
    """Images, cameras and tracks of the verified inlier matches of a COLMAP database.

    Pairs count with at least ``min_num_matches`` inliers and a verified configuration
    (WATERMARK ones too unless ``ignore_watermarks``).  The one-physical-camera rule
    of :func:`~colmap_autocal.io.model.check_cameras` applies (each camera id is one
    physical camera unless ``single_camera``).  The file is only read, through :func:`private_copy`.
    """
    path = Path(path)
    with private_copy(path) as copy:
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
    check_cameras(used, path, single_camera)

    index_of = {int(im.image_id): k for k, im in enumerate(images)}
    num_keypoints = np.array([len(keypoints[int(im.image_id)]) for im in images], dtype=np.int64)
    pairs, matches, skipped = [], [], {"unverified": 0, "watermark": 0, "few": 0}
    for pair_id, geometry in zip(pair_ids, geometries):
        id1, id2 = (int(v) for v in pycolmap.pair_id_to_image_pair(int(pair_id)))
        config = int(geometry.config)
        inliers = np.asarray(geometry.inlier_matches, dtype=np.int64).reshape(-1, 2)
        if id1 not in index_of or id2 not in index_of:
            continue
        if ignore_watermarks and config == int(Config.WATERMARK):
            skipped["watermark"] += 1
            continue
        if config not in VERIFIED_CONFIGS:
            skipped["unverified"] += 1
            continue
        if len(inliers) < min_num_matches:
            skipped["few"] += 1
            continue
        i, j = index_of[id1], index_of[id2]
        if inliers.min() < 0 or np.any(inliers[:, 0] >= num_keypoints[i]) or np.any(inliers[:, 1] >= num_keypoints[j]):
            raise AutocalError(f"matches of images {id1} and {id2} name keypoints that do not exist", path)
        pairs.append((i, j))
        matches.append(inliers)
    logger.info(
        "database: %d images, %d verified pairs used (%d unverified, %d watermark, %d with < %d inliers skipped)",
        len(images), len(pairs), skipped["unverified"], skipped["watermark"], skipped["few"], min_num_matches,
    )
    if len(pairs) < MIN_IMAGES - 1:
        raise AutocalError(
            f"the database has {len(pairs)} verified image pair(s) with at least {min_num_matches} inlier "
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
