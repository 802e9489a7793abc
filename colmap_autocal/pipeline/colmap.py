"""Structure from motion through pycolmap: images -> database -> sparse model, and COLMAP's
own self-calibrating peers for ``colmap-autocal compare``.

Everything is written under the work or output folders given; image folders and
input databases are only read (a mapper runs on its own copy of the database, since
pycolmap rewrites a database file merely by opening it).

What COLMAP does without a trusted focal length (what the peers reproduce): each
camera starts at f = 1.2 x the larger image side with the principal point at the
image centre and ``has_prior_focal_length = False``; two-view geometries are then
estimated as fundamental matrices (uncalibrated). The incremental mapper refines
the focal length(s) in bundle adjustment (``ba_refine_focal_length``) but keeps the
principal point fixed at the centre (``ba_refine_principal_point = False``), so a
principal point off centre is never recovered. The global peer first estimates the
focal length from the fundamental matrices of the view graph
(``pycolmap.calibrate_view_graph``), then runs GLOMAP-style global mapping whose
bundle adjustment also refines the focal length only.
"""

from __future__ import annotations

import logging
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import cv2
import numpy as np
import pycolmap

from colmap_autocal.errors import AutocalError
from colmap_autocal.io.database import copy_database
from colmap_autocal.reprojection import model_reprojection_errors

logger = logging.getLogger(__name__)

IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp", ".pgm", ".ppm", ".pnm", ".webp")
DEFAULT_FOCAL_FACTOR = 1.2  # COLMAP's prior without EXIF: f = 1.2 x max(width, height)
MIN_REGISTERED_IMAGES = 3

# progress(stage, done, total): called at the start and after each step of a stage.
ProgressCallback = Callable[[str, int, int], None]


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels (COLMAP convention, pixel centres at +0.5)."""

    fx: float
    fy: float
    cx: float
    cy: float
    skew: float = 0.0

    @classmethod
    def from_camera(cls, camera: pycolmap.Camera) -> "Intrinsics":
        return cls(
            fx=float(camera.focal_length_x), fy=float(camera.focal_length_y),
            cx=float(camera.principal_point_x), cy=float(camera.principal_point_y),
        )

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, self.skew, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class MapperResult:
    """One COLMAP run on a database: the largest model and what it says about K."""

    method: str  # "colmap_incremental" or "colmap_global"
    intrinsics: tuple[Intrinsics, ...]  # one per camera of the model, by camera id
    mean_reprojection_error: float  # pixels, mean over observations
    rms_reprojection_error: float  # pixels
    num_registered: int
    num_images: int  # images in the database
    num_points3D: int
    seconds: float  # mapping only (features and matches are shared by the peers)
    model_path: Path
    reconstruction: pycolmap.Reconstruction = field(repr=False, compare=False)
    # colmap_global only: the cameras calibrate_view_graph left, before global bundle adjustment
    view_graph_intrinsics: tuple[Intrinsics, ...] | None = None


def list_images(image_dir: str | Path) -> list[str]:
    """Image file names (relative, '/'-separated, sorted) under ``image_dir``; recursive like COLMAP."""
    image_dir = Path(image_dir)
    if not image_dir.is_dir():
        raise AutocalError("image folder does not exist", image_dir)
    names = sorted(
        path.relative_to(image_dir).as_posix()
        for path in image_dir.rglob("*")
        if path.is_file() and path.suffix.lower() in IMAGE_EXTENSIONS and not path.name.startswith(".")
    )
    if not names:
        raise AutocalError(f"no images ({', '.join(IMAGE_EXTENSIONS)}) in this folder", image_dir)
    return names


def check_images(image_dir: str | Path, names: list[str], *, single_camera: bool) -> dict[str, tuple[int, int]]:
    """(width, height) of every image; AutocalError naming the first unreadable one.

    One shared camera needs one image size, so mixed sizes are an error then.
    """
    image_dir = Path(image_dir)
    sizes = {}
    for name in names:
        try:  # cv2 says None for an unreadable file as for a corrupt one
            (image_dir / name).open("rb").close()
        except OSError as error:
            raise AutocalError(f"cannot read this image ({error.strerror})", image_dir / name) from None
        image = cv2.imread(str(image_dir / name), cv2.IMREAD_UNCHANGED)
        if image is None or image.size == 0:
            raise AutocalError("cannot read this image (corrupt or not an image)", image_dir / name)
        sizes[name] = (int(image.shape[1]), int(image.shape[0]))
    if single_camera and len(set(sizes.values())) > 1:
        distinct = sorted(set(sizes.values()))
        raise AutocalError(
            f"images have {len(distinct)} different sizes {distinct[:4]}; one shared camera needs one size "
            "(use single_camera=False)",
            image_dir,
        )
    return sizes


def _check_work_dir(image_dir: Path, work_dir: Path) -> None:
    image_dir, work_dir = image_dir.resolve(), work_dir.resolve()
    if work_dir == image_dir or image_dir in work_dir.parents:
        raise AutocalError("the work folder must not be inside the image folder (inputs are never written)", work_dir)


def _reset_cameras_to_default_prior(database_path: Path, camera_model: str) -> None:
    """Forget any EXIF focal length: every camera starts from COLMAP's default guess."""
    db = pycolmap.Database.open(str(database_path))
    try:
        for camera in db.read_all_cameras():
            default = pycolmap.Camera.create_from_model_name(
                camera.camera_id, camera_model,
                DEFAULT_FOCAL_FACTOR * max(camera.width, camera.height), camera.width, camera.height,
            )
            if camera.has_prior_focal_length:
                logger.info("camera %d: ignoring the EXIF focal length %.1f px", camera.camera_id, camera.focal_length)
            camera.params = default.params
            camera.has_prior_focal_length = False
            db.update_camera(camera)
    finally:
        db.close()


