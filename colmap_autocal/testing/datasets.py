"""Seeded COLMAP datasets where COLMAP's assumptions fail (``pycolmap.synthesize_dataset``), for the
comparison benchmark and the tests: a database with noisy matches, the truth beside it.
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass, field
from pathlib import Path

import pycolmap

from colmap_autocal.errors import AutocalError
from colmap_autocal.pipeline.colmap import DEFAULT_FOCAL_FACTOR, Intrinsics
from colmap_autocal.pipeline.compare import Comparison, compare_database
from colmap_autocal.pipeline.scene import SceneProgress
from colmap_autocal.stratified.upgrade import UpgradeOptions


@dataclass(frozen=True)
class SyntheticDataset:
    """A seeded ``pycolmap.synthesize_dataset`` scene: database with matches, no images.

    ``database_path``: the camera reset to ``prior`` (what a mapper is told, no trusted
    focal); keypoints ``db.read_keypoints(image_id)[:, :2]`` (pixels, noisy); raw
    matches ``db.read_matches(id1, id2)``; verified ones ``pair_ids, geometries =
    db.read_two_view_geometries()`` with ``pycolmap.pair_id_to_image_pair(pair_id)``
    and ``geometry.inlier_matches`` (k, 2) keypoint rows, ``geometry.F``, re-estimated
    from the noisy keypoints. ``truth`` (also at ``truth_path``): the true camera,
    ``images[i].cam_from_world()``, ``points3D[j].xyz`` and tracks; image ids and
    keypoint rows are the database's (``truth.images[i].points2D[k].xy`` is keypoint
    k, noise included; project ``points3D`` with the true camera for noise-free pixels).
    """

    database_path: Path
    truth_path: Path
    truth: pycolmap.Reconstruction = field(repr=False, compare=False)
    true_intrinsics: Intrinsics
    prior: Intrinsics
    width: int
    height: int


def synthesize_colmap_dataset(
    work_dir: str | Path,
    *,
    seed: int,
    width: int = 1024,
    height: int = 768,
    true_intrinsics: Intrinsics,
    prior_focal: float | None = None,
    num_frames: int = 12,
    num_points3D: int = 400,
    point2D_noise_px: float = 0.5,
) -> SyntheticDataset:
    """A seeded pycolmap synthetic scene whose true K breaks COLMAP's assumptions.

    One PINHOLE camera (``true_intrinsics``) over ``num_frames`` frames; keypoints
    get Gaussian noise of ``point2D_noise_px``; the database camera is then reset to
    the prior a user without calibration has: focal ``prior_focal`` (default COLMAP's
    1.2 x the larger side), principal point at the centre, no trusted focal.
    """
    work_dir = Path(work_dir)
    work_dir.mkdir(parents=True, exist_ok=True)
    database_path = work_dir / "database.db"
    database_path.unlink(missing_ok=True)
    truth_path = work_dir / "truth"
    if truth_path.exists():
        shutil.rmtree(truth_path)
    truth_path.mkdir()

    pycolmap.set_random_seed(seed)
    options = pycolmap.SyntheticDatasetOptions()
    options.num_rigs = 1
    options.num_cameras_per_rig = 1
    options.num_frames_per_rig = num_frames
    options.num_points3D = num_points3D
    options.camera_width, options.camera_height = width, height
    options.camera_model_id = pycolmap.CameraModelId.PINHOLE
    t = true_intrinsics
    options.camera_params = [t.fx, t.fy, t.cx, t.cy]
    options.camera_has_prior_focal_length = False
    options.sensor_from_rig_translation_stddev = 0.0
    options.sensor_from_rig_rotation_stddev = 0.0
    db = pycolmap.Database.open(str(database_path))
    try:
        truth = pycolmap.synthesize_dataset(options, db)
        noise = pycolmap.SyntheticNoiseOptions()
        noise.point2D_stddev = point2D_noise_px
        pycolmap.synthesize_noise(noise, truth, db)
        prior = Intrinsics(
            fx=prior_focal or DEFAULT_FOCAL_FACTOR * max(width, height),
            fy=prior_focal or DEFAULT_FOCAL_FACTOR * max(width, height),
            cx=width / 2.0, cy=height / 2.0,
        )
        for camera in db.read_all_cameras():
            camera.params = [prior.fx, prior.fy, prior.cx, prior.cy]
            camera.has_prior_focal_length = False
            db.update_camera(camera)
        # The synthesizer's two-view geometries come from the noise-free truth; a peer
        # must only see what matching would give, so verify the noisy matches again.
        db.clear_two_view_geometries()
    finally:
        db.close()
    pycolmap.geometric_verification(database_path)
    truth.write(truth_path)
    return SyntheticDataset(
        database_path=database_path, truth_path=truth_path, truth=truth,
        true_intrinsics=true_intrinsics, prior=prior, width=width, height=height,
    )


# Scenes where COLMAP's assumptions fail, for `colmap-autocal compare` (1024 x 768 images,
# 12 views at 5 units of a [-1, 1]^3 point cloud, 0.5 px keypoint noise).
SYNTHETIC_CASES: dict[str, dict] = {
    # Focal near COLMAP's prior, principal point 100 px from the centre (80, 60).
    "principal_point_100px": dict(true_intrinsics=Intrinsics(1100.0, 1100.0, 592.0, 444.0), num_points3D=400),
    # f = 2.9 x the larger side; a narrow field of view sees a tenth of the points.
    "telephoto": dict(true_intrinsics=Intrinsics(3000.0, 3000.0, 552.0, 354.0), num_points3D=3000),
    # Wide lens, and the mapper is told f = 5 x the true focal.
    "prior_5x_off": dict(true_intrinsics=Intrinsics(800.0, 800.0, 552.0, 354.0), prior_focal=4000.0, num_points3D=400),
}


def synthesize_case(name: str, work_dir: str | Path, *, seed: int = 0) -> SyntheticDataset:
    """One of :data:`SYNTHETIC_CASES`, written to ``work_dir``."""
    if name not in SYNTHETIC_CASES:
        raise AutocalError(f"unknown synthetic case {name!r} (one of {', '.join(SYNTHETIC_CASES)})")
    return synthesize_colmap_dataset(work_dir, seed=seed, **SYNTHETIC_CASES[name])


def compare_synthetic(case: str, work_dir: str | Path, *, seed: int = 0,
                      options: UpgradeOptions = UpgradeOptions(bundle_adjust=True),
                      progress: SceneProgress | None = None) -> Comparison:
    """Compare on a seeded ``pycolmap.synthesize_dataset`` case of :data:`SYNTHETIC_CASES`."""
    data = synthesize_case(case, work_dir, seed=seed)
    return compare_database(data.database_path, Path(work_dir) / "methods", scene=f"{case} (seed {seed})",
                            truth=data.true_intrinsics, options=options, seed=seed, progress=progress)
