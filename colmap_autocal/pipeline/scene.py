"""A scene folder end to end: images (and optionally a model, a database, a robot log) in,
a calibrated metric model and reports out.  One entry point, :func:`run_scene`.

The scene-folder contract (docs/design.md, 3.4)::

    SCENE/images/            required; readable images (searched recursively, as COLMAP does)
    SCENE/sparse/0/          optional COLMAP model (intrinsics unknown or wrong): upgraded as it is
    SCENE/database.db        optional COLMAP database (used when there is no model): its matches
                             go through the projective SfM of projective/incremental.py
    SCENE/robot_poses.csv    optional robot log (base_from_gripper per image): hand-eye calibration
    SCENE/autocal/           everything this module writes, and nothing anywhere else:
        colmap/              COLMAP's work files (features, matches, mapper models) when it ran
        sparse/              the metric COLMAP model (binary)
        report.json          upgrade report (the contract keys of docs/design.md at the top) + scene and hand-eye
        report.html          self-contained report (html_report.py)
        points.ply           metric points, coloured
        cameras.ply          camera frustums

Without a model or database, COLMAP runs through pycolmap (sfm.py: SIFT, exhaustive or
sequential matching, incremental mapping, one shared camera, no trusted focal length).
The stratified upgrade then runs with pycolmap bundle adjustment on by default.  A
database is never opened in place: pycolmap rewrites a database it merely opens, so
every reader works on a copy.  The robot log is matched against the model before the
long upgrade, so a log naming images the model lacks fails at once.
"""

from __future__ import annotations

import contextlib
import logging
import time
from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import pycolmap

from colmap_autocal.bnb.search import Progress
from colmap_autocal.checks import Flag, flags_report, handeye_checks, upgrade_checks
from colmap_autocal.errors import AutocalError
from colmap_autocal.handeye import (
    CalibrationResult,
    calibrate_hand_eye,
    handeye_data_from_model,
    match_log_to_model,
    read_robot_log,
    read_timestamps,
)
from colmap_autocal.handeye import report as handeye_report
from colmap_autocal.handeye.calibrate import DEFAULT_MAX_SECONDS, RUN_SEARCH_BUDGET_SECONDS
from colmap_autocal.handeye.geometry import epipolar_residuals
from colmap_autocal.handeye.motions import HandEyeData
from colmap_autocal.handeye.search import SearchProgress
from colmap_autocal.handeye.time_offset import RobotLogOptions, read_synchronized_log, sync_report
from colmap_autocal.io.files import check_outputs_apart, check_writable, folder_lock, signals_deferred
from colmap_autocal.io.model import Observations, observations_from_reconstruction, read_model, write_reconstruction
from colmap_autocal.io.ply import export_ply, model_arrays
from colmap_autocal.pipeline import colmap as sfm
from colmap_autocal.projective.incremental import observations_from_database
from colmap_autocal.reporting.html_report import ReportData, write_report
from colmap_autocal.reporting.json_report import jsonable, model_files, upgrade_report, write_json_atomic
from colmap_autocal.reprojection import model_reprojection_errors
from colmap_autocal.stratified.submodels import SubmodelResult, sibling_submodels, submodel_entry, upgrade_folders
from colmap_autocal.stratified.upgrade import UpgradeOptions, UpgradeResult, upgrade_observations

logger = logging.getLogger(__name__)

OUTPUT_FOLDER = "autocal"
IMAGES_FOLDER = "images"
MODEL_FOLDER = Path("sparse") / "0"
DATABASE_FILE = "database.db"
ROBOT_LOG_FILE = "robot_poses.csv"


class SceneProgress:
    """Progress of a scene run; the default draws nothing.  Subclass to display it.

    ``step(stage, done, total)`` for counted steps (features, matching, mapping, hand-eye),
    called with done = 0 at the start and done = total at the end; ``search(stage,
    state)`` for the branch and bounds of the upgrade (the upgrade's StageProgress:
    state None once the stage is over); ``handeye(state)`` for the hand-eye search.
    """

    def step(self, stage: str, done: int, total: int) -> None:
        """A counted step moved."""

    def search(self, stage: str, state: Progress | None) -> None:
        """A branch and bound moved (state None: it is over)."""

    def handeye(self, state: SearchProgress) -> None:
        """The hand-eye search moved."""


