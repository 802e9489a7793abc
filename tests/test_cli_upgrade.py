"""`colmap-autocal upgrade` end to end: exit codes, report contract, input untouched, progress."""

from __future__ import annotations

import hashlib
import io
import json
import subprocess
import sys

import numpy as np
import pycolmap
import pytest

from colmap_autocal.bnb.search import Progress
from colmap_autocal.errors import AutocalError
from colmap_autocal.testing.synthetic import wrong_intrinsics_model
from colmap_autocal_cli.main import main
from colmap_autocal_cli.progress import GapProgress, gap_fraction
from colmap_autocal_cli.upgrade import parse_focal_range

CONTRACT_STAGE_KEYS = {"lower_bound": float, "upper_bound": float, "nodes": int, "seconds": float, "certified": bool}


@pytest.fixture(scope="module")
def scene_folder(tmp_path_factory):
    """A noise-free wrong-intrinsics model (binary) and a text copy, with the true K."""
    root = tmp_path_factory.mktemp("scene")
    model, scene = wrong_intrinsics_model(10, 0.0, seed=5, principal_point_true=(500.0, 400.0))
    binary, text = root / "sparse_bin", root / "sparse_txt"
    binary.mkdir()
    text.mkdir()
    model.write_binary(str(binary))
    model.write_text(str(text))
    return root, binary, text, scene


def _digest(folder) -> dict:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.rglob("*"))}


