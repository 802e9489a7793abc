"""JSON reports of an upgrade, and atomic writing of JSON files.

The report follows the contract of docs/design.md (3.3): ``K`` (3x3, pixels), ``plane_at_infinity``
(4 numbers, input frame), ``affine`` and ``metric`` each with ``lower_bound``,
``upper_bound``, ``nodes``, ``seconds``, ``certified``; ``seconds`` for the whole run.
Everything else is added beside those keys.  Non-finite numbers (an upper bound before
any feasible point) become ``null``, so the file is strict JSON.
"""

from __future__ import annotations

import dataclasses
import importlib.metadata
import json
import math
import platform
import re
from pathlib import Path
from typing import Any

import numpy as np

from colmap_autocal.bnb.search import Progress
from colmap_autocal.io.files import write_text_atomic
from colmap_autocal.io.model import MODEL_METADATA_FILE
from colmap_autocal.reporting.ranges_report import ranges_block

# Convergence histories longer than this are thinned (first and last kept) for the report.
MAX_HISTORY_POINTS = 500
# A JSON list of numbers only (no strings: no quotes in the class), to print on one line.
_NUMBER_LIST = re.compile(r"\[\s*([-+.\deEnul,\s]*?)\s*\]")


def _number(value: float) -> float | None:
    value = float(value)
    return value if math.isfinite(value) else None


def jsonable(value: Any) -> Any:
    """Plain JSON types from numpy arrays, dataclasses, paths and tuples; NaN/inf -> None."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: jsonable(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist())
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return _number(value)
    if isinstance(value, Path):
        return str(value)
    return value


def history_rows(history: tuple[Progress, ...], limit: int = MAX_HISTORY_POINTS) -> list[list[float | None]]:
    """[nodes, lower bound, upper bound, seconds] per snapshot, thinned to at most ``limit``."""
    if len(history) > limit:
        keep = np.unique(np.linspace(0, len(history) - 1, limit).round().astype(int))
        history = tuple(history[i] for i in keep)
    return [[int(h.nodes), _number(h.lower_bound), _number(h.upper_bound), _number(h.seconds)] for h in history]


def _stage(result, epsilon: float) -> dict:
    return {
        "lower_bound": _number(result.lower_bound),
        "upper_bound": _number(result.upper_bound),
        "gap": _number(result.upper_bound - result.lower_bound),
        "epsilon": float(epsilon),
        "nodes": int(result.nodes),
        "seconds": float(result.seconds),
        "solver_seconds": float(result.solver_seconds),
        "certified": bool(result.certified),
        "stop_reason": str(result.stop_reason),
        "history_columns": ["nodes", "lower_bound", "upper_bound", "seconds"],
        "history": history_rows(result.history),
    }


def versions() -> dict[str, str]:
    """Versions of the software that produced a result."""
    import clarabel
    import pycolmap
    import scipy

    return {
        "colmap_autocal": importlib.metadata.version("colmap-autocal"),
        "pycolmap": pycolmap.__version__,
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "clarabel": clarabel.__version__,
        "python": platform.python_version(),
    }


def _tracks(result) -> dict | None:
    """The short tracks dropped before the projective stage (projective/tracks.py), None when not recorded."""
    tracks = result.tracks
    if tracks is None:
        return None
    return {
        "min_track_length": int(tracks.min_track_length), "points": int(tracks.num_points),
        "points_dropped": int(tracks.num_points_dropped),
        "observations_dropped": int(tracks.num_observations_dropped), "applied": bool(tracks.applied),
    }


def _linked_views(result) -> dict | None:
    """The images left out as too weakly tied to the rest (projective/linked_views.py), None when not recorded."""
    linked = result.linked
    if linked is None:
        return None
    return {
        "images": int(linked.num_images), "parts": int(linked.num_parts), "applied": bool(linked.applied),
        "left_out": [{"image": name, "shared_points": int(shared)}
                     for name, shared in zip(linked.left_out, linked.shared_points)],
    }


def _outliers(result) -> dict | None:
    """Counts of the projective stage's outlier rejection (None when it did not run)."""
    rejection = result.outliers
    if rejection is None:
        return None
    return {
        "observations": int(rejection.num_observations),
        "outliers": int(rejection.num_outliers),
        "observations_dropped": int(rejection.num_dropped_observations),
        "points_dropped": int(rejection.num_points_dropped),
        "images_dropped": int(rejection.num_images_dropped),
        "noise_sigma_pixels": _number(rejection.sigma_pixels),
        "threshold_pixels": _number(rejection.threshold_pixels),
    }


