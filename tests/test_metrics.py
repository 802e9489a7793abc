import numpy as np
import pytest

from colmap_autocal import reprojection
from colmap_autocal.testing import metrics, synthetic
from colmap_autocal.testing.synthetic import GridLines


def test_delta_p_zero_on_truth_and_known_on_perturbation():
    p0 = np.array([0.003, -0.002, 0.005])
    assert metrics.delta_p(p0, p0) == 0.0
    p = p0 * np.array([1.1, 0.8, 1.0])
    assert metrics.delta_p(p, p0) == pytest.approx(np.sqrt(0.1**2 + 0.2**2))
    # 4-vector planes are taken up to scale
    assert metrics.delta_p(-7.0 * np.append(p, 1.0), np.append(p0, 1.0)) == pytest.approx(np.sqrt(0.05))


def test_intrinsics_errors_zero_on_truth_and_known_on_perturbation():
    K0 = np.array([[1.0, 0.0, 0.02], [0.0, 1.05, -0.01], [0.0, 0.0, 1.0]])
    for delta in (metrics.delta_f, metrics.delta_uv, metrics.delta_s):
        assert delta(K0, K0) == 0.0
        assert delta(3.0 * K0, K0) == pytest.approx(0.0, abs=1e-15)  # K is homogeneous
    K = K0.copy()
    K[0, 0] *= 1.1
    K[1, 1] *= 0.95
    K[0, 2] += 0.01
    K[1, 2] -= 0.02
    K[0, 1] = 0.005
    assert metrics.delta_f(K, K0) == pytest.approx(0.15)
    assert metrics.delta_uv(K, K0) == pytest.approx(0.03)
    assert metrics.delta_s(K, K0) == pytest.approx(0.005)


def test_normalized_intrinsics_gives_the_papers_units():
    K_pix = np.array([[500.0, 0.0, 500.0], [0.0, 500.0, 500.0], [0.0, 0.0, 1.0]])
    np.testing.assert_allclose(metrics.normalized_intrinsics(K_pix, (1000, 1000)), np.eye(3))
    # a 10 px principal point error on a 1000 px image is 0.02 normalized units
    K_off = K_pix.copy()
    K_off[0, 2] += 10.0
    assert metrics.delta_uv(
        metrics.normalized_intrinsics(K_off, (1000, 1000)), metrics.normalized_intrinsics(K_pix, (1000, 1000))
    ) == pytest.approx(0.02)


def test_line_angles_known_values():
    theta = 7.0
    t = np.linspace(0.0, 4.0, 5)[:, None]
    d = np.array([np.cos(np.radians(theta)), np.sin(np.radians(theta)), 0.0])
    points = np.vstack([t * np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, 3.0]) + t * d])
    lines = np.array([np.arange(5), np.arange(5, 10)])
    both_x = GridLines(lines, np.array([0, 0]), np.array([2, 2]), np.zeros((3, 0), int))
    assert metrics.parallelism_deviation_deg(points, both_x) == pytest.approx(theta)
    # lines labelled perpendicular at 90 - 7 degrees deviate by 7
    d_perp = np.array([np.cos(np.radians(83.0)), np.sin(np.radians(83.0)), 0.0])
    points_perp = np.vstack([points[:5], t * d_perp])
    x_and_y = GridLines(lines, np.array([0, 1]), np.array([2, 2]), np.zeros((3, 0), int))
    assert metrics.orthogonality_deviation_deg(points_perp, x_and_y) == pytest.approx(theta)
    # homogeneous points with arbitrary scales give the same answer
    X = np.hstack([points, np.ones((10, 1))]) * np.linspace(0.5, 3.0, 10)[:, None]
    assert metrics.parallelism_deviation_deg(X, both_x) == pytest.approx(theta)


def test_grid_measures_zero_on_truth_and_known_under_a_shear():
    points, grid = synthetic.grid_points()
    assert metrics.parallelism_deviation_deg(points, grid) < 1e-9
    assert metrics.orthogonality_deviation_deg(points, grid) < 1e-9
    assert metrics.plane_orthogonality_deviation_deg(points, grid) < 1e-9
    # x' = x + k z: only the z lines (and the x=0 grid's normal) turn, by atan(k) against x;
    # a third of the perpendicular pairs are x-z pairs, so the mean is atan(k) / 3.
    k = 0.2
    shear = np.array([[1.0, 0.0, k], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    sheared = points @ shear.T
    expected = np.degrees(np.arctan(k)) / 3.0
    assert metrics.parallelism_deviation_deg(sheared, grid) < 1e-9  # affine maps keep parallelism
    assert metrics.orthogonality_deviation_deg(sheared, grid) == pytest.approx(expected)
    assert metrics.plane_orthogonality_deviation_deg(sheared, grid) == pytest.approx(expected)
    # a projective map with a finite plane at infinity breaks parallelism
    H = np.eye(4)
    H[3, :3] = [0.01, 0.02, 0.0]
    X = np.hstack([points, np.ones((75, 1))]) @ H.T
    assert metrics.parallelism_deviation_deg(X, grid) > 0.1


def test_reprojection_rms_zero_on_exact_data_and_known_on_offset():
    scene = synthetic.random_scene(4, 0.0, seed=0)
    obs = scene.observations
    cams = np.einsum("ij,mjk->mik", scene.K, scene.cam_from_world)
    assert reprojection.reprojection_rms(cams, scene.points, obs.obs_image, obs.obs_point, obs.obs_xy) < 1e-9
    shifted = obs.obs_xy + np.array([3.0, 4.0])
    # RMS over coordinates: sqrt((3^2 + 4^2) / 2)
    rms = reprojection.reprojection_rms(cams, scene.points, obs.obs_image, obs.obs_point, shifted)
    assert rms == pytest.approx(np.sqrt(12.5))
    # the projective scene reproduces the normalized observations
    rms_norm = reprojection.reprojection_rms(
        scene.projective_cameras, scene.projective_points, obs.obs_image, obs.obs_point, scene.observations_normalized
    )
    assert rms_norm < 1e-12


def test_model_reprojection_rms_matches_the_array_version():
    scene = synthetic.random_scene(6, 0.5, seed=9)
    obs = scene.observations
    cams = np.einsum("ij,mjk->mik", scene.K, scene.cam_from_world)
    expected = reprojection.reprojection_rms(cams, scene.points, obs.obs_image, obs.obs_point, obs.obs_xy)
    assert reprojection.model_reprojection_rms(scene.reconstruction) == pytest.approx(expected, rel=1e-9)
    assert expected == pytest.approx(scene.noise_pixels, rel=0.1)
