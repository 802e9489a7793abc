"""The library's front door: pycolmap objects in, results out, no files needed.

``upgrade`` runs the certified stratified self-calibration (Chandraker et al., IJCV
2010) on a ``pycolmap.Reconstruction`` or a model folder or database path;
``calibrate_hand_eye`` the certified hand-eye calibration (Heller, Havlena and Pajdla,
PAMI) of a metric reconstruction and robot poses; ``run_scene`` a whole scene folder.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np
import pycolmap

from colmap_autocal.handeye import CalibrationResult, RobotLog, handeye_data_from_model, read_robot_log
from colmap_autocal.handeye import calibrate_hand_eye as _calibrate_hand_eye_data
from colmap_autocal.handeye.log_values import check_transform
from colmap_autocal.io.model import Observations, observations_from_reconstruction, read_model
from colmap_autocal.pipeline.scene import SceneOptions, SceneProgress, SceneResult
from colmap_autocal.pipeline.scene import run_scene as _run_scene
from colmap_autocal.projective.incremental import read_input
from colmap_autocal.stratified.upgrade import StageProgress, UpgradeOptions, UpgradeResult, upgrade_observations

RobotPoses = str | Path | RobotLog | Mapping[str, np.ndarray]


def _observations(model: pycolmap.Reconstruction | str | Path, single_camera: bool) -> Observations:
    if isinstance(model, pycolmap.Reconstruction):
        return observations_from_reconstruction(model, source=None, single_camera=single_camera)
    return read_input(model, single_camera=single_camera)


def _calibrated_observations(model: pycolmap.Reconstruction | str | Path) -> Observations:
    """A calibrated model's observations, undistorted through its cameras (a model folder or in memory)."""
    if isinstance(model, pycolmap.Reconstruction):
        return observations_from_reconstruction(model, source=None, undistort=True)
    return read_model(model, undistort=True)


def upgrade(
    model: pycolmap.Reconstruction | str | Path,
    options: UpgradeOptions = UpgradeOptions(),
    progress: StageProgress | None = None,
) -> UpgradeResult:
    """Certified intrinsics and a metric model of an uncalibrated reconstruction.

    ``model``: a ``pycolmap.Reconstruction`` in memory (never modified), or the path of a
    COLMAP model folder or ``database.db``.  ``result.reconstruction`` is the metric
    ``pycolmap.Reconstruction``, ``result.K`` its intrinsics (pixels), ``result.affine``
    and ``result.metric`` the two certificates.  Nothing is written.
    """
    return upgrade_observations(_observations(model, options.single_camera), options, progress)


def _robot_log(robot_log: RobotPoses, image_names: tuple[str, ...]) -> RobotLog:
    if isinstance(robot_log, RobotLog):
        return robot_log
    if isinstance(robot_log, Mapping):
        names = tuple(robot_log)
        where = tuple(f"entry {n!r}" for n in names)
        # The checks of a log file (4x4, finite, a rotation block, last row 0 0 0 1): one clear error each.
        poses = np.array([check_transform(robot_log[n], None, w) for n, w in zip(names, where)]).reshape(-1, 4, 4)
        return RobotLog(image_names=names, base_from_gripper=poses, where=where)
    return read_robot_log(robot_log, image_names=image_names)


def calibrate_hand_eye(
    reconstruction: pycolmap.Reconstruction | str | Path,
    robot_log: RobotPoses,
    *,
    skip_missing: bool = False,
    **options,
) -> CalibrationResult:
    """Certified ``cam_from_gripper`` of a metric reconstruction and the gripper poses of its images.

    ``reconstruction``: a ``pycolmap.Reconstruction`` or a model folder; its keypoints are undistorted
    through its cameras (SIMPLE_RADIAL, OPENCV, ...).
    ``robot_log``: a log file (CSV, TUM, JSON, YAML), a :class:`~colmap_autocal.handeye.RobotLog`,
    or a mapping image name -> 4x4 ``base_from_gripper`` (robot units).  ``options`` go to
    :func:`colmap_autocal.handeye.calibrate_hand_eye` (``workers``, ``max_seconds``,
    ``sigma_min``, ``baselines``, ...).
    """
    observations = _calibrated_observations(reconstruction)
    log = _robot_log(robot_log, observations.image_names)
    data = handeye_data_from_model(observations, log, skip_unknown=skip_missing)
    return _calibrate_hand_eye_data(data, **options)


def run_scene(
    scene_dir: str | Path, options: SceneOptions = SceneOptions(), progress: SceneProgress | None = None
) -> SceneResult:
    """Calibrate a scene folder end to end (images, optional model or database, optional robot log).

    Writes only under ``SCENE/autocal/``; see :mod:`colmap_autocal.pipeline.scene`.
    """
    return _run_scene(scene_dir, options, progress)
