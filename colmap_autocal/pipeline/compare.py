"""colmap-autocal beside COLMAP's own self-calibration, on the same matches (one database).

Methods (rows of the table):

* ``colmap_incremental``: COLMAP's incremental mapper refining the focal length from
  its default prior (1.2 x the larger side), principal point fixed at the centre;
* ``colmap_global``: COLMAP's view-graph calibration, then global mapping;
* ``colmap_autocal_certified``: the stratified upgrade of the incremental model, K of
  the certified metric stage (before bundle adjustment);
* ``colmap_autocal``: the same after pycolmap bundle adjustment (the K ``run`` writes).

Times are each method's own: mapping for the peers, the incremental mapping it
starts from plus the upgrade for colmap-autocal; features and matching, shared by
all, are reported apart.  With ground truth, errors are relative for the focal
lengths (percent) and in pixels for the principal point and skew.
"""

from __future__ import annotations

import json
import logging
import math
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pycolmap

from colmap_autocal.errors import AutocalError
from colmap_autocal.io.model import observations_from_reconstruction
from colmap_autocal.pipeline import colmap as sfm
from colmap_autocal.pipeline.colmap import Intrinsics
from colmap_autocal.pipeline.scene import SceneProgress, claimed_scene, read_database_observations, scene_paths
from colmap_autocal.reporting.json_report import jsonable, write_json_atomic
from colmap_autocal.reprojection import model_reprojection_errors
from colmap_autocal.stratified.camera_model import final_bundle_adjustment
from colmap_autocal.stratified.upgrade import UpgradeOptions, upgrade_observations

logger = logging.getLogger(__name__)

METHODS = ("colmap_incremental", "colmap_global", "colmap_autocal_certified", "colmap_autocal")


@dataclass(frozen=True)
class MethodRow:
    """One method's intrinsics, fit and time (intrinsics None: the method failed, see ``note``)."""

    method: str
    intrinsics: Intrinsics | None
    mean_reprojection_error: float  # pixels, mean distance over observations
    seconds: float
    num_registered: int
    num_images: int
    certified: bool | None = None  # colmap-autocal only
    note: str = ""


@dataclass(frozen=True)
class Comparison:
    scene: str
    rows: tuple[MethodRow, ...]
    truth: Intrinsics | None
    image_size: tuple[int, int]
    features_seconds: float  # features and matching, shared by every method (0: given database)


def intrinsics_errors(k: Intrinsics, truth: Intrinsics) -> dict[str, float]:
    """Relative focal errors (percent) and principal point / skew errors (pixels) against the truth."""
    return {
        "fx_percent": 100.0 * (k.fx / truth.fx - 1.0),
        "fy_percent": 100.0 * (k.fy / truth.fy - 1.0),
        "cx_px": k.cx - truth.cx,
        "cy_px": k.cy - truth.cy,
        "skew_px": k.skew - truth.skew,
        "focal_percent": 100.0 * max(abs(k.fx / truth.fx - 1.0), abs(k.fy / truth.fy - 1.0)),
        "principal_point_px": float(math.hypot(k.cx - truth.cx, k.cy - truth.cy)),
    }


