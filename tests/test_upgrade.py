"""The stratified upgrade end to end (library): accuracy, certificates, frames, failures."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pycolmap
import pytest

from colmap_autocal.checks import upgrade_checks
from colmap_autocal.errors import AutocalError
from colmap_autocal.io.model import Observations, observations_from_reconstruction
from colmap_autocal.reporting.json_report import upgrade_report, write_json_atomic
from colmap_autocal.reprojection import model_reprojection_rms
from colmap_autocal.stratified.groups import modulus_pairs
from colmap_autocal.stratified.modulus import modulus_residuals, pair_modulus_coefficients
from colmap_autocal.stratified.upgrade import (
    UpgradeOptions,
    orient_in_front,
    upgrade_model,
    upgrade_observations,
)
from colmap_autocal.testing.synthetic import maximum_likelihood_intrinsics, wrong_intrinsics_model

# The metric stage at the default (wide) intrinsics bounds needs far more than a test's
# budget to close the gap on noisy data; its incumbent is found in the first nodes, so
# the accuracy tests stop it on time and check K (and that the report says so).
FAST = dict(affine_max_seconds=10.0, metric_max_seconds=1.5)


def homography_dlt(X_from: np.ndarray, X_to: np.ndarray) -> np.ndarray:
    """H (4x4) with X_to ~ H X_from (homogeneous points), linear least squares."""
    rows = []
    for a, b in zip(X_from, X_to):
        for i in range(4):
            for j in range(i + 1, 4):
                row = np.zeros(16)
                row[4 * j : 4 * j + 4] += b[i] * a
                row[4 * i : 4 * i + 4] -= b[j] * a
                rows.append(row)
    return np.linalg.svd(np.array(rows))[2][-1].reshape(4, 4)


def aligned_error(points: np.ndarray, truth: np.ndarray) -> float:
    """RMS distance after the best similarity, relative to the truth's RMS spread."""
    truth_from_points = pycolmap.estimate_sim3d(points, truth).matrix()
    moved = points @ truth_from_points[:, :3].T + truth_from_points[:, 3]
    spread = np.sqrt(np.mean(np.sum((truth - truth.mean(0)) ** 2, axis=1)))
    return float(np.sqrt(np.mean(np.sum((moved - truth) ** 2, axis=1))) / spread)


@pytest.fixture(scope="module")
def noise_free():
    """Noise-free wrong-intrinsics model, principal point off the image centre."""
    model, scene = wrong_intrinsics_model(10, 0.0, seed=3, principal_point_true=(540.0, 370.0))
    observations = observations_from_reconstruction(model)
    return observations, scene, upgrade_observations(observations)


def test_noise_free_scene_gives_exact_K_with_both_stages_certified(noise_free):
    observations, scene, result = noise_free
    assert result.affine.certified and result.metric.certified and result.certified
    assert np.max(np.abs(result.K_certified - scene.K)) / scene.K[0, 0] < 1e-5
    assert np.max(np.abs(result.K - scene.K)) / scene.K[0, 0] < 1e-5
    assert abs(result.skew) < 1e-5 * scene.K[0, 0]
    assert result.behind_cameras == 0
    assert result.rms_metric < 1e-4 and result.rms_input > 1.0  # the wrong model did not fit; the upgrade does


def test_noise_free_plane_at_infinity_matches_the_truth(noise_free):
    observations, scene, result = noise_free
    projective = result.projective
    H = homography_dlt(np.hstack([scene.points, np.ones((scene.num_points, 1))]), projective.points)
    pi_true = np.linalg.solve(H.T, [0.0, 0.0, 0.0, 1.0])
    p, p_true = result.plane_at_infinity_projective[:3], pi_true[:3] / pi_true[3]
    assert np.linalg.norm(p - p_true) / np.linalg.norm(p_true) < 1e-5
    pi_input = projective.from_input.T @ result.plane_at_infinity_projective
    pi_input /= np.linalg.norm(pi_input)
    assert abs(np.linalg.norm(result.plane_at_infinity) - 1.0) < 1e-12
    assert abs(abs(pi_input @ result.plane_at_infinity) - 1.0) < 1e-12


