"""Hostile input: one line naming the file and the problem, exit 2; never a traceback, hang or huge allocation.

Models are tiny pycolmap synthetic datasets (6 images, 40 points); the CLI runs in
process except for the forged-header case, whose time and peak memory are measured
in a child process.
"""

from __future__ import annotations

import json
import shutil
import struct
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pycolmap
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from colmap_autocal.errors import AutocalError
from colmap_autocal.handeye.robot_log import read_robot_log, read_timestamps
from colmap_autocal.io.model import read_model

HEADER = "image_name,tx,ty,tz,qw,qx,qy,qz\n"


def _synthetic(num_frames: int = 6) -> pycolmap.Reconstruction:
    options = pycolmap.SyntheticDatasetOptions()
    options.num_rigs, options.num_cameras_per_rig, options.num_frames_per_rig = 1, 1, num_frames
    options.num_points3D = 40
    options.camera_width, options.camera_height = 320, 240
    options.camera_model_id = pycolmap.CameraModelId.PINHOLE
    options.camera_params = [300.0, 300.0, 160.0, 120.0]
    pycolmap.set_random_seed(1)
    return pycolmap.synthesize_dataset(options)


@pytest.fixture(scope="module")
def good_model(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("good") / "sparse"
    folder.mkdir()
    _synthetic().write_binary(str(folder))
    return folder


def _copy(good_model: Path, tmp_path: Path, name: str = "model") -> Path:
    return Path(shutil.copytree(good_model, tmp_path / name))


# ---------------------------------------------------------------- 1. binary headers and structure


def test_a_forged_points_count_fails_fast_and_small_in_a_child_process(good_model, tmp_path, one_line_error):
    model = _copy(good_model, tmp_path)
    data = (model / "points3D.bin").read_bytes()
    (model / "points3D.bin").write_bytes(struct.pack("<Q", 2**62) + data[8:])
    # A wrapper child runs the CLI as its own child, so RUSAGE_CHILDREN sees that process alone; the CLI
    # child times main() itself, as importing numpy, scipy and pycolmap takes seconds on a loaded machine.
    timing = tmp_path / "seconds.txt"
    cli = (
        "import sys, time; from colmap_autocal_cli.main import main; start = time.perf_counter(); "
        f"code = main(sys.argv[1:]); open({str(timing)!r}, 'w').write(str(time.perf_counter() - start)); "
        "sys.exit(code)"
    )
    script = textwrap.dedent(
        f"""
        import resource, subprocess, sys
        done = subprocess.run([sys.executable, "-c", {cli!r}, "upgrade", {str(model)!r}, {str(tmp_path / 'out')!r}],
                              capture_output=True, text=True, timeout=60)
        print(done.returncode, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)
        sys.stderr.write(done.stderr)
        """
    )
    child = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    code, peak_kb = child.stdout.split()
    one_line_error(
        int(code), child.stderr, "points3D.bin", f"header says {2**62} points but the file holds at most"
    )
    assert float(timing.read_text()) < 2.0
    assert int(peak_kb) < 500 * 1024


@pytest.mark.pycolmap_api
@pytest.mark.parametrize("name", ["cameras.bin", "images.bin", "points3D.bin", "rigs.bin", "frames.bin"])
def test_empty_and_truncated_binary_files_are_named(good_model, tmp_path, name, cli, one_line_error):
    model = _copy(good_model, tmp_path)
    data = (model / name).read_bytes()
    (model / name).write_bytes(b"")
    code, _, err = cli("upgrade", model, tmp_path / "out")
    one_line_error(code, err, f"{name}: cannot read a COLMAP model file: the file is empty")
    (model / name).write_bytes(data[: len(data) // 2])
    code, _, err = cli("upgrade", model, tmp_path / "out")
    one_line_error(code, err, f"{name}: cannot read a COLMAP model file")
    assert any(word in err for word in ("truncated", "holds at most", "bytes remain")), err


def test_a_nested_count_and_an_unterminated_name_are_refused(good_model, tmp_path, cli, one_line_error):
    model = _copy(good_model, tmp_path)
    data = bytearray((model / "images.bin").read_bytes())
    name_end = data.index(b"\0", 8 + 64)
    data[name_end + 1 : name_end + 9] = struct.pack("<Q", 2**60)  # the first image's number of points2D
    (model / "images.bin").write_bytes(bytes(data))
    code, _, err = cli("upgrade", model, tmp_path / "out")
    one_line_error(code, err, "images.bin", f"image 1 of 6 (id 1) says {2**60} points2D but only")
    # One image, cut inside its name: pycolmap's name loop would spin forever at the end of the file.
    (model / "images.bin").write_bytes(struct.pack("<Q", 1) + bytes(data[8:name_end]))
    code, _, err = cli("upgrade", model, tmp_path / "out")
    one_line_error(code, err, "images.bin", "runs to the end of the file")


def test_trailing_bytes_and_an_unknown_camera_model(good_model, tmp_path, cli, one_line_error):
    model = _copy(good_model, tmp_path)
    (model / "points3D.bin").write_bytes((model / "points3D.bin").read_bytes() + b"junk")
    code, _, err = cli("upgrade", model, tmp_path / "out")
    one_line_error(code, err, "points3D.bin", "4 bytes follow its 40 points")
    model = _copy(good_model, tmp_path, "model2")
    data = bytearray((model / "cameras.bin").read_bytes())
    data[12:16] = struct.pack("<i", 99)
    (model / "cameras.bin").write_bytes(bytes(data))
    code, _, err = cli("upgrade", model, tmp_path / "out")
    one_line_error(code, err, "cameras.bin", "camera 1 has the unknown camera model id 99")


@pytest.mark.pycolmap_api
def test_a_bad_text_model_names_its_file(tmp_path, cli, one_line_error):
    model = tmp_path / "text"
    model.mkdir()
    _synthetic().write_text(str(model))
    lines = (model / "images.txt").read_text().splitlines()
    first = next(k for k, line in enumerate(lines) if not line.startswith("#"))
    lines[first] = lines[first].replace(" ", " x", 1)
    (model / "images.txt").write_text("\n".join(lines) + "\n")
    code, _, err = cli("upgrade", model, tmp_path / "out")
    one_line_error(code, err, f"images.txt: cannot read a COLMAP model file: line {first + 1}: image 1: expected numbers")


# ---------------------------------------------------------------- 2. cameras


@pytest.mark.parametrize(
    "focal, message",
    [
        (0.0, "focal length 0 px is not usable"),
        (-300.0, "focal length -300 px is not usable"),
        (1e-300, "focal length 1e-300 px is not usable"),
        (float("nan"), "non-finite parameter"),
        (float("inf"), "non-finite parameter"),
    ],
)
@pytest.mark.parametrize("text", [False, True])
def test_a_camera_without_a_usable_focal_length(tmp_path, focal, message, text, cli, one_line_error):
    reconstruction = _synthetic()
    reconstruction.cameras[1].params = [focal, 300.0, 160.0, 120.0]
    model = tmp_path / "model"
    model.mkdir()
    (reconstruction.write_text if text else reconstruction.write_binary)(str(model))
    code, _, err = cli("upgrade", model, tmp_path / "out")
    name = "cameras.txt" if text else "cameras.bin"
    if text and not np.isfinite(focal):  # pycolmap's text reader refuses "nan"/"inf" itself, naming no camera
        one_line_error(code, err, name, "cannot read a COLMAP model")
    else:
        one_line_error(code, err, name, "camera 1", message)


@pytest.mark.parametrize("size", [(0, 0), (-320, 240)])
def test_a_camera_without_a_usable_image_size(tmp_path, size, cli, one_line_error):
    model = tmp_path / "model"
    model.mkdir()
    _synthetic().write_text(str(model))
    text = (model / "cameras.txt").read_text().replace("PINHOLE 320 240", f"PINHOLE {size[0]} {size[1]}")
    (model / "cameras.txt").write_text(text)
    code, _, err = cli("upgrade", model, tmp_path / "out")
    one_line_error(code, err, "cameras.txt")
    assert "camera 1: image size" in err or "cannot read a COLMAP model" in err, err


# ---------------------------------------------------------------- 3. robot logs


def _handeye(cli, model: Path, log: Path, *extra: str) -> tuple[int, str]:
    code, _, err = cli("handeye", model, log, "--max-seconds", "1", *extra)
    return code, err


def _rows(n: int = 6, t: str = "0.1,0.2,{k}", q: str = "1,0,0,0") -> str:
    return "".join(f"image{k}.png,{t.format(k=k)},{q}\n" for k in range(n))


def test_unreadable_logs(good_model, tmp_path, monkeypatch, cli, one_line_error):
    folder = tmp_path / "log.csv"
    folder.mkdir()
    code, err = _handeye(cli, good_model, folder)
    one_line_error(code, err, "log.csv: is a folder, not a robot log")
    fifo = tmp_path / "fifo.csv"
    import os

    os.mkfifo(fifo)
    code, err = _handeye(cli, good_model, fifo)
    one_line_error(code, err, "fifo.csv: not a regular file")
    log = tmp_path / "locked.csv"
    log.write_text(HEADER + _rows())
    real_open = Path.open

    def locked(self, *args, **kwargs):
        if self.name == "locked.csv":
            raise PermissionError(13, "Permission denied", str(self))
        return real_open(self, *args, **kwargs)

    monkeypatch.setattr(Path, "open", locked)
    code, err = _handeye(cli, good_model, log)
    one_line_error(code, err, "locked.csv: cannot read (Permission denied)")


def test_a_binary_timestamps_file(good_model, tmp_path, cli, one_line_error):
    tum = tmp_path / "traj.tum"
    tum.write_text("100.0 0 0 0 0 0 0 1\n")
    stamps = tmp_path / "stamps.csv"
    stamps.write_bytes(b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR")
    code, err = _handeye(cli, good_model, tum, "--timestamps", str(stamps))
    one_line_error(code, err, "stamps.csv: not UTF-8 text (byte 0x89 at offset 0)")
    stamps.write_bytes(b"a.png,1.0\n\x00\x00\x00")
    with pytest.raises(AutocalError, match="NUL character at offset 10"):
        read_timestamps(stamps)


def test_deep_and_duplicated_json(good_model, tmp_path, cli, one_line_error):
    log = tmp_path / "log.json"
    log.write_text("[" * 100_000 + "]" * 100_000)
    code, err = _handeye(cli, good_model, log)
    one_line_error(code, err, "log.json", "nested too deeply")
    eye = np.eye(4).tolist()
    log.write_text('{"a.png": %s, "b.png": %s, "a.png": %s}' % (json.dumps(eye), json.dumps(eye), json.dumps(eye)))
    code, err = _handeye(cli, good_model, log)
    one_line_error(code, err, "log.json", "the key 'a.png' appears twice")


def test_encodings(good_model, tmp_path, cli, one_line_error):
    body = HEADER + _rows()
    log = tmp_path / "log.csv"
    log.write_bytes(b"\xef\xbb\xbf" + body.encode())
    assert len(read_robot_log(log)) == 6  # a BOM (Excel's UTF-8 CSV) is dropped
    log.write_bytes(body.encode("utf-16"))
    assert len(read_robot_log(log)) == 6
    log.write_bytes((HEADER + "caf\u00e9.png,0,0,0,1,0,0,0\n").encode("latin-1"))
    code, err = _handeye(cli, good_model, log)
    one_line_error(code, err, "log.csv: not UTF-8 text (byte 0xe9 at offset 35)")


@pytest.mark.parametrize(
    "t, message",
    [("1e300,0,0", "is beyond 1e+09 robot units"), ("inf,0,0", "non-finite"), ("0,nan,0", "non-finite")],
)
def test_absurd_translations(good_model, tmp_path, t, message, cli, one_line_error):
    log = tmp_path / "log.csv"
    log.write_text(HEADER + _rows(t=t))
    code, err = _handeye(cli, good_model, log)
    one_line_error(code, err, "log.csv: line 2", message)
    matrix = np.eye(4)
    matrix[0, 3] = 1e300
    json_log = tmp_path / "log.json"
    json_log.write_text(json.dumps({"a.png": matrix.tolist()}))
    code, err = _handeye(cli, good_model, json_log)
    one_line_error(code, err, "log.json: entry 'a.png'", "beyond 1e+09")


def test_quaternions_far_from_unit_and_scalar_last(good_model, tmp_path, caplog, cli, one_line_error):
    log = tmp_path / "log.csv"
    log.write_text(HEADER + _rows(q="2,0,0,0"))
    code, err = _handeye(cli, good_model, log)
    one_line_error(code, err, "log.csv: line 2: quaternion norm is 2")
    # Scalar-last rows under a scalar-first header: the last column is never negative, qw is.
    rng = np.random.default_rng(0)
    q = rng.normal(size=(10, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 3] < 0] *= -1
    q[0, 0] = -abs(q[0, 0])
    rows = "".join(f"im{k}.png,0,0,{k},{','.join(f'{v:.17g}' for v in q[k])}\n" for k in range(10))
    log.write_text(HEADER + rows)
    read_robot_log(log)
    assert "look like scalar-last quaternions" in caplog.text
    # Saying so in the header reads them right, without the warning.
    caplog.clear()
    log.write_text("image_name,tx,ty,tz,qx,qy,qz,qw\n" + rows)
    got = read_robot_log(log)
    assert "scalar-last" not in caplog.text
    np.testing.assert_allclose(got.base_from_gripper[1][:3, :3], _rotation_xyzw(q[1]), atol=1e-12)


def _rotation_xyzw(q: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_quat(q).as_matrix()


# ---------------------------------------------------------------- 4. intrinsics bounds


@pytest.mark.parametrize(
    "argv, fragments",
    [
        (["--focal-range", "3000", "100"], ["--focal-range"]),
        (["--focal-range", "100", "1e300"], ["--focal-range", "fx range"]),
        (["--focal-range", "nan", "100"], ["--focal-range"]),
        (["--focal-range", "1e-300x", "10x"], ["--focal-range", "focal factors"]),
        (["--skew-max", "1e9"], ["--skew-max", "exceeds 1"]),
        (["--skew-max", "-1"], ["--skew-max"]),
    ],
)
def test_impossible_bounds_fail_before_reading_the_model(tmp_path, argv, fragments, cli, one_line_error):
    code, _, err = cli("upgrade", tmp_path / "no_model_needed", tmp_path / "out", *argv)
    one_line_error(code, err, *fragments)


def test_principal_point_ranges_outside_the_image():
    from colmap_autocal.stratified.intrinsics import IntrinsicsBounds

    with pytest.raises(AutocalError, match=r"--principal-point-range.*cx range \(0, 1000\) px leaves the image"):
        IntrinsicsBounds(cx=(0, 1000)).resolved((320, 240))
    with pytest.raises(AutocalError, match=r"--principal-point-range.*cy range \(-50, -10\)"):
        IntrinsicsBounds(cy=(-50, -10)).resolved((320, 240))
    with pytest.raises(AutocalError, match=r"--principal-point-range.*inverted"):
        IntrinsicsBounds(cx=(200, 100))
    with pytest.raises(AutocalError, match=r"--focal-range.*fx range \(1e\+06, 1e\+06\) px leaves"):
        IntrinsicsBounds(fx=(1e6, 1e6)).resolved((320, 240))


# ---------------------------------------------------------------- 5. fuzz

MODEL_FILES = ("cameras.bin", "images.bin", "points3D.bin")


@st.composite
def mutations(draw):
    name = draw(st.sampled_from(MODEL_FILES))
    kind = draw(st.sampled_from(("truncate", "flip", "count")))
    return name, kind, draw(st.floats(0.0, 1.0)), draw(st.integers(0, 7)), draw(st.integers(0, 2**64 - 1))


def _mutated(data: bytes, kind: str, where: float, bit: int, value: int) -> bytes:
    at = min(int(where * len(data)), len(data) - 1)
    if kind == "truncate" or len(data) < 8:
        return data[: max(at, 0)]
    out = bytearray(data)
    if kind == "flip":
        out[at] ^= 1 << bit
    else:  # a random 8-byte count written at a random place (the header itself when at is 0)
        at = min(at, len(data) - 8)
        out[at : at + 8] = struct.pack("<Q", value)
    return bytes(out)


@pytest.mark.pycolmap_api
@settings(max_examples=300, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(changes=st.lists(mutations(), min_size=1, max_size=3))
def test_fuzzed_binary_models_read_or_fail_cleanly(good_model, tmp_path, changes):
    model = tmp_path / "fuzz"
    shutil.rmtree(model, ignore_errors=True)
    shutil.copytree(good_model, model)
    for name, kind, where, bit, value in changes:
        (model / name).write_bytes(_mutated((model / name).read_bytes(), kind, where, bit, value))
    start = time.perf_counter()
    try:
        read_model(model)
    except AutocalError as error:
        assert "\n" not in str(error)
    assert time.perf_counter() - start < 2.0


@settings(max_examples=300, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    text=st.lists(st.sampled_from(list("0123456789.,-+eE naix#\n\r\t{}[]\":qwtz_") + ["png", "1e300", "\ufeff"]))
    .map("".join),
    suffix=st.sampled_from((".csv", ".json", ".tum")),
    header=st.booleans(),
)
@example(text='"\n', suffix=".csv", header=False)  # a quoted newline in the header once reached the message
def test_fuzzed_robot_logs_read_or_fail_cleanly(tmp_path, text, suffix, header):
    log = tmp_path / f"log{suffix}"
    log.write_text((HEADER if header and suffix == ".csv" else "") + text)
    stamps = tmp_path / "stamps.csv"
    stamps.write_text(text)
    for read in (
        lambda: read_robot_log(log, image_names=("1.0.png", "2.png", "x.png")),
        lambda: read_timestamps(stamps),
    ):
        try:
            read()
        except AutocalError as error:
            assert "\n" not in str(error)
