"""No output lands on, inside or around an input; writes leave nothing behind; one run per scene.

Each case checks the inputs' checksums and the files beside them, so a refusal that
still wrote something fails.  The path checks come before any reading, so the models
here can be tiny.
"""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from colmap_autocal.errors import AutocalError
from colmap_autocal.io.files import check_outputs_apart, replace_folder, write_text_atomic


def tree(root: Path) -> dict[str, str]:
    """sha256 of every file under ``root`` (symlinks not followed), by relative path."""
    return {
        p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() and not p.is_symlink() else "link"
        for p in sorted(root.rglob("*"))
        if not p.is_dir() or p.is_symlink()
    }


@pytest.fixture
def handeye_inputs(tmp_path):
    model = tmp_path / "model"
    model.mkdir()
    for name in ("cameras.bin", "images.bin", "points3D.bin"):
        (model / name).write_bytes(os.urandom(64))
    log = tmp_path / "robot_poses.csv"
    log.write_text("image_name,tx,ty,tz,qw,qx,qy,qz\nimg_00.png,0,0,0,1,0,0,0\n")
    return tmp_path, model, log


@pytest.mark.parametrize("report", ["LOG", "MODEL/images.bin", "MODEL/x.json", "MODEL"])
def test_handeye_report_never_goes_over_or_into_its_inputs(handeye_inputs, report, cli, one_line_error):
    root, model, log = handeye_inputs
    before = tree(root)
    target = report.replace("LOG", str(log)).replace("MODEL", str(model))
    code, _, err = cli("handeye", str(model), str(log), "--report", target)
    one_line_error(code, err, "refusing to write the report")
    assert tree(root) == before


def test_handeye_report_through_a_symlink_to_the_log_is_refused(handeye_inputs, cli, one_line_error):
    root, model, log = handeye_inputs
    (root / "out").mkdir()
    (root / "out" / "report.json").symlink_to(log)
    before = tree(root)
    code, _, err = cli("handeye", str(model), str(log), "--report", str(root / "out" / "report.json"))
    one_line_error(code, err, "refusing to write the report", "robot log")
    assert tree(root) == before


@pytest.mark.parametrize("command", ["handeye", "upgrade"])
def test_an_unwritable_or_folder_report_fails_before_any_work(handeye_inputs, command, cli, one_line_error):
    root, model, log = handeye_inputs
    (root / "a_folder").mkdir()
    before = tree(root)
    for report, fragment in (("/proc/x.json", "cannot write the report"), (str(root / "a_folder"), "is a folder")):
        args = [str(model), str(log)] if command == "handeye" else [str(model), str(root / "out")]
        start = time.perf_counter()
        code, _, err = cli(command, *args, "--report", report)
        one_line_error(code, err, fragment)
        assert time.perf_counter() - start < 2.0
        assert tree(root) == before  # no model written, no .tmp left


def test_upgrade_output_through_a_symlink_to_the_input_is_refused(tmp_path, cli, one_line_error, model_scene):
    scene, _ = model_scene(4)
    model = scene / "sparse" / "0"
    (tmp_path / "out").symlink_to(model)
    before = tree(scene)
    code, _, err = cli("upgrade", str(model), str(tmp_path / "out"))
    one_line_error(code, err, "refusing to write the output model")
    assert tree(scene) == before


@pytest.mark.parametrize("link", ["autocal->images", "autocal->sparse/0", "autocal->.", "autocal/sparse->../sparse/0"])
def test_run_never_writes_into_the_scene_inputs_through_symlinks(link, cli, one_line_error, model_scene):
    scene, _ = model_scene(4)
    (scene / "robot_poses.csv").write_text("image_name,tx,ty,tz,qw,qx,qy,qz\n")
    name, target = link.split("->")
    (scene / name).parent.mkdir(parents=True, exist_ok=True)
    (scene / name).symlink_to(target, target_is_directory=True)
    before = tree(scene)
    code, _, err = cli("run", str(scene))
    one_line_error(code, err, "refusing to write")
    assert tree(scene) == before


