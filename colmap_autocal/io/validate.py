"""Hostile-input checks on a COLMAP model: binary files walked before pycolmap reads them, cameras after.

pycolmap trusts every count in a binary model: ``points2D.reserve(count)`` on a forged
count allocates without bound, and an image name cut by the end of the file makes its
read loop spin forever.  :func:`check_binary_model` therefore walks each binary file's
record structure (COLMAP's little-endian layout, ``reconstruction_io_binary.cc``)
against the file's length, without reading the data into memory (mmap), and refuses
the file before pycolmap sees it.  Text models are parsed line by line by pycolmap and
need no such guard; :func:`text_model_culprit` only names the file a failure came from.
"""

from __future__ import annotations

import mmap
import re
import struct
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import TextIO

import numpy as np
import pycolmap

from colmap_autocal.errors import AutocalError

MODEL_STEMS = ("cameras", "images", "points3D")
# Each file refers only to the ones before it (a rig to its cameras, a frame to its rig, ...).
FILE_ORDER = ("cameras", "rigs", "frames", "images", "points3D")

# Camera sanity: wider than any use of a real camera, narrow enough that K stays invertible
# and the normalization of the later stages stays well conditioned.
MAX_IMAGE_SIDE = 1_000_000  # pixels
MIN_FOCAL_FACTOR = 1e-3  # focal length in units of the larger image side
MAX_FOCAL_FACTOR = 1e4

_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")
_CAMERA_HEAD = struct.Struct("<IiQQ")  # id, model id, width, height
_RIG_HEAD = struct.Struct("<II")  # id, number of sensors
_POINT_TRACK = struct.Struct("<Q")  # the track length, 43 bytes into a point record


def _num_params_by_model() -> dict[int, int]:
    """COLMAP camera model id -> number of parameters, from the installed pycolmap (so they agree)."""
    table = {}
    for model in pycolmap.CameraModelId.__members__.values():
        if model.name != "INVALID":
            table[int(model)] = len(pycolmap.Camera.create_from_model_id(1, model, 1.0, 1, 1).params)
    return table


NUM_PARAMS = _num_params_by_model()


def model_format(folder: Path) -> str | None:
    """"bin" or "txt" as pycolmap chooses (binary when all three .bin files exist), None if neither is complete."""
    for ext in ("bin", "txt"):
        if all((folder / f"{stem}.{ext}").is_file() for stem in MODEL_STEMS):
            return ext
    return None


def missing_model_files(folder: Path) -> str:
    """What keeps ``folder`` from being a model (:func:`model_format` None), in words."""
    entries = [folder / f"{stem}.{ext}" for stem in MODEL_STEMS for ext in ("bin", "txt")]
    odd = [p.name for p in entries if p.exists() and not p.is_file()]
    if odd:  # a folder, a FIFO (reading one would wait forever), a device
        return f"{', '.join(odd)} {'is' if len(odd) == 1 else 'are'} not a regular file"
    found = [p.name for p in entries if p.is_file()]
    if not found:
        return "none of cameras, images, points3D (.bin or .txt)"
    return (f"a model needs cameras, images and points3D, all .bin or all .txt; found only {', '.join(found)}")


class _Walk:
    """A cursor over one binary model file; every read is checked against the file's end."""

    def __init__(self, data: bytes | mmap.mmap, path: Path, noun: str) -> None:
        self.data, self.path, self.noun = data, path, noun
        self.size = len(data)
        self.offset = 0
        self.count = 0
        self.index = 0  # the record being read, for messages

    def fail(self, problem: str) -> AutocalError:
        return AutocalError(f"cannot read a COLMAP model file: {problem}", self.path)

    def need(self, nbytes: int) -> None:
        if self.offset + nbytes > self.size:
            raise self.fail(
                f"the file ends inside {self.noun} {self.index + 1} of {self.count} "
                f"(byte {self.offset} of {self.size}): truncated?"
            )

    def skip(self, nbytes: int) -> None:
        self.need(nbytes)
        self.offset += nbytes

    def unpack(self, layout: struct.Struct) -> tuple:
        self.need(layout.size)
        values = layout.unpack_from(self.data, self.offset)
        self.offset += layout.size
        return values

    def room(self, count: int, record_size: int, what: str, owner: str) -> None:
        """Refuse a nested count whose records (at least ``record_size`` bytes each) cannot fit in the rest."""
        remaining = self.size - self.offset
        if count * record_size > remaining:
            raise self.fail(
                f"{self.noun} {self.index + 1} of {self.count} ({owner}) says {count} {what} "
                f"but only {remaining} bytes remain"
            )

    def repeated(self, count: int, record_size: int, what: str, owner: str) -> None:
        """Skip ``count`` records of exactly ``record_size`` bytes."""
        self.room(count, record_size, what, owner)
        self.offset += count * record_size