@dataclass(frozen=True)
class SceneOptions:
    """What a scene run may change; bundle adjustment on by default (unlike a bare upgrade)."""

    upgrade: UpgradeOptions = field(default_factory=lambda: UpgradeOptions(bundle_adjust=True))
    matcher: str = "exhaustive"  # COLMAP matcher when it runs: exhaustive or sequential
    seed: int = 0  # COLMAP mapper's random seed
    skip_missing_poses: bool = False  # robot log images not in the model: ignored instead of an error
    handeye_workers: int | None = None  # processes of the hand-eye search (None: all CPUs)
    # The full rotation search takes minutes on 2 cores; past this it stops, reported uncertified.
    handeye_max_seconds: float | None = DEFAULT_MAX_SECONDS
    # And past this when the motion certificate holds (calibrate.RUN_SEARCH_BUDGET_SECONDS; None: the full limit).
    handeye_budget_if_certified: float | None = RUN_SEARCH_BUDGET_SECONDS
    robot_log: RobotLogOptions = field(default_factory=RobotLogOptions)  # another log, its clock and direction
    # Only the main model (SCENE/sparse/0, or the mapper's largest), not the other sub-models next to it.
    largest: bool = False


@dataclass(frozen=True, eq=False)
class SceneResult:
    """The outputs of a scene run and what the reports were made from."""

    scene_dir: Path
    output_dir: Path  # SCENE/autocal
    source: str  # "sparse/0", "database.db" or "images" (COLMAP ran)
    input_path: Path  # the model or database the upgrade read
    upgrade: UpgradeResult
    handeye: CalibrationResult | None
    handeye_data: HandEyeData | None
    errors_before: np.ndarray  # (k,) pixels, per observation, before the upgrade
    errors_after: np.ndarray  # (k,) pixels, of the written metric model
    report: dict
    files: dict[str, Path]
    seconds: float
    stage_seconds: dict[str, float]
    checks: tuple[Flag, ...] = ()  # failed result checks (colmap_autocal.checks), upgrade then hand-eye


def scene_paths(scene_dir: str | Path) -> dict[str, Path]:
    """Where the contract puts each input and output of ``scene_dir``."""
    scene = Path(scene_dir)
    out = scene / OUTPUT_FOLDER
    return {
        "images": scene / IMAGES_FOLDER, "model": scene / MODEL_FOLDER, "database": scene / DATABASE_FILE,
        "robot_log": scene / ROBOT_LOG_FILE, "output": out, "colmap": out / "colmap", "sparse": out / "sparse",
        "report_json": out / "report.json", "report_html": out / "report.html",
        "points_ply": out / "points.ply", "cameras_ply": out / "cameras.ply", "submodels": out / "submodels",
        "compare": out / "compare", "compare_json": out / "compare.json",
    }


def check_scene(scene_dir: str | Path) -> tuple[list[str], dict[str, tuple[int, int]]]:
    """Image names and sizes of a valid scene folder; AutocalError naming what is wrong."""
    scene = Path(scene_dir)
    if not scene.exists():
        raise AutocalError("no such scene folder", scene)
    if not scene.is_dir():
        raise AutocalError("not a folder; a scene folder holds images/ (and optionally sparse/0, robot_poses.csv)", scene)
    paths = scene_paths(scene)
    if not paths["images"].is_dir():
        raise AutocalError("the scene folder has no images/ folder (the scene contract: SCENE/images/)", scene)
    if paths["output"].exists() and not paths["output"].is_dir():
        raise AutocalError("exists and is not a folder; results go into SCENE/autocal/", paths["output"])
    names = sfm.list_images(paths["images"])
    sizes = sfm.check_images(paths["images"], names, single_camera=False)
    return names, sizes


