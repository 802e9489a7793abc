"""Robot logs: gripper poses base_from_gripper by image name (the DESIGN contract and common formats).

Formats, chosen by the file's extension:

* ``.csv``: header ``image_name,tx,ty,tz,qw,qx,qy,qz``, one row per image, the
  quaternion scalar first as in COLMAP's images.txt.  The columns are found by their
  names, so a log that stores the scalar last says so by its header
  (``...,qx,qy,qz,qw``).  Blank lines and lines starting with ``#`` are ignored.
* ``.tum`` or ``.txt``: a TUM trajectory, rows ``timestamp tx ty tz qx qy qz qw``
  (scalar LAST, as TUM defines it).  Rows carry no image names, so images are
  matched by time: each image's timestamp is taken from ``image_timestamps`` when
  given (CLI: ``--timestamps FILE`` with rows ``image_name,timestamp``), otherwise
  from its name, whose stem (``1305031102.175304.png`` -> ``1305031102.175304``)
  must be a number of seconds (an integer stem of 16 or more digits is read as
  nanoseconds, the ROS convention).  The nearest row within ``max_time_offset``
  seconds is used, without interpolation; images farther from every row get no pose.
* ``.json`` (and ``.yaml``/``.yml`` when PyYAML is importable): either a mapping
  ``{image_name: 4x4}`` or a list of ``{"image_name": ..., "base_from_gripper": 4x4}``.

Files are UTF-8 text (a byte-order mark is dropped) or UTF-16 with its byte-order
mark; anything else is refused naming the first bad byte.  JSON objects with a key
twice are refused rather than silently keeping the last value.

Units are kept as given: the hand-eye translation comes out in the log's units;
translations beyond ``MAX_TRANSLATION`` are refused as corrupt.
Quaternions whose norm is within ``QUATERNION_NORM_TOL`` of 1 are normalized (logs
print 4-6 decimals); farther ones are errors, as they are not rotations.  Matrices
must have the last row (0, 0, 0, 1) and a rotation block within ``ROTATION_TOL`` of
orthonormal with determinant +1; such a block is projected onto SO(3).
"""

from __future__ import annotations

import codecs
import csv
import io
import json
import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from colmap_autocal.errors import AutocalError

logger = logging.getLogger(__name__)

CSV_HEADER = ("image_name", "tx", "ty", "tz", "qw", "qx", "qy", "qz")
QUATERNION_NORM_TOL = 1e-3
ROTATION_TOL = 1e-3
LAST_ROW_TOL = 1e-9
DEFAULT_MAX_TIME_OFFSET = 0.02  # seconds
NANOSECOND_DIGITS = 16
MAX_TRANSLATION = 1e9  # robot units: beyond any workcell in mm, a corrupt or misparsed value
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


def _check_translation(t: np.ndarray, path: Path, where: str) -> None:
    if not np.all(np.abs(t) <= MAX_TRANSLATION):
        raise AutocalError(
            f"{where}: translation {t.tolist()} is beyond {MAX_TRANSLATION:g} robot units (corrupt or misparsed?)",
            path,
        )


def _warn_if_scalar_last(q_wxyz: np.ndarray, path: Path) -> None:
    """Say so when every row looks like a scalar-last quaternion read as scalar-first (see ORDER_HINT_MIN_ROWS)."""
    if len(q_wxyz) >= ORDER_HINT_MIN_ROWS and np.all(q_wxyz[:, 3] >= 0) and np.any(q_wxyz[:, 0] < 0):
        logger.warning(
            "%s: the rows look like scalar-last quaternions (the qz column is never negative, qw is); "
            "if the log stores qx,qy,qz,qw, name the columns so in its header",
            path,
        )


def _rotation_from_quaternion(q_wxyz: np.ndarray, path: Path, where: str) -> np.ndarray:
    """R of a unit quaternion (w, x, y, z); small norm errors are normalized (module doc)."""
    norm = float(np.linalg.norm(q_wxyz))
    if not math.isfinite(norm) or abs(norm - 1.0) > QUATERNION_NORM_TOL:
        raise AutocalError(
            f"{where}: quaternion norm is {norm:.6g}, not 1 (tolerance {QUATERNION_NORM_TOL:g}); "
            "is the column order qw,qx,qy,qz?",
            path,
        )
    w, x, y, z = q_wxyz / norm
    return Rotation.from_quat([x, y, z, w]).as_matrix()


def _check_transform(matrix: object, path: Path, where: str) -> np.ndarray:
    try:
        m = np.asarray(matrix, dtype=float)
    except (TypeError, ValueError, OverflowError):
        raise AutocalError(f"{where}: base_from_gripper is not a 4x4 matrix of numbers", path) from None
    if m.shape != (4, 4):
        raise AutocalError(f"{where}: base_from_gripper has shape {m.shape}, expected 4x4", path)
    if not np.all(np.isfinite(m)):
        raise AutocalError(f"{where}: base_from_gripper holds a non-finite value", path)
    _check_translation(m[:3, 3], path, where)
    if np.max(np.abs(m[3] - [0, 0, 0, 1])) > LAST_ROW_TOL:
        raise AutocalError(f"{where}: the last row of base_from_gripper is {m[3].tolist()}, expected [0, 0, 0, 1]", path)
    r = m[:3, :3]
    error = float(np.max(np.abs(r.T @ r - np.eye(3))))
    if error > ROTATION_TOL or np.linalg.det(r) <= 0:
        raise AutocalError(
            f"{where}: the rotation block is not a rotation (|R^T R - I| = {error:.3g}, det = {np.linalg.det(r):.3g}; "
            f"tolerance {ROTATION_TOL:g})",
            path,
        )
    uu, _, vt = np.linalg.svd(r)
    out = m.copy()
    out[:3, :3] = uu @ vt
    return out