def read_truth(path: str | Path) -> Intrinsics:
    """True intrinsics from a JSON file with ``K`` (3x3 pixels) or PINHOLE ``params`` [fx, fy, cx, cy]."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise AutocalError("no such ground-truth file", path) from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise AutocalError(f"cannot read the ground truth as JSON ({error})", path) from None
    try:
        if "K" in data:
            K = np.asarray(data["K"], float).reshape(3, 3)
            truth = Intrinsics(fx=K[0, 0], fy=K[1, 1], cx=K[0, 2], cy=K[1, 2], skew=K[0, 1])
        else:
            fx, fy, cx, cy = (float(v) for v in data["params"])
            truth = Intrinsics(fx=fx, fy=fy, cx=cx, cy=cy)
    except (KeyError, TypeError, ValueError):
        raise AutocalError("expected 'K' (3x3) or 'params' [fx, fy, cx, cy] in the ground truth", path) from None
    values = (truth.fx, truth.fy, truth.cx, truth.cy, truth.skew)
    if not all(math.isfinite(v) for v in values) or truth.fx <= 0 or truth.fy <= 0:
        raise AutocalError(f"the ground truth's fx, fy, cx, cy, skew {values} are not finite with fx, fy > 0", path)
    return truth


def _failed(method: str, error: AutocalError, num_images: int) -> MethodRow:
    logger.warning("%s failed: %s", method, error)
    return MethodRow(method, None, math.nan, math.nan, 0, num_images, note=error.problem)


def _peer_row(result: sfm.MapperResult) -> MethodRow:
    return MethodRow(result.method, result.intrinsics[0], result.mean_reprojection_error, result.seconds,
                     result.num_registered, result.num_images)


def compare_database(
    database_path: str | Path,
    work_dir: str | Path,
    *,
    scene: str,
    image_dir: str | Path | None = None,
    truth: Intrinsics | None = None,
    options: UpgradeOptions = UpgradeOptions(bundle_adjust=True),
    seed: int = 0,
    features_seconds: float = 0.0,
    progress: SceneProgress | None = None,
) -> Comparison:
    """Every method of the module docstring on the matches of one database; work files in ``work_dir``.

    The database is only copied (sfm.py's mappers work on private copies).
    """
    progress = progress or SceneProgress()
    work_dir = Path(work_dir)
    rows: list[MethodRow] = []
    incremental = None
    try:
        incremental = sfm.colmap_incremental(database_path, work_dir / "incremental", image_dir=image_dir, seed=seed,
                                             progress=progress.step)
        rows.append(_peer_row(incremental))
        num_images = incremental.num_images
    except AutocalError as error:
        num_images = 0
        rows.append(_failed("colmap_incremental", error, num_images))
    try:
        rows.append(_peer_row(sfm.colmap_global(database_path, work_dir / "global", image_dir=image_dir, seed=seed,
                                                progress=progress.step)))
    except AutocalError as error:
        rows.append(_failed("colmap_global", error, num_images))

    start = time.perf_counter()
    try:
        if incremental is not None:
            observations = observations_from_reconstruction(incremental.reconstruction, source=incremental.model_path)
            base_seconds = incremental.seconds
        else:  # no COLMAP model: the project's projective SfM registers the views from the matches
            observations = read_database_observations(Path(database_path), single_camera=False)
            base_seconds = 0.0
        progress.step("stratified upgrade", 0, 1)
        # Bundle adjustment apart, to measure the certified K's own model before it moves.
        upgrade = upgrade_observations(observations, replace(options, bundle_adjust=False), progress.search)
        progress.step("stratified upgrade", 1, 1)
    except AutocalError as error:
        rows += [_failed(m, error, num_images) for m in METHODS[2:]]
        upgrade = None
    if upgrade is not None:
        certified_seconds = base_seconds + time.perf_counter() - start
        certified_error = float(np.mean(model_reprojection_errors(upgrade.reconstruction)))
        adjusted, bundle = final_bundle_adjustment(upgrade.reconstruction, options.refine_distortion, options.camera_model)
        seconds = base_seconds + time.perf_counter() - start
        Kc, Kb = upgrade.K_certified, bundle.K_after
        registered, total = upgrade.num_images, num_images or upgrade.num_images
        rows.append(MethodRow(
            "colmap_autocal_certified", Intrinsics(fx=Kc[0, 0], fy=Kc[1, 1], cx=Kc[0, 2], cy=Kc[1, 2], skew=Kc[0, 1]),
            certified_error, certified_seconds, registered, total, certified=upgrade.certified,
            note="reprojection error of the PINHOLE model (skew dropped)",
        ))
        # PINHOLE keeps no skew: the written camera's is zero by construction.
        rows.append(MethodRow(
            "colmap_autocal", Intrinsics(fx=Kb[0, 0], fy=Kb[1, 1], cx=Kb[0, 2], cy=Kb[1, 2], skew=0.0),
            float(np.mean(model_reprojection_errors(adjusted))), seconds, registered, total,
            certified=upgrade.certified, note="" if upgrade.certified else "a stage stopped on a limit",
        ))
    return Comparison(scene=scene, rows=tuple(rows), truth=truth, image_size=_image_size(upgrade, incremental),
                      features_seconds=features_seconds)


def _image_size(upgrade, incremental) -> tuple[int, int]:
    if upgrade is not None:
        return tuple(int(v) for v in upgrade.image_size)
    if incremental is not None:
        camera = next(iter(incremental.reconstruction.cameras.values()))
        return int(camera.width), int(camera.height)
    return (0, 0)


def _database_image_names(database_path: Path) -> set[str] | None:
    """Image names of a database we wrote ourselves (opening rewrites it: never a user's file)."""
    try:
        db = pycolmap.Database.open(str(database_path))
        try:
            return {image.name for image in db.read_all_images()}
        finally:
            db.close()
    except Exception:  # a corrupt leftover is rebuilt, not an error
        return None


def compare_scene(
    scene_dir: str | Path,
    *,
    truth_path: str | Path | None = None,
    options: UpgradeOptions = UpgradeOptions(bundle_adjust=True),
    matcher: str = "exhaustive",
    seed: int = 0,
    progress: SceneProgress | None = None,
) -> Comparison:
    """Compare on a scene folder and write ``SCENE/autocal/compare.json``; work files in SCENE/autocal/compare/.

    The matches: SCENE/database.db when present (copied), else the database ``run``
    left in SCENE/autocal/colmap/ when it holds exactly the scene's images, else SIFT
    and matching anew into SCENE/autocal/compare/.
    """
    progress = progress or SceneProgress()
    scene = Path(scene_dir)
    truth = read_truth(truth_path) if truth_path is not None else None
    with claimed_scene(scene) as names:
        return _compare_claimed_scene(scene, names, truth, options, matcher, seed, progress)


def _compare_claimed_scene(scene: Path, names: list[str], truth, options: UpgradeOptions, matcher: str, seed: int,
                           progress: SceneProgress) -> Comparison:
    paths = scene_paths(scene)
    work = paths["compare"]
    features_seconds = 0.0
    if paths["database"].is_file():
        database = paths["database"]
    elif (paths["colmap"] / "database.db").is_file() and _database_image_names(paths["colmap"] / "database.db") == set(names):
        database = paths["colmap"] / "database.db"
        logger.info("using the features and matches of a previous run: %s", database)
    else:
        start = time.perf_counter()
        database = sfm.build_database(paths["images"], work / "matches", matcher=matcher, progress=progress.step)
        features_seconds = time.perf_counter() - start
    comparison = compare_database(database, work, scene=scene.resolve().name, image_dir=paths["images"], truth=truth,
                                  options=options, seed=seed, features_seconds=features_seconds, progress=progress)
    write_json_atomic(paths["compare_json"], comparison_dict(comparison))
    return comparison


def comparison_dict(comparison: Comparison) -> dict:
    """JSON-ready form: one entry per method, with its errors when the truth is known."""
    methods = []
    for row in comparison.rows:
        entry = jsonable(row)
        if row.intrinsics is not None and comparison.truth is not None:
            entry["errors"] = intrinsics_errors(row.intrinsics, comparison.truth)
        methods.append(entry)
    return {
        "scene": comparison.scene,
        "image_size": list(comparison.image_size),
        "truth": jsonable(comparison.truth),
        "features_matching_seconds": comparison.features_seconds,
        "methods": methods,
        "notes": "seconds: mapping for COLMAP's peers; incremental mapping + upgrade for colmap-autocal; features and "
                 "matching apart. mean_reprojection_error: mean pixel distance over the model's observations.",
    }


def format_table(comparisons: list[Comparison]) -> str:
    """The comparison as a fixed-width text table (errors columns when the truth is known)."""
    with_truth = any(c.truth is not None for c in comparisons)
    w = max([5] + [len(c.scene) for c in comparisons])
    header = (f"{'scene':<{w}} {'method':<27} {'fx':>8} {'fy':>8} {'cx':>7} {'cy':>7} {'skew':>6} {'reproj px':>9} "
              f"{'sec':>6}")
    if with_truth:
        header += f" {'dfx %':>7} {'dfy %':>7} {'dcx px':>7} {'dcy px':>7} {'dpp px':>7}"
    lines = [header, "-" * len(header)]
    for comparison in comparisons:
        if comparison.truth is not None:
            t = comparison.truth
            lines.append(f"{comparison.scene:<{w}} {'truth':<27} {t.fx:8.1f} {t.fy:8.1f} {t.cx:7.1f} {t.cy:7.1f} "
                         f"{t.skew:6.2f}")
        for row in comparison.rows:
            name = row.method + ("" if row.certified is None else (" *" if row.certified else " (uncert.)"))
            if row.intrinsics is None:
                lines.append(f"{comparison.scene:<{w}} {name:<27} failed: {row.note}")
                continue
            k = row.intrinsics
            line = (f"{comparison.scene:<{w}} {name:<27} {k.fx:8.1f} {k.fy:8.1f} {k.cx:7.1f} {k.cy:7.1f} {k.skew:6.2f} "
                    f"{row.mean_reprojection_error:9.3f} {row.seconds:6.1f}")
            if comparison.truth is not None:
                e = intrinsics_errors(k, comparison.truth)
                line += (f" {e['fx_percent']:7.2f} {e['fy_percent']:7.2f} {e['cx_px']:7.1f} {e['cy_px']:7.1f} "
                         f"{e['principal_point_px']:7.1f}")
            lines.append(line)
        if comparison.features_seconds:
            lines.append(f"{comparison.scene:<{w}} (features + matching, shared: {comparison.features_seconds:.1f} s)")
    lines.append("*: both stages certified (the certified row is the global optimum; the last row is refined from it "
                 "by bundle adjustment); reproj px: mean reprojection distance; sec: mapping, or mapping + upgrade")
    return "\n".join(lines)
