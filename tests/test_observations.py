import logging
import os

import numpy as np
import pycolmap
import pytest

from colmap_autocal.errors import AutocalError
from colmap_autocal.io.model import observations_from_reconstruction, read_model, write_metric_model
from colmap_autocal.projective.incremental import read_input
from colmap_autocal.testing import synthetic
from colmap_autocal.testing.handeye_scenes import distort_keypoints

# .ci/run runs these again at the lowest supported pycolmap
pytestmark = pytest.mark.pycolmap_api

ARRAY_FIELDS = (
    "image_ids",
    "camera_ids",
    "image_sizes",
    "point_ids",
    "obs_image",
    "obs_point",
    "obs_xy",
    "cam_from_world",
    "K",
    "points_xyz",
)


def _write(reconstruction, folder, text=False):
    folder.mkdir(parents=True, exist_ok=True)
    (reconstruction.write_text if text else reconstruction.write_binary)(str(folder))
    return folder


def _model(num_images=5, cameras=None, track_length=None, seed=0):
    """A small hand-built model: optional per-image cameras, optional short tracks."""
    scene = synthetic.random_scene(num_images, 0.1, seed, num_points=20)
    rec = pycolmap.Reconstruction()
    cameras = cameras or [pycolmap.Camera(model="PINHOLE", width=1000, height=1000, params=[500, 500, 500, 500])]
    for cid, cam in enumerate(cameras, start=1):
        cam.camera_id = cid
        rec.add_camera_with_trivial_rig(cam)
    obs = scene.observations
    for i in range(num_images):
        rows = obs.obs_image == i
        # one spare keypoint (last) that no track uses
        keypoints = np.vstack([obs.obs_xy[rows], [[10.0, 10.0]]])
        camera_id = min(i + 1, len(cameras))
        image = pycolmap.Image(name=f"im{i}.jpg", keypoints=keypoints, camera_id=camera_id, image_id=i + 1)
        pose = scene.cam_from_world[i]
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(pycolmap.Rotation3d(pose[:, :3]), pose[:, 3]))
    for j in range(scene.num_points):
        track = pycolmap.Track()
        for i in range(num_images if track_length is None else track_length):
            track.add_element(i + 1, j)
        rec.add_point3D(scene.points[j], track)
    return rec, scene


@pytest.mark.parametrize("text", [False, True])
def test_round_trip_without_loss(tmp_path, text):
    scene = synthetic.random_scene(6, 0.5, seed=21)
    out = tmp_path / "metric"
    written = write_metric_model(scene.observations, scene.K, scene.cam_from_world, scene.points, out, text=text)
    assert (out / ("cameras.txt" if text else "cameras.bin")).is_file()
    back = read_model(out)
    assert back.source == out
    assert back.image_names == scene.observations.image_names
    for field in ARRAY_FIELDS:
        a, b = getattr(back, field), getattr(scene.observations, field)
        assert a.shape == b.shape, field
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-9, err_msg=field)
    assert written.num_points3D() == scene.num_points
    camera = written.cameras[1]
    assert camera.model_name == "PINHOLE"
    np.testing.assert_allclose(camera.params, [500.0, 500.0, 500.0, 500.0])
    # nothing but the model is left next to it
    assert [p.name for p in tmp_path.iterdir()] == ["metric"]


def test_read_keeps_only_registered_images_and_tracks_of_two(tmp_path):
    rec, scene = _model(num_images=6)
    extra_track = pycolmap.Track()
    extra_track.add_element(1, 20)  # the spare keypoint: a track of length 1 must not become a point
    single_id = rec.add_point3D(np.zeros(3), extra_track)
    rec.deregister_frame(3)
    obs = read_model(_write(rec, tmp_path / "m"))
    assert obs.image_ids.tolist() == [1, 2, 4, 5, 6]
    assert obs.num_points == 20 and single_id not in obs.point_ids
    assert len(obs.obs_xy) == 5 * 20
    assert set(obs.obs_image.tolist()) == set(range(5))
    # pixels and poses are those of the images they belong to
    for k in range(0, len(obs.obs_xy), 17):
        i, j = obs.obs_image[k], obs.obs_point[k]
        image_index = int(obs.image_ids[i]) - 1
        rows = np.flatnonzero(scene.observations.obs_image == image_index)
        np.testing.assert_allclose(obs.obs_xy[k], scene.observations.obs_xy[rows[j]])
    np.testing.assert_allclose(obs.cam_from_world[2], scene.cam_from_world[3], atol=1e-12)


