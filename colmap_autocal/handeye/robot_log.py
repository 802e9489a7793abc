"""Robot logs: gripper poses base_from_gripper by image name (the contract of docs/design.md 3.4 and common formats).

Formats, chosen by the file's extension:

* ``.csv``: header ``image_name,tx,ty,tz,qw,qx,qy,qz``, one row per image, the
  quaternion scalar first as in COLMAP's images.txt.  The columns are found by their
  names, so a log that stores the scalar last says so by its header
  (``...,qx,qy,qz,qw``).  Blank lines and lines starting with ``#`` are ignored.
* ``.tum`` or ``.txt``: a TUM trajectory, rows ``timestamp tx ty tz qx qy qz qw``
  (scalar LAST, as TUM defines it).
* a ROS bag (``.bag``, a ROS 2 bag folder, ``.db3``/``.mcap``): poses from a PoseStamped
  topic or the /tf chain between two frames (rosbag_log.py, ``bag=BagTopics(...)``).
* ``.json`` or ``.yaml``/``.yml``: either a mapping ``{image_name: 4x4}`` or a list of
  ``{"image_name": ..., "base_from_gripper": 4x4}``; YAML may also be the sample file
  of easy_handeye or MoveIt Calibration (calibration_samples.py), which names no
  images: sample k is the k-th of the given ``image_names`` in name order (the
  capture order of names like frame_0001.png), and the counts must agree.

Trajectories (TUM, bags) carry no image names, so images are matched by time: each
image's timestamp is taken from ``image_timestamps`` when given (CLI: ``--timestamps
FILE`` with rows ``image_name,timestamp``), otherwise from its name, whose stem
(``1305031102.175304.png`` -> ``1305031102.175304``) must be a number of seconds (an
integer stem of 16 or more digits is read as nanoseconds, the ROS convention), plus
``time_offset`` (time_offset.py estimates it).  Between two rows both within
``max_time_offset`` seconds the pose is interpolated (SLERP, trajectory.py), else the
nearest row within ``max_time_offset`` is used; images farther from every row get no pose.

Files are UTF-8 text (a byte-order mark is dropped) or UTF-16 with its byte-order
mark; anything else is refused naming the first bad byte.  JSON objects and YAML
mappings with a key twice are refused rather than silently keeping the last value.
Pose values are checked as log_values.py says; units are kept as given: the hand-eye
translation comes out in the log's units.  ``invert``: the log holds gripper_from_base.
"""

from __future__ import annotations

import codecs
import csv
import io
import json
import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from colmap_autocal.errors import AutocalError
from colmap_autocal.handeye.calibration_samples import load_yaml, sample_poses
from colmap_autocal.handeye.log_values import check_transform, parse_floats, pose
from colmap_autocal.handeye.rosbag_log import BagTopics, is_bag, read_bag_trajectory
from colmap_autocal.handeye.trajectory import Trajectory, inverted, poses_at, sorted_trajectory

logger = logging.getLogger(__name__)

CSV_HEADER = ("image_name", "tx", "ty", "tz", "qw", "qx", "qy", "qz")
DEFAULT_MAX_TIME_OFFSET = 0.02  # seconds
TRAJECTORY_SUFFIXES = (".tum", ".txt")
NANOSECOND_DIGITS = 16
MAX_TEXT_BYTES = 512 * 2**20  # a log this large is not a robot log; refuse before reading it into memory
# A scalar-last log read as scalar-first: the column read as qz is never negative (the writer's
# sign convention for its scalar) while the one read as qw is.  Below this many rows, chance.
ORDER_HINT_MIN_ROWS = 8


@dataclass(frozen=True)
class RobotLog:
    """Gripper poses by image name, in the order of the file."""

    image_names: tuple[str, ...]
    base_from_gripper: np.ndarray  # (n, 4, 4), robot units
    where: tuple[str, ...]  # "line 7" or "entry 'img.png'": for error messages
    source: Path | None = None

    def __len__(self) -> int:
        return len(self.image_names)


def _check_file(path: Path, what: str) -> None:
    """A regular file: a folder or a FIFO (whose open would block) is refused before opening it."""
    if not path.exists():
        raise AutocalError(f"no such {what}", path)
    if path.is_dir():
        raise AutocalError(f"is a folder, not a {what}", path)
    if not path.is_file():
        raise AutocalError(f"not a regular file (a pipe or device?), expected a {what}", path)