def test_noise_free_metric_model_is_the_true_scene_up_to_a_similarity(noise_free):
    observations, scene, result = noise_free
    reconstruction = result.reconstruction
    points = np.array([reconstruction.point3D(int(i)).xyz for i in observations.point_ids])
    assert aligned_error(points, scene.points) < 1e-6
    # Gauge of the output: aligned onto the input model (its units and placement).
    assert aligned_error(points, observations.points_xyz) < 0.05
    assert np.linalg.norm(points.mean(0) - observations.points_xyz.mean(0)) < 0.05 * np.ptp(observations.points_xyz)
    # Placed by the least-squares similarity onto the input: a second alignment finds nothing left to do.
    input_from_output = pycolmap.estimate_sim3d(points, observations.points_xyz)
    assert input_from_output.scale == pytest.approx(1.0, abs=1e-9)
    assert np.allclose(input_from_output.rotation.matrix(), np.eye(3), atol=1e-9)
    assert np.linalg.norm(input_from_output.translation) < 1e-9 * np.ptp(observations.points_xyz)
    # The cameras moved with the points: the placed model still reprojects exactly (noise-free data).
    assert model_reprojection_rms(reconstruction) < 1e-6
    (camera,) = reconstruction.cameras.values()
    assert camera.model_name == "PINHOLE"
    for image_id, pose in zip(observations.image_ids, scene.cam_from_world):
        R = reconstruction.image(int(image_id)).cam_from_world().rotation.matrix()
        assert abs(np.linalg.det(R) - 1.0) < 1e-9
    depths = [
        reconstruction.image(int(el.image_id)).cam_from_world() * reconstruction.point3D(pid).xyz
        for pid in list(reconstruction.points3D)[:20]
        for el in reconstruction.point3D(pid).track.elements
    ]
    assert min(d[2] for d in depths) > 0


# In a COLMAP model each image typically observes 1000-3000 triangulated points (public
# sparse models: tens of thousands of points of mean track length 5-6 over ~100 images),
# so 20 images give 20 000-60 000 observations; 1000 points seen in all 20 views give
# 20 000, the low end.  The maximum-likelihood K of this scene is off the truth by 2.7e-4
# on average at 0.1 % noise (bench/bench_metric.py --only ml-floor, 20 seeds); with the
# 100 points of Table 1 it is 9e-4 and exceeds 0.1 % for 7 of 20 seeds, so no method can
# promise 0.1 % there.  The seeds are the first three; at this size 1 seed in 20 (seed 8)
# has an ML error of 0.103 %.
WRONG_MODEL_VIEWS, WRONG_MODEL_POINTS = 20, 1000
WRONG_MODEL_SEEDS = (0, 1, 2)


@pytest.mark.pycolmap_api
@pytest.mark.parametrize("seed", WRONG_MODEL_SEEDS)
def test_wrong_intrinsics_model_with_noise_then_bundle_adjustment_reaches_maximum_likelihood(seed):
    """True f = 1000 px, model written with f = 600 px and the principal point 80 px off.

    Noise 0.1 % of the image coordinates (0.512 px).  Before bundle adjustment: f within
    0.5 %, principal point within 5 px.  After it: the maximum-likelihood solution of the
    camera model the F-test chose (same reprojection RMS, K within 0.01 px, 1/27 of the ML
    error's mean) and so f within 0.1 %.
    """
    model, scene = wrong_intrinsics_model(WRONG_MODEL_VIEWS, 0.1, seed=seed, num_points=WRONG_MODEL_POINTS)
    observations = observations_from_reconstruction(model)
    result = upgrade_observations(observations, UpgradeOptions(bundle_adjust=True, **FAST))
    K_true = scene.K
    K = result.K_certified
    assert abs(K[0, 0] / K_true[0, 0] - 1) < 5e-3 and abs(K[1, 1] / K_true[1, 1] - 1) < 5e-3
    assert np.hypot(K[0, 2] - K_true[0, 2], K[1, 2] - K_true[1, 2]) < 5.0
    assert result.affine.certified  # the affine stage closes within its budget

    bundle = result.bundle_adjustment
    K_ml, rms_ml = maximum_likelihood_intrinsics(scene.reconstruction, bundle.aspect_test.chosen)
    K_ba = result.K
    assert bundle.rms_after == pytest.approx(rms_ml, rel=1e-9)
    assert np.max(np.abs(K_ba - K_ml)) < 0.01  # pixels
    assert abs(K_ba[0, 0] / K_true[0, 0] - 1) < 1e-3 and abs(K_ba[1, 1] / K_true[1, 1] - 1) < 1e-3
    assert np.hypot(K_ba[0, 2] - K_true[0, 2], K_ba[1, 2] - K_true[1, 2]) < 5.0
    assert bundle.rms_after < bundle.rms_before
    assert bundle.rms_after < 1.05 * scene.noise_pixels
    # The report tells the truth about the metric certificate whatever it is.
    report = upgrade_report(result)
    assert report["metric"]["certified"] is result.metric.certified
    assert report["metric"]["stop_reason"] == result.metric.stop_reason
    assert report["bundle_adjustment"]["K_after"] == K_ba.tolist()


