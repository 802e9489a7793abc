"""A COLMAP database (no model) -> projective SfM -> the unchanged pipeline; databases read through private copies."""

import hashlib
import shutil
import sqlite3

import numpy as np
import pycolmap
import pytest

from colmap_autocal.errors import AutocalError
from colmap_autocal.io.database import copy_database, read_database, track_components
from colmap_autocal.pipeline.colmap import colmap_incremental
from colmap_autocal.pipeline.scene import read_database_observations
from colmap_autocal.projective.incremental import read_input
from colmap_autocal.projective.multiview import canonical_cameras, resection_dlt, triangulate
from colmap_autocal.projective.reconstruction import point_homography, projective_reconstruction
from colmap_autocal.reporting.json_report import upgrade_report
from colmap_autocal.stratified.upgrade import upgrade_observations
from colmap_autocal.testing import synthetic
from colmap_autocal.testing.synthetic import write_database


def true_points(scene, observations):
    """(n,) the true point of each track: its pixels must be that point's noisy projections."""
    true_point = np.full(observations.num_points, -1)
    truth = scene.observations
    for k in range(len(observations.obs_image)):
        rows = np.flatnonzero(truth.obs_image == observations.obs_image[k])
        distances = np.linalg.norm(truth.obs_xy[rows] - observations.obs_xy[k], axis=1)
        assert distances.min() < 1e-3  # float32 keypoints
        p = truth.obs_point[rows[np.argmin(distances)]]
        j = observations.obs_point[k]
        assert true_point[j] in (-1, p)
        true_point[j] = p
    return true_point