def _decode(data: bytes, path: Path) -> str:
    """UTF-8 (BOM dropped) or BOM-marked UTF-16 text; AutocalError naming the first undecodable byte."""
    if data[:2] in (codecs.BOM_UTF16_LE, codecs.BOM_UTF16_BE):
        encoding, start = "utf-16", 0  # the codec reads and drops the BOM itself
    else:
        encoding, start = "utf-8", len(codecs.BOM_UTF8) if data.startswith(codecs.BOM_UTF8) else 0
    try:
        text = data[start:].decode(encoding)
    except UnicodeDecodeError as error:
        offset = start + error.start
        raise AutocalError(f"not {encoding.upper()} text (byte 0x{data[offset]:02x} at offset {offset})", path) from None
    if "\0" in text:
        raise AutocalError(f"holds a NUL character at offset {text.index(chr(0))}: a binary file, not text", path)
    return text


def _read_text(path: Path, what: str) -> str:
    """The whole text of a log file, every failure an AutocalError naming it."""
    _check_file(path, what)
    try:
        size = path.stat().st_size
        if size > MAX_TEXT_BYTES:
            raise AutocalError(f"is {size} bytes; a {what} over {MAX_TEXT_BYTES // 2**20} MiB is refused", path)
        with path.open("rb") as handle:
            data = handle.read(MAX_TEXT_BYTES + 1)
    except OSError as error:
        raise AutocalError(f"cannot read ({error.strerror or error})", path) from None
    return _decode(data, path)


def _csv_rows(text: str, path: Path) -> list[tuple[int, list[str]]]:
    """(line number, fields) of the non-blank, non-comment rows."""
    try:
        return [
            (n, row)
            for n, row in enumerate(csv.reader(io.StringIO(text, newline="")), start=1)
            if row and not row[0].lstrip().startswith("#")
        ]
    except csv.Error as error:
        raise AutocalError(f"not a valid CSV file ({error})", path) from None




def _warn_if_scalar_last(q_wxyz: np.ndarray, path: Path) -> None:
    """Say so when every row looks like a scalar-last quaternion read as scalar-first (see ORDER_HINT_MIN_ROWS)."""
    if len(q_wxyz) >= ORDER_HINT_MIN_ROWS and np.all(q_wxyz[:, 3] >= 0) and np.any(q_wxyz[:, 0] < 0):
        logger.warning(
            "%s: the rows look like scalar-last quaternions (the qz column is never negative, qw is); "
            "if the log stores qx,qy,qz,qw, name the columns so in its header",
            path,
        )










def _finish(names: list[str], poses: list[np.ndarray], where: list[str], path: Path) -> RobotLog:
    seen: dict[str, str] = {}
    for name, w in zip(names, where):
        if name in seen:
            raise AutocalError(f"image '{name}' appears twice ({seen[name]} and {w})", path)
        seen[name] = w
    if not names:
        raise AutocalError("the robot log holds no poses", path)
    return RobotLog(tuple(names), np.array(poses).reshape(-1, 4, 4), tuple(where), path)


def _read_csv(path: Path) -> RobotLog:
    names, poses, where, quaternions = [], [], [], []
    rows = _csv_rows(_read_text(path, "robot log"), path)
    if not rows:
        raise AutocalError("the robot log is empty", path)
    line, header = rows[0]
    columns = [f.strip() for f in header]
    if sorted(columns) != sorted(CSV_HEADER):
        raise AutocalError(
            f"line {line}: expected the header {','.join(CSV_HEADER)} (columns in any order), got {','.join(header)!r}",
            path,
        )
    # CSV_HEADER order: image_name, tx, ty, tz, qw, qx, qy, qz.
    order = [columns.index(name) for name in CSV_HEADER]
    for line, row in rows[1:]:
        w = f"line {line}"
        if len(row) != len(CSV_HEADER):
            raise AutocalError(f"{w}: malformed row, {len(row)} fields instead of {len(CSV_HEADER)}", path)
        row = [row[k] for k in order]
        name = row[0].strip()
        if not name:
            raise AutocalError(f"{w}: malformed row, empty image_name", path)
        values = parse_floats(row[1:], path, w)
        names.append(name)
        poses.append(pose(values[:3], values[3:], path, w))
        where.append(w)
        quaternions.append(values[3:])
    if columns.index("qw") < columns.index("qz"):  # a header saying scalar last needs no hint
        _warn_if_scalar_last(np.array(quaternions).reshape(-1, 4), path)
    return _finish(names, poses, where, path)