@pytest.mark.pycolmap_api
def test_refine_distortion_uses_a_distortion_camera_model(noise_free):
    observations, scene, _ = noise_free
    result = upgrade_observations(observations, UpgradeOptions(bundle_adjust=True, refine_distortion=True))
    (camera,) = result.reconstruction.cameras.values()
    assert camera.model_name == "OPENCV"  # the output contract, whatever the fit
    assert result.bundle_adjustment.camera_model == "RADIAL"  # noise-free square pixels: the F-test keeps them
    assert np.max(np.abs(result.bundle_adjustment.distortion)) < 1e-6
    assert np.max(np.abs(result.K - scene.K)) / scene.K[0, 0] < 1e-5
    with pytest.raises(AutocalError, match="bundle_adjust"):
        UpgradeOptions(refine_distortion=True)


def test_stage_limits_give_uncertified_results_and_still_a_model():
    model, _ = wrong_intrinsics_model(10, 0.5, seed=1)
    observations = observations_from_reconstruction(model)
    result = upgrade_observations(observations, UpgradeOptions(affine_max_nodes=1, metric_max_nodes=1))
    assert not result.affine.certified and result.affine.stop_reason == "node_limit"
    assert not result.metric.certified and result.metric.stop_reason == "node_limit"
    assert not result.certified
    assert result.affine.upper_bound - result.affine.lower_bound > 1e-7
    assert result.reconstruction.num_points3D() == observations.num_points
    report = upgrade_report(result)
    assert report["certified"] is False and report["affine"]["certified"] is False
    assert report["affine"]["gap"] == pytest.approx(result.affine.upper_bound - result.affine.lower_bound)
    assert any("not certified" in w for w in report["warnings"])


def _pure_translation_observations(seed: int) -> Observations:
    rng = np.random.default_rng(seed)
    K = np.array([[1000.0, 0.0, 512.0], [0.0, 1000.0, 384.0], [0.0, 0.0, 1.0]])
    m, n = 8, 60
    points = rng.uniform(-5, 5, (n, 3)) + [0.0, 0.0, 30.0]
    poses = np.array([np.hstack([np.eye(3), -rng.uniform(-4, 4, (3, 1))]) for _ in range(m)])
    image, point = np.repeat(np.arange(m), n), np.tile(np.arange(n), m)
    uvw = np.einsum("ij,kj->ki", K, np.einsum("kij,kj->ki", poses[image], np.append(points[point], np.ones((m * n, 1)), 1)))
    xy = uvw[:, :2] / uvw[:, 2:] + 0.3 * rng.standard_normal((m * n, 2))
    return Observations(
        image_ids=np.arange(1, m + 1), image_names=tuple(f"{i}.png" for i in range(m)),
        camera_ids=np.ones(m, dtype=np.int64), image_sizes=np.tile([1024, 768], (m, 1)),
        point_ids=np.arange(1, n + 1), obs_image=image, obs_point=point, obs_xy=xy,
        cam_from_world=poses, K=np.tile(K, (m, 1, 1)), points_xyz=points,
    )


def test_pure_translation_is_a_weak_free_calibration_flagged_and_refused_when_strict():
    # Noise keeps (24)'s Jacobian of full rank, so the tracks decide: they leave f free.
    observations = _pure_translation_observations(0)
    result = upgrade_observations(observations, UpgradeOptions(camera_model="free", **FAST))
    assert result.ranges.weak and result.ranges.cameras[0].focal_uncertainty > 0.5
    assert any("barely fix the calibration" in w for w in result.warnings)
    assert "bounds" in {flag.code for flag in upgrade_checks(result)}  # exit 3: K decided by the search region
    with pytest.raises(AutocalError, match="barely fix the calibration.*strict"):
        upgrade_observations(observations, UpgradeOptions(camera_model="free", strict=True, **FAST))


def test_pure_translation_with_square_pixels_is_flagged_at_the_range_edge():
    """Square pixels: the first-order focal uncertainty at the optimum (8 %) stays under the 10 % limit, because
    the optimum sits on the lower focal bound (the noise-level residuals of (24) shrink with f), not at a point the
    data fix; the K on the edge is reported in the message and flagged by the result check (exit 3)."""
    from colmap_autocal.checks import upgrade_checks

    result = upgrade_observations(_pure_translation_observations(0), UpgradeOptions(**FAST))
    assert "edge of its range" in result.metric.message
    assert any(flag.code == "bounds" for flag in upgrade_checks(result))