def _pose(t: Sequence[float], q_wxyz: Sequence[float], path: Path, where: str) -> np.ndarray:
    _check_translation(np.asarray(t, float), path, where)
    out = np.eye(4)
    out[:3, :3] = _rotation_from_quaternion(np.asarray(q_wxyz, float), path, where)
    out[:3, 3] = t
    return out


def _parse_floats(fields: Sequence[str], path: Path, where: str) -> np.ndarray:
    try:
        values = np.array([float(f) for f in fields])
    except ValueError:
        raise AutocalError(f"{where}: malformed row, expected numbers but got {list(fields)}", path) from None
    if not np.all(np.isfinite(values)):
        raise AutocalError(f"{where}: malformed row, non-finite value in {list(fields)}", path)
    return values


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
        values = _parse_floats(row[1:], path, w)
        names.append(name)
        poses.append(_pose(values[:3], values[3:], path, w))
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
        poses.append(_check_transform(matrix, path, w))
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


def _read_yaml(path: Path) -> RobotLog:
    try:
        import yaml
    except ImportError:
        raise AutocalError("reading YAML needs PyYAML (pip install pyyaml); or give the log as CSV or JSON", path) from None
    try:
        data = yaml.safe_load(_read_text(path, "robot log"))
    except yaml.YAMLError as error:
        raise AutocalError(f"not valid YAML ({error})", path) from None
    except RecursionError:
        raise AutocalError("not a robot log: YAML nested too deeply", path) from None
    return _read_entries(data, path)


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
        stamp = _parse_floats(row[1:], path, f"line {line}")[0]
        if row[0].strip() in out:
            raise AutocalError(f"line {line}: image '{row[0].strip()}' appears twice", path)
        out[row[0].strip()] = float(stamp)
    return out


def _read_tum(
    path: Path,
    image_names: Sequence[str] | None,
    image_timestamps: Mapping[str, float] | None,
    max_time_offset: float,
) -> RobotLog:
    if image_names is None:
        raise AutocalError("a TUM trajectory is matched to images by time: the model's image names are needed", path)
    stamps, poses, lines = [], [], []
    for line, text in enumerate(_read_text(path, "robot log").splitlines(), start=1):
        text = text.strip()
        if not text or text.startswith("#"):
            continue
        fields = text.replace(",", " ").split()
        w = f"line {line}"
        if len(fields) != 8:
            raise AutocalError(f"{w}: malformed row, {len(fields)} fields instead of 8 (timestamp tx ty tz qx qy qz qw)", path)
        values = _parse_floats(fields, path, w)
        stamps.append(values[0])
        # TUM stores the quaternion scalar last.
        poses.append(_pose(values[1:4], [values[7], values[4], values[5], values[6]], path, w))
        lines.append(line)
    if not stamps:
        raise AutocalError("the trajectory holds no poses", path)
    stamps_arr = np.array(stamps)
    order = np.argsort(stamps_arr, kind="stable")
    sorted_stamps = stamps_arr[order]
    duplicated = np.flatnonzero(np.diff(sorted_stamps) == 0)
    if len(duplicated):
        a, b = order[duplicated[0]], order[duplicated[0] + 1]
        raise AutocalError(f"lines {lines[a]} and {lines[b]} have the same timestamp {stamps_arr[a]}", path)
    names, chosen, where, unnamed = [], [], [], []
    for name in image_names:
        stamp = image_timestamps.get(name) if image_timestamps is not None else timestamp_from_name(name)
        if stamp is None:
            unnamed.append(name)
            continue
        k = int(np.searchsorted(sorted_stamps, stamp))
        near = [c for c in (k - 1, k) if 0 <= c < len(sorted_stamps)]
        best = min(near, key=lambda c: abs(sorted_stamps[c] - stamp))
        if abs(sorted_stamps[best] - stamp) <= max_time_offset:
            names.append(name)
            chosen.append(poses[order[best]])
            where.append(f"line {lines[order[best]]}")
    if unnamed and image_timestamps is None:
        raise AutocalError(
            f"{len(unnamed)} image name(s) such as '{unnamed[0]}' hold no timestamp; give a timestamps file "
            "(image_name,timestamp)",
            path,
        )
    if unnamed:
        logger.warning("%d image(s) such as %s have no timestamp in the mapping", len(unnamed), unnamed[0])
    logger.info("matched %d of %d images to the trajectory within %.3g s", len(names), len(image_names), max_time_offset)
    return _finish(names, chosen, where, path) if names else RobotLog((), np.zeros((0, 4, 4)), (), path)


def read_robot_log(
    path: str | Path,
    *,
    image_names: Sequence[str] | None = None,
    image_timestamps: Mapping[str, float] | None = None,
    max_time_offset: float = DEFAULT_MAX_TIME_OFFSET,
) -> RobotLog:
    """Read a robot log in any of the formats of the module docstring.

    ``image_names`` (the model's) and ``image_timestamps`` are used only to match a
    TUM trajectory by time.
    """
    path = Path(path)
    _check_file(path, "robot log")
    suffix = path.suffix.lower()
    if suffix == ".csv":
        return _read_csv(path)
    if suffix == ".json":
        return _read_json(path)
    if suffix in (".yaml", ".yml"):
        return _read_yaml(path)
    if suffix in (".tum", ".txt"):
        return _read_tum(path, image_names, image_timestamps, max_time_offset)
    raise AutocalError(f"unknown robot log format '{suffix}' (expected .csv, .tum/.txt, .json, .yaml)", path)
