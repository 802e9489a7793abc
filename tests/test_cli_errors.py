"""How each command ends on bad input, a bad environment, a bug or a signal: one line, the documented exit code.

Found by running every command on hostile inputs as a new user would (docs/design.md 3.2
and 4).  Models are pycolmap's tiny synthetic datasets; the CLI runs in process except
where a file descriptor or a signal is what is tested.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pycolmap
import pytest
from scipy.spatial.transform import Rotation

import colmap_autocal
from colmap_autocal.errors import AutocalError
from colmap_autocal.io.files import signals_deferred
from colmap_autocal.pipeline import colmap as sfm
from colmap_autocal.pipeline import scene as scene_module
from colmap_autocal_cli import upgrade as upgrade_cli

ROOT = Path(__file__).resolve().parents[1]
CHILD_ENV = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), str(ROOT / "cli"), os.environ.get("PYTHONPATH", "")])}
CLI = [sys.executable, "-c", "import sys; from colmap_autocal_cli.main import main; sys.exit(main())"]


def _synthetic(num_frames: int = 6, points: int = 40) -> pycolmap.Reconstruction:
    options = pycolmap.SyntheticDatasetOptions()
    options.num_rigs, options.num_cameras_per_rig, options.num_frames_per_rig = 1, 1, num_frames
    options.num_points3D = points
    options.camera_width, options.camera_height = 320, 240
    options.camera_model_id = pycolmap.CameraModelId.PINHOLE
    options.camera_params = [300.0, 300.0, 160.0, 120.0]
    pycolmap.set_random_seed(1)
    return pycolmap.synthesize_dataset(options)


def _model(folder: Path, text: bool = False, reconstruction: pycolmap.Reconstruction | None = None) -> Path:
    folder.mkdir(parents=True)
    reconstruction = reconstruction or _synthetic()
    (reconstruction.write_text if text else reconstruction.write_binary)(str(folder))
    return folder


def _tree(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


# ---------------------------------------------------------------- signals, environment errors, bugs


def _handeye_scene(tmp_path: Path) -> tuple[Path, Path]:
    from test_handeye_cli import _write_scene  # the hand-eye CLI tests' small ball scene

    _, model, log = _write_scene(tmp_path, noise=2e-3)  # noisy: the paper's search runs for many seconds
    return model, log


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGHUP])
def test_a_stop_signal_mid_search_ends_in_one_line_with_nothing_left(tmp_path, signum):
    model, log = _handeye_scene(tmp_path)
    report = tmp_path / "out" / "handeye.json"
    child = subprocess.Popen(
        [*CLI, "handeye", str(model), str(log), "--report", str(report), "--max-seconds", "120", "--workers", "2"],
        env=CHILD_ENV, stderr=subprocess.PIPE, text=True, start_new_session=True,
    )
    try:
        lines = []
        for line in child.stderr:  # the search announces itself when it starts
            lines.append(line)
            if line.startswith("hand-eye search (the paper's)"):
                break
        time.sleep(1.0)  # well into the search: its worker processes are running
        workers = subprocess.run(["pgrep", "-g", str(child.pid)], capture_output=True, text=True).stdout.split()
        assert len(workers) >= 2, lines  # the CLI and its workers
        child.send_signal(signum)  # to the CLI alone, as `kill PID` does
        rest = child.stderr.read()
        code = child.wait(timeout=60)
    finally:
        if child.poll() is None:
            os.killpg(child.pid, signal.SIGKILL)
    assert code == 128 + signum, rest
    assert rest.strip().splitlines() == [f"colmap-autocal handeye: stopped by {signal.Signals(signum).name}"], rest
    deadline = time.monotonic() + 10
    while subprocess.run(["pgrep", "-g", str(child.pid)], capture_output=True).returncode == 0:
        assert time.monotonic() < deadline, "worker processes outlived the CLI"
        time.sleep(0.2)
    assert not report.parent.exists() or not list(report.parent.iterdir())  # no report, no temporary file


def test_os_errors_and_bugs_end_in_one_line(tmp_path, monkeypatch, cli):
    model = _model(tmp_path / "model")

    def denied(args):
        raise PermissionError(13, "Permission denied", str(model / "cameras.bin"))

    monkeypatch.setattr(upgrade_cli, "_upgrade", denied)
    code, _, err = cli("upgrade", model, tmp_path / "out")
    assert code == 2 and err.splitlines() == [f"colmap-autocal upgrade: error: {model / 'cameras.bin'}: Permission denied"]

    def bug(args):
        raise TypeError("unsupported operand\ntype(s)")

    monkeypatch.setattr(upgrade_cli, "_upgrade", bug)
    code, _, err = cli("upgrade", model, tmp_path / "out")
    assert code == 4 and len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert "internal error (TypeError: unsupported operand type(s))" in err
    code, _, err = cli("-v", "upgrade", model, tmp_path / "out")
    assert code == 4 and "Traceback" in err and err.splitlines()[-1].startswith("colmap-autocal upgrade: internal error")


def _as_user_without_root_powers() -> list[str]:
    """A prefix that runs a command without root's power to ignore file permissions (skip when there is none)."""
    if os.geteuid() != 0:
        return []
    if shutil.which("setpriv") is None:
        pytest.skip("running as root without setpriv: permissions cannot be tested")
    return ["setpriv", "--bounding-set=-dac_override,-dac_read_search"]


