"""COLMAP models <-> plain arrays, and writing metric models back through pycolmap."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pycolmap

from colmap_autocal.errors import AutocalError
from colmap_autocal.io.files import check_outputs_apart, check_replaceable, replace_folder
from colmap_autocal.io.validate import (
    cameras_file,
    check_camera,
    check_model_files,
    missing_model_files,
    model_format,
    text_model_culprit,
)

logger = logging.getLogger(__name__)

MIN_IMAGES = 3
MIN_TRACK_LENGTH = 2


@dataclass(frozen=True)
class Observations:
    """Tracks of a COLMAP model as arrays; the input of every later stage.

    Images are indexed 0..m-1 in ``image_ids`` order, points 0..n-1 in
    ``point_ids`` order; observation k is point ``obs_point[k]`` seen at pixel
    ``obs_xy[k]`` in image ``obs_image[k]``.  From a database (no model) the
    pose, point and K fields are placeholders: see ``model_frame``.
    """

    image_ids: np.ndarray  # (m,) COLMAP image ids
    image_names: tuple[str, ...]  # (m,)
    camera_ids: np.ndarray  # (m,) COLMAP camera id of each image
    image_sizes: np.ndarray  # (m, 2) width, height in pixels
    point_ids: np.ndarray  # (n,) COLMAP point3D ids
    obs_image: np.ndarray  # (k,) image index
    obs_point: np.ndarray  # (k,) point index
    obs_xy: np.ndarray  # (k, 2) pixel coordinates (COLMAP convention, pixel centre at +0.5)
    cam_from_world: np.ndarray  # (m, 3, 4) the model's poses
    K: np.ndarray  # (m, 3, 3) the model's calibration (possibly wrong)
    points_xyz: np.ndarray  # (n, 3) the model's points
    source: Path | None = None  # the file or folder read, for error messages
    # False for a database input (no model): cam_from_world and points_xyz are NaN, K is
    # T^-1 (a neutral placeholder), and no input frame exists to report planes in.
    model_frame: bool = True
    # Database input: (cameras (m, 3, 4), points (n, 4)) of the projective SfM, normalized
    # coordinates; projective_reconstruction starts from them instead of T K [R|t].
    projective_start: tuple[np.ndarray, np.ndarray] | None = None

    @property
    def num_images(self) -> int:
        return len(self.image_ids)

    @property
    def num_points(self) -> int:
        return len(self.point_ids)


def check_cameras(
    cameras: dict[int, pycolmap.Camera], source: str | Path | None, single_camera: bool, undistort: bool = False
) -> None:
    """The model's COLMAP cameras: each id is one physical camera (calibrated on its own,
    :mod:`colmap_autocal.stratified.groups`), even when its parameters equal another's
    (COLMAP writes one starting guess for every folder of one image size).  With
    ``single_camera`` all are one camera, which needs one image size.

    Distortion parameters are warned about, unless ``undistort`` (the observations go through them).
    """
    if single_camera and len(cameras) > 1:
        sizes = {(int(cam.width), int(cam.height)) for cam in cameras.values()}
        if len(sizes) > 1:
            raise AutocalError(
                f"single_camera was asked for but the images have different sizes {sorted(sizes)}", source
            )
        logger.info("treating %d COLMAP cameras as one physical camera", len(cameras))
    elif len(cameras) > 1:
        logger.info(
            "%d COLMAP cameras (ids %s): each is calibrated as its own physical camera "
            "(single_camera / --single-camera if they are one)", len(cameras), sorted(cameras),
        )
    for cid, cam in cameras.items():
        check_camera(cid, cam, cameras_file(source))
    for cid, cam in cameras.items():
        extra = np.asarray(cam.params, float)[np.asarray(cam.extra_params_idxs(), dtype=np.int64)]
        if not np.any(np.abs(extra) > 0):
            continue
        if undistort:
            logger.info("camera %d (%s): observations undistorted by its parameters %s", cid, cam.model_name,
                        np.round(extra, 6).tolist())
        else:
            logger.warning(
                "camera %d (%s) has distortion parameters %s; observations are used as measured (not undistorted)",
                cid,
                cam.model_name,
                np.round(extra, 6).tolist(),
            )


def _model_file(source: str | Path | None, stem: str) -> Path | None:
    """``source/stem.bin`` or ``.txt`` (the one read) for a model folder; ``source`` itself otherwise."""
    if source is None or not Path(source).is_dir():
        return None if source is None else Path(source)
    return Path(source) / f"{stem}.{model_format(Path(source)) or 'bin'}"


def check_finite(
    cam_from_world: np.ndarray,
    points_xyz: np.ndarray,
    obs_xy: np.ndarray,
    images: list,
    point_ids: np.ndarray,
    obs_image: np.ndarray,
    source: str | Path | None,
) -> None:
    """AutocalError naming the file and the first image or point whose pose, position or keypoint is NaN or infinite.

    ``cam_from_world`` (m, 3, 4), ``points_xyz`` (n, 3), ``obs_xy`` (k, 2) with ``obs_image``
    (k,) its image index; ``images`` the m pycolmap images, ``point_ids`` the n point ids.
    A NaN would otherwise surface later as a misleading geometric complaint.
    """
    bad_poses = np.flatnonzero(~np.isfinite(cam_from_world).all(axis=(1, 2)))
    if bad_poses.size:
        image = images[bad_poses[0]]
        pose_file = _model_file(source, "frames")  # COLMAP >= 3.12 keeps the poses there
        if pose_file is not None and not pose_file.is_file():
            pose_file = _model_file(source, "images")
        raise AutocalError(
            f"image {image.image_id} ({image.name}) has a non-finite pose ({bad_poses.size} image(s) in all)", pose_file
        )
    bad_points = np.flatnonzero(~np.isfinite(points_xyz).all(axis=1))
    if bad_points.size:
        raise AutocalError(
            f"point {point_ids[bad_points[0]]} has a non-finite position ({bad_points.size} point(s) in all)",
            _model_file(source, "points3D"),
        )
    bad_keypoints = np.flatnonzero(~np.isfinite(obs_xy).all(axis=1))
    if bad_keypoints.size:
        image = images[obs_image[bad_keypoints[0]]]
        raise AutocalError(
            f"image {image.image_id} ({image.name}) has a non-finite keypoint ({bad_keypoints.size} observation(s) in all)",
            _model_file(source, "images"),
        )


def observations_from_reconstruction(
    reconstruction: pycolmap.Reconstruction,
    *,
    source: str | Path | None = None,
    single_camera: bool = False,
    undistort: bool = False,
) -> Observations:
    """Registered images and their tracks of length >= 2 as arrays.

    Each COLMAP camera id is one physical camera unless ``single_camera`` says all
    are one (:func:`check_cameras`). Errors name ``source``.  With ``undistort`` (a calibrated
    model, as hand-eye reads one) the keypoints are undistorted through their COLMAP camera
    (:func:`undistorted_keypoints`), so that ``K`` alone maps them to rays; a keypoint its camera
    cannot undistort is dropped, with any track left shorter than two.
    """
    image_ids = np.array(sorted(reconstruction.reg_image_ids()), dtype=np.int64)
    if len(image_ids) < MIN_IMAGES:
        raise AutocalError(
            f"the model has {len(image_ids)} registered image(s); self-calibration needs at least {MIN_IMAGES}",
            source,
        )
    images = [reconstruction.image(int(i)) for i in image_ids]
    cameras = {int(im.camera_id): reconstruction.camera(int(im.camera_id)) for im in images}
    check_cameras(cameras, source, single_camera, undistort)

    index_of_image = {int(i): k for k, i in enumerate(image_ids)}
    # Undistorted keypoints by image id, and those their camera cannot undistort.
    undistorted = {int(im.image_id): _undistorted(im, cameras[int(im.camera_id)]) for im in images} if undistort else {}
    lost = sum(int(np.sum(failed)) for _, failed in undistorted.values())
    if lost:
        logger.warning("%d keypoint(s) cannot be undistorted by their camera's parameters and are left out", lost)
    point_ids = []
    for pid, point in reconstruction.points3D.items():
        # Count only observations in registered images: a track may still name deregistered ones.
        seen = [el for el in point.track.elements if int(el.image_id) in index_of_image]
        if undistort:
            seen = [el for el in seen if not undistorted[int(el.image_id)][1][int(el.point2D_idx)]]
        if len(seen) >= MIN_TRACK_LENGTH:
            point_ids.append(int(pid))
    point_ids = np.array(sorted(point_ids), dtype=np.int64)
    if len(point_ids) == 0:
        raise AutocalError("the model has no 3D points seen by at least two registered images", source)
    index_of_point = {int(p): k for k, p in enumerate(point_ids)}

    obs_image, obs_point, obs_xy = [], [], []
    for k, im in enumerate(images):
        xy, failed = undistorted.get(int(im.image_id), (None, None))
        for idx, p2d in enumerate(im.points2D):
            if p2d.has_point3D() and int(p2d.point3D_id) in index_of_point and (xy is None or not failed[idx]):
                obs_image.append(k)
                obs_point.append(index_of_point[int(p2d.point3D_id)])
                obs_xy.append(np.asarray(p2d.xy, float) if xy is None else xy[idx])

    cam_from_world = np.array([im.cam_from_world().matrix() for im in images])
    points_xyz = np.array([reconstruction.point3D(int(p)).xyz for p in point_ids]).reshape(-1, 3)
    obs_xy = np.array(obs_xy, dtype=float).reshape(-1, 2)
    check_finite(cam_from_world, points_xyz, obs_xy, images, point_ids, np.array(obs_image, dtype=np.int64), source)
    return Observations(
        image_ids=image_ids,
        image_names=tuple(im.name for im in images),
        camera_ids=np.array([int(im.camera_id) for im in images], dtype=np.int64),
        image_sizes=np.array([[cameras[int(im.camera_id)].width, cameras[int(im.camera_id)].height] for im in images]),
        point_ids=point_ids,
        obs_image=np.array(obs_image, dtype=np.int64),
        obs_point=np.array(obs_point, dtype=np.int64),
        obs_xy=obs_xy,
        cam_from_world=cam_from_world,
        K=np.array([cameras[int(im.camera_id)].calibration_matrix() for im in images]),
        points_xyz=points_xyz,
        source=None if source is None else Path(source),
    )


def undistorted_keypoints(camera: pycolmap.Camera, xy: np.ndarray) -> np.ndarray:
    """Pixels (k, 2) of ``camera`` without its distortion: K cam_from_img(xy), K its calibration matrix.

    NaN where the camera's model cannot invert its distortion there (pycolmap's own NaN).
    """
    normalized = np.asarray(camera.cam_from_img(np.asarray(xy, float).reshape(-1, 2)), float).reshape(-1, 2)
    K = np.asarray(camera.calibration_matrix(), float)
    return normalized @ K[:2, :2].T + K[:2, 2]


def _undistorted(image: pycolmap.Image, camera: pycolmap.Camera) -> tuple[np.ndarray, np.ndarray]:
    """Every keypoint of ``image`` (k, 2) undistorted by ``camera``, and which of them (k,) have a 3D point and are
    finite yet cannot be undistorted (a non-finite keypoint stays as it is, for check_finite to name)."""
    xy = np.array([p2d.xy for p2d in image.points2D], float).reshape(-1, 2)
    if len(xy) == 0:
        return xy, np.zeros(0, bool)
    measured = np.isfinite(xy).all(axis=1)
    undistorted = undistorted_keypoints(camera, np.where(measured[:, None], xy, 0.0))
    tracked = np.array([p2d.has_point3D() for p2d in image.points2D])
    failed = tracked & measured & ~np.isfinite(undistorted).all(axis=1)
    return np.where(measured[:, None], undistorted, xy), failed


def read_model(path: str | Path, *, single_camera: bool = False, undistort: bool = False) -> Observations:
    """Read a COLMAP model folder (binary or text) into :class:`Observations`.

    A ``database.db`` has no model: :func:`colmap_autocal.projective.incremental.read_input`
    reads either, registering a database's views by projective SfM (``model_frame=False``).
    """
    path = Path(path)
    if not path.exists():
        raise AutocalError("no such model folder", path)
    if not path.is_dir():
        raise AutocalError("not a folder; expected a COLMAP model folder (cameras, images, points3D)", path)
    if model_format(path) is None:
        raise AutocalError(f"no COLMAP model here: {missing_model_files(path)}", path)
    check_model_files(path)  # before pycolmap, which trusts the files' counts (io/validate.py)
    try:
        reconstruction = pycolmap.Reconstruction(str(path))
    except Exception as error:  # pycolmap raises ValueError/RuntimeError with C++ file:line prefixes
        raise AutocalError(f"cannot read a COLMAP model here ({error})", text_model_culprit(path) or path) from error
    return observations_from_reconstruction(reconstruction, source=path, single_camera=single_camera, undistort=undistort)


def build_reconstruction(
    observations: Observations,
    K: np.ndarray,
    cam_from_world: np.ndarray,
    points_xyz: np.ndarray,
    *,
    skew_warning_tol: float = 1e-3,
    image_camera: np.ndarray | None = None,
    camera_ids: tuple[int, ...] | None = None,
) -> pycolmap.Reconstruction:
    """A pycolmap Reconstruction with PINHOLE cameras K, the given poses and points.

    ``K`` (3, 3) is one camera (id 1) for every image; (G, 3, 3) is G cameras, image i
    seeing ``K[image_camera[i]]``, with ids ``camera_ids`` (default 1..G).  Image ids and
    names, image sizes and tracks come from ``observations``; ``cam_from_world[i]``
    must be a rotation and translation (metric). PINHOLE has no skew: a skew above
    ``skew_warning_tol`` * fx is dropped with a warning.
    """
    K = np.asarray(K, float)
    K = (K / K[..., 2:, 2:]).reshape(-1, 3, 3)
    image_camera = np.zeros(observations.num_images, np.int64) if image_camera is None else np.asarray(image_camera)
    camera_ids = tuple(range(1, len(K) + 1)) if camera_ids is None else tuple(int(c) for c in camera_ids)
    cam_from_world = np.asarray(cam_from_world, float)
    points_xyz = np.asarray(points_xyz, float)
    m, n = observations.num_images, observations.num_points
    if cam_from_world.shape != (m, 3, 4) or points_xyz.shape != (n, 3):
        raise ValueError(f"expected poses ({m},3,4) and points ({n},3), got {cam_from_world.shape}, {points_xyz.shape}")
    if image_camera.shape != (m,) or len(camera_ids) != len(K):
        raise ValueError(f"expected image_camera ({m},) and {len(K)} camera ids, got {image_camera.shape}, {camera_ids}")

    reconstruction = pycolmap.Reconstruction()
    for g, (Kg, camera_id) in enumerate(zip(K, camera_ids)):
        if abs(Kg[0, 1]) > skew_warning_tol * abs(Kg[0, 0]):
            logger.warning("skew %.3g px is dropped: a COLMAP PINHOLE camera has none", Kg[0, 1])
        sizes = np.unique(observations.image_sizes[image_camera == g], axis=0)
        if len(sizes) != 1:
            raise AutocalError(
                f"camera {camera_id} is written for images of {len(sizes)} sizes {sizes.tolist()}", observations.source
            )
        width, height = (int(v) for v in sizes[0])
        camera = pycolmap.Camera(
            model="PINHOLE", width=width, height=height, params=[Kg[0, 0], Kg[1, 1], Kg[0, 2], Kg[1, 2]],
            camera_id=camera_id,
        )
        reconstruction.add_camera_with_trivial_rig(camera)
    point2d_index = np.empty(len(observations.obs_image), dtype=np.int64)
    for i, image_id in enumerate(observations.image_ids):
        rows = np.flatnonzero(observations.obs_image == i)
        point2d_index[rows] = np.arange(len(rows))
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(cam_from_world[i, :, :3]), cam_from_world[i, :, 3])
        image = pycolmap.Image(
            name=observations.image_names[i],
            keypoints=observations.obs_xy[rows],
            camera_id=camera_ids[image_camera[i]],
            image_id=int(image_id),
        )
        reconstruction.add_image_with_trivial_frame(image, pose)
    order = np.argsort(observations.obs_point, kind="stable")
    starts = np.searchsorted(observations.obs_point[order], np.arange(n + 1))
    for j, point_id in enumerate(observations.point_ids):
        track = pycolmap.Track()
        for k in order[starts[j] : starts[j + 1]]:
            track.add_element(int(observations.image_ids[observations.obs_image[k]]), int(point2d_index[k]))
        reconstruction.add_point3D_with_id(int(point_id), pycolmap.Point3D(xyz=points_xyz[j], track=track))
    return reconstruction


# Written beside COLMAP's files: each camera's K with its 1-sigma and certificate (reporting/json_report.py).
MODEL_METADATA_FILE = "autocal_cameras.json"
MODEL_FILES = frozenset(
    f"{stem}.{ext}" for stem in ("cameras", "images", "points3D", "rigs", "frames") for ext in ("bin", "txt")
) | {MODEL_METADATA_FILE}


def check_model_output(output_dir: str | Path, source: str | Path | None) -> None:
    """AutocalError when the model folder ``output_dir`` is, holds or lies in ``source``, or holds foreign files.

    Called by the writers and, before any work, by the CLI.
    """
    check_outputs_apart({"output model": output_dir}, {"input model": source}, folders=frozenset({"output model"}))
    check_replaceable(output_dir, MODEL_FILES, "a COLMAP model")


def write_metric_model(
    observations: Observations,
    K: np.ndarray,
    cam_from_world: np.ndarray,
    points_xyz: np.ndarray,
    output_dir: str | Path,
    *,
    skew_warning_tol: float = 1e-3,
    text: bool = False,
) -> pycolmap.Reconstruction:
    """Write the metric model (one PINHOLE camera K, pixels) to ``output_dir`` atomically.

    See :func:`write_reconstruction` for the rules on the output folder. Binary
    unless ``text``. Returns the written reconstruction.
    """
    check_model_output(output_dir, observations.source)
    reconstruction = build_reconstruction(
        observations, K, cam_from_world, points_xyz, skew_warning_tol=skew_warning_tol
    )
    return write_reconstruction(reconstruction, output_dir, source=observations.source, text=text)


def write_reconstruction(
    reconstruction: pycolmap.Reconstruction,
    output_dir: str | Path,
    *,
    source: str | Path | None = None,
    text: bool = False,
    extra_files: dict[str, str] | None = None,
) -> pycolmap.Reconstruction:
    """Write any pycolmap model to ``output_dir`` atomically (e.g. after bundle adjustment).

    ``extra_files`` (name -> text, names of MODEL_FILES) are written with it, in the same swap.

    The model is written into a temporary sibling folder and renamed into place,
    so a reader never sees half a model. An existing output folder is replaced
    only when it holds nothing but COLMAP model files; the input model
    (``source``) or a folder containing it is never written over.
    Binary unless ``text``. Returns ``reconstruction``.
    """
    output_dir = Path(output_dir)
    check_model_output(output_dir, source)

    def fill(staging: Path) -> None:
        if text:
            reconstruction.write_text(str(staging))
        else:
            reconstruction.write_binary(str(staging))
        for name, content in (extra_files or {}).items():
            (staging / name).write_text(content)

    replace_folder(output_dir, fill)
    logger.info(
        "wrote model with %d images and %d points to %s",
        reconstruction.num_reg_images(), reconstruction.num_points3D(), output_dir,
    )
    return reconstruction