def _plural(count: int, noun: str) -> str:
    return f"{count} {noun}" if count == 1 else f"{count} {noun}s"


def _header(walk: _Walk, min_record: int) -> None:
    if walk.size == 0:
        raise walk.fail("the file is empty (it should start with an 8-byte count)")
    if walk.size < _U64.size:
        raise walk.fail(f"the file is {walk.size} bytes, shorter than its 8-byte count")
    (walk.count,) = _U64.unpack_from(walk.data, 0)
    walk.offset = _U64.size
    most = (walk.size - _U64.size) // min_record
    if walk.count > most:
        raise walk.fail(f"header says {_plural(walk.count, walk.noun)} but the file holds at most {most}")


def _camera(walk: _Walk) -> None:
    camera_id, model_id, _, _ = walk.unpack(_CAMERA_HEAD)
    if model_id not in NUM_PARAMS:
        raise walk.fail(f"camera {camera_id} has the unknown camera model id {model_id}")
    walk.skip(8 * NUM_PARAMS[model_id])


def _rig(walk: _Walk) -> None:
    rig_id, num_sensors = walk.unpack(_RIG_HEAD)
    if num_sensors == 0:
        return
    walk.skip(8)  # the reference sensor: type i32, id u32
    # Each further sensor is type i32, id u32, has_pose u8 and, with a pose, 7 f64.
    walk.room(num_sensors - 1, 9, "further sensors", f"id {rig_id}")
    for _ in range(num_sensors - 1):
        walk.skip(8)
        walk.need(1)
        has_pose = walk.data[walk.offset]
        walk.offset += 1
        if has_pose:
            walk.skip(56)


def _frame(walk: _Walk) -> None:
    (frame_id,) = walk.unpack(_U32)
    walk.skip(4 + 56)  # rig id, rig_from_world
    (num_data,) = walk.unpack(_U32)
    walk.repeated(num_data, 16, "data ids", f"id {frame_id}")  # sensor type i32, sensor id u32, data id u64


def _image(walk: _Walk) -> None:
    (image_id,) = walk.unpack(_U32)
    walk.skip(56 + 4)  # cam_from_world, camera id
    end = walk.data.find(b"\0", walk.offset)
    if end < 0:
        raise walk.fail(
            f"the name of image {walk.index + 1} of {walk.count} (id {image_id}) runs to the end of the file: "
            "truncated?"
        )
    walk.offset = end + 1
    (num_points2D,) = walk.unpack(_U64)
    walk.repeated(num_points2D, 24, "points2D", f"id {image_id}")  # x f64, y f64, point3D id u64


def _point(walk: _Walk) -> None:
    (point_id,) = walk.unpack(_U64)
    walk.skip(24 + 3 + 8)  # xyz, rgb, error
    (track_length,) = walk.unpack(_POINT_TRACK)
    walk.repeated(track_length, 8, "track elements", f"id {point_id}")  # image id u32, point2D index u32


# stem -> (noun, the smallest record, the reader of one record)
_LAYOUTS: dict[str, tuple[str, int, Callable[[_Walk], None]]] = {
    "rigs": ("rig", 4 + 4, _rig),
    "cameras": ("camera", 4 + 4 + 8 + 8 + 8 * min(NUM_PARAMS.values()), _camera),
    "frames": ("frame", 4 + 4 + 56 + 4, _frame),
    "images": ("image", 4 + 56 + 4 + 1 + 8, _image),
    "points3D": ("point", 8 + 24 + 3 + 8 + 8, _point),
}


def check_binary_file(data: bytes | mmap.mmap, path: Path, stem: str) -> None:
    """Walk one binary model file (``stem`` of ``_LAYOUTS``); AutocalError naming ``path`` if it cannot be read."""
    noun, min_record, record = _LAYOUTS[stem]
    walk = _Walk(data, path, noun)
    _header(walk, min_record)
    for walk.index in range(walk.count):
        record(walk)
    if walk.offset != walk.size:
        raise walk.fail(
            f"{walk.size - walk.offset} bytes follow its {_plural(walk.count, noun)}: corrupt or not this format"
        )


def _check_binary_path(path: Path, stem: str) -> None:
    try:
        with open(path, "rb") as file:
            size = path.stat().st_size
            if size == 0:  # mmap cannot map an empty file
                check_binary_file(b"", path, stem)
                return
            with mmap.mmap(file.fileno(), 0, access=mmap.ACCESS_READ) as data:
                check_binary_file(data, path, stem)
    except OSError as error:
        raise AutocalError(f"cannot read ({error.strerror or error})", path) from None


# Characters of lines of numbers only: such a line is checked by one regular-expression match
# (a model's points2D lines hold millions of fields); any other is parsed field by field for its message.
_NUMBERS_ONLY = re.compile(r"[-+0-9.eE \t]*")