def _read_entries(data: object, path: Path) -> RobotLog:
    names, poses, where = [], [], []
    if isinstance(data, Mapping):
        items = [(str(k), v, f"entry '{k}'") for k, v in data.items()]
    elif isinstance(data, list):
        items = []
        for n, entry in enumerate(data):
            if not isinstance(entry, Mapping) or "image_name" not in entry or "base_from_gripper" not in entry:
                raise AutocalError(f"entry {n}: expected an object with image_name and base_from_gripper", path)
            items.append((str(entry["image_name"]), entry["base_from_gripper"], f"entry {n} ('{entry['image_name']}')"))
    else:
        raise AutocalError("expected a mapping image_name -> 4x4 matrix or a list of {image_name, base_from_gripper}", path)
    for name, matrix, w in items:
        names.append(name)
        poses.append(check_transform(matrix, path, w))
        where.append(w)
    return _finish(names, poses, where, path)


def _unique_keys(path: Path):
    """A JSON object hook refusing a key given twice (json keeps the last one silently)."""

    def hook(pairs: list[tuple[str, object]]) -> dict:
        out: dict = {}
        for key, value in pairs:
            if key in out:
                raise AutocalError(f"the key '{key}' appears twice in one JSON object", path)
            out[key] = value
        return out

    return hook


def _read_json(path: Path) -> RobotLog:
    text = _read_text(path, "robot log")
    try:
        data = json.loads(text, object_pairs_hook=_unique_keys(path))
    except json.JSONDecodeError as error:
        raise AutocalError(f"line {error.lineno}: not valid JSON ({error.msg})", path) from None
    except ValueError as error:  # e.g. an integer beyond Python's digit limit
        raise AutocalError(f"not valid JSON ({error})", path) from None
    except RecursionError:
        raise AutocalError("not a robot log: JSON nested too deeply", path) from None
    return _read_entries(data, path)


def _read_yaml(path: Path, image_names: Sequence[str] | None) -> RobotLog:
    data = load_yaml(_read_text(path, "robot log"), path)
    samples = sample_poses(data, path)
    if samples is None:
        return _read_entries(data, path)
    return _name_samples(samples, image_names, path)


def _name_samples(samples: list[tuple[str, np.ndarray]], image_names: Sequence[str] | None, path: Path) -> RobotLog:
    """Sample k is the k-th image in name order (the file has no names): the counts must agree."""
    if image_names is None:
        raise AutocalError("the samples carry no image names: sample k is the k-th image, the image names are needed", path)
    ordered = sorted(image_names)
    if len(ordered) != len(samples):
        raise AutocalError(
            f"{len(samples)} samples but {len(ordered)} images: sample k is the k-th image in name order, so the "
            "counts must agree (or give a CSV log with image names)",
            path,
        )
    logger.info("%s: sample k taken as image k in name order (%s first)", path, ordered[0])
    return _finish(ordered, [m for _, m in samples], [f"{w} ('{n}')" for (w, _), n in zip(samples, ordered)], path)


def timestamp_from_name(name: str) -> float | None:
    """The timestamp in seconds encoded in an image name's stem, or None (module doc)."""
    stem = Path(name).name
    suffix = Path(stem).suffix
    if suffix and not suffix[1:].isdigit():
        stem = stem[: -len(suffix)]
    try:
        value = float(stem)
    except ValueError:
        return None
    digits = stem.lstrip("-")
    if digits.isdigit() and len(digits) >= NANOSECOND_DIGITS:
        return int(digits) * 1e-9
    return value if math.isfinite(value) else None


def read_timestamps(path: str | Path) -> dict[str, float]:
    """A CSV ``image_name,timestamp`` (seconds), header optional."""
    path = Path(path)
    out: dict[str, float] = {}
    for line, row in _csv_rows(_read_text(path, "timestamps file"), path):
        if line == 1 and row[0].strip() == "image_name":
            continue
        if len(row) != 2:
            raise AutocalError(f"line {line}: malformed row, expected image_name,timestamp", path)
        stamp = parse_floats(row[1:], path, f"line {line}")[0]
        if row[0].strip() in out:
            raise AutocalError(f"line {line}: image '{row[0].strip()}' appears twice", path)
        out[row[0].strip()] = float(stamp)
    return out


def read_tum_trajectory(path: Path) -> Trajectory:
    """The rows of a TUM file ``timestamp tx ty tz qx qy qz qw`` in time order."""
    stamps, poses, where = [], [], []
    for line, text in enumerate(_read_text(path, "robot log").splitlines(), start=1):
        text = text.strip()
        if not text or text.startswith("#"):
            continue
        fields = text.replace(",", " ").split()
        w = f"line {line}"
        if len(fields) != 8:
            raise AutocalError(f"{w}: malformed row, {len(fields)} fields instead of 8 (timestamp tx ty tz qx qy qz qw)", path)
        values = parse_floats(fields, path, w)
        stamps.append(values[0])
        # TUM stores the quaternion scalar last.
        poses.append(pose(values[1:4], [values[7], values[4], values[5], values[6]], path, w))
        where.append(w)
    return sorted_trajectory(np.array(stamps), np.array(poses).reshape(-1, 4, 4), where, path)


