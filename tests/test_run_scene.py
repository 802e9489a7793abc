"""`colmap-autocal run` on scene folders: K from images against the stored truth, and bad input.

The one slow test runs COLMAP (SIFT, matching, incremental mapping) on a sample scene
copied to tmp_path (about a minute and a half on a loaded 2-core machine); the
bad-input tests use tiny synthetic models and images and take a second each.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pycolmap

from colmap_autocal.pipeline.colmap import Intrinsics
from colmap_autocal.testing.datasets import synthesize_colmap_dataset
from colmap_autocal_cli.main import main

SAMPLES = Path(__file__).resolve().parents[1] / "sample_scenes"


def snapshot(scene: Path) -> dict[str, str]:
    """sha256 of every file under ``scene`` outside ``scene/autocal``."""
    return {
        path.relative_to(scene).as_posix(): hashlib.sha256(path.read_bytes()).hexdigest()
        for path in sorted(scene.rglob("*"))
        if path.is_file() and path.relative_to(scene).parts[0] != "autocal"
    }


def folders(scene: Path) -> set[str]:
    return {p.relative_to(scene).as_posix() for p in scene.rglob("*") if p.is_dir() and p.relative_to(scene).parts[0] != "autocal"}


def run_cli(capsys, *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def assert_one_line_error(code: int, err: str, *fragments: str) -> None:
    assert code == 2
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    for fragment in fragments:
        assert fragment in lines[0], lines[0]


def write_noise_images(folder: Path, names: list[str], size: tuple[int, int] = (64, 48), seed: int = 0) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    for name in names:
        (folder / name).parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(folder / name), rng.integers(0, 255, (size[1], size[0], 3), dtype=np.uint8))


def model_scene(root: Path, num_frames: int) -> tuple[Path, list[str]]:
    """SCENE/sparse/0 from pycolmap's synthesizer (320 x 240 PINHOLE camera) and a noise image per model image."""
    options = pycolmap.SyntheticDatasetOptions()
    options.num_rigs, options.num_cameras_per_rig, options.num_frames_per_rig = 1, 1, num_frames
    options.num_points3D = 60
    options.camera_width, options.camera_height = 320, 240
    options.camera_model_id = pycolmap.CameraModelId.PINHOLE
    options.camera_params = [300.0, 300.0, 160.0, 120.0]
    pycolmap.set_random_seed(1)
    model = pycolmap.synthesize_dataset(options)
    scene = root / "scene"
    (scene / "sparse" / "0").mkdir(parents=True)
    model.write(str(scene / "sparse" / "0"))
    names = sorted(image.name for image in model.images.values())
    write_noise_images(scene / "images", names, size=(320, 240))
    return scene, names


# ---------------------------------------------------------------- the end-to-end run (slow)


def test_run_from_images_recovers_the_true_K_and_writes_only_autocal(tmp_path, capsys):
    scene = tmp_path / "corner"
    shutil.copytree(SAMPLES / "corner" / "images", scene / "images")
    shutil.copy(SAMPLES / "corner" / "truth.json", scene / "truth.json")  # a bystander file that must stay as it is
    before, dirs_before = snapshot(scene), folders(scene)

    code, out, err = run_cli(capsys, "run", str(scene))
    assert code == 0, err
    assert snapshot(scene) == before
    assert folders(scene) == dirs_before

    truth = json.loads((SAMPLES / "corner" / "truth.json").read_text())
    K_true, width, height = np.array(truth["K"]), truth["width"], truth["height"]
    report = json.loads((scene / "autocal" / "report.json").read_text())
    K = np.array(report["K"])
    assert abs(K[0, 0] / K_true[0, 0] - 1) < 0.01
    assert abs(K[1, 1] / K_true[1, 1] - 1) < 0.01
    assert abs(K[0, 2] - K_true[0, 2]) < 0.01 * width
    assert abs(K[1, 2] - K_true[1, 2]) < 0.01 * height
    # The written model carries the same K, and COLMAP's own guess was visibly wrong.
    model = pycolmap.Reconstruction(str(scene / "autocal" / "sparse"))
    np.testing.assert_allclose(next(iter(model.cameras.values())).calibration_matrix(), K, atol=1e-6)
    assert abs(report["input_K"][0][2] - K_true[0, 2]) > 0.05 * width
    for key in ("plane_at_infinity", "affine", "metric", "seconds"):
        assert key in report
    assert report["affine"]["certified"] and report["metric"]["certified"]
    for name in ("report.html", "points.ply", "cameras.ply"):
        assert (scene / "autocal" / name).stat().st_size > 1000
    html = (scene / "autocal" / "report.html").read_text()
    for plot in ("convergence-affine", "convergence-metric", "reprojection-before", "reprojection-after",
                 "view-top", "view-side"):
        assert f'data-plot="{plot}"' in html
    assert "K after bundle adjustment" in out and "certified" in out