PARTIAL_DATABASE = ".database.db.partial"
DATABASE_COMPANIONS = ("-wal", "-shm", "-journal")


def build_database(
    image_dir: str | Path,
    work_dir: str | Path,
    *,
    matcher: str = "exhaustive",
    single_camera: bool = True,
    camera_model: str = "PINHOLE",
    image_names: Sequence[str] | None = None,
    progress: ProgressCallback | None = None,
) -> Path:
    """SIFT features and verified matches of the images in ``work_dir/database.db`` (rebuilt).

    Cameras start from COLMAP's default prior (focal 1.2 x the larger side, centred
    principal point) with no trusted focal length, even when the images carry EXIF.
    ``image_names`` (relative to ``image_dir``) restricts the run to those images.
    """
    image_dir, work_dir = Path(image_dir), Path(work_dir)
    if matcher not in ("exhaustive", "sequential"):
        raise AutocalError(f"unknown matcher {matcher!r} (exhaustive or sequential)")
    if camera_model not in ("PINHOLE", "SIMPLE_PINHOLE"):
        raise AutocalError(f"unsupported camera model {camera_model!r} (PINHOLE or SIMPLE_PINHOLE)")
    names = list_images(image_dir)
    if image_names is not None:
        unknown = sorted(set(image_names) - set(names))
        if unknown:
            raise AutocalError("no such image in the image folder", image_dir / unknown[0])
        names = sorted(set(image_names))
    if len(names) < MIN_REGISTERED_IMAGES:
        raise AutocalError(
            f"only {len(names)} image(s); self-calibration needs at least {MIN_REGISTERED_IMAGES} views", image_dir
        )
    check_images(image_dir, names, single_camera=single_camera)
    _check_work_dir(image_dir, work_dir)
    work_dir.mkdir(parents=True, exist_ok=True)
    final = work_dir / "database.db"
    # Built under another name and renamed when complete: a run killed while matching must not
    # leave a database.db that a later compare takes for the previous run's whole matches.
    database_path = work_dir / PARTIAL_DATABASE
    _remove_database(database_path)
    try:
        _fill_database(database_path, image_dir, names, matcher, single_camera, camera_model,
                       progress or (lambda stage, done, total: None))
        _remove_database(final)
        for suffix in DATABASE_COMPANIONS:  # a -wal still holds committed pages when a connection was not closed
            if Path(f"{database_path}{suffix}").exists():
                Path(f"{database_path}{suffix}").replace(f"{final}{suffix}")
        database_path.replace(final)
    finally:
        _remove_database(database_path)
    return final