def image_stamps(
    image_names: Sequence[str], image_timestamps: Mapping[str, float] | None, source: Path | None
) -> dict[str, float]:
    """Each image's timestamp: from the mapping when given, else from its name (module doc)."""
    stamps = {}
    unnamed = []
    for name in image_names:
        stamp = image_timestamps.get(name) if image_timestamps is not None else timestamp_from_name(name)
        if stamp is None:
            unnamed.append(name)
        else:
            stamps[name] = float(stamp)
    if unnamed and image_timestamps is None:
        raise AutocalError(
            f"{len(unnamed)} image name(s) such as '{unnamed[0]}' hold no timestamp; give a timestamps file "
            "(image_name,timestamp)",
            source,
        )
    if unnamed:
        logger.warning("%d image(s) such as %s have no timestamp in the mapping", len(unnamed), unnamed[0])
    return stamps


def log_from_trajectory(
    trajectory: Trajectory,
    stamps: Mapping[str, float],
    *,
    max_time_offset: float = DEFAULT_MAX_TIME_OFFSET,
    time_offset: float = 0.0,
) -> RobotLog:
    """The pose of each image at its timestamp + ``time_offset`` on the log's clock (module doc)."""
    names = list(stamps)
    times = np.array([stamps[n] for n in names], float) + time_offset
    poses, valid, nearest = poses_at(trajectory, times, max_time_offset)
    keep = np.flatnonzero(valid)
    logger.info(
        "matched %d of %d images to the trajectory within %.3g s (time offset %.4g s)",
        len(keep), len(names), max_time_offset, time_offset,
    )
    if not len(keep):
        return RobotLog((), np.zeros((0, 4, 4)), (), trajectory.source)
    where = [trajectory.where[nearest[k]] for k in keep]
    return _finish([names[k] for k in keep], list(poses[keep]), where, trajectory.source)


def read_trajectory(path: str | Path, bag: BagTopics | None = None) -> Trajectory | None:
    """The timed trajectory of a TUM file or a ROS bag; None for the formats keyed by image name."""
    path = Path(path)
    if is_bag(path):
        return read_bag_trajectory(path, bag or BagTopics())
    _check_file(path, "robot log")
    return read_tum_trajectory(path) if path.suffix.lower() in TRAJECTORY_SUFFIXES else None


def read_robot_log(
    path: str | Path,
    *,
    image_names: Sequence[str] | None = None,
    image_timestamps: Mapping[str, float] | None = None,
    max_time_offset: float = DEFAULT_MAX_TIME_OFFSET,
    time_offset: float = 0.0,
    invert: bool = False,
    bag: BagTopics | None = None,
) -> RobotLog:
    """Read a robot log in any of the formats of the module docstring.

    ``image_names`` (the model's) are needed to match a trajectory (TUM, bag) by time,
    with ``image_timestamps``, ``max_time_offset`` and ``time_offset`` (seconds added
    to an image's time to get the log's), and to name the samples of a file without
    names.  ``invert``: the log holds gripper_from_base.
    """
    path = Path(path)
    trajectory = read_trajectory(path, bag)
    if trajectory is not None:
        if image_names is None:
            raise AutocalError("a trajectory is matched to images by time: the model's image names are needed", path)
        if invert:
            trajectory = inverted(trajectory)
        stamps = image_stamps(image_names, image_timestamps, path)
        return log_from_trajectory(trajectory, stamps, max_time_offset=max_time_offset, time_offset=time_offset)
    log = _read_named(path, image_names)
    return replace(log, base_from_gripper=np.linalg.inv(log.base_from_gripper)) if invert else log


def _read_named(path: Path, image_names: Sequence[str] | None) -> RobotLog:
    suffix = path.suffix.lower()
    if suffix == ".csv":
        return _read_csv(path)
    if suffix == ".json":
        return _read_json(path)
    if suffix in (".yaml", ".yml"):
        return _read_yaml(path, image_names)
    raise AutocalError(
        f"unknown robot log format '{suffix}' (expected .csv, .tum/.txt, .json, .yaml, a ROS .bag or ROS 2 bag folder)",
        path,
    )
