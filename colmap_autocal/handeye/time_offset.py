"""The offset between a timed robot log's clock and the images', and the log read with it.

Convention: the robot pose of an image taken at t (the images' clock) is the log's
pose at t + offset (the log's clock).  The estimate minimizes the fast hand-eye
residual of consistency.py over the offset, with the log interpolated (SLERP) at
each image's t + offset: a grid over [-window, window], then a golden-section search
in the grid cells beside the best node.  Only images whose t +- window lies inside the
log's span take part, so every offset is judged on the same images.  It is reported
with its effect (the residual at 0 and at the estimate); a known offset is given
instead (CLI ``--time-offset S``) and then nothing is estimated.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from colmap_autocal.errors import AutocalError
from colmap_autocal.handeye.consistency import DirectionCheck, check_direction, park_residual
from colmap_autocal.handeye.robot_log import (
    DEFAULT_MAX_TIME_OFFSET,
    RobotLog,
    image_stamps,
    inverted,
    log_from_trajectory,
    read_robot_log,
    read_trajectory,
)
from colmap_autocal.handeye.rosbag_log import BagTopics
from colmap_autocal.handeye.trajectory import Trajectory, poses_at

logger = logging.getLogger(__name__)

DEFAULT_WINDOW = 0.5  # seconds: clocks of one workcell, unsynchronized but set by NTP or by hand
GRID_CELLS = 50  # per side of the window
TOLERANCE = 1e-4  # seconds, of the golden-section search
MIN_IMAGES = 3
GOLDEN = (math.sqrt(5) - 1) / 2


@dataclass(frozen=True)
class TimeOffsetEstimate:
    offset: float  # seconds added to an image's time to get the log's
    residual_at_zero: float  # consistency.park_residual with no offset
    residual: float  # at the estimate
    images: int  # images that took part
    window: float


def golden_section(f: Callable[[float], float], a: float, b: float, tolerance: float) -> float:
    """A minimizer of a unimodal f on [a, b] to within ``tolerance``."""
    c, d = b - GOLDEN * (b - a), a + GOLDEN * (b - a)
    fc, fd = f(c), f(d)
    while b - a > tolerance:
        if fc <= fd:
            b, d, fd = d, c, fc
            c = b - GOLDEN * (b - a)
            fc = f(c)
        else:
            a, c, fc = c, d, fd
            d = a + GOLDEN * (b - a)
            fd = f(d)
    return (a + b) / 2


def estimate_time_offset(
    trajectory: Trajectory, image_times: np.ndarray, cam_from_world: np.ndarray, window: float = DEFAULT_WINDOW
) -> TimeOffsetEstimate | None:
    """The offset of least residual within +-window (module doc); None when too few images lie inside the log."""
    image_times = np.asarray(image_times, float)
    inside = (image_times - window >= trajectory.stamps[0]) & (image_times + window <= trajectory.stamps[-1])
    if np.count_nonzero(inside) < MIN_IMAGES:
        logger.warning(
            "no time offset estimated: %d image(s) lie %.3g s inside the robot log's span (at least %d needed)",
            np.count_nonzero(inside), window, MIN_IMAGES,
        )
        return None
    times, cams = image_times[inside], np.asarray(cam_from_world)[inside]

    def residual(offset: float) -> float:
        return park_residual(poses_at(trajectory, times + offset)[0], cams)

    grid = np.linspace(-window, window, 2 * GRID_CELLS + 1)
    values = np.array([residual(g) for g in grid])
    best = int(np.nanargmin(values))
    step = grid[1] - grid[0]
    lo, hi = max(grid[best] - step, -window), min(grid[best] + step, window)
    offset = float(golden_section(residual, lo, hi, TOLERANCE))
    estimate = TimeOffsetEstimate(offset, residual(0.0), residual(offset), int(len(times)), window)
    logger.info(
        "time offset %.4f s (residual %.4g at 0, %.4g at the estimate, %d images)",
        offset, estimate.residual_at_zero, estimate.residual, estimate.images,
    )
    return estimate


@dataclass(frozen=True)
class SyncedLog:
    """A robot log matched to a model, with how: the time offset and the direction check."""

    log: RobotLog
    time_offset: float
    estimate: TimeOffsetEstimate | None  # None when the offset was given or the log is not timed
    direction: DirectionCheck | None  # None with fewer than 3 images in both


def _model_poses(names: Sequence[str], image_names: Sequence[str], cam_from_world: np.ndarray) -> np.ndarray:
    index = {n: k for k, n in enumerate(image_names)}
    return np.asarray(cam_from_world)[[index[n] for n in names]]


def read_synchronized_log(
    path: str | Path,
    image_names: Sequence[str],
    cam_from_world: np.ndarray,
    *,
    image_timestamps: Mapping[str, float] | None = None,
    time_offset: float | None = None,
    invert: bool = False,
    bag: BagTopics | None = None,
    max_time_offset: float = DEFAULT_MAX_TIME_OFFSET,
    window: float = DEFAULT_WINDOW,
    sample_names: Sequence[str] | None = None,
) -> SyncedLog:
    """Read a robot log for a metric model (image_names, cam_from_world (N, 3, 4)), checked as the module doc says.

    ``time_offset`` None: estimated for a timed log (TUM, bag).  ``sample_names``:
    the images a sample file's samples stand for, in any order (default the model's).
    """
    path = Path(path)
    trajectory = read_trajectory(path, bag)
    estimate = None
    if trajectory is None:
        if time_offset:
            raise AutocalError("--time-offset needs a timed robot log (TUM or a bag)", path)
        log = read_robot_log(path, image_names=sample_names or image_names, invert=invert)
        offset = 0.0
    else:
        trajectory = inverted(trajectory) if invert else trajectory
        stamps = image_stamps(image_names, image_timestamps, path)
        if time_offset is None:
            names = list(stamps)
            estimate = estimate_time_offset(
                trajectory, np.array([stamps[n] for n in names]), _model_poses(names, image_names, cam_from_world), window
            )
        offset = estimate.offset if estimate is not None else float(time_offset or 0.0)
        log = log_from_trajectory(trajectory, stamps, max_time_offset=max_time_offset, time_offset=offset)
    in_model = set(image_names)
    known = [k for k, n in enumerate(log.image_names) if n in in_model]
    direction = None
    if len(known) >= MIN_IMAGES:
        cams = _model_poses([log.image_names[k] for k in known], image_names, cam_from_world)
        direction = check_direction(log.base_from_gripper[known], cams, path)
    return SyncedLog(log, offset, estimate, direction)


@dataclass(frozen=True)
class RobotLogOptions:
    """How a scene run reads its robot log (defaults: SCENE/robot_poses.csv as written)."""

    path: Path | None = None  # any format of robot_log.py; None: the scene's robot_poses.csv
    timestamps: Path | None = None  # CSV image_name,timestamp for a timed log
    time_offset: float | None = None  # None: estimated for a timed log
    invert: bool = False  # the log holds gripper_from_base
    bag: BagTopics | None = None


def sync_report(synced: SyncedLog) -> dict:
    """The report's account of the time offset and the direction check."""
    e, d = synced.estimate, synced.direction
    return {
        "time_offset_seconds": synced.time_offset,
        "time_offset_estimated": e is not None,
        "residual_at_zero_offset": None if e is None else e.residual_at_zero,
        "residual_at_offset": None if e is None else e.residual,
        "offset_images": None if e is None else e.images,
        "residual_as_read": None if d is None else d.residual,
        "residual_inverted": None if d is None else d.residual_inverted,
        "looks_inverted": None if d is None else d.looks_inverted,
    }