def test_missing_folder_file_and_database_give_one_line_errors(tmp_path):
    with pytest.raises(AutocalError, match="no such model folder") as error:
        read_model(tmp_path / "nope")
    assert str(tmp_path / "nope") in str(error.value)
    a_file = tmp_path / "file.txt"
    a_file.write_text("x")
    with pytest.raises(AutocalError, match="not a folder"):
        read_model(a_file)
    with pytest.raises(AutocalError, match="no such database file") as error:
        read_input(tmp_path / "database.db")
    assert "database.db" in str(error.value)


def test_unreadable_folders(tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(AutocalError, match="no COLMAP model here: none of cameras, images, points3D") as error:
        read_model(empty)
    assert str(empty) in str(error.value) and "\n" not in str(error.value)
    garbage = tmp_path / "garbage"
    garbage.mkdir()
    for name in ("cameras.bin", "images.bin", "points3D.bin"):
        (garbage / name).write_bytes(b"\x07 not a model")
    with pytest.raises(AutocalError, match="cannot read a COLMAP model"):
        read_model(garbage)


def test_too_few_images_and_no_points(tmp_path):
    rec, _ = _model(num_images=2)
    with pytest.raises(AutocalError, match="2 registered image") as error:
        read_model(_write(rec, tmp_path / "two"))
    assert "two" in str(error.value)
    rec, _ = _model(num_images=4)
    for fid in (2, 3):
        rec.deregister_frame(fid)
    with pytest.raises(AutocalError, match="2 registered image"):
        read_model(_write(rec, tmp_path / "dereg"))
    rec, _ = _model(num_images=4, track_length=1)
    with pytest.raises(AutocalError, match="no 3D points"):
        read_model(_write(rec, tmp_path / "nopoints"))


def _pinhole(f, width=1000, height=1000):
    return pycolmap.Camera(model="PINHOLE", width=width, height=height, params=[f, f, width / 2, height / 2])


def test_several_cameras_are_read_with_their_ids(tmp_path):
    rec, _ = _model(num_images=4, cameras=[_pinhole(500), _pinhole(510), _pinhole(505), _pinhole(500)])
    folder = _write(rec, tmp_path / "multi")
    assert read_model(folder).camera_ids.tolist() == [1, 2, 3, 4]  # grouped by stratified/groups.py
    obs = read_model(folder, single_camera=True)
    assert obs.camera_ids.tolist() == [1, 2, 3, 4]
    np.testing.assert_allclose(obs.K[:, 0, 0], [500, 510, 505, 500])


def test_identical_duplicate_cameras_are_one_camera(tmp_path):
    rec, _ = _model(num_images=3, cameras=[_pinhole(500), _pinhole(500), _pinhole(500)])
    obs = read_model(_write(rec, tmp_path / "dup"))
    assert obs.num_images == 3


def test_single_camera_needs_equal_image_sizes(tmp_path):
    rec, _ = _model(num_images=3, cameras=[_pinhole(500), _pinhole(500, 1000, 1000), _pinhole(500, 1200, 1000)])
    with pytest.raises(AutocalError, match="different sizes"):
        read_model(_write(rec, tmp_path / "sizes"), single_camera=True)


def test_write_refuses_to_overwrite_the_input(tmp_path):
    scene = synthetic.random_scene(4, 0.0, seed=1)
    source = tmp_path / "scene" / "sparse" / "0"
    write_metric_model(scene.observations, scene.K, scene.cam_from_world, scene.points, source)
    obs = read_model(source)
    before = {p.name: p.read_bytes() for p in source.iterdir()}
    for target in (source, source.parent, tmp_path / "scene", tmp_path / "scene" / "sparse" / "." / "0"):
        with pytest.raises(AutocalError, match="refusing to write the output model here: it (is|contains) the input model"):
            write_metric_model(obs, scene.K, obs.cam_from_world, obs.points_xyz, target)
    assert {p.name: p.read_bytes() for p in source.iterdir()} == before
    # a sibling is fine
    write_metric_model(obs, scene.K, obs.cam_from_world, obs.points_xyz, tmp_path / "scene" / "autocal")
    assert read_model(tmp_path / "scene" / "autocal").num_images == 4


def test_write_replaces_an_old_model_but_not_other_files(tmp_path):
    scene = synthetic.random_scene(4, 0.0, seed=2)
    out = tmp_path / "out"
    write_metric_model(scene.observations, scene.K, scene.cam_from_world, scene.points, out, text=True)
    K2 = scene.K.copy()
    K2[0, 0] = 777.0
    write_metric_model(scene.observations, K2, scene.cam_from_world, scene.points, out)
    assert sorted(os.listdir(out)) == sorted(f"{s}.bin" for s in ("cameras", "images", "points3D", "rigs", "frames"))
    assert read_model(out).K[0, 0, 0] == 777.0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
    (out / "notes.md").write_text("mine")
    with pytest.raises(AutocalError, match="not a COLMAP model"):
        write_metric_model(scene.observations, scene.K, scene.cam_from_world, scene.points, out)
    assert (out / "notes.md").read_text() == "mine"
    a_file = tmp_path / "file"
    a_file.write_text("x")
    with pytest.raises(AutocalError, match="not a folder"):
        write_metric_model(scene.observations, scene.K, scene.cam_from_world, scene.points, a_file)


def test_write_warns_about_dropped_skew(tmp_path, caplog):
    scene = synthetic.random_scene(3, 0.0, seed=3)
    K = scene.K.copy()
    K[0, 1] = 5.0
    with caplog.at_level(logging.WARNING, logger="colmap_autocal.io.model"):
        rec = write_metric_model(scene.observations, K, scene.cam_from_world, scene.points, tmp_path / "s")
    assert any("skew" in r.message for r in caplog.records)
    np.testing.assert_allclose(rec.cameras[1].calibration_matrix(), scene.K)
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="colmap_autocal.io.model"):
        write_metric_model(scene.observations, scene.K, scene.cam_from_world, scene.points, tmp_path / "t")
    assert not any("skew" in r.message for r in caplog.records)