def _remove_database(path: Path) -> None:
    for suffix in ("", *DATABASE_COMPANIONS):
        Path(f"{path}{suffix}").unlink(missing_ok=True)


def _fill_database(
    database_path: Path, image_dir: Path, names: list[str], matcher: str, single_camera: bool, camera_model: str,
    progress: ProgressCallback,
) -> None:
    """Features and matches of ``names`` into the new database ``database_path`` (build_database's work)."""
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = camera_model
    reader.default_focal_length_factor = DEFAULT_FOCAL_FACTOR
    # In batches, so that progress moves; with one shared camera, later batches reuse it.
    batch = max(4, -(-len(names) // 20))
    progress("extract features", 0, len(names))
    for start in range(0, len(names), batch):
        pycolmap.extract_features(
            database_path, image_dir, image_names=names[start : start + batch],
            camera_mode=pycolmap.CameraMode.SINGLE if single_camera else pycolmap.CameraMode.PER_IMAGE,
            reader_options=reader,
        )
        if single_camera and reader.existing_camera_id < 0:
            db = pycolmap.Database.open(str(database_path))
            cameras = db.read_all_cameras()
            db.close()
            if cameras:
                reader.existing_camera_id = cameras[0].camera_id
        progress("extract features", min(start + batch, len(names)), len(names))

    db = pycolmap.Database.open(str(database_path))
    try:
        registered = {image.name for image in db.read_all_images()}
        without_features = [image.name for image in db.read_all_images() if db.num_keypoints_for_image(image.image_id) == 0]
    finally:
        db.close()
    missing = [name for name in names if name not in registered]
    if missing:
        raise AutocalError("COLMAP could not read this image", image_dir / missing[0])
    if len(without_features) == len(names):
        raise AutocalError("no SIFT features found in any image (blank or textureless images?)", image_dir)
    _reset_cameras_to_default_prior(database_path, camera_model)

    progress("match features", 0, 1)
    if matcher == "exhaustive":
        pycolmap.match_exhaustive(database_path)
    else:
        pycolmap.match_sequential(database_path)
    progress("match features", 1, 1)


def _private_copy(database_path: Path, output_dir: Path) -> Path:
    """``output_dir/database.db``, a copy of the database for a mapper, and an empty
    ``output_dir/sparse/`` (nothing else in ``output_dir`` is touched).

    Merely opening a database with pycolmap rewrites the file, and view-graph
    calibration rewrites its cameras and two-view geometries: an input database (a
    user's ``SCENE/database.db``, or the one the peers share) is only ever copied
    (:func:`~colmap_autocal.io.database.copy_database`).
    """
    if not database_path.is_file():
        raise AutocalError("database does not exist", database_path)
    local = output_dir / "database.db"
    if local.resolve() == database_path.resolve():
        raise AutocalError("the output folder must not be the folder of the input database", output_dir)
    if (output_dir / "sparse").exists():
        shutil.rmtree(output_dir / "sparse")
    (output_dir / "sparse").mkdir(parents=True)
    return copy_database(database_path, local)  # with its -wal: committed pages may wait there


def _num_database_images(database_path: Path) -> int:
    """Images in the database; fewer than three views cannot be self-calibrated."""
    db = pycolmap.Database.open(str(database_path))
    try:
        total = db.num_images()
    finally:
        db.close()
    if total < MIN_REGISTERED_IMAGES:
        raise AutocalError(
            f"only {total} image(s) in the database; self-calibration needs at least {MIN_REGISTERED_IMAGES} views",
            database_path,
        )
    return total


def _largest(models: dict[int, pycolmap.Reconstruction], database_path: Path) -> tuple[int, pycolmap.Reconstruction]:
    if not models:
        raise AutocalError("COLMAP could not reconstruct anything (no initial image pair; too few matches?)", database_path)
    index, model = max(models.items(), key=lambda item: item[1].num_reg_images())
    if model.num_reg_images() < MIN_REGISTERED_IMAGES:
        raise AutocalError(
            f"COLMAP registered only {model.num_reg_images()} images; at least {MIN_REGISTERED_IMAGES} are needed",
            database_path,
        )
    return index, model


def _database_intrinsics(database_path: Path) -> tuple[Intrinsics, ...]:
    db = pycolmap.Database.open(str(database_path))
    try:
        cameras = sorted(db.read_all_cameras(), key=lambda camera: camera.camera_id)
    finally:
        db.close()
    return tuple(Intrinsics.from_camera(camera) for camera in cameras)


def _mapper_result(
    method: str, model: pycolmap.Reconstruction, model_path: Path, database_path: Path, seconds: float,
    view_graph_intrinsics: tuple[Intrinsics, ...] | None = None,
) -> MapperResult:
    db = pycolmap.Database.open(str(database_path))
    num_images = db.num_images()
    db.close()
    errors = model_reprojection_errors(model)
    return MapperResult(
        method=method,
        intrinsics=tuple(Intrinsics.from_camera(model.cameras[i]) for i in sorted(model.cameras)),
        mean_reprojection_error=float(errors.mean()) if errors.size else float("nan"),
        rms_reprojection_error=float(np.sqrt(np.mean(errors**2))) if errors.size else float("nan"),
        num_registered=model.num_reg_images(),
        num_images=num_images,
        num_points3D=model.num_points3D(),
        seconds=seconds,
        model_path=model_path,
        reconstruction=model,
        view_graph_intrinsics=view_graph_intrinsics,
    )


def _largest_mapped(
    method: str,
    stage: str,
    models: dict[int, pycolmap.Reconstruction],
    output_dir: Path,
    database_path: Path,
    local_database: Path,
    start: float,
    view_graph_intrinsics: tuple[Intrinsics, ...] | None = None,
) -> MapperResult:
    """The largest of a mapper's ``models`` (``output_dir/sparse/<k>``) as a result, logged under ``stage``.

    ``start`` is the mapping's ``time.perf_counter()``; errors name the input
    ``database_path``, the image count comes from the mapper's ``local_database``.
    """
    seconds = time.perf_counter() - start
    index, model = _largest(models, database_path)
    result = _mapper_result(
        method, model, output_dir / "sparse" / str(index), local_database, seconds, view_graph_intrinsics
    )
    logger.info(
        "%s: %d/%d images, %d points, mean error %.3f px, %.1f s",
        stage, result.num_registered, result.num_images, result.num_points3D, result.mean_reprojection_error, seconds,
    )
    return result


def colmap_incremental(
    database_path: str | Path,
    output_dir: str | Path,
    *,
    image_dir: str | Path | None = None,
    seed: int = 0,
    progress: ProgressCallback | None = None,
) -> MapperResult:
    """COLMAP's incremental mapper as COLMAP runs it: focal refined from the prior, principal point fixed.

    Works on ``output_dir/database.db``, a copy; models go to ``output_dir/sparse/<k>/``.
    ``image_dir`` is only read, for point colours (None: no colours, e.g. for
    synthetic databases without images).
    """
    database_path, output_dir = Path(database_path), Path(output_dir)
    local_database = _private_copy(database_path, output_dir)
    total = _num_database_images(local_database)
    options = pycolmap.IncrementalPipelineOptions()
    options.ba_refine_focal_length = True
    options.ba_refine_principal_point = False
    if hasattr(options, "min_model_size"):  # pycolmap >= 4.2; 4.1's global mapper has no such option
        options.min_model_size = MIN_REGISTERED_IMAGES
    options.random_seed = seed
    options.extract_colors = image_dir is not None
    progress = progress or (lambda stage, done, total: None)
    registered = 0

    def initial_pair() -> None:
        nonlocal registered
        registered = 1  # next_image then fires once for the pair itself: 2 registered

    def next_image() -> None:
        nonlocal registered
        registered += 1
        progress("incremental mapping", min(registered, total), total)

    progress("incremental mapping", 0, total)
    start = time.perf_counter()
    models = pycolmap.incremental_mapping(
        local_database, output_dir if image_dir is None else Path(image_dir), output_dir / "sparse", options,
        initial_image_pair_callback=initial_pair, next_image_callback=next_image,
    )
    result = _largest_mapped(
        "colmap_incremental", "incremental mapping", models, output_dir, database_path, local_database, start
    )
    progress("incremental mapping", total, total)
    return result


def colmap_global(
    database_path: str | Path,
    output_dir: str | Path,
    *,
    image_dir: str | Path | None = None,
    seed: int = 0,
    progress: ProgressCallback | None = None,
) -> MapperResult:
    """COLMAP's view-graph calibration, then global mapping.

    Works on ``output_dir/database.db``, a copy (``calibrate_view_graph`` rewrites its
    cameras and two-view geometries); models go to ``output_dir/sparse/<k>/``.
    """
    database_path, output_dir = Path(database_path), Path(output_dir)
    local_database = _private_copy(database_path, output_dir)
    _num_database_images(local_database)
    progress = progress or (lambda stage, done, total: None)

    start = time.perf_counter()
    progress("view-graph calibration", 0, 1)
    calibration = pycolmap.ViewGraphCalibrationOptions()
    calibration.random_seed = seed
    if not pycolmap.calibrate_view_graph(local_database, calibration):
        raise AutocalError("COLMAP's view-graph calibration failed (too few fundamental matrices agree)", database_path)
    view_graph = _database_intrinsics(local_database)
    progress("view-graph calibration", 1, 1)
    progress("global mapping", 0, 1)
    options = pycolmap.GlobalPipelineOptions()
    options.random_seed = seed
    if hasattr(options, "min_model_size"):  # pycolmap >= 4.2; 4.1's global mapper has no such option
        options.min_model_size = MIN_REGISTERED_IMAGES
    models = pycolmap.global_mapping(
        local_database, output_dir if image_dir is None else Path(image_dir), output_dir / "sparse", options
    )
    result = _largest_mapped(
        "colmap_global", "global mapping", models, output_dir, database_path, local_database, start, view_graph
    )
    progress("global mapping", 1, 1)
    return result


def reconstruct_from_images(
    image_dir: str | Path,
    work_dir: str | Path,
    *,
    matcher: str = "exhaustive",
    single_camera: bool = True,
    camera_model: str = "PINHOLE",
    image_names: Sequence[str] | None = None,
    seed: int = 0,
    progress: ProgressCallback | None = None,
) -> pycolmap.Reconstruction:
    """Images -> COLMAP sparse model (the largest), with no trusted focal length.

    Writes ``work_dir/database.db`` (features and matches) and
    ``work_dir/incremental/{database.db, sparse/<k>/}``. The model's K is
    COLMAP's guess (focal refined, principal point at the centre): what the
    stratified upgrade starts from, not a calibration.
    """
    database_path = build_database(
        image_dir, work_dir, matcher=matcher, single_camera=single_camera,
        camera_model=camera_model, image_names=image_names, progress=progress,
    )
    return colmap_incremental(
        database_path, Path(work_dir) / "incremental", image_dir=image_dir, seed=seed, progress=progress
    ).reconstruction
