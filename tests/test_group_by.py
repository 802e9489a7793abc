"""--group-by folder|size|exif: one K per physical camera when the model's COLMAP camera ids are wrong."""

from __future__ import annotations

import json

import numpy as np
import pycolmap
import pytest
from PIL import Image

from colmap_autocal.errors import AutocalError
from colmap_autocal.io.model import MODEL_METADATA_FILE, observations_from_reconstruction
from colmap_autocal.stratified.groups import camera_groups, group_camera_ids
from colmap_autocal.stratified.upgrade import UpgradeOptions, upgrade_observations
from colmap_autocal.testing.multi_camera import multi_camera_model
from colmap_autocal_cli.main import main

pytestmark = pytest.mark.pycolmap_api

SIZES = [(1024, 768), (1280, 960)]
K_A = np.array([[950.0, 0.0, 500.0], [0.0, 950.0, 395.0], [0.0, 0.0, 1.0]])
K_B = np.array([[1400.0, 0.0, 660.0], [0.0, 1400.0, 460.0], [0.0, 0.0, 1.0]])
K_START = np.array([[1100.0, 0.0, 512.0], [0.0, 1100.0, 384.0], [0.0, 0.0, 1.0]])  # one guess for every id


def assert_both_recovered(cameras_K, certified) -> None:
    """The issue's target after bundle adjustment: focal within 0.5 %, principal point within 2 px, certified."""
    assert all(certified)
    for K, K_true in zip(cameras_K, (K_A, K_B)):
        assert abs(K[0, 0] / K_true[0, 0] - 1) < 5e-3 and abs(K[1, 1] / K_true[1, 1] - 1) < 5e-3
        assert abs(K[0, 2] - K_true[0, 2]) < 2.0 and abs(K[1, 2] - K_true[1, 2]) < 2.0


@pytest.mark.parametrize("group_by, written, sizes", [
    ("folder", "image", SIZES),  # one COLMAP camera per image, the folders right
    ("folder", "one", SIZES[0]),  # one COLMAP camera for two folders of one size
    ("size", "image", SIZES),  # one COLMAP camera per image, the sizes right
])
def test_wrong_camera_ids_regrouped_give_both_K(group_by, written, sizes):
    model = multi_camera_model([K_A, K_B], 8, 0.15, seed=7, K_start=K_START, image_size=sizes, written_cameras=written)
    observations = observations_from_reconstruction(model)
    result = upgrade_observations(
        observations, UpgradeOptions(bundle_adjust=True, group_by=group_by, metric_max_seconds=10.0)
    )
    assert [len(c.group.views) for c in result.cameras] == [8, 8]
    assert_both_recovered(result.K_written, [c.certified for c in result.cameras])
    assert result.affine.certified and result.certified
    # one pycolmap camera per group in the output, each image on its group's
    assert len(result.reconstruction.cameras) == 2
    camera_of = {c.group.key: c.group.camera_id for c in result.cameras}
    for image in result.reconstruction.images.values():
        key = f"folder {image.name.split('/')[0]}" if group_by == "folder" else "size {}x{}".format(
            *SIZES[image.name.startswith("cam2/")])
        assert image.camera_id == camera_of[key]


def test_group_camera_ids_keep_the_users_ids_unless_a_camera_is_split():
    assert group_camera_ids([(3,), (1, 2)]) == [3, 1]  # whole cameras merged: their first ids
    assert group_camera_ids([(1,), (1,)]) == [1, 2]  # one camera split into two: new ids


def test_a_folder_of_two_sizes_is_one_clear_error():
    model = multi_camera_model([K_A, K_B], 4, 0.1, seed=1, K_start=K_START, image_size=SIZES, written_cameras="image")
    observations = observations_from_reconstruction(model)
    renamed = observations.__class__(**{**observations.__dict__, "image_names": tuple(
        f"all/{name.split('/')[1]}" for name in observations.image_names)})
    with pytest.raises(AutocalError, match="folder all .* different sizes"):
        camera_groups(renamed, single_camera=False, group_by="folder")
    with pytest.raises(AutocalError, match="single_camera .* group_by"):
        UpgradeOptions(single_camera=True, group_by="size")


def write_exif_images(folder, names, cameras) -> None:
    """Small JPEGs with EXIF Make, Model and FocalLength (only their EXIF is read)."""
    for name, (make, model, focal) in zip(names, cameras):
        path = folder / name
        path.parent.mkdir(parents=True, exist_ok=True)
        exif = Image.Exif()
        exif[0x010F], exif[0x0110] = make, model
        exif.get_ifd(0x8769)[0x920A] = focal
        Image.new("RGB", (16, 12), (90, 90, 90)).save(path, exif=exif)