def _camera_adjustments(result) -> dict:
    """camera_id -> the bundle adjustment's CameraAdjustment ({} when it did not run)."""
    bundle = result.bundle_adjustment
    return {} if bundle is None else {c.camera_id: c for c in bundle.cameras}


def camera_entries(result) -> list[dict]:
    """One entry per physical camera (stratified/groups.py): what it is, its written K with the 1-sigma of the
    final bundle adjustment, the metric stage's K and certificate, and the search region it holds for."""
    entries = []
    adjustments = _camera_adjustments(result)
    for calibration, K_written in zip(result.cameras, result.K_written):
        group, metric = calibration.group, calibration.metric
        adjusted = adjustments.get(group.camera_id)
        entries.append({
            "camera_id": group.camera_id,
            "input_camera_ids": list(group.input_camera_ids),
            "group_by": group.group_by,
            "group_key": group.key,
            "num_images": len(group.views),
            "image_size": list(group.image_size),
            "K": jsonable(K_written),
            "K_std_pixels": None if adjusted is None else jsonable(adjusted.K_std),
            "K_certified": None if metric is None else jsonable(metric.K),
            "certified": calibration.certified,
            "metric": None if metric is None else {
                "lower_bound": _number(metric.lower_bound), "upper_bound": _number(metric.upper_bound),
                "nodes": int(metric.nodes), "stop_reason": metric.stop_reason, "message": metric.message,
                "scope": metric.scope,
            },
            "bundle_adjustment": None if adjusted is None else {
                "K_before": jsonable(adjusted.K_before), "K_after": jsonable(adjusted.K_after),
                "K_std_pixels": jsonable(adjusted.K_std),
            },
            "intrinsics_bounds_pixels": jsonable(result.options.bounds.resolved(group.image_size)),
            "message": calibration.message,
        })
    return entries


def model_metadata(result) -> dict:
    """What the written model folder carries beside its COLMAP files (MODEL_METADATA_FILE): each camera's
    K, 1-sigma and certificate, so the intrinsics' uncertainty travels with the model."""
    return {
        "description": "colmap-autocal: per COLMAP camera, K (pixels), the 1-sigma of fx, fy, cx, cy from the final "
        "bundle adjustment's covariance (null without one), the metric stage's certified K and its certificate",
        "certified": bool(result.certified),
        "cameras": camera_entries(result),
        "versions": versions(),
    }