# ---------------------------------------------------------------- bad input (fast)


def test_a_folder_without_images_is_one_clear_line(tmp_path, capsys):
    scene = tmp_path / "scene"
    scene.mkdir()
    code, _, err = run_cli(capsys, "run", str(scene))
    assert_one_line_error(code, err, str(scene), "no images/ folder")
    (scene / "images").mkdir()
    (scene / "images" / "notes.txt").write_text("not an image")
    code, _, err = run_cli(capsys, "run", str(scene))
    assert_one_line_error(code, err, "images", "no images")
    assert not (scene / "autocal").exists()


def test_an_unreadable_image_is_named(tmp_path, capsys):
    scene = tmp_path / "scene"
    write_noise_images(scene / "images", ["a.png", "b.png", "c.png"])
    (scene / "images" / "broken.jpg").write_bytes(b"\xff\xd8\xff\xe0 truncated, not a JPEG")
    before = snapshot(scene)
    code, _, err = run_cli(capsys, "run", str(scene))
    assert_one_line_error(code, err, "broken.jpg", "cannot read")
    assert snapshot(scene) == before


def test_a_robot_log_naming_images_not_in_the_model_fails_before_the_upgrade(tmp_path, capsys):
    scene, names = model_scene(tmp_path, num_frames=5)
    rows = ["image_name,tx,ty,tz,qw,qx,qy,qz"] + [f"{name},0.1,0.2,{0.1 * k},1,0,0,0" for k, name in enumerate(names)]
    rows.append("ghost_image.png,0,0,0,1,0,0,0")
    (scene / "robot_poses.csv").write_text("\n".join(rows) + "\n")
    before = snapshot(scene)
    code, _, err = run_cli(capsys, "run", str(scene))
    assert_one_line_error(code, err, "robot_poses.csv", "ghost_image.png", "not in the model")
    assert snapshot(scene) == before
    assert not (scene / "autocal" / "sparse").exists()


def test_a_model_with_too_few_registered_images(tmp_path, capsys):
    scene, _ = model_scene(tmp_path, num_frames=2)
    code, _, err = run_cli(capsys, "run", str(scene))
    assert_one_line_error(code, err, "sparse/0", "2 registered image(s)")


def test_images_colmap_cannot_register(tmp_path, capsys):
    """Noise images share no features: COLMAP registers nothing, a clear line says so, inputs untouched."""
    scene = tmp_path / "scene"
    write_noise_images(scene / "images", [f"n{k}.png" for k in range(3)], size=(160, 120), seed=3)
    before = snapshot(scene)
    code, _, err = run_cli(capsys, "run", str(scene))
    assert code == 2, err
    assert_one_line_error(code, err, "COLMAP")
    assert snapshot(scene) == before


def test_refine_distortion_without_bundle_adjustment_is_refused(tmp_path, capsys):
    scene = tmp_path / "scene"
    write_noise_images(scene / "images", ["a.png", "b.png", "c.png"])
    code, _, err = run_cli(capsys, "run", str(scene), "--no-bundle-adjust", "--refine-distortion")
    assert_one_line_error(code, err, "--refine-distortion")


def test_run_on_a_scene_database_recovers_K_and_leaves_the_database_as_it_was(tmp_path, capsys):
    """SCENE/database.db (seeded pycolmap synthetic matches, principal point 100 px off centre): K to 1%."""
    pycolmap.logging.minloglevel = 2
    truth = Intrinsics(1100.0, 1100.0, 592.0, 444.0)
    data = synthesize_colmap_dataset(tmp_path / "synthetic", seed=3, true_intrinsics=truth, num_frames=8,
                                     num_points3D=200)
    scene = tmp_path / "scene"
    # The synthetic matches come without pixels: one placeholder image satisfies the contract.
    write_noise_images(scene / "images", ["placeholder.png"])
    shutil.copy(data.database_path, scene / "database.db")
    before = snapshot(scene)
    code, out, err = run_cli(capsys, "run", str(scene))
    assert code == 0, err
    assert snapshot(scene) == before
    report = json.loads((scene / "autocal" / "report.json").read_text())
    K = np.array(report["K"])
    assert report["source"] == "database.db"
    assert abs(K[0, 0] / truth.fx - 1) < 0.01 and abs(K[1, 1] / truth.fy - 1) < 0.01
    assert abs(K[0, 2] - truth.cx) < 0.01 * data.width and abs(K[1, 2] - truth.cy) < 0.01 * data.height
    assert report["reprojection_error_pixels"]["after"]["count"] == report["num_observations"]
    model = pycolmap.Reconstruction(str(scene / "autocal" / "sparse"))
    assert model.num_reg_images() == 8