def _model_errors(path: Path) -> np.ndarray:
    return model_reprojection_errors(pycolmap.Reconstruction(str(path)))


def _projective_errors(result: UpgradeResult) -> np.ndarray:
    """Per-observation pixel errors of the projective reconstruction (no input model to measure)."""
    projective = result.projective
    pixels_per_unit = 1.0 / projective.normalization[:, 0, 0]
    return np.linalg.norm(projective.residuals(), axis=1) * pixels_per_unit[projective.obs_image]


def _colmap_model(paths: dict[str, Path], options: SceneOptions, progress: SceneProgress) -> tuple[Path, dict]:
    """Run COLMAP on the images into SCENE/autocal/colmap/; the model's path and its figures."""
    start = time.perf_counter()
    database = sfm.build_database(paths["images"], paths["colmap"], matcher=options.matcher, progress=progress.step)
    features_seconds = time.perf_counter() - start
    mapped = sfm.colmap_incremental(
        database, paths["colmap"] / "incremental", image_dir=paths["images"], seed=options.seed, progress=progress.step
    )
    summary = {
        "database": database, "model": mapped.model_path, "registered_images": mapped.num_registered,
        "images": mapped.num_images, "points": mapped.num_points3D,
        "mean_reprojection_error": mapped.mean_reprojection_error, "features_matching_seconds": features_seconds,
        "mapping_seconds": mapped.seconds, "matcher": options.matcher,
    }
    return mapped.model_path, summary


def read_database_observations(database: Path, *, single_camera: bool) -> Observations:
    """:func:`observations_from_database` (one private copy of the file); errors name the user's file."""
    try:
        return observations_from_database(database, single_camera=single_camera)
    except AutocalError as error:
        raise AutocalError(error.problem, database) from None


def _read_input(paths: dict[str, Path], options: SceneOptions, progress: SceneProgress
                ) -> tuple[str, Path, Observations, dict | None]:
    single = options.upgrade.single_camera
    if paths["model"].is_dir():
        return "sparse/0", paths["model"], read_model(paths["model"], single_camera=single), None
    if paths["database"].is_file():
        progress.step("projective SfM from the database", 0, 1)
        observations = read_database_observations(paths["database"], single_camera=single)
        progress.step("projective SfM from the database", 1, 1)
        return "database.db", paths["database"], observations, None
    model_path, colmap = _colmap_model(paths, options, progress)
    return "images", model_path, read_model(model_path, single_camera=single), colmap


def handeye_residuals(data: HandEyeData, cam_from_gripper: np.ndarray) -> np.ndarray:
    """(M,) epipolar residual (rad) of every correspondence at X = cam_from_gripper (Sect. 2)."""
    r_x, t_x = cam_from_gripper[:3, :3], cam_from_gripper[:3, 3]
    return epipolar_residuals(r_x, -r_x.T @ t_x, data.rotation_b, data.t_b, data.u, data.v, data.motion)


def _describe(source: str, colmap: dict | None) -> str:
    if source == "sparse/0":
        return "COLMAP model SCENE/sparse/0"
    if source == "database.db":
        return "COLMAP database SCENE/database.db (projective SfM from its matches)"
    return (f"images only: COLMAP ({colmap['matcher']} matching, incremental mapping) registered "
            f"{colmap['registered_images']}/{colmap['images']} images")


SCENE_INPUTS = ("images", "model", "database", "robot_log")
SCENE_OUTPUT_FOLDERS = frozenset({"output", "colmap", "sparse", "compare", "submodels"})
SCENE_BUSY = "another colmap-autocal run or compare is working on this scene; try again when it has finished"