def test_cli_end_to_end_writes_model_and_contract_report(scene_folder):
    root, binary, _, scene = scene_folder
    before = _digest(binary)
    output, report_path = root / "autocal" / "sparse", root / "autocal" / "report.json"
    run = subprocess.run(
        [sys.executable, "-m", "colmap_autocal_cli.main", "upgrade", str(binary), str(output), "--report", str(report_path)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert run.returncode == 0, run.stderr
    assert "fx" in run.stdout and "certified" in run.stdout
    assert _digest(binary) == before  # the input is byte-identical

    report = json.loads(report_path.read_text())
    K = np.array(report["K"])
    assert K.shape == (3, 3) and all(isinstance(x, float) for row in report["K"] for x in row)
    assert np.max(np.abs(K - scene.K)) / scene.K[0, 0] < 1e-5
    plane = report["plane_at_infinity"]
    assert len(plane) == 4 and all(isinstance(x, float) for x in plane)
    assert report["plane_at_infinity_frame"] == "input"
    for stage in ("affine", "metric"):
        for key, kind in CONTRACT_STAGE_KEYS.items():
            assert isinstance(report[stage][key], kind), (stage, key)
        assert report[stage]["certified"] is True
        assert report[stage]["upper_bound"] - report[stage]["lower_bound"] <= report[stage]["epsilon"]
    assert isinstance(report["seconds"], float) and report["seconds"] >= report["affine"]["seconds"]
    assert report["affine"]["view_scaling"] == "determinant"  # the weighting of (13) the certificate is for

    written = pycolmap.Reconstruction(str(output))
    (camera,) = written.cameras.values()
    assert camera.model_name == "PINHOLE" and np.allclose(camera.calibration_matrix(), K)


def test_cli_text_input_and_output(scene_folder, capsys):
    root, _, text, scene = scene_folder
    before = _digest(text)
    output = root / "metric_txt"
    assert main(["upgrade", str(text), str(output), "--text", "--focal-range", "0.5x", "2x"]) == 0
    assert _digest(text) == before
    assert (output / "cameras.txt").exists() and not (output / "cameras.bin").exists()
    K = pycolmap.Reconstruction(str(output)).camera(1).calibration_matrix()
    assert np.max(np.abs(K - scene.K)) / scene.K[0, 0] < 1e-5
    assert "fx" in capsys.readouterr().out


def _one_line_error(capsys, argv) -> str:
    assert main(argv) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1, captured.err
    assert captured.out == ""
    return lines[0]


def test_cli_bad_inputs_give_exit_code_2_and_one_line(scene_folder, tmp_path, capsys):
    root, binary, _, _ = scene_folder
    before = _digest(binary)
    line = _one_line_error(capsys, ["upgrade", str(tmp_path / "missing"), str(tmp_path / "out")])
    assert "missing" in line and "no such" in line

    few = pycolmap.Reconstruction(str(binary))
    for frame_id in sorted(few.reg_frame_ids())[2:]:
        few.deregister_frame(frame_id)
    few_folder = tmp_path / "two_images"
    few_folder.mkdir()
    few.write_binary(str(few_folder))
    line = _one_line_error(capsys, ["upgrade", str(few_folder), str(tmp_path / "out")])
    assert "2 registered image" in line and "two_images" in line

    for output in (binary, binary / "autocal", root):
        line = _one_line_error(capsys, ["upgrade", str(binary), str(output)])
        assert "output" in line
    line = _one_line_error(capsys, ["upgrade", str(binary), str(tmp_path / "o"), "--report", str(binary / "r.json")])
    assert "report" in line
    line = _one_line_error(capsys, ["upgrade", str(binary), str(tmp_path / "o"), "--refine-distortion"])
    assert "bundle-adjust" in line
    line = _one_line_error(capsys, ["upgrade", str(binary), str(tmp_path / "o"), "--focal-range", "0.3x", "3000"])
    assert "focal-range" in line
    line = _one_line_error(capsys, ["upgrade", str(binary), str(tmp_path / "o"), "--focal-range", "3000", "500"])
    assert "focal-range" in line
    assert _digest(binary) == before
    assert not (tmp_path / "o").exists() and not (tmp_path / "out").exists()


def test_focal_range_pixels_or_factors():
    assert parse_focal_range(["0.3x", "10X"]) == {"focal_factors": (0.3, 10.0)}
    assert parse_focal_range(["500", "3000"]) == {"fx": (500.0, 3000.0), "fy": (500.0, 3000.0)}
    with pytest.raises(AutocalError):
        parse_focal_range(["-1", "10"])


def _states(gaps):
    return [Progress(nodes=i + 1, lower_bound=0.0, upper_bound=g, open_boxes=1, seconds=0.1 * i) for i, g in enumerate(gaps)]


def test_progress_line_shows_each_stage_gap_closing():
    stream = io.StringIO()
    progress = GapProgress({"affine": 1e-7, "metric": 1e-5}, stream=stream, enabled=True)
    for state in _states([1e-1, 1e-4, 1e-8]):
        progress("affine", state)
    for state in _states([float("inf"), 1e-2, 1e-6]):
        progress("metric", state)
    progress.close()
    text = stream.getvalue()
    lines = text.split("\n")
    assert text.startswith("\r") and text.endswith("\n")
    # Each stage's bar is closed on its own line, drawn last full (gap below tolerance).
    assert len(lines) == 3 and lines[2] == ""
    assert "affine" in lines[0] and lines[0].endswith("| 100%, gap 1.00e-08 -> 1e-07  nodes      3     0.2 s")
    assert "metric" in lines[1] and "metric" not in lines[0] and "1.00e-06 -> 1e-05" in lines[1]
    assert gap_fraction(1e-1, 1e-4, 1e-7) == pytest.approx(0.5)
    assert gap_fraction(1e-1, float("inf"), 1e-7) == 0.0


def test_progress_is_silent_when_not_a_terminal():
    stream = io.StringIO()  # isatty() is False
    progress = GapProgress({"affine": 1e-7}, stream=stream)
    for state in _states([1e-1, 1e-8]):
        progress("affine", state)
    progress.close()
    assert stream.getvalue() == ""


def test_modulus_pairs_all_from_the_command_line(scene_folder, capsys):
    """--modulus-pairs all: the affine objective over every pair of the 10 views, certified, the true K (noise-free
    tracks: every pair's residual vanishes at the true plane), and the report names the pairs."""
    root, binary, _, scene = scene_folder
    output, report_path = root / "pairs" / "sparse", root / "pairs" / "report.json"
    code = main(["upgrade", str(binary), str(output), "--report", str(report_path), "--modulus-pairs", "all"])
    assert code == 0, capsys.readouterr().err
    report = json.loads(report_path.read_text())
    assert report["affine"]["modulus_pairs"] == "all" and report["options"]["modulus_pairs"] == "all"
    assert report["affine"]["certified"] and report["metric"]["certified"]
    assert np.max(np.abs(np.array(report["K"]) - scene.K)) / scene.K[0, 0] < 1e-5
