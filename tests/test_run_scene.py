"""`colmap-autocal run` on scene folders: K from images against the stored truth, and bad input.

The one slow test runs COLMAP (SIFT, matching, incremental mapping) on a sample scene
copied to tmp_path (about a minute and a half on a loaded 2-core machine); the
bad-input tests use tiny synthetic models and images and take a second each.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pycolmap
import pytest
from scipy.spatial.transform import Rotation

import colmap_autocal.pipeline.scene as scene_module
from colmap_autocal.io.model import build_reconstruction
from colmap_autocal.pipeline.colmap import Intrinsics
from colmap_autocal.projective.outliers import subset_observations
from colmap_autocal.testing.datasets import synthesize_colmap_dataset
from colmap_autocal.testing.handeye_scenes import ball_scene


def folders(scene: Path) -> set[str]:
    return {p.relative_to(scene).as_posix() for p in scene.rglob("*") if p.is_dir() and p.relative_to(scene).parts[0] != "autocal"}


# ---------------------------------------------------------------- the end-to-end run (slow)


@pytest.mark.pycolmap_api
def test_run_from_images_recovers_the_true_K_and_writes_only_autocal(tmp_path, cli, snapshot, samples):
    scene = tmp_path / "corner"
    shutil.copytree(samples / "corner" / "images", scene / "images")
    shutil.copy(samples / "corner" / "truth.json", scene / "truth.json")  # a bystander file that must stay as it is
    before, dirs_before = snapshot(scene), folders(scene)

    code, out, err = cli("run", str(scene))
    assert code == 0, err
    assert snapshot(scene) == before
    assert folders(scene) == dirs_before

    truth = json.loads((samples / "corner" / "truth.json").read_text())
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


def test_a_folder_without_images_is_one_clear_line(tmp_path, cli, one_line_error):
    scene = tmp_path / "scene"
    scene.mkdir()
    code, _, err = cli("run", str(scene))
    one_line_error(code, err, str(scene), "no images/ folder")
    (scene / "images").mkdir()
    (scene / "images" / "notes.txt").write_text("not an image")
    code, _, err = cli("run", str(scene))
    one_line_error(code, err, "images", "no images")
    assert not (scene / "autocal").exists()


def test_an_unreadable_image_is_named(tmp_path, cli, one_line_error, snapshot, noise_images):
    scene = tmp_path / "scene"
    noise_images(scene / "images", ["a.png", "b.png", "c.png"])
    (scene / "images" / "broken.jpg").write_bytes(b"\xff\xd8\xff\xe0 truncated, not a JPEG")
    before = snapshot(scene)
    code, _, err = cli("run", str(scene))
    one_line_error(code, err, "broken.jpg", "cannot read")
    assert snapshot(scene) == before


def test_a_robot_log_naming_images_not_in_the_model_fails_before_the_upgrade(cli, one_line_error, model_scene, snapshot):
    scene, names = model_scene(5)
    rows = ["image_name,tx,ty,tz,qw,qx,qy,qz"] + [f"{name},0.1,0.2,{0.1 * k},1,0,0,0" for k, name in enumerate(names)]
    rows.append("ghost_image.png,0,0,0,1,0,0,0")
    (scene / "robot_poses.csv").write_text("\n".join(rows) + "\n")
    before = snapshot(scene)
    code, _, err = cli("run", str(scene))
    one_line_error(code, err, "robot_poses.csv", "ghost_image.png", "not in the model")
    assert snapshot(scene) == before
    assert not (scene / "autocal" / "sparse").exists()


def test_a_model_with_too_few_registered_images(cli, one_line_error, model_scene):
    scene, _ = model_scene(2)
    code, _, err = cli("run", str(scene))
    one_line_error(code, err, "sparse/0", "2 registered image(s)")


def test_images_colmap_cannot_register(tmp_path, cli, one_line_error, snapshot, noise_images):
    """Noise images share no features: COLMAP registers nothing, a clear line says so, inputs untouched."""
    scene = tmp_path / "scene"
    noise_images(scene / "images", [f"n{k}.png" for k in range(3)], size=(160, 120), seed=3)
    before = snapshot(scene)
    code, _, err = cli("run", str(scene))
    assert code == 2, err
    one_line_error(code, err, "COLMAP")
    assert snapshot(scene) == before


def test_refine_distortion_without_bundle_adjustment_is_refused(tmp_path, cli, one_line_error, noise_images):
    scene = tmp_path / "scene"
    noise_images(scene / "images", ["a.png", "b.png", "c.png"])
    code, _, err = cli("run", str(scene), "--no-bundle-adjust", "--refine-distortion")
    one_line_error(code, err, "--refine-distortion")


@pytest.mark.pycolmap_api
def test_run_on_a_scene_database_recovers_K_and_leaves_the_database_as_it_was(tmp_path, cli, snapshot, noise_images):
    """SCENE/database.db (seeded pycolmap synthetic matches, principal point 100 px off centre): K to 1%."""
    pycolmap.logging.minloglevel = 2
    truth = Intrinsics(1100.0, 1100.0, 592.0, 444.0)
    data = synthesize_colmap_dataset(tmp_path / "synthetic", seed=3, true_intrinsics=truth, num_frames=8,
                                     num_points3D=200)
    scene = tmp_path / "scene"
    # The synthetic matches come without pixels: one placeholder image satisfies the contract.
    noise_images(scene / "images", ["placeholder.png"])
    shutil.copy(data.database_path, scene / "database.db")
    before = snapshot(scene)
    code, out, err = cli("run", str(scene))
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


def test_images_the_upgrade_leaves_out_keep_the_hand_eye_stage(tmp_path, monkeypatch, noise_images):
    """A robot scene whose upgrade leaves one image out (as an outlier or a weakly tied view): the hand-eye stage
    runs on the images the metric model has, instead of failing on a robot pose without a metric pose."""
    truth = ball_scene(0, 0.0, n_points=40, n_poses=7, seed=51)
    folder = tmp_path / "scene"
    (folder / "sparse" / "0").mkdir(parents=True)
    build_reconstruction(truth.observations(), truth.K[0], truth.cam_from_world, truth.points_model).write_binary(
        str(folder / "sparse" / "0"))
    noise_images(folder / "images", list(truth.names), size=truth.image_size)
    rows = ["image_name,tx,ty,tz,qw,qx,qy,qz"]
    for name, pose in zip(truth.names, truth.base_from_gripper):
        x, y, z, w = Rotation.from_matrix(pose[:3, :3]).as_quat()
        rows.append(",".join([name] + [f"{v:.17g}" for v in (*pose[:3, 3], w, x, y, z)]))
    (folder / "robot_poses.csv").write_text("\n".join(rows) + "\n")

    upgrade = scene_module.upgrade_observations

    def without_last_image(observations, *args, **kwargs):
        kept = np.flatnonzero(observations.obs_image < observations.num_images - 1)
        points = np.unique(observations.obs_point[kept])
        return upgrade(subset_observations(observations, np.arange(observations.num_images - 1), points, kept),
                       *args, **kwargs)

    monkeypatch.setattr(scene_module, "upgrade_observations", without_last_image)
    result = scene_module.run_scene(folder, scene_module.SceneOptions(handeye_workers=1))
    assert result.handeye is not None and len(result.handeye_data.base_from_gripper) == 6
    x = result.handeye.cam_from_gripper
    assert np.allclose(x[:3, :3], truth.cam_from_gripper[:3, :3], atol=1e-4)