@contextlib.contextmanager
def claimed_scene(scene_dir: str | Path) -> Iterator[list[str]]:
    """Check a scene folder and hold its lock; yields the image names.

    Every output under ``SCENE/autocal/`` is checked against every input, through
    symlinks (an ``autocal`` linked to ``images`` or ``sparse/0`` is refused), before any
    work; a second run or compare on the same scene is refused while this one holds it.
    """
    scene = Path(scene_dir)
    names, _ = check_scene(scene)
    paths = scene_paths(scene)
    outputs = {key.replace("_", " "): path for key, path in paths.items() if key not in SCENE_INPUTS}
    inputs = {key.replace("_", " "): paths[key] for key in SCENE_INPUTS if paths[key].exists()}
    check_outputs_apart(outputs, inputs, folders=SCENE_OUTPUT_FOLDERS)
    try:  # a file inside SCENE/autocal/ is probed: every result goes there; found now, not after the work
        check_writable(paths["report_json"], "results")
    except AutocalError as error:
        raise AutocalError(error.problem, paths["output"]) from None
    with folder_lock(scene, wait=False, busy_message=SCENE_BUSY):
        yield names


def run_scene(scene_dir: str | Path, options: SceneOptions = SceneOptions(), progress: SceneProgress | None = None) -> SceneResult:
    """Calibrate a scene folder (module docstring); writes only under ``SCENE/autocal/``."""
    with claimed_scene(scene_dir) as names:
        return _run_claimed_scene(Path(scene_dir), names, options, progress or SceneProgress())