def test_a_model_folder_that_cannot_be_entered(tmp_path):
    model = _model(tmp_path / "model")
    model.chmod(0o600)  # listable by its owner, but no file in it can be opened
    try:
        done = subprocess.run([*_as_user_without_root_powers(), *CLI, "upgrade", str(model), str(tmp_path / "out")],
                              env=CHILD_ENV, capture_output=True, text=True, timeout=120)
    finally:
        model.chmod(0o755)
    assert done.returncode == 2, done.stderr
    assert done.stderr.splitlines() == [f"colmap-autocal upgrade: error: {model}/cameras.bin: Permission denied"]
    assert not (tmp_path / "out").exists()


def test_a_scene_whose_results_cannot_be_written_is_refused_before_the_work(model_scene):
    scene, names = model_scene(6)
    (scene / "autocal").mkdir()
    (scene / "autocal").chmod(0o555)
    try:
        done = subprocess.run([*_as_user_without_root_powers(), *CLI, "run", str(scene)], env=CHILD_ENV,
                              capture_output=True, text=True, timeout=120)
        (scene / "autocal").chmod(0o755)
        (scene / "images" / names[0]).chmod(0)
        unreadable = subprocess.run([*_as_user_without_root_powers(), *CLI, "run", str(scene)], env=CHILD_ENV,
                                    capture_output=True, text=True, timeout=120)
    finally:
        (scene / "autocal").chmod(0o755)
        (scene / "images" / names[0]).chmod(0o644)
    assert done.returncode == 2, done.stderr
    assert done.stderr.splitlines() == [f"colmap-autocal run: error: {scene}/autocal: cannot write the results here "
                                        "(Permission denied)"]  # it came after the whole run
    assert unreadable.returncode == 2, unreadable.stderr
    assert unreadable.stderr.splitlines() == [
        f"colmap-autocal run: error: {scene}/images/{names[0]}: cannot read this image (Permission denied)"
    ]
    assert list((scene / "autocal").iterdir()) == []