def test_distortion_is_reported_not_silently_used(tmp_path, caplog):
    radial = pycolmap.Camera(model="SIMPLE_RADIAL", width=1000, height=1000, params=[500, 500, 500, 0.02])
    rec, _ = _model(num_images=3, cameras=[radial])
    with caplog.at_level(logging.WARNING, logger="colmap_autocal.io.model"):
        obs = read_model(_write(rec, tmp_path / "radial"))
    assert any("distortion" in r.message for r in caplog.records)
    np.testing.assert_allclose(obs.K[0], [[500, 0, 500], [0, 500, 500], [0, 0, 1]])



def _distorted_model(model: str, params: list[float]):
    """:func:`_model` through a COLMAP camera with distortion: (reconstruction, the pinhole keypoints' Observations).

    ``params`` start with fx, fy, cx, cy (OPENCV) or f, cx, cy (SIMPLE_RADIAL); the keypoints are the pinhole
    projections moved by the camera's distortion (pycolmap's img_from_cam).
    """
    camera = pycolmap.Camera(model=model, width=1000, height=1000, params=params)
    K = np.asarray(camera.calibration_matrix())
    pinhole = pycolmap.Camera(model="PINHOLE", width=1000, height=1000, params=K[[0, 1, 0, 1], [0, 1, 2, 2]])
    rec, _ = _model(num_images=4, cameras=[pinhole])
    reference = observations_from_reconstruction(rec)
    distort_keypoints(rec, camera)
    return rec, reference


@pytest.mark.parametrize("model, params", [("OPENCV", [520, 510, 480, 530, -0.2, 0.05, 1e-3, -5e-4]),
                                           ("SIMPLE_RADIAL", [500, 500, 500, 0.4])])
def test_undistort_gives_back_the_pinhole_keypoints(tmp_path, model, params, caplog):
    rec, reference = _distorted_model(model, params)
    folder = _write(rec, tmp_path / model)
    as_measured = read_model(folder)
    with caplog.at_level(logging.INFO, logger="colmap_autocal.io.model"):
        undistorted = read_model(folder, undistort=True)
    assert any("undistorted by its parameters" in r.message for r in caplog.records)
    assert np.max(np.abs(as_measured.obs_xy - reference.obs_xy)) > 5.0  # the distortion matters here
    np.testing.assert_allclose(undistorted.obs_xy, reference.obs_xy, atol=1e-6)
    np.testing.assert_array_equal(undistorted.obs_point, reference.obs_point)
    np.testing.assert_allclose(undistorted.K, reference.K)


def test_keypoints_that_cannot_be_undistorted_are_left_out(caplog):
    rec, reference = _distorted_model("SIMPLE_RADIAL", [500, 500, 500, 0.0])
    # A strong barrel distortion folds back beyond a radius: pycolmap cannot undistort keypoints out there.
    rec.camera(1).params = [500, 500, 500, -3.0]
    xy = np.array([p.xy for im in rec.images.values() for p in im.points2D if p.has_point3D()])
    fails = int(np.sum(~np.isfinite(rec.camera(1).cam_from_img(xy)).all(axis=1)))
    assert 0 < fails < len(xy) - 10
    with caplog.at_level(logging.WARNING, logger="colmap_autocal.io.model"):
        obs = observations_from_reconstruction(rec, undistort=True)
    assert any(f"{fails} keypoint(s) cannot be undistorted" in r.message for r in caplog.records)
    assert np.all(np.isfinite(obs.obs_xy))
    assert len(obs.obs_xy) <= len(reference.obs_xy) - fails
    assert np.all(np.bincount(obs.obs_point) >= 2)