def test_cli_group_by_exif_and_the_model_carries_each_K_with_its_std(tmp_path, capsys):
    model = multi_camera_model([K_A, K_B], 8, 0.15, seed=7, K_start=K_START, image_size=SIZES[0], written_cameras="one")
    (tmp_path / "in").mkdir()
    model.write_binary(str(tmp_path / "in"))
    names = [model.image(i).name for i in sorted(model.images)]
    # the folders say nothing here: the EXIF tells the two cameras apart
    flat = {name: f"{k:03d}.jpg" for k, name in enumerate(names)}
    for image in model.images.values():
        image.name = flat[image.name]
    model.write_binary(str(tmp_path / "in"))
    write_exif_images(tmp_path / "images", [flat[n] for n in names],
                      [("Acme", "Eye", 8.0) if n.startswith("cam1/") else ("Acme", "Eye", 12.0) for n in names])
    args = ["upgrade", str(tmp_path / "in"), str(tmp_path / "out"), "--bundle-adjust", "--max-seconds", "10",
            "--report", str(tmp_path / "r.json")]
    assert main(args + ["--group-by", "exif", "--image-path", str(tmp_path / "images")]) == 0
    out = capsys.readouterr().out
    assert "exif Acme Eye f=8mm 1024x768" in out and "exif Acme Eye f=12mm 1024x768" in out and "1-sigma camera" in out
    written = pycolmap.Reconstruction(str(tmp_path / "out"))
    assert len(written.cameras) == 2
    report = json.loads((tmp_path / "r.json").read_text())
    metadata = json.loads((tmp_path / "out" / MODEL_METADATA_FILE).read_text())
    assert metadata["cameras"] == report["cameras"]
    Ks = [np.array(c["K"]) for c in metadata["cameras"]]
    assert_both_recovered(Ks, [c["certified"] for c in metadata["cameras"]])
    for entry in metadata["cameras"]:
        std = np.array(entry["K_std_pixels"])
        assert np.all(std > 0) and np.all(std < 5)
        np.testing.assert_allclose(written.camera(entry["camera_id"]).calibration_matrix(), entry["K"])


def test_cli_group_by_exif_without_images_or_exif_is_one_line(tmp_path, capsys):
    model = multi_camera_model([K_A, K_B], 4, 0.1, seed=2, K_start=K_START, image_size=SIZES[0], written_cameras="one")
    (tmp_path / "in").mkdir()
    model.write_binary(str(tmp_path / "in"))
    assert main(["upgrade", str(tmp_path / "in"), str(tmp_path / "out"), "--group-by", "exif"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--group-by exif needs the model's images: --image-path" in err[0]
    first = model.image(min(model.images)).name
    (tmp_path / "images" / first).parent.mkdir(parents=True)
    Image.new("RGB", (8, 8)).save(tmp_path / "images" / first)  # a PNG without EXIF
    assert main(["upgrade", str(tmp_path / "in"), str(tmp_path / "out"), "--group-by", "exif",
                 "--image-path", str(tmp_path / "images")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and first in err[0] and "no EXIF Make, Model, FocalLength" in err[0]
    assert not (tmp_path / "out").exists()


def test_run_and_batch_pass_group_by():
    import argparse

    from colmap_autocal_cli.run import add_scene_arguments, scene_upgrade_options

    parser = argparse.ArgumentParser()
    add_scene_arguments(parser)
    parser.set_defaults(text=False)
    assert scene_upgrade_options(parser.parse_args(["--group-by", "folder"])).group_by == "folder"
    assert scene_upgrade_options(parser.parse_args([])).group_by == "camera"


def test_run_groups_a_scene_by_folder_and_exif_without_exif_is_one_line(tmp_path, cli, one_line_error):
    from conftest import write_noise_images

    model = multi_camera_model([K_A, K_B], 8, 0.15, seed=7, K_start=K_START, image_size=SIZES[0], written_cameras="one")
    scene = tmp_path / "scene"
    (scene / "sparse" / "0").mkdir(parents=True)
    model.write_binary(str(scene / "sparse" / "0"))
    write_noise_images(scene / "images", [image.name for image in model.images.values()], size=SIZES[0])
    code, _, err = cli("run", scene, "--group-by", "exif")
    one_line_error(code, err, "cam1/image000.png", "no EXIF Make, Model, FocalLength")
    code, out, err = cli("run", scene, "--group-by", "folder", "--max-seconds", "10")
    assert code == 0, err
    assert "camera 1 (folder cam1, 8 images)" in out and "1-sigma camera 2" in out
    report = json.loads((scene / "autocal" / "report.json").read_text())
    assert [c["group_key"] for c in report["cameras"]] == ["folder cam1", "folder cam2"]
    assert_both_recovered([np.array(c["K"]) for c in report["cameras"]], [c["certified"] for c in report["cameras"]])
    written = pycolmap.Reconstruction(str(scene / "autocal" / "sparse"))
    assert len(written.cameras) == 2
    metadata = json.loads((scene / "autocal" / "sparse" / MODEL_METADATA_FILE).read_text())
    assert metadata["cameras"] == report["cameras"]
