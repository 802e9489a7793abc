import numpy as np
import pytest

from colmap_autocal.reprojection import model_reprojection_rms, reprojection_rms
from colmap_autocal.testing import synthetic
from colmap_autocal.testing.metrics import orthogonality_deviation_deg, parallelism_deviation_deg, plane_normal

IDENTITY_POSE = np.hstack([np.eye(3), np.zeros((3, 1))])


def _exact_normalized(scene):
    """Noise-free normalized projections, in the scene's observation order."""
    obs = scene.observations
    cams = np.einsum("ij,mjk->mik", scene.K_normalized, scene.cam_from_world)
    X = np.hstack([scene.points, np.ones((scene.num_points, 1))])
    uvw = np.einsum("kij,kj->ki", cams[obs.obs_image], X[obs.obs_point])
    return uvw[:, :2] / uvw[:, 2:]


def _centres(scene):
    R, t = scene.cam_from_world[:, :, :3], scene.cam_from_world[:, :, 3]
    return -np.einsum("mji,mj->mi", R, t)


def test_random_scene_is_reproducible_and_seed_dependent():
    a = synthetic.random_scene(5, 0.5, seed=11)
    b = synthetic.random_scene(5, 0.5, seed=11)
    c = synthetic.random_scene(5, 0.5, seed=12)
    for field in ("points", "cam_from_world", "observations_normalized", "projective_cameras", "plane_at_infinity"):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
    assert not np.allclose(a.points, c.points)
    assert not np.allclose(a.plane_at_infinity, c.plane_at_infinity)


@pytest.mark.parametrize("seed", range(5))
@pytest.mark.parametrize("image_size", [(1000, 1000), (1024, 768)])
def test_random_scene_geometry_follows_table1_protocol(seed, image_size):
    scene = synthetic.random_scene(10, 0.0, seed, image_size=image_size)
    assert scene.num_views == 10 and scene.num_points == 100
    np.testing.assert_array_equal(scene.cam_from_world[0], IDENTITY_POSE)
    np.testing.assert_allclose(scene.K_normalized, np.eye(3), atol=1e-15)
    # rotations are rotations
    for pose in scene.cam_from_world:
        np.testing.assert_allclose(pose[:, :3] @ pose[:, :3].T, np.eye(3), atol=1e-12)
        assert np.linalg.det(pose[:, :3]) > 0
    # points fill a cube of side 20: the frame moved, distances did not
    spread = np.linalg.norm(scene.points[:, None] - scene.points[None], axis=2).max()
    assert 20.0 < spread <= 20.0 * np.sqrt(3) + 1e-9
    # cameras at the nominal distance 40 (+-5% jitter) from the cube centre (~ the centroid)
    distance = np.linalg.norm(_centres(scene) - scene.points.mean(axis=0), axis=1)
    assert np.all(distance > 40 * 0.95 - 3.0) and np.all(distance < 40 * 1.05 + 3.0)
    # in front of every camera and inside every image
    obs = scene.observations
    X = np.hstack([scene.points, np.ones((scene.num_points, 1))])
    cam_points = np.einsum("kij,kj->ki", scene.cam_from_world[obs.obs_image], X[obs.obs_point])
    assert np.all(cam_points[:, 2] > 0)
    assert np.all(obs.obs_xy > 0) and np.all(obs.obs_xy < np.array(image_size))
    assert len(set(obs.image_names)) == 10


def test_projective_scene_is_eq4_transform_of_the_metric_one():
    scene = synthetic.random_scene(8, 0.0, seed=3)
    H = scene.projective_transform
    K = scene.K_normalized
    p = scene.plane_at_infinity[:3]
    np.testing.assert_allclose(H[:3, :3], K)
    np.testing.assert_allclose(H[3], np.append(-p @ K, 1.0))
    np.testing.assert_array_equal(scene.projective_cameras[0], IDENTITY_POSE)
    plane = np.linalg.inv(H).T @ np.array([0.0, 0.0, 0.0, 1.0])
    np.testing.assert_allclose(plane / plane[3], scene.plane_at_infinity, atol=1e-15)
    for P, pose in zip(scene.projective_cameras, scene.cam_from_world):
        np.testing.assert_allclose(P @ H, K @ pose, atol=1e-12)
    np.testing.assert_allclose(scene.projective_points, np.hstack([scene.points, np.ones((scene.num_points, 1))]) @ H.T)
    # the projective scene reproduces the observations (noise-free here)
    rms = reprojection_rms(
        scene.projective_cameras,
        scene.projective_points,
        scene.observations.obs_image,
        scene.observations.obs_point,
        scene.observations_normalized,
    )
    assert rms < 1e-12
    # the plane sent to infinity stays clear of points and camera centres (quasi-affine H)
    side = 1.0 - np.vstack([scene.points, _centres(scene)]) @ K.T @ p
    assert np.all(side >= synthetic.PLANE_CLEARANCE - 1e-12)
    assert np.all(np.abs(p) > 0)