def _digest(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def noisy(tmp_path_factory):
    scene = synthetic.random_scene(10, 0.1, seed=1)
    path = tmp_path_factory.mktemp("noisy") / "database.db"
    write_database(scene, path, seed=0, wrong_matches=4, spurious_tracks=5)
    before = _digest(path)
    observations = read_input(path)
    assert _digest(path) == before  # the input is only read
    return scene, observations


def test_database_gives_all_views_at_the_noise_level(noisy):
    scene, observations = noisy
    assert not observations.model_frame
    assert observations.num_images == scene.num_views
    np.testing.assert_array_equal(observations.image_ids, np.arange(1, scene.num_views + 1))
    assert np.isnan(observations.cam_from_world).all() and np.isnan(observations.points_xyz).all()
    # Every kept track is one true point (the spurious tracks never survive), each point once;
    # at most 2 tracks are lost per wrong match.
    true_point = true_points(scene, observations)
    assert len(set(true_point.tolist())) == observations.num_points >= scene.num_points - 2 * 4
    assert np.bincount(observations.obs_point).min() >= 3

    reconstruction = projective_reconstruction(observations)
    assert not reconstruction.has_input_frame
    np.testing.assert_array_equal(reconstruction.cameras[0], np.eye(3, 4))
    assert reconstruction.rms_pixels < 1.5 * scene.noise_pixels
    assert reconstruction.rms_pixels > 0.5 * scene.noise_pixels  # not fitting the noise away


def test_outlier_tracks_do_not_survive_in_two_views(tmp_path):
    # 20 views: the spurious tracks get ~100 chances to find two epipolar-consistent views;
    # such a point at a false depth broke the chirality box before points needed 3 views.
    scene = synthetic.random_scene(20, 0.1, seed=0)
    path = tmp_path / "database.db"
    write_database(scene, path, seed=0, wrong_matches=3, spurious_tracks=5)
    observations = read_input(path)
    true_point = true_points(scene, observations)
    assert len(set(true_point.tolist())) == observations.num_points
    assert np.bincount(observations.obs_point).min() >= 3


def test_initial_keyword_starts_from_given_cameras(noisy):
    scene, observations = noisy
    cameras, points = observations.projective_start
    # Any projective change of frame of the start reconstructs the same: P H^-1, H X.
    rng = np.random.default_rng(5)
    H = np.eye(4) + 0.3 * rng.normal(size=(4, 4))
    moved = projective_reconstruction(observations, initial=(cameras @ np.linalg.inv(H), points @ H.T))
    assert moved.rms_pixels < 1.5 * scene.noise_pixels
    assert moved.rms_pixels == pytest.approx(projective_reconstruction(observations).rms_pixels, rel=1e-3)


@pytest.mark.parametrize("noise_percent, tolerance", [(0.0, 1e-4), (0.1, 1e-2)])
def test_pipeline_recovers_K_from_a_database(tmp_path, noise_percent, tolerance):
    scene = synthetic.random_scene(10, noise_percent, seed=1)
    path = tmp_path / "database.db"
    write_database(scene, path, seed=1, wrong_matches=3, spurious_tracks=3)
    observations = read_input(path)
    result = upgrade_observations(observations)
    assert result.certified
    error = np.abs(result.K_certified - scene.K) / scene.K[0, 0]
    assert error.max() < tolerance, result.K_certified
    assert result.behind_cameras == 0
    # No input frame: the plane at infinity is reported in the projective frame, where the
    # true one is H^-T (0, 0, 0, 1) for the H with X_projective ~ H X_true.
    X_true = np.hstack([scene.points[true_points(scene, observations)], np.ones((observations.num_points, 1))])
    H = point_homography(X_true, result.projective.points)
    plane = np.linalg.solve(H.T, [0.0, 0.0, 0.0, 1.0])
    plane *= np.sign(plane[3]) / np.linalg.norm(plane)
    np.testing.assert_allclose(result.plane_at_infinity, plane, atol=30 * tolerance)
    expected = result.plane_at_infinity_projective / np.linalg.norm(result.plane_at_infinity_projective)
    np.testing.assert_allclose(result.plane_at_infinity, expected * np.sign(expected[3]), atol=1e-12)
    assert upgrade_report(result)["plane_at_infinity_frame"] == "projective"


def test_track_components_drop_contradictions():
    # Image 0..2 with 3 keypoints each. Track A: (0,0)-(1,0)-(2,0); track B: (0,1)-(1,1);
    # a wrong match (1,2)-(2,0) and (0,2)-(1,2) makes {(0,2),(1,2),(2,0),(1,0),(0,0)} hold
    # two keypoints of image 0: dropped whole.
    pairs = np.array([[0, 1], [1, 2], [0, 1], [1, 2], [0, 1]])
    matches = [np.array([[0, 0]]), np.array([[0, 0]]), np.array([[1, 1]]), np.array([[2, 0]]), np.array([[2, 2]])]
    obs_image, obs_keypoint, obs_track, conflicting = track_components(np.array([3, 3, 3]), pairs, matches)
    assert conflicting == 1
    np.testing.assert_array_equal(obs_image, [0, 1])
    np.testing.assert_array_equal(obs_keypoint, [1, 1])
    np.testing.assert_array_equal(obs_track, [0, 0])


def test_two_view_and_resection_geometry():
    scene = synthetic.random_scene(3, 0.0, seed=2, num_points=30)
    P = scene.projective_cameras
    X = scene.projective_points
    x = [(X @ Pi.T)[:, :2] / (X @ Pi.T)[:, 2:] for Pi in P]
    # F from the true cameras (x2^T F x1 = 0), then the canonical pair reprojects exactly.
    e2 = P[1] @ np.linalg.svd(P[0])[2][-1]
    skew = np.array([[0, -e2[2], e2[1]], [e2[2], 0, -e2[0]], [-e2[1], e2[0], 0]])
    F = skew @ P[1] @ np.linalg.pinv(P[0])
    P1, P2 = canonical_cameras(F)
    cams = np.stack([P1, P2])
    obs_camera = np.repeat([0, 1], 30)
    obs_point = np.tile(np.arange(30), 2)
    Xc = triangulate(cams, obs_camera, obs_point, np.vstack(x[:2]), 30)
    for c, xc in zip(cams, x[:2]):
        y = Xc @ c.T
        np.testing.assert_allclose(y[:, :2] / y[:, 2:], xc, atol=1e-9)
    P3 = resection_dlt(Xc, x[2])
    y = Xc @ P3.T
    np.testing.assert_allclose(y[:, :2] / y[:, 2:], x[2], atol=1e-9)


@pytest.mark.pycolmap_api
def test_bad_databases_give_one_line_errors(tmp_path):
    with pytest.raises(AutocalError, match="no such database file") as error:
        read_input(tmp_path / "missing.db")
    assert "missing.db" in str(error.value)

    text = tmp_path / "text.db"
    text.write_text("not a database at all\n" * 10)
    with pytest.raises(AutocalError, match="not a COLMAP database") as error:
        read_input(text)
    assert "text.db" in str(error.value)

    other = tmp_path / "other.db"
    connection = sqlite3.connect(other)
    connection.execute("CREATE TABLE things (x INTEGER)")
    connection.commit()
    connection.close()
    with pytest.raises(AutocalError, match="not a COLMAP database"):
        read_input(other)

    empty = tmp_path / "empty.db"
    pycolmap.Database.open(str(empty)).close()
    with pytest.raises(AutocalError, match="no images") as error:
        read_input(empty)
    assert "empty.db" in str(error.value)


def test_too_few_verified_pairs(tmp_path):
    scene = synthetic.random_scene(4, 0.1, seed=3, num_points=40)
    path = tmp_path / "database.db"
    write_database(scene, path, seed=2)
    database = pycolmap.Database.open(str(path))
    try:
        # Matching ran but verification rejected all pairs but one.
        for i in range(1, 5):
            for j in range(i + 1, 5):
                if (i, j) != (1, 2):
                    geometry = database.read_two_view_geometry(i, j)
                    geometry.config = pycolmap.TwoViewGeometryConfiguration.DEGENERATE
                    geometry.inlier_matches = np.zeros((0, 2), dtype=np.uint32)
                    database.delete_two_view_geometry(i, j)
                    database.write_two_view_geometry(i, j, geometry)
    finally:
        database.close()
    with pytest.raises(AutocalError, match="1 verified image pair") as error:
        read_input(path)
    assert "database.db" in str(error.value)


def test_views_that_cannot_be_registered_are_left_out(tmp_path, caplog):
    scene = synthetic.random_scene(5, 0.1, seed=4, num_points=60)
    path = tmp_path / "database.db"
    write_database(scene, path, seed=3, garbage_images=(4,))
    with caplog.at_level("WARNING"):
        observations = read_input(path)
    assert observations.num_images == 4 and 5 not in observations.image_ids
    assert "img004.jpg" in caplog.text

    path = tmp_path / "two.db"
    write_database(scene, path, seed=3, garbage_images=(2, 3, 4))
    with pytest.raises(AutocalError, match="only 2 image") as error:
        read_input(path)
    assert "two.db" in str(error.value)


def test_different_cameras_need_single_camera(tmp_path):
    scene = synthetic.random_scene(4, 0.1, seed=5, num_points=40)
    cameras = [pycolmap.Camera(model="SIMPLE_PINHOLE", width=1000, height=1000, params=[f, 500, 500])
               for f in (1200.0, 1300.0, 1400.0, 1500.0)]
    path = tmp_path / "database.db"
    write_database(scene, path, seed=4, cameras=cameras)
    observations = read_input(path)  # four cameras of one view each: no pair of views of one camera
    assert observations.camera_ids.tolist() == [1, 2, 3, 4]
    with pytest.raises(AutocalError, match="give 0.*--single-camera"):
        upgrade_observations(observations)
    assert read_input(path, single_camera=True).num_images == 4


def test_unverified_and_small_pairs_are_ignored(tmp_path):
    scene = synthetic.random_scene(4, 0.1, seed=6, num_points=40)
    path = tmp_path / "database.db"
    write_database(scene, path, seed=5)
    database = pycolmap.Database.open(str(path))
    try:
        geometry = database.read_two_view_geometry(1, 2)
        geometry.config = pycolmap.TwoViewGeometryConfiguration.WATERMARK
        database.delete_two_view_geometry(1, 2)
        database.write_two_view_geometry(1, 2, geometry)
        geometry = database.read_two_view_geometry(3, 4)
        geometry.inlier_matches = geometry.inlier_matches[:10]
        database.delete_two_view_geometry(3, 4)
        database.write_two_view_geometry(3, 4, geometry)
    finally:
        database.close()
    tracks = read_database(path, min_num_matches=15)
    kept = {tuple(sorted(tracks.image_ids[p])) for p in tracks.pairs}
    assert kept == {(1, 3), (1, 4), (2, 3), (2, 4)}


@pytest.mark.pycolmap_api
def test_database_verified_by_colmap(tmp_path):
    # pycolmap's own synthetic database, matches verified by COLMAP (CALIBRATED/UNCALIBRATED configs,
    # rigs and frames, COLMAP's pair order).
    from colmap_autocal.pipeline.colmap import Intrinsics
    from colmap_autocal.testing.datasets import synthesize_colmap_dataset

    noise_px = 0.5
    dataset = synthesize_colmap_dataset(
        tmp_path, seed=3, true_intrinsics=Intrinsics(1100.0, 1100.0, 592.0, 444.0), num_frames=6,
        num_points3D=120, point2D_noise_px=noise_px,
    )
    observations = read_input(dataset.database_path)
    assert observations.num_images == dataset.truth.num_reg_images() == 6
    assert observations.num_points >= 0.9 * dataset.truth.num_points3D()
    reconstruction = projective_reconstruction(observations)
    assert 0.5 * noise_px < reconstruction.rms_pixels < 1.5 * noise_px


def test_affine_stage_in_a_frame_with_negative_d():
    # A database's SfM frame has det H < 0 against the metric one about half the time; then
    # delta = -1 and d(v) = pi_inf,4 <= 0 on the chirality region, whose closure reaches
    # d = 0. The affine stage once took the sign of d from that rounding-level end and cut
    # the true plane away (certified wrong plane). The same scene in a flipped frame:
    from dataclasses import replace

    from colmap_autocal.projective.chirality import quasi_affine_frames
    from colmap_autocal.stratified.affine import affine_upgrade

    scene = synthetic.random_scene(10, 0.0, seed=1)
    base = projective_reconstruction(scene.observations)  # the model's frame: plane (0, 0, 0, 1)
    G = np.eye(4)
    G[3] = [0.5, -0.3, 2.0, -1.0]  # keeps P_1 = [I|0], det G < 0
    cameras = base.cameras @ np.linalg.inv(G)
    cameras /= np.linalg.norm(cameras, axis=(1, 2), keepdims=True)
    cameras[0] = np.eye(3, 4)
    points = base.points @ G.T
    flipped = replace(base, cameras=cameras, points=points / np.linalg.norm(points, axis=1, keepdims=True),
                      has_input_frame=False, from_input=np.eye(4))
    plane = np.linalg.solve(G.T, np.linalg.solve(base.from_input.T, [0.0, 0.0, 0.0, 1.0]))
    frames = quasi_affine_frames(flipped, point_subset="all")
    assert [frame.delta for frame in frames] == [-1]
    result = affine_upgrade(flipped, frames)
    assert result.certified
    np.testing.assert_allclose(result.plane_at_infinity, plane / plane[3], atol=1e-6)


def test_a_wal_mode_database_folder_is_left_untouched(tmp_path):
    scene = synthetic.random_scene(6, 0.0, seed=4)
    path = tmp_path / "database.db"
    write_database(scene, path, seed=4)
    connection = sqlite3.connect(path)
    assert connection.execute("PRAGMA journal_mode=WAL").fetchone()[0] == "wal"
    connection.close()
    before = {p.name: _digest(p) for p in tmp_path.iterdir()}
    observations = read_input(path)
    assert observations.num_images == 6
    assert {p.name: _digest(p) for p in tmp_path.iterdir()} == before


def _wal_only_database(source, folder):
    """A copy of ``source`` whose rows all wait in its -wal file: committed, never checkpointed.

    The schema is in the main file; the rows are written in WAL mode with automatic
    checkpoints off, and both files are copied while the writer is still open (closing
    the last connection would checkpoint).
    """
    live = folder / "live"
    live.mkdir()
    pycolmap.Database.open(str(live / "database.db")).close()
    writer = sqlite3.connect(live / "database.db")
    try:
        assert writer.execute("PRAGMA journal_mode=WAL").fetchone()[0] == "wal"
        writer.execute("PRAGMA wal_autocheckpoint=0")
        writer.execute("ATTACH DATABASE ? AS source", (str(source),))
        tables = [row[0] for row in writer.execute(
            "SELECT name FROM source.sqlite_master WHERE type='table' AND name NOT LIKE 'sqlite_%'"
        )]
        for table in tables:
            writer.execute(f"INSERT INTO main.{table} SELECT * FROM source.{table}")
        writer.commit()
        frozen = folder / "frozen"
        frozen.mkdir()
        for name in ("database.db", "database.db-wal"):
            shutil.copyfile(live / name, frozen / name)
    finally:
        writer.close()
    path = frozen / "database.db"
    main_only = folder / "main_only.db"
    shutil.copyfile(path, main_only)
    reader = sqlite3.connect(main_only)
    assert reader.execute("SELECT COUNT(*) FROM images").fetchone()[0] == 0  # nothing checkpointed
    reader.close()
    return path


@pytest.fixture(scope="module")
def wal_database(tmp_path_factory):
    scene = synthetic.random_scene(6, 0.0, seed=4)
    folder = tmp_path_factory.mktemp("wal")
    write_database(scene, folder / "source.db", seed=4)
    return scene, _wal_only_database(folder / "source.db", folder)


def test_committed_pages_in_the_wal_file_are_read_by_the_projective_sfm(wal_database):
    scene, path = wal_database
    before = {p.name: _digest(p) for p in path.parent.iterdir()}
    assert read_input(path).num_images == scene.num_views
    assert read_database_observations(path, single_camera=False).num_images == scene.num_views
    assert {p.name: _digest(p) for p in path.parent.iterdir()} == before


@pytest.mark.pycolmap_api
def test_committed_pages_in_the_wal_file_reach_the_mapper(wal_database, tmp_path):
    scene, path = wal_database
    result = colmap_incremental(path, tmp_path / "incremental")
    assert result.num_images == scene.num_views


def test_a_copy_never_replays_a_stale_wal_file(wal_database, tmp_path):
    scene, path = wal_database
    destination = copy_database(path, tmp_path / "database.db")
    assert (tmp_path / "database.db-wal").is_file()
    other = tmp_path / "other.db"
    pycolmap.Database.open(str(other)).close()  # no rows, no -wal
    copy_database(other, destination)
    assert not (tmp_path / "database.db-wal").exists()
    reader = sqlite3.connect(destination)
    assert reader.execute("SELECT COUNT(*) FROM images").fetchone()[0] == 0
    reader.close()