class _TextWalk:
    """The data lines of one text model file, read as a stream; every problem names the file and the line."""

    def __init__(self, stream: TextIO, path: Path) -> None:
        self.stream, self.path = stream, path
        self.index = 0  # the number of the line last read

    def fail(self, problem: str) -> AutocalError:
        return AutocalError(f"cannot read a COLMAP model file: line {self.index}: {problem}", self.path)

    def _line(self) -> str | None:
        try:
            line = self.stream.readline()
        except UnicodeDecodeError:
            self.index += 1
            raise self.fail("not UTF-8 text") from None
        except OSError as error:
            raise AutocalError(f"cannot read ({error.strerror or error})", self.path) from None
        if not line:
            return None
        self.index += 1
        if not line.endswith("\n") and line.strip():  # COLMAP ends every line with a newline
            raise self.fail("the file ends inside this line (no newline after it): truncated?")
        return line.strip()

    def next_data(self) -> tuple[str, list[str]] | None:
        """The next line that is neither blank nor a comment, and its fields; None at the end."""
        while (line := self._line()) is not None:
            if line and not line.startswith("#"):
                return line, line.split()
        return None

    def next_raw(self) -> tuple[str, list[str]]:
        """The very next line, blank or not (an image's points2D line), and its fields."""
        line = self._line()
        if line is None:
            raise AutocalError(
                f"cannot read a COLMAP model file: the file ends after line {self.index}, before the points2D line "
                "of its last image: truncated?", self.path,
            )
        return line, line.split()

    def numbers(self, fields: list[str], what: str, text: str | None = None) -> None:
        """Every field a finite number (``text``: the fields as one string, when at hand)."""
        if _NUMBERS_ONLY.fullmatch(" ".join(fields) if text is None else text):
            return  # no letter: no NaN, no inf, no word (a malformed number is left to pycolmap)
        try:
            values = np.array(fields, dtype=float)
        except ValueError:
            raise self.fail(f"{what}: expected numbers, got {' '.join(fields)[:80]!r}") from None
        if not np.all(np.isfinite(values)):
            raise self.fail(f"{what}: non-finite value in {' '.join(fields)[:80]!r}")


_NUM_PARAMS_BY_NAME = {
    model.name: NUM_PARAMS[int(model)] for model in pycolmap.CameraModelId.__members__.values() if model.name != "INVALID"
}


def _text_cameras(walk: _TextWalk) -> None:
    count = 0
    while (data := walk.next_data()) is not None:
        _, fields = data
        count += 1
        if len(fields) < 4:
            raise walk.fail(f"expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS..., got {len(fields)} field(s)")
        model = fields[1]
        if model not in _NUM_PARAMS_BY_NAME:
            raise walk.fail(f"unknown camera model {model[:40]!r}")
        expected = 4 + _NUM_PARAMS_BY_NAME[model]
        if len(fields) != expected:
            raise walk.fail(f"a {model} camera has {expected - 4} parameters, this line {len(fields) - 4}")
        walk.numbers([fields[0], *fields[2:]], "camera")
    if count == 0:
        raise AutocalError("cannot read a COLMAP model file: the file holds no cameras", walk.path)


def _text_frames(walk: _TextWalk) -> None:
    while (data := walk.next_data()) is not None:
        _, fields = data
        if len(fields) < 10:
            raise walk.fail(f"expected FRAME_ID RIG_ID QW QX QY QZ TX TY TZ NUM_DATA_IDS DATA_IDS..., got {len(fields)} field(s)")
        walk.numbers(fields[:10], f"frame {fields[0][:20]}")
        if not fields[9].isdigit() or len(fields) != 10 + 3 * int(fields[9]):
            raise walk.fail(f"frame {fields[0][:20]} says {fields[9][:20]} data ids (SENSOR_TYPE SENSOR_ID DATA_ID each) "
                            f"but the line holds {len(fields) - 10} fields after it")


def _text_images(walk: _TextWalk) -> None:
    count = 0
    while (data := walk.next_data()) is not None:
        _, fields = data
        count += 1
        if len(fields) < 10:
            raise walk.fail(f"expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME, got {len(fields)} field(s)")
        walk.numbers(fields[:9], f"image {fields[0][:20]}")
        line, points = walk.next_raw()
        if len(points) % 3:
            raise walk.fail(f"the points2D of image {fields[0][:20]} are X Y POINT3D_ID triples, "
                            f"but the line holds {len(points)} fields")
        walk.numbers(points, f"points2D of image {fields[0][:20]}", line)
    if count == 0:
        raise AutocalError("cannot read a COLMAP model file: the file holds no images", walk.path)


