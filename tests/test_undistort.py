"""--undistort-to: undistorted images with PINHOLE cameras of the calibrated K (COLMAP's undistorter)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest

from colmap_autocal.errors import AutocalError
from colmap_autocal.io.undistort import undistort_model
from colmap_autocal.reprojection import model_reprojection_rms
from colmap_autocal.stratified.upgrade import bundle_adjustment_options
from colmap_autocal.testing.sample_models import sample_scene_model
from colmap_autocal_cli.main import main

# .ci/run runs these again at the lowest supported pycolmap
pytestmark = pytest.mark.pycolmap_api

CORNER = Path(__file__).resolve().parents[1] / "sample_scenes" / "corner"
IMAGES = CORNER / "images"


def check_undistorted(folder: Path, model_before: pycolmap.Reconstruction) -> pycolmap.Reconstruction:
    """PINHOLE cameras, every image file of its camera's size, reprojection RMS unchanged within 0.05 px."""
    model = pycolmap.Reconstruction(str(folder / "sparse"))
    assert {cam.model_name for cam in model.cameras.values()} == {"PINHOLE"}
    assert model.num_reg_images() == model_before.num_reg_images()
    for image in model.images.values():
        camera = model.camera(image.camera_id)
        height, width = cv2.imread(str(folder / "images" / image.name)).shape[:2]
        assert (width, height) == (camera.width, camera.height)
    assert abs(model_reprojection_rms(model) - model_reprojection_rms(model_before)) < 0.05
    return model


def test_a_distorted_camera_becomes_pinhole(tmp_path):
    model = sample_scene_model(CORNER, k1=-0.05, noise_pixels=0.3)
    model.write_binary(str(tmp_path))
    undistorted = undistort_model(tmp_path, IMAGES, tmp_path.parent / f"{tmp_path.name}_undistorted")
    assert undistorted.num_images == model.num_reg_images() == len(list(IMAGES.glob("*.jpg")))
    result = check_undistorted(undistorted.path, model)
    assert result.camera(1).width != 640  # the radial warp changes the frame: the stated size is the new one


def test_cli_upgrade_undistorts_with_the_calibrated_K(tmp_path, capsys):
    model = sample_scene_model(CORNER, noise_pixels=0.2, seed=1)
    camera = model.camera(1)
    camera.params = [768.0, 768.0, 320.0, 240.0]  # COLMAP's default guess for 640x480
    pycolmap.bundle_adjustment(model, bundle_adjustment_options(refine_intrinsics=False))
    (tmp_path / "in").mkdir()
    model.write_binary(str(tmp_path / "in"))
    code = main(["upgrade", str(tmp_path / "in"), str(tmp_path / "out"), "--undistort-to", str(tmp_path / "und"),
                 "--image-path", str(IMAGES), "--bundle-adjust", "--max-seconds", "5"])
    assert code == 0
    assert "undistorted: 14 images" in capsys.readouterr().out
    calibrated = pycolmap.Reconstruction(str(tmp_path / "out"))
    undistorted = check_undistorted(tmp_path / "und", calibrated)
    np.testing.assert_allclose(undistorted.camera(1).params, calibrated.camera(1).params, rtol=1e-9)
    np.testing.assert_allclose(calibrated.camera(1).params[:2], 448.0, rtol=0.01)  # truth.json's K


def test_undistort_outputs_are_guarded(tmp_path, cli, one_line_error):
    sample_scene_model(CORNER).write_binary(str(tmp_path))
    with pytest.raises(AutocalError, match="inside"):
        undistort_model(tmp_path, IMAGES, tmp_path / "und")
    with pytest.raises(AutocalError, match="not in the image folder"):
        undistort_model(tmp_path, tmp_path, tmp_path.parent / f"{tmp_path.name}_x")
    code, _, err = cli("upgrade", str(tmp_path), str(tmp_path.parent / "o"), "--undistort-to", str(tmp_path.parent / "u"))
    one_line_error(code, err, "--image-path")
    code, _, err = cli("upgrade", str(tmp_path), str(tmp_path.parent / "o"), "--undistort-to", str(IMAGES / "u"),
                       "--image-path", str(IMAGES))
    one_line_error(code, err, "undistorted output")


def test_cli_run_undistorts_the_scenes_model(model_scene, cli, tmp_path):
    scene, names = model_scene(8)
    code, out, err = cli("run", scene, "--undistort-to", tmp_path / "und", "--max-seconds", "5")
    assert code == 0, err
    assert f"undistorted: {len(names)} images" in out
    check_undistorted(tmp_path / "und", pycolmap.Reconstruction(str(scene / "autocal" / "sparse")))
    code, _, err = cli("run", scene, "--undistort-to", scene / "autocal" / "und")
    assert code == 2 and "undistorted output" in err
