"""COLMAP through pycolmap: images -> model, the COLMAP peers, synthetic datasets, bad input."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest
from scipy.spatial.transform import Rotation

from colmap_autocal.errors import AutocalError
from colmap_autocal.pipeline.colmap import (
    DEFAULT_FOCAL_FACTOR,
    Intrinsics,
    build_database,
    colmap_global,
    colmap_incremental,
    reconstruct_from_images,
)
from colmap_autocal.reprojection import model_reprojection_errors as reprojection_errors
from colmap_autocal.testing.datasets import SYNTHETIC_CASES, synthesize_case, synthesize_colmap_dataset

# .ci/run runs these again at the lowest supported pycolmap
pytestmark = pytest.mark.pycolmap_api

SAMPLES = Path(__file__).resolve().parents[1] / "sample_scenes"


def snapshot(folder: Path) -> dict[str, tuple[int, int]]:
    return {str(p.relative_to(folder)): (p.stat().st_size, p.stat().st_mtime_ns) for p in folder.rglob("*")}


def similarity(source: np.ndarray, target: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """s, R, t minimising |s R source + t - target| (Umeyama)."""
    mu_s, mu_t = source.mean(0), target.mean(0)
    S, T = source - mu_s, target - mu_t
    U, D, Vt = np.linalg.svd(T.T @ S)
    sign = np.diag([1, 1, np.sign(np.linalg.det(U @ Vt))])
    R = U @ sign @ Vt
    s = np.trace(np.diag(D) @ sign) / (S**2).sum()
    return s, R, mu_t - s * R @ mu_s


def test_reconstruct_sample_scene_matches_truth(tmp_path):
    """The only slow test (~15 s): SIFT, exhaustive matching and incremental mapping of
    every other image of the robot_arm scene. Every image registers, the error is
    sub-pixel, the poses are the true ones up to a similarity, and nothing is written
    beside the images."""
    scene = SAMPLES / "robot_arm"
    truth = json.loads((scene / "truth.json").read_text())
    truth["images"] = {name: truth["images"][name] for name in sorted(truth["images"])[::2]}
    before = snapshot(scene)
    stages = []
    model = reconstruct_from_images(
        scene / "images", tmp_path / "work", image_names=list(truth["images"]),
        progress=lambda stage, done, total: stages.append((stage, done, total)),
    )
    assert snapshot(scene) == before
    assert (tmp_path / "work" / "database.db").is_file()
    assert {stage for stage, _, _ in stages} == {"extract features", "match features", "incremental mapping"}
    assert ("incremental mapping", len(truth["images"]), len(truth["images"])) in stages

    assert model.num_reg_images() == len(truth["images"])
    assert len(model.cameras) == 1
    camera = next(iter(model.cameras.values()))
    assert camera.model_name == "PINHOLE"
    # COLMAP keeps the principal point where it assumed it, the centre.
    assert (camera.principal_point_x, camera.principal_point_y) == (truth["width"] / 2, truth["height"] / 2)
    errors = reprojection_errors(model)
    assert errors.size > 1500
    assert errors.mean() < 1.0
    image = next(iter(model.images.values()))
    spot = [
        np.linalg.norm(image.project_point(model.points3D[p.point3D_id].xyz) - p.xy)
        for p in image.points2D
        if p.has_point3D()
    ]
    assert np.allclose(errors[: len(spot)], spot)  # pycolmap's own projection agrees

    images = {image.name: image for image in model.images.values()}
    names = sorted(images)
    true_poses = [np.array(truth["images"][n]["cam_from_world"]) for n in names]
    true_centres = np.array([-P[:3, :3].T @ P[:3, 3] for P in true_poses])
    centres = np.array([images[n].projection_center() for n in names])
    s, R, t = similarity(centres, true_centres)
    extent = np.linalg.norm(true_centres - true_centres.mean(0), axis=1).max()
    assert np.abs(s * centres @ R.T + t - true_centres).max() < 0.05 * extent
    # With the principal point fixed at the centre, each camera turns to absorb the offset.
    fx, fy, cx, cy = truth["params"]
    absorbed = np.degrees(np.arctan(np.hypot(cx - camera.principal_point_x, cy - camera.principal_point_y) / fx))
    for name, P in zip(names, true_poses):
        rotation = images[name].cam_from_world().rotation.matrix() @ R.T
        assert np.degrees(Rotation.from_matrix(rotation @ P[:3, :3].T).magnitude()) < absorbed + 0.5


def test_empty_folder_is_a_clear_error(tmp_path):
    (tmp_path / "images").mkdir()
    (tmp_path / "images" / "notes.txt").write_text("not an image")
    with pytest.raises(AutocalError, match="no images") as info:
        reconstruct_from_images(tmp_path / "images", tmp_path / "work")
    assert info.value.path == tmp_path / "images"
    with pytest.raises(AutocalError, match="does not exist"):
        reconstruct_from_images(tmp_path / "missing", tmp_path / "work")
    assert not (tmp_path / "work").exists()


def test_unreadable_image_is_named(tmp_path):
    images = tmp_path / "images"
    images.mkdir()
    for name in ("img_00.jpg", "img_01.jpg"):
        shutil.copy(SAMPLES / "corner" / "images" / name, images / name)
    (images / "img_02.jpg").write_bytes(b"\xff\xd8\xff\xe0 truncated jpeg")
    with pytest.raises(AutocalError, match="cannot read") as info:
        build_database(images, tmp_path / "work")
    assert info.value.path == images / "img_02.jpg"


def test_inputs_are_never_written(tmp_path):
    images = tmp_path / "images"
    images.mkdir()
    shutil.copy(SAMPLES / "corner" / "images" / "img_00.jpg", images / "a.jpg")
    with pytest.raises(AutocalError, match="only 1 image"):
        build_database(images, tmp_path / "work")
    for name in ("b.jpg", "c.jpg"):
        shutil.copy(images / "a.jpg", images / name)
    with pytest.raises(AutocalError, match="must not be inside the image folder"):
        build_database(images, images / "work")
    with pytest.raises(AutocalError, match="sequential"):
        build_database(images, tmp_path / "work", matcher="vocabtree")
    with pytest.raises(AutocalError, match="no such image") as info:
        build_database(images, tmp_path / "work", image_names=["a.jpg", "b.jpg", "z.jpg"])
    assert info.value.path == images / "z.jpg"
    assert sorted(p.name for p in images.iterdir()) == ["a.jpg", "b.jpg", "c.jpg"]


def test_synthetic_dataset_holds_truth_and_a_wrong_prior(tmp_path):
    """Seeded: the same seed gives the same keypoints; the database camera is the prior
    (5x off, centred), the truth model the requested K; the two-view geometries come
    from the noisy keypoints (re-verified), not from the noise-free truth."""
    small = dict(true_intrinsics=Intrinsics(800, 800, 552, 354), prior_focal=4000, num_frames=6, num_points3D=150)
    a = synthesize_colmap_dataset(tmp_path / "a", seed=7, **small)
    b = synthesize_colmap_dataset(tmp_path / "b", seed=7, **small)
    c = synthesize_colmap_dataset(tmp_path / "c", seed=8, **small)
    assert a.truth.num_reg_images() == 6
    truth_camera = next(iter(a.truth.cameras.values()))
    assert np.allclose(truth_camera.params, [800, 800, 552, 354])
    assert pycolmap.Reconstruction(a.truth_path).num_points3D() == a.truth.num_points3D()
    dbs = [pycolmap.Database.open(str(d.database_path)) for d in (a, b, c)]
    try:
        (camera,) = dbs[0].read_all_cameras()
        assert np.allclose(camera.params, [4000, 4000, 512, 384]) and not camera.has_prior_focal_length
        kp = [db.read_keypoints(1)[:, :2] for db in dbs]
        assert np.array_equal(kp[0], kp[1]) and not np.array_equal(kp[0], kp[2])
        # keypoints = true projections + 0.5 px noise
        image = a.truth.images[1]
        pose = image.cam_from_world().matrix()
        observed = [(i, p.point3D_id) for i, p in enumerate(image.points2D) if p.has_point3D()]
        xyz = np.array([a.truth.points3D[pid].xyz for _, pid in observed])
        projected = np.asarray(truth_camera.img_from_cam(xyz @ pose[:, :3].T + pose[:, 3]))
        residual = kp[0][[i for i, _ in observed]] - projected
        assert 0.35 < residual.std() < 0.65
        pair_ids, geometries = dbs[0].read_two_view_geometries()
        assert len(geometries) == 15
        K = truth_camera.calibration_matrix()
        for pair_id, geometry in zip(pair_ids[:5], geometries[:5]):
            id1, id2 = pycolmap.pair_id_to_image_pair(pair_id)
            P1, P2 = (a.truth.images[i].cam_from_world().matrix() for i in (id1, id2))
            rel = np.vstack([P2, [0, 0, 0, 1]]) @ np.linalg.inv(np.vstack([P1, [0, 0, 0, 1]]))
            tx = np.array([[0, -rel[2, 3], rel[1, 3]], [rel[2, 3], 0, -rel[0, 3]], [-rel[1, 3], rel[0, 3], 0]])
            F_true = np.linalg.inv(K).T @ tx @ rel[:3, :3] @ np.linalg.inv(K)
            F_true, F = F_true / np.linalg.norm(F_true), geometry.F / np.linalg.norm(geometry.F)
            distance = min(np.linalg.norm(F - F_true), np.linalg.norm(F + F_true))
            assert 1e-9 < distance < 0.05
    finally:
        for db in dbs:
            db.close()


def test_colmap_peers_on_a_synthetic_dataset(tmp_path):
    """Both peers register the views of a synthetic scene; COLMAP recovers the focal from
    a prior 5x off but keeps the principal point at the centre, which is what makes its
    reprojection error exceed the keypoint noise."""
    data = synthesize_colmap_dataset(
        tmp_path / "data", seed=1, true_intrinsics=Intrinsics(800, 800, 552, 354), prior_focal=4000,
        num_frames=8, num_points3D=200,
    )
    truth = data.true_intrinsics
    before = data.database_path.read_bytes()
    for peer in (colmap_incremental, colmap_global):
        result = peer(data.database_path, tmp_path / peer.__name__)
        assert result.num_registered >= 7 and result.num_images == 8
        (k,) = result.intrinsics
        assert abs(k.fx / truth.fx - 1) < 0.02 and abs(k.fy / truth.fy - 1) < 0.02
        assert (k.cx, k.cy, k.skew) == (data.width / 2, data.height / 2, 0.0)
        assert result.mean_reprojection_error > 0.63  # 0.5 px noise alone gives 0.5 sqrt(pi/2)
        assert result.model_path.is_dir() and result.seconds > 0
        assert (result.view_graph_intrinsics is None) == (peer is colmap_incremental)
    assert data.database_path.read_bytes() == before  # both peers worked on copies


def test_too_few_images_and_mapping_failure(tmp_path):
    two = synthesize_colmap_dataset(
        tmp_path / "two", seed=0, true_intrinsics=Intrinsics(900, 900, 540, 400), num_frames=2, num_points3D=200
    )
    for peer in (colmap_incremental, colmap_global):
        with pytest.raises(AutocalError, match="only 2 image"):
            peer(two.database_path, tmp_path / "two_out")
    none = synthesize_colmap_dataset(
        tmp_path / "none", seed=0, true_intrinsics=Intrinsics(900, 900, 540, 400), num_frames=4, num_points3D=100
    )
    db = pycolmap.Database.open(str(none.database_path))
    db.clear_two_view_geometries()
    db.close()
    with pytest.raises(AutocalError, match="could not reconstruct"):
        colmap_incremental(none.database_path, tmp_path / "none_out")
    with pytest.raises(AutocalError, match="does not exist"):
        colmap_incremental(tmp_path / "nothing.db", tmp_path / "nothing_out")
    with pytest.raises(AutocalError, match="must not be the folder of the input database"):
        colmap_incremental(none.database_path, none.database_path.parent)


def test_synthetic_cases_are_what_they_say(tmp_path):
    """Each case breaks the COLMAP assumption it is named after (1024 x 768 images)."""
    width, height = 1024, 768
    pp = SYNTHETIC_CASES["principal_point_100px"]["true_intrinsics"]
    assert np.isclose(np.hypot(pp.cx - width / 2, pp.cy - height / 2), 100.0)
    tele = SYNTHETIC_CASES["telephoto"]["true_intrinsics"]
    assert tele.fx > 2.5 * max(width, height)
    wide = SYNTHETIC_CASES["prior_5x_off"]
    assert wide["prior_focal"] == 5 * wide["true_intrinsics"].fx
    with pytest.raises(AutocalError, match="unknown synthetic case"):
        synthesize_case("fisheye", tmp_path / "x")


def test_default_prior_is_colmaps():
    assert DEFAULT_FOCAL_FACTOR == pycolmap.ImageReaderOptions().default_focal_length_factor


def test_one_shared_camera_needs_one_image_size(tmp_path):
    images = tmp_path / "images"
    images.mkdir()
    for name in ("a.jpg", "b.jpg"):
        shutil.copy(SAMPLES / "corner" / "images" / "img_00.jpg", images / name)
    cv2.imwrite(str(images / "c.png"), np.zeros((80, 100, 3), np.uint8))
    with pytest.raises(AutocalError, match="2 different sizes"):
        build_database(images, tmp_path / "work")
    assert not (tmp_path / "work").exists()


def test_sequential_matching_shares_one_camera_with_colmaps_default_prior(tmp_path):
    """Five images extracted in two batches still share one camera, which starts at
    f = 1.2 x the larger side with the principal point at the centre and no trusted focal."""
    images = tmp_path / "images"
    images.mkdir()
    for index in range(5):  # half size: SIFT on a loaded machine is the slow part
        image = cv2.imread(str(SAMPLES / "corner" / "images" / f"img_{index:02d}.jpg"))
        cv2.imwrite(str(images / f"img_{index:02d}.png"), cv2.resize(image, (320, 240), interpolation=cv2.INTER_AREA))
    database = build_database(images, tmp_path / "work", matcher="sequential", camera_model="SIMPLE_PINHOLE")
    db = pycolmap.Database.open(str(database))
    try:
        (camera,) = db.read_all_cameras()
        assert camera.model_name == "SIMPLE_PINHOLE"
        assert np.allclose(camera.params, [384.0, 160.0, 120.0]) and not camera.has_prior_focal_length
        assert {image.camera_id for image in db.read_all_images()} == {camera.camera_id}
        assert db.num_images() == 5 and db.num_verified_image_pairs() >= 4
    finally:
        db.close()