def test_a_second_run_on_a_busy_scene_says_so(cli, one_line_error, model_scene):
    scene, _ = model_scene(4)
    holder = subprocess.Popen(
        [sys.executable, "-c",
         "import fcntl, os, sys, time; fd = os.open(sys.argv[1], os.O_RDONLY); fcntl.flock(fd, fcntl.LOCK_EX); "
         "print('locked', flush=True); time.sleep(30)", str(scene)],
        stdout=subprocess.PIPE, text=True,
    )
    try:
        assert holder.stdout.readline().strip() == "locked"
        before = tree(scene)
        code, _, err = cli("run", str(scene))
        one_line_error(code, err, "another colmap-autocal run or compare is working on this scene")
        assert tree(scene) == before
    finally:
        holder.kill()
        holder.wait()


def test_check_outputs_apart_follows_symlinks_and_names_the_input(tmp_path):
    (tmp_path / "model").mkdir()
    (tmp_path / "alias").symlink_to(tmp_path / "model")
    with pytest.raises(AutocalError, match="lies inside the input model"):
        check_outputs_apart({"report": tmp_path / "alias" / "r.json"}, {"input model": tmp_path / "model"})
    with pytest.raises(AutocalError, match="contains the input model"):
        check_outputs_apart({"output": tmp_path}, {"input model": tmp_path / "model"}, folders=frozenset({"output"}))
    (tmp_path / "loop").symlink_to(tmp_path / "loop")
    with pytest.raises(AutocalError, match="symlink loop"):
        check_outputs_apart({"report": tmp_path / "loop"}, {"input model": tmp_path / "model"})
    check_outputs_apart({"report": tmp_path / "r.json"}, {"input model": tmp_path / "model"})  # apart: no error


def test_a_write_killed_during_the_swap_is_restored_and_cleaned_by_the_next(tmp_path):
    target = tmp_path / "out"
    # What a kill between the two renames leaves: the old model displaced, no target.
    (tmp_path / ".out.old-dead" / "model").mkdir(parents=True)
    (tmp_path / ".out.old-dead" / "model" / "cameras.txt").write_text("old")
    (tmp_path / ".out.tmp-dead").mkdir()

    def fail(staging: Path) -> None:
        (staging / "cameras.txt").write_text("half")
        raise OSError(28, "No space left on device")

    with pytest.raises(AutocalError, match="No space left"):
        replace_folder(target, fail)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
    assert (target / "cameras.txt").read_text() == "old"  # the earlier result is back, nothing else left

    replace_folder(target, lambda staging: (staging / "cameras.txt").write_text("new"))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
    assert (target / "cameras.txt").read_text() == "new"


def test_a_failed_swap_keeps_the_previous_output_and_leaves_nothing(tmp_path, monkeypatch):
    target = tmp_path / "out"
    replace_folder(target, lambda staging: (staging / "cameras.txt").write_text("first"))
    real_replace = os.replace
    failures = []

    def replace_failing_into_target(src, dst):
        if Path(dst) == target and not failures:  # the swap's second rename, once
            failures.append(src)
            raise OSError(13, "Permission denied")
        return real_replace(src, dst)

    monkeypatch.setattr(os, "replace", replace_failing_into_target)
    with pytest.raises(AutocalError, match="Permission denied"):
        replace_folder(target, lambda staging: (staging / "cameras.txt").write_text("second"))
    monkeypatch.undo()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
    assert (target / "cameras.txt").read_text() == "first"


def test_an_atomic_file_write_over_a_symlink_replaces_the_link_not_its_target(tmp_path):
    (tmp_path / "precious.csv").write_text("keep")
    (tmp_path / "report.json").symlink_to(tmp_path / "precious.csv")
    write_text_atomic(tmp_path / "report.json", "{}")
    assert (tmp_path / "precious.csv").read_text() == "keep"
    assert (tmp_path / "report.json").read_text() == "{}" and not (tmp_path / "report.json").is_symlink()