def test_orient_in_front_undoes_the_point_reflection():
    rng = np.random.default_rng(1)
    points = rng.uniform(-1, 1, (20, 3))
    poses = np.array([np.hstack([np.eye(3), [[0.0], [0.0], [5.0 + i]]]) for i in range(3)])
    image, point = np.repeat(np.arange(3), 20), np.tile(np.arange(20), 3)
    mirrored = poses.copy()
    mirrored[:, :, 3] *= -1
    fixed_poses, fixed_points, behind = orient_in_front(mirrored, -points, image, point)
    assert behind == 0 and np.allclose(fixed_points, points) and np.allclose(fixed_poses, poses)
    points_behind = points.copy()
    points_behind[0, 2] = -20.0  # behind every camera
    assert orient_in_front(poses, points_behind, image, point)[2] == 3


def _tree_digest(folder) -> dict:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir())}


@pytest.mark.pycolmap_api
def test_upgrade_model_reads_and_writes_folders_and_never_touches_the_input(tmp_path, noise_free):
    model, scene = wrong_intrinsics_model(10, 0.0, seed=3, principal_point_true=(540.0, 370.0))
    source = tmp_path / "sparse"
    source.mkdir()
    model.write_text(str(source))
    before = _tree_digest(source)
    for bad in (source, source / "autocal", tmp_path):
        with pytest.raises(AutocalError, match="output"):
            upgrade_model(source, bad)
    result = upgrade_model(source, tmp_path / "metric", UpgradeOptions(text=True))
    assert _tree_digest(source) == before
    written = pycolmap.Reconstruction(str(tmp_path / "metric"))
    assert (tmp_path / "metric" / "cameras.txt").exists()
    (camera,) = written.cameras.values()
    assert np.allclose(camera.calibration_matrix(), result.K)
    assert np.max(np.abs(result.K - scene.K)) / scene.K[0, 0] < 1e-5
    assert written.num_reg_images() == 10 and written.num_points3D() == model.num_points3D()
    assert result.output_path == tmp_path / "metric" and result.seconds >= result.affine.seconds

    report_path = tmp_path / "report.json"
    write_json_atomic(report_path, upgrade_report(result))
    report = json.loads(report_path.read_text())
    assert np.allclose(report["K"], result.K)
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []  # no temporary left


def test_write_json_atomic_writes_strict_json_and_replaces(tmp_path):
    path = tmp_path / "sub" / "r.json"
    write_json_atomic(path, {"a": np.arange(3), "b": float("inf"), "c": (1.5, np.float64("nan"))})
    assert json.loads(path.read_text()) == {"a": [0, 1, 2], "b": None, "c": [1.5, None]}
    write_json_atomic(path, {"a": 1})
    assert json.loads(path.read_text()) == {"a": 1}
    assert sorted(p.name for p in path.parent.iterdir()) == ["r.json"]


def test_every_pair_of_views_in_the_affine_objective_is_certified_and_exact_at_the_true_plane():
    """UpgradeOptions(modulus_pairs="all"): the affine stage sums (13) over the 45 pairs of 10 views (not the
    paper's 9 with the first).  Every pair's residual vanishes at the true plane, so noise-free tracks give it
    and the true K; on 0.1 % noise (seed 5) both stages certify and K is within 0.5 % and 8 px (8 seeds: mean
    focal 0.17 % against 0.15 % with the paper's pairs, principal point 3.5 against 4.7 px); the report names
    the pairs; an unknown choice is refused."""
    model, scene = wrong_intrinsics_model(10, 0.0, seed=5, num_points=150, principal_point_true=(530, 400))
    result = upgrade_observations(observations_from_reconstruction(model), UpgradeOptions(modulus_pairs="all"))
    pairs = modulus_pairs((result.cameras[0].group,), "all")
    assert pairs.shape == (45, 2) and np.all(pairs[:, 0] < pairs[:, 1])
    coefficients = pair_modulus_coefficients(result.projective.cameras, pairs)
    p = result.affine.plane_at_infinity[:3] / result.affine.plane_at_infinity[3]
    assert np.max(np.abs(modulus_residuals(coefficients, p))) < 1e-6
    np.testing.assert_allclose(result.K_certified, scene.K, atol=1e-3 * 1000)
    model, scene = wrong_intrinsics_model(10, 0.1, seed=5, num_points=150, principal_point_true=(530, 400))
    result = upgrade_observations(observations_from_reconstruction(model), UpgradeOptions(modulus_pairs="all"))
    assert result.affine.certified and result.metric.certified
    K = result.K_certified
    assert abs(K[0, 0] / scene.K[0, 0] - 1) < 5e-3 and np.hypot(*(K[:2, 2] - scene.K[:2, 2])) < 8.0
    assert upgrade_report(result)["affine"]["modulus_pairs"] == "all"
    with pytest.raises(AutocalError, match="modulus_pairs"):
        UpgradeOptions(modulus_pairs="some")