def _text_points(walk: _TextWalk) -> None:
    while (data := walk.next_data()) is not None:
        line, fields = data
        if len(fields) < 8 or (len(fields) - 8) % 2:
            raise walk.fail(f"expected POINT3D_ID X Y Z R G B ERROR and (IMAGE_ID, POINT2D_IDX) pairs, "
                            f"got {len(fields)} field(s)")
        walk.numbers(fields, f"point {fields[0][:20]}", line)


_TEXT_LAYOUTS: dict[str, Callable[[_TextWalk], None]] = {
    "cameras": _text_cameras, "frames": _text_frames, "images": _text_images, "points3D": _text_points,
}


def check_text_model(folder: Path) -> None:
    """Check the fields of each line of a text model's cameras, frames, images and points3D (nothing to do for binary).

    pycolmap stops a malformed text file with a C++ check message, skips a NaN keypoint's
    line and accepts a file cut inside its last line; here each names its line.
    """
    if model_format(folder) != "txt":
        return
    for stem, check in _TEXT_LAYOUTS.items():
        path = folder / f"{stem}.txt"
        if stem not in MODEL_STEMS and not path.is_file():
            continue
        try:
            stream = open(path, encoding="utf-8-sig")  # noqa: SIM115 - closed below, errors named
        except OSError as error:
            raise AutocalError(f"cannot read ({error.strerror or error})", path) from None
        with stream:
            check(_TextWalk(stream, path))


def check_model_files(folder: Path) -> None:
    """Everything checked before pycolmap reads the model folder ``folder`` (binary or text)."""
    ext = model_format(folder)
    present = [stem for stem in ("rigs", "frames") if (folder / f"{stem}.{ext}").is_file()]
    if len(present) == 1:  # pycolmap then fails on a missing id ("unordered_map::at")
        other = "frames" if present == ["rigs"] else "rigs"
        raise AutocalError(
            f"{present[0]}.{ext} is here without {other}.{ext} (COLMAP 3.12 and later write both, older versions neither)",
            folder,
        )
    check_binary_model(folder)
    check_text_model(folder)


def check_binary_model(folder: Path) -> None:
    """Walk every binary file pycolmap would read in ``folder`` (nothing to do for a text model)."""
    if model_format(folder) != "bin":
        return
    for stem in FILE_ORDER:
        path = folder / f"{stem}.bin"
        if stem in MODEL_STEMS or path.is_file():
            _check_binary_path(path, stem)


def text_model_culprit(folder: Path) -> Path | None:
    """The text file of ``folder`` whose addition makes pycolmap fail, or None (also for a binary model).

    Called after a failed read: pycolmap's messages name a C++ source line, not the
    file.  The files are tried in pycolmap's order, each one added to the good ones
    before it, the rest stood in for by empty files.
    """
    if model_format(folder) != "txt":
        return None
    present = [stem for stem in FILE_ORDER if (folder / f"{stem}.txt").is_file()]
    with tempfile.TemporaryDirectory(prefix="colmap-autocal-") as staging:
        for stem in MODEL_STEMS:
            (Path(staging) / f"{stem}.txt").write_text("")
        for stem in present:
            (Path(staging) / f"{stem}.txt").unlink(missing_ok=True)
            (Path(staging) / f"{stem}.txt").symlink_to((folder / f"{stem}.txt").resolve())
            try:
                pycolmap.Reconstruction(staging)
            except Exception:  # any pycolmap failure: this file is the first bad one
                return folder / f"{stem}.txt"
    return None


def cameras_file(source: str | Path | None) -> Path | None:
    """The file holding the cameras of ``source``: cameras.bin/.txt of a model folder, else ``source`` itself."""
    if source is None:
        return None
    source = Path(source)
    if source.is_dir():
        return source / f"cameras.{model_format(source) or 'bin'}"
    return source


def check_camera(camera_id: int, camera: pycolmap.Camera, path: Path | None) -> None:
    """A camera the later stages can use: positive bounded size, finite parameters, sane focal lengths."""
    width, height = int(camera.width), int(camera.height)
    if not (0 < width <= MAX_IMAGE_SIDE and 0 < height <= MAX_IMAGE_SIDE):
        raise AutocalError(
            f"camera {camera_id}: image size {width}x{height} is not usable (each side 1..{MAX_IMAGE_SIDE} pixels)",
            path,
        )
    params = np.asarray(camera.params, float)
    if not np.all(np.isfinite(params)):
        raise AutocalError(f"camera {camera_id}: non-finite parameter in {params.tolist()}", path)
    side = max(width, height)
    low, high = MIN_FOCAL_FACTOR * side, MAX_FOCAL_FACTOR * side
    for focal in params[np.asarray(camera.focal_length_idxs(), dtype=np.int64)]:
        if not low <= focal <= high:
            raise AutocalError(
                f"camera {camera_id}: focal length {focal:.6g} px is not usable for a {width}x{height} image "
                f"(expected {low:.3g} to {high:.3g} px)",
                path,
            )