def _run_claimed_scene(scene: Path, names: list[str], options: SceneOptions, progress: SceneProgress) -> SceneResult:
    start = time.perf_counter()
    paths = scene_paths(scene)
    stage_seconds: dict[str, float] = {}
    logger.info("scene %s: %d images", scene, len(names))

    clock = time.perf_counter()
    source, input_path, observations, colmap = _read_input(paths, options, progress)
    stage_seconds["input"] = time.perf_counter() - clock
    missing = sorted(set(observations.image_names) - set(names))
    if missing:
        logger.warning("%d model image(s) are not in SCENE/images/, e.g. %s", len(missing), missing[0])

    log = None
    log_options = options.robot_log
    log_path = log_options.path or paths["robot_log"]
    stamps = read_timestamps(log_options.timestamps) if log_options.timestamps else None
    log_args = {"image_timestamps": stamps, "invert": log_options.invert, "bag": log_options.bag}
    if log_options.path is not None or log_path.is_file():
        # Checked before the upgrade, at the given offset; the metric model then fixes the offset and direction.
        log = read_robot_log(
            log_path, image_names=observations.image_names, time_offset=log_options.time_offset or 0.0, **log_args
        )
        match_log_to_model(log, observations.image_names, skip_unknown=options.skip_missing_poses)

    progress.step("stratified upgrade", 0, 1)
    upgrade_options = options.upgrade if options.upgrade.image_path else replace(options.upgrade, image_path=paths["images"])
    upgrade = upgrade_observations(observations, upgrade_options, progress.search)
    progress.step("stratified upgrade", 1, 1)
    stage_seconds["upgrade"] = upgrade.seconds
    upgrade = replace(upgrade, input_path=input_path, output_path=paths["sparse"])
    errors_before = _projective_errors(upgrade) if source == "database.db" else _model_errors(input_path)
    errors_after = model_reprojection_errors(upgrade.reconstruction)

    handeye = data = None
    if log is not None:
        clock = time.perf_counter()
        progress.step("hand-eye branch and bound", 0, 1)
        metric = observations_from_reconstruction(upgrade.reconstruction, source=paths["sparse"], undistort=True)
        synced = read_synchronized_log(
            log_path, metric.image_names, metric.cam_from_world, time_offset=log_options.time_offset, **log_args
        )
        # The log was matched to the input model above; images the upgrade left out (outliers, weakly tied
        # views) have a robot pose but no metric pose, and only they can be missing here.
        left_out = sorted(set(observations.image_names) - set(metric.image_names))
        if left_out:
            logger.warning("hand-eye: %d image(s) the upgrade left out have a robot pose but no metric pose and are "
                           "not used: %s", len(left_out), ", ".join(left_out[:8]) + (" ..." if len(left_out) > 8 else ""))
        data = handeye_data_from_model(metric, synced.log, skip_unknown=options.skip_missing_poses or bool(left_out))
        handeye = calibrate_hand_eye(
            data, baselines=True, workers=options.handeye_workers, max_seconds=options.handeye_max_seconds,
            budget_if_motions_certified=options.handeye_budget_if_certified, on_search_progress=progress.handeye,
        )
        progress.step("hand-eye branch and bound", 1, 1)
        stage_seconds["handeye"] = time.perf_counter() - clock

    # The other sub-models (several connected parts of the view graph): each calibrated on its own.
    others = () if options.largest or source == "database.db" else sibling_submodels(input_path)
    submodels = upgrade_folders(others, paths["submodels"], options.upgrade, progress.search)

    checks = upgrade_checks(upgrade) + (() if handeye is None else handeye_checks(handeye))
    report = upgrade_report(upgrade)
    report["checks"] = flags_report(checks)
    report["upgrade_seconds"] = report["seconds"]
    report.update({
        "scene": str(scene.resolve()),
        "scene_name": scene.resolve().name,
        "source": source,
        "source_description": _describe(source, colmap),
        "input_K": jsonable(observations.K[0]) if observations.model_frame else None,
        "colmap": jsonable(colmap),
        "reprojection_error_pixels": {
            label: {"mean": float(np.mean(e)), "median": float(np.median(e)), "rms_distance": float(np.sqrt(np.mean(e**2))),
                    "max": float(np.max(e)), "count": int(e.size)} if e.size else None
            for label, e in (("before", errors_before), ("after", errors_after))
        },
        "handeye": None if handeye is None else handeye_report(
            handeye, data, model=paths["sparse"], robot_log=log_path
        ),
        "robot_log_sync": None if handeye is None else sync_report(synced),
        "submodels": [submodel_entry(SubmodelResult(input_path.name, input_path, upgrade.num_images, upgrade))]
        + [submodel_entry(sub) for sub in submodels] if source != "database.db" else [],
    })

    points, _, poses, _, _ = model_arrays(upgrade.reconstruction)
    residuals = None if handeye is None else handeye_residuals(data, handeye.cam_from_gripper)
    motion_names = () if data is None or not data.pose_names else tuple(
        f"{Path(data.pose_names[p]).stem}→{Path(data.pose_names[q]).stem}" for p, q in data.pairs
    )
    files = {key: paths[key] for key in ("sparse", "report_json", "report_html", "points_ply", "cameras_ply")}
    report["files"] = {key: str(path) for key, path in files.items()}
    # The outputs are written together at the end, with Ctrl-C and SIGTERM held back: a run stopped
    # earlier (in the long hand-eye search, say) leaves the previous run's set whole.
    with signals_deferred():
        clock = time.perf_counter()
        write_reconstruction(
            upgrade.reconstruction, paths["sparse"], source=input_path, text=options.upgrade.text,
            extra_files=model_files(upgrade),
        )
        export_ply(upgrade.reconstruction, paths["points_ply"], paths["cameras_ply"])
        stage_seconds["export"] = time.perf_counter() - clock
        stage_seconds["total"] = time.perf_counter() - start
        report["scene_stage_seconds"] = dict(stage_seconds)
        report["seconds"] = stage_seconds["total"]
        write_report(paths["report_html"], ReportData(
            report=jsonable(report),
            errors_before=errors_before,
            errors_before_label="projective reconstruction" if source == "database.db" else "input model (COLMAP's K)",
            errors_after=errors_after,
            points=points,
            cam_from_world=poses,
            handeye_residuals_rad=residuals,
            handeye_motion=None if data is None else data.motion,
            handeye_motion_names=motion_names,
        ))
        write_json_atomic(paths["report_json"], report)
    return SceneResult(
        scene_dir=scene, output_dir=paths["output"], source=source, input_path=input_path, upgrade=upgrade,
        handeye=handeye, handeye_data=data, errors_before=errors_before, errors_after=errors_after, report=report,
        files=files, seconds=time.perf_counter() - start, stage_seconds=stage_seconds, checks=checks,
    )