def upgrade_report(result) -> dict:
    """The JSON-ready report of an :class:`~colmap_autocal.stratified.upgrade.UpgradeResult`."""
    options = result.options
    affine = _stage(result.affine, options.affine_epsilon)
    affine["modulus_pairs"] = options.modulus_pairs  # the view pairs of the objective its certificate is for
    affine["plane_at_infinity_projective"] = jsonable(result.plane_at_infinity_projective)
    affine["frames_searched"] = len(result.affine.frame_searches)
    affine["view_scaling"] = result.affine.view_scaling
    affine["view_reference"] = jsonable(result.affine.view_reference)
    affine["passes"] = result.affine.passes
    affine["relaxation"] = result.affine.relaxation
    metric = _stage(result.metric, options.metric_epsilon)
    metric["K_normalized"] = jsonable(result.metric.K_normalized)
    metric["omega"] = jsonable(result.metric.omega)
    metric["focal_uncertainty"] = _number(result.metric.focal_uncertainty)
    metric["message"] = result.metric.message
    metric["scope"] = result.metric.scope
    metric["camera_model"] = result.metric.camera_model
    bundle = result.bundle_adjustment
    # The one-camera fields describe the first view's camera: given only when it is the model's only camera.
    one_camera = len(result.cameras) <= 1
    report = {
        "K": jsonable(result.K),
        "plane_at_infinity": jsonable(result.plane_at_infinity),
        # A database has no model frame: the plane is then given in the projective frame.
        "plane_at_infinity_frame": "input" if result.projective.has_input_frame else "projective",
        "affine": affine,
        "metric": metric,
        "seconds": float(result.seconds),
        "certified": bool(result.certified),
        "K_certified": jsonable(result.K_certified) if one_camera else None,
        "cameras": camera_entries(result),
        "skew": float(result.skew) if one_camera else None,
        "skew_fraction": float(result.skew / result.K_certified[0, 0]) if one_camera else None,
        "image_size": list(result.image_size) if one_camera else None,
        "num_images": int(result.num_images),
        "num_points": int(result.num_points),
        "num_observations": int(result.num_observations),
        "reprojection_rms_pixels": {
            "input": _number(result.rms_input),
            "projective": _number(result.rms_projective),
            "metric": _number(result.rms_metric),
        },
        "intrinsics_ranges": ranges_block(result.ranges),
        "observations_behind_cameras": int(result.behind_cameras),
        "outliers": _outliers(result),
        "tracks": _tracks(result),
        "linked_views": _linked_views(result),
        "bundle_adjustment": None
        if bundle is None
        else {
            "rms_before": _number(bundle.rms_before),
            "rms_after": _number(bundle.rms_after),
            "K_before": jsonable(bundle.K_before) if one_camera else None,
            "K_after": jsonable(bundle.K_after) if one_camera else None,
            "K_std_pixels": jsonable(bundle.K_std) if one_camera else None,
            "sigma_pixels": _number(bundle.sigma_pixels),
            "num_residuals": int(bundle.num_residuals),
            "num_parameters": int(bundle.num_parameters),
            "camera_model": bundle.camera_model,
            "aspect_test": None if bundle.aspect_test is None else jsonable(bundle.aspect_test),
            "distortion": list(bundle.distortion),
            "seconds": float(bundle.seconds),
        },
        "stage_seconds": jsonable(result.stage_seconds),
        "warnings": list(result.warnings),
        "input": None if result.input_path is None else str(result.input_path),
        "output": None if result.output_path is None else str(result.output_path),
        "options": jsonable(options),
        "intrinsics_bounds_pixels": jsonable(options.bounds.resolved(result.image_size)) if one_camera else None,
        "versions": versions(),
    }
    return report


def json_text(data: Any) -> str:
    """``data`` as strict JSON (NaN and inf as null), matrices and history rows one per line."""
    text = json.dumps(jsonable(data), indent=2, allow_nan=False)
    return _NUMBER_LIST.sub(lambda match: "[" + re.sub(r"\s*,\s*", ", ", match.group(1)) + "]", text) + "\n"


# Keys one of our reports always holds (upgrade, sub-models, hand-eye): an existing file with none is not replaced.
REPORT_MARKERS = frozenset({"K", "submodels", "cam_from_gripper"})


def write_json_atomic(path: str | Path, data: Any) -> None:
    """Write ``data`` as strict JSON (:func:`json_text`) to ``path`` atomically."""
    write_text_atomic(path, json_text(data))


def model_files(result) -> dict[str, str]:
    """The files a written metric model carries beside COLMAP's (io/model.py MODEL_METADATA_FILE)."""
    return {MODEL_METADATA_FILE: json_text(model_metadata(result))}