def test_noise_has_the_requested_std_in_normalized_and_pixel_units():
    scene = synthetic.random_scene(20, 1.0, seed=5)
    residual = scene.observations_normalized - _exact_normalized(scene)
    assert abs(residual.std() / 0.01 - 1.0) < 0.05
    assert abs(residual.mean()) < 0.001
    assert scene.noise_normalized == pytest.approx(0.01)
    assert scene.noise_pixels == pytest.approx(0.01 * 500)
    # the pycolmap model carries the same noisy pixels
    rms = model_reprojection_rms(scene.reconstruction)
    assert rms == pytest.approx(5.0, rel=0.05)
    T = scene.normalization
    pixels = scene.observations.obs_xy
    np.testing.assert_allclose(pixels @ T[:2, :2].T + T[:2, 2], scene.observations_normalized, atol=1e-12)


def test_noise_free_model_reprojects_exactly():
    scene = synthetic.random_scene(5, 0.0, seed=2)
    assert model_reprojection_rms(scene.reconstruction) < 1e-9
    assert scene.reconstruction.num_reg_images() == 5
    assert scene.reconstruction.num_points3D() == 100
    camera = scene.reconstruction.cameras[1]
    assert camera.model_name == "PINHOLE"
    np.testing.assert_allclose(camera.calibration_matrix(), scene.K)


@pytest.mark.parametrize("seed", range(4))
def test_grid_scene_structure_and_camera_placement(seed):
    scene = synthetic.grid_scene(10, 0.0, seed)
    grid = scene.grid
    assert scene.num_points == 75 and grid.point_indices.shape == (30, 5)
    np.testing.assert_array_equal(scene.cam_from_world[0], IDENTITY_POSE)
    # true points: lines straight, parallel where labelled, perpendicular otherwise
    assert parallelism_deviation_deg(scene.points, grid) < 1e-6
    assert orthogonality_deviation_deg(scene.points, grid) < 1e-6
    spread = np.ptp(scene.points @ np.linalg.svd(scene.points - scene.points.mean(0))[2].T, axis=0).max()
    assert 15.0 < spread < 35.0  # about the size of the random scene's cube
    # every camera sits on the side of each grid that the other two grids are on
    centres = _centres(scene)
    for a in range(3):
        on_plane = scene.points[grid.plane_point_indices[a]]
        others = np.delete(scene.points, grid.plane_point_indices[a], axis=0)
        normal = plane_normal(on_plane)
        normal *= np.sign(np.mean((others - on_plane.mean(0)) @ normal))
        assert np.all((centres - on_plane.mean(0)) @ normal > 5.0)
    obs = scene.observations
    assert np.all(obs.obs_xy > 0) and np.all(obs.obs_xy < 1000)
    assert model_reprojection_rms(scene.reconstruction) < 1e-9


def test_grid_scene_lines_are_the_labelled_ones():
    points, grid = synthetic.grid_points()
    for idx, axis, plane in zip(grid.point_indices, grid.direction_axis, grid.plane_axis):
        steps = np.diff(points[idx], axis=0)
        expected = np.zeros(3)
        expected[axis] = synthetic.GRID_SPACING
        np.testing.assert_allclose(steps, np.tile(expected, (4, 1)))
        assert np.all(points[idx][:, plane] == 0) and axis != plane
    assert len(np.unique(points, axis=0)) == 75
    assert np.bincount(grid.direction_axis).tolist() == [10, 10, 10]


def test_wrong_intrinsics_model_is_visibly_off_and_the_truth_is_not():
    model, truth = synthetic.wrong_intrinsics_model(20, 0.1, seed=4)
    camera = model.cameras[1]
    np.testing.assert_allclose(camera.params, [600.0, 600.0, 512.0 + 80.0, 384.0 + 80.0])
    assert truth.K[0, 0] == 1000.0 and truth.image_size == (1024, 768)
    truth_rms = model_reprojection_rms(truth.reconstruction)
    wrong_rms = model_reprojection_rms(model)
    assert truth_rms == pytest.approx(truth.noise_pixels, rel=0.15)
    assert wrong_rms > 5.0 * truth_rms
    # BA moved the poses away from the truth (it compensated what it could)
    assert model.num_reg_images() == 20 and model.num_points3D() == 100
    moved = max(
        np.abs(model.image(i).cam_from_world().matrix() - truth.cam_from_world[i - 1]).max() for i in range(1, 21)
    )
    assert moved > 1e-3


def test_wrong_intrinsics_true_principal_point_is_configurable():
    _, truth = synthetic.wrong_intrinsics_model(5, 0.0, seed=1, principal_point_true=(530.0, 370.0))
    np.testing.assert_allclose(truth.K[:2, 2], [530.0, 370.0])
    assert model_reprojection_rms(truth.reconstruction) < 1e-9