def test_upgrade_keeps_pycolmaps_log_lines_off_stderr(tmp_path):
    model = _model(tmp_path / "model")
    done = subprocess.run([*CLI, "upgrade", str(model), str(tmp_path / "out")], env=CHILD_ENV, capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stderr == ""  # the bundle adjustment of the ranges logged four glog lines here
    assert "metric model: 6 images" in done.stdout


# ---------------------------------------------------------------- outputs: refused before the work, whole or absent


@pytest.fixture
def no_work(monkeypatch):
    """The upgrade must not start: each case is refused by the checks before it."""

    def started(*args, **kwargs):
        raise AssertionError("the upgrade started before the output checks")

    monkeypatch.setattr(upgrade_cli, "upgrade_model", started)
    monkeypatch.setattr(upgrade_cli, "upgrade_submodels", started)


def test_output_problems_are_found_before_the_work(tmp_path, cli, one_line_error, no_work):
    model = _model(tmp_path / "model")
    foreign = tmp_path / "out"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("precious")
    code, _, err = cli("upgrade", model, foreign)
    one_line_error(code, err, "out: the output folder holds files that are not a COLMAP model (notes.txt)")
    assert (foreign / "notes.txt").read_text() == "precious"
    code, _, err = cli("upgrade", model, tmp_path / "fresh", "--undistort-to", tmp_path / "dense", "--image-path",
                       tmp_path / "no-images")
    one_line_error(code, err, "no-images: no such image folder")
    notes = tmp_path / "notes.txt"
    notes.write_text("precious")
    code, _, err = cli("upgrade", model, tmp_path / "fresh", "--report", notes)
    one_line_error(code, err, "notes.txt: the report exists and is not a colmap-autocal JSON report")
    assert notes.read_text() == "precious"
    subs = tmp_path / "sparse"
    _model(subs / "0")
    (tmp_path / "subout" / "0").mkdir(parents=True)
    (tmp_path / "subout" / "0" / "mine.txt").write_text("precious")
    code, _, err = cli("upgrade", subs, tmp_path / "subout")
    one_line_error(code, err, "subout/0: the output folder holds files that are not a COLMAP model (mine.txt)")


def test_an_existing_report_is_replaced(tmp_path, cli):
    model = _model(tmp_path / "model")
    report = tmp_path / "report.json"
    report.write_text(json.dumps({"K": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "note": "an earlier run"}))
    code, _, err = cli("upgrade", model, tmp_path / "out", "--report", report)
    assert code == 0, err
    assert np.allclose(json.loads(report.read_text())["K"], [[300, 0, 160], [0, 300, 120], [0, 0, 1]], atol=1e-3)


def test_undistort_refuses_files_that_are_no_images(tmp_path, cli, one_line_error):
    model = _model(tmp_path / "model")
    images = tmp_path / "images"
    images.mkdir()
    for image in pycolmap.Reconstruction(str(model)).images.values():
        (images / image.name).write_bytes(b"not an image")  # COLMAP copies such files into DIR/images as they are
    code, _, err = cli("upgrade", model, tmp_path / "out", "--undistort-to", tmp_path / "dense", "--image-path", images)
    one_line_error(code, err, "not an image file (no decoder reads it)")
    assert not (tmp_path / "dense").exists()


def test_a_database_interrupted_while_matching_is_not_left_as_whole(tmp_path, monkeypatch, noise_images):
    images = tmp_path / "images"
    noise_images(images, [f"{k}.png" for k in range(3)], size=(160, 120))
    work = tmp_path / "colmap"
    work.mkdir()
    (work / "database.db").write_bytes(b"an earlier run's database")

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(pycolmap, "match_exhaustive", interrupted)
    with pytest.raises(KeyboardInterrupt):
        sfm.build_database(images, work)
    assert _tree(work) == {"database.db": b"an earlier run's database"}  # compare would have reused a partial one


def test_a_scene_run_stopped_before_its_end_writes_none_of_its_outputs(model_scene, monkeypatch):
    scene, names = model_scene(6)
    rows = ["image_name,tx,ty,tz,qw,qx,qy,qz"]
    for k, name in enumerate(names):
        x, y, z, w = Rotation.from_rotvec([0.3 * k, 0.2, 0.1 * k]).as_quat()
        rows.append(f"{name},{100 * k},0,0,{w},{x},{y},{z}")
    (scene / "robot_poses.csv").write_text("\n".join(rows) + "\n")
    (scene / "autocal").mkdir()
    (scene / "autocal" / "report.json").write_text('{"K": "the previous run"}')

    def stopped(*args, **kwargs):  # Ctrl-C in the hand-eye stage, after the upgrade
        raise KeyboardInterrupt

    monkeypatch.setattr(scene_module, "handeye_data_from_model", stopped)
    with pytest.raises(KeyboardInterrupt):
        colmap_autocal.run_scene(scene)
    assert _tree(scene / "autocal") == {"report.json": b'{"K": "the previous run"}'}  # no new model beside it


def test_signals_deferred_holds_ctrl_c_until_the_block_ends():
    # Python's own Ctrl-C handler, whatever was inherited (a shell's background job starts with SIGINT ignored).
    inherited = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        done = []
        with pytest.raises(KeyboardInterrupt):
            with signals_deferred():
                signal.raise_signal(signal.SIGINT)
                done.append("after the signal")
        assert done == ["after the signal"]
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    finally:
        signal.signal(signal.SIGINT, inherited)


# ---------------------------------------------------------------- model files pycolmap would misread


def _first_data_line(lines: list[str], skip: int = 0) -> int:
    return [k for k, line in enumerate(lines) if line and not line.startswith("#")][skip]


def _cut_points(model: Path) -> str:
    text = (model / "points3D.txt").read_text()
    (model / "points3D.txt").write_text(text[: text.rindex(" ", 0, len(text) - 2)])  # cut between two track pairs
    return f"points3D.txt: cannot read a COLMAP model file: line {text.count(chr(10))}: the file ends inside this line"


def _nan_keypoint(model: Path) -> str:
    lines = (model / "images.txt").read_text().splitlines()
    k = _first_data_line(lines, 1)  # the first image's points2D line
    lines[k] = "nan " + lines[k].split(" ", 1)[1]
    (model / "images.txt").write_text("\n".join(lines) + "\n")
    return f"images.txt: cannot read a COLMAP model file: line {k + 1}: points2D of image 1: non-finite value"


def _no_cameras(model: Path) -> str:
    (model / "cameras.txt").write_text("# Camera list\n")
    return "cameras.txt: cannot read a COLMAP model file: the file holds no cameras"


def _odd_points2d(model: Path) -> str:
    lines = (model / "images.txt").read_text().splitlines()
    k = _first_data_line(lines, 1)
    lines[k] += " 3.5"
    (model / "images.txt").write_text("\n".join(lines) + "\n")
    return f"line {k + 1}: the points2D of image 1 are X Y POINT3D_ID triples"


def _frames_without_rigs(model: Path) -> str:
    (model / "rigs.txt").unlink()
    return "frames.txt is here without rigs.txt"


def _missing_points(model: Path) -> str:
    (model / "points3D.txt").unlink()
    return "no COLMAP model here: a model needs cameras, images and points3D, all .bin or all .txt; found only cameras.txt, images.txt"


@pytest.mark.parametrize("damage", [_cut_points, _nan_keypoint, _no_cameras, _odd_points2d, _frames_without_rigs,
                                    _missing_points])
def test_text_models_are_checked_line_by_line(tmp_path, cli, one_line_error, damage):
    model = _model(tmp_path / "model", text=True)
    message = damage(model)
    code, _, err = cli("upgrade", model, tmp_path / "out")
    one_line_error(code, err, message)


def test_non_finite_values_of_a_binary_model_are_named(tmp_path, cli, one_line_error):
    reconstruction = _synthetic()
    point_id = min(reconstruction.points3D)
    reconstruction.point3D(point_id).xyz = np.array([np.nan, 0.0, 0.0])
    model = _model(tmp_path / "points", reconstruction=reconstruction)
    code, _, err = cli("upgrade", model, tmp_path / "out")
    one_line_error(code, err, f"points3D.bin: point {point_id} has a non-finite position")
    reconstruction = _synthetic()
    image = reconstruction.image(min(reconstruction.images))
    image.points2D[0].xy = np.array([np.inf, 1.0])
    model = _model(tmp_path / "keypoints", reconstruction=reconstruction)
    code, _, err = cli("upgrade", model, tmp_path / "out")
    one_line_error(code, err, f"images.bin: image {image.image_id} ({image.name}) has a non-finite keypoint")


def test_a_forged_count_in_a_sub_model_fails_fast(tmp_path):
    subs = tmp_path / "sparse"
    _model(subs / "0")
    forged = _model(subs / "1")
    data = (forged / "points3D.bin").read_bytes()
    (forged / "points3D.bin").write_bytes(struct.pack("<Q", 2**62) + data[8:])
    done = subprocess.run([*CLI, "upgrade", str(subs), str(tmp_path / "out"), "--largest"], env=CHILD_ENV,
                          capture_output=True, text=True, timeout=60)  # pycolmap itself allocated until killed
    assert done.returncode == 2, done.stderr
    assert done.stderr.splitlines() == [
        f"colmap-autocal upgrade: error: {forged}/points3D.bin: cannot read a COLMAP model file: header says "
        f"{2**62} points but the file holds at most {(len(data) - 8) // 51}"
    ]


def test_odd_files_where_a_model_or_database_should_be(tmp_path, cli, one_line_error):
    model = _model(tmp_path / "model")
    (model / "cameras.bin").unlink()
    os.mkfifo(model / "cameras.bin")  # reading a FIFO would wait for a writer forever
    code, _, err = cli("upgrade", model, tmp_path / "out")
    one_line_error(code, err, "no COLMAP model here: cameras.bin is not a regular file")
    other = tmp_path / "matches.sqlite"
    other.write_bytes(b"neither")
    code, _, err = cli("upgrade", other, tmp_path / "out")
    one_line_error(code, err, "matches.sqlite: neither a COLMAP model folder (cameras, images, points3D) nor an SQLite")


# ---------------------------------------------------------------- other inputs


def test_compare_refuses_a_ground_truth_with_nan(tmp_path, cli, one_line_error):
    truth = tmp_path / "truth.json"
    truth.write_text('{"params": [NaN, 500, 320, 240]}')  # Python's json reads NaN
    code, _, err = cli("compare", tmp_path / "scene", "--truth", truth)
    one_line_error(code, err, "truth.json: the ground truth's fx, fy, cx, cy, skew (nan, 500.0, 320.0, 240.0, 0.0)")


def test_degenerate_robot_motions_name_the_log(tmp_path, cli, one_line_error):
    model, log = _handeye_scene(tmp_path)
    header, *rows = log.read_text().splitlines()
    pose = rows[0].split(",")[1:]
    log.write_text("\n".join([header] + [",".join([row.split(",")[0], *pose]) for row in rows]) + "\n")
    code, _, err = cli("handeye", model, log)
    one_line_error(code, err, f"{log}: no motion has a rotation between")


@pytest.mark.parametrize("matrix, message", [
    (np.eye(3), "entry '000000.png': base_from_gripper has shape (3, 3), expected 4x4"),
    (np.full((4, 4), np.nan), "holds a non-finite value"),
    (np.diag([2.0, 1.0, 1.0, 1.0]), "the rotation block is not a rotation"),
])
def test_the_library_checks_robot_poses_given_as_a_mapping(tmp_path, matrix, message):
    model, _ = _handeye_scene(tmp_path)
    with pytest.raises(AutocalError, match=message.replace("(", r"\(").replace(")", r"\)")):
        colmap_autocal.calibrate_hand_eye(model, {"000000.png": matrix})


def test_a_stopped_batch_hides_only_the_nannys_kill_notices():
    from colmap_autocal_cli.batch import _no_kill_notices

    def record(message: str) -> logging.LogRecord:
        return logging.LogRecord("distributed.nanny", logging.WARNING, __file__, 1, message, (), None)

    assert not _no_kill_notices(record("Worker process still alive after 4.0 seconds, killing"))
    assert _no_kill_notices(record("Worker exceeded 95% memory budget. Restarting..."))


def test_a_problem_found_deep_in_the_upgrade_names_the_input(tmp_path, cli, one_line_error):
    from colmap_autocal.testing.multi_camera import multi_camera_model

    K = [np.array([[950.0, 0, 512], [0, 950, 384], [0, 0, 1]]), np.array([[1400.0, 0, 530], [0, 1400, 370], [0, 0, 1]])]
    start = np.array([[1100.0, 0, 512], [0, 1100, 384], [0, 0, 1]])
    model = _model(tmp_path / "model", reconstruction=multi_camera_model(K, 2, 0.5, 3, start))  # two views per camera
    code, _, err = cli("upgrade", model, tmp_path / "out")
    one_line_error(code, err, f"error: {model}: the affine upgrade needs at least 3 pairs of views of one camera")


def test_an_atomic_write_removes_what_a_killed_write_of_that_file_left(tmp_path):
    from colmap_autocal.io.files import write_text_atomic

    (tmp_path / ".report.json.k1ll3d.tmp").write_text("half a report")  # SIGKILL between write and rename
    (tmp_path / ".other.json.k1ll3d.tmp").write_text("another file's")
    write_text_atomic(tmp_path / "report.json", "{}")
    assert sorted(p.name for p in tmp_path.iterdir()) == [".other.json.k1ll3d.tmp", "report.json"]
