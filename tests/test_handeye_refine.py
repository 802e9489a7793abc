"""Least-squares refinement of the hand-eye solution (refine.py) on seeded ball scenes with known X."""

import json

import numpy as np
import pytest

from colmap_autocal.errors import AutocalError
from colmap_autocal.handeye.baselines import solution_residual
from colmap_autocal.handeye.calibrate import calibrate_hand_eye, report, tracks_from_observations
from colmap_autocal.handeye.geometry import (
    epipolar_residuals,
    epipolar_terms,
    rotation_from_vector,
    signed_plane_angles,
    transform_from,
    vector_from_rotation,
)
from colmap_autocal.handeye.motions import build_handeye_data
from colmap_autocal.handeye.refine import bundle_refine_hand_eye, refine_hand_eye, sampson_residuals
from colmap_autocal.testing.handeye_scenes import MOTION_OFFSET, ball_scene


def _data(scene, **options):
    return build_handeye_data(
        scene.base_from_gripper, scene.cam_from_world, scene.K, scene.obs_pose, scene.obs_point, scene.obs_xy,
        consecutive=True, **options,
    )


def _errors(x, truth):
    """Rotation error (deg; from the rotation vector, exact near zero unlike arccos) and translation error."""
    angle = np.linalg.norm(vector_from_rotation(x[:3, :3].T @ truth[:3, :3]))
    return float(np.degrees(angle)), float(np.linalg.norm(x[:3, 3] - truth[:3, 3]))


def _perturbed(x, rng, degrees, translation):
    axis = rng.normal(size=3)
    shift = rng.normal(size=3)
    rotation = rotation_from_vector(np.radians(degrees) * axis / np.linalg.norm(axis)) @ x[:3, :3]
    return transform_from(rotation, x[:3, 3] + translation * shift / np.linalg.norm(shift))


def _args(data, x):
    r = x[:3, :3]
    return (r, -r.T @ x[:3, 3], data.rotation_b, data.t_b, data.u, data.v, data.motion)


def test_sampson_error_is_the_smallest_turn_of_both_bearings_to_first_order():
    """For one correspondence: the smallest joint turn of v and w that puts them on a plane through t."""
    rng = np.random.default_rng(3)
    checked = 0
    for _ in range(20):
        t, v, w = (x / np.linalg.norm(x) for x in rng.normal(size=(3, 3)))
        # Move v off the plane (t, w) by a small angle so that the constraint is nearly met.
        n = np.cross(t, w)
        n /= np.linalg.norm(n)
        v = v - (v @ n) * n + rng.choice([-1, 1]) * rng.uniform(5e-4, 2e-3) * n
        v /= np.linalg.norm(v)
        # R_X = R_B = I, t' = 0, t_B = t: then t_A = t and R_A = I, so w = R_A u = u.
        terms = epipolar_terms(np.eye(3), np.zeros(3), np.eye(3)[None], t[None], w[None], v[None], np.zeros(1, int))
        predicted = abs(sampson_residuals(terms)[0])

        # Each bearing moves in its tangent plane: x' = (x + B_x a) / |x + B_x a| turns by atan |a|.
        basis_v, basis_w = (np.linalg.svd(x[None])[2][1:].T for x in (v, w))

        def g(p):
            return t @ np.cross(v + basis_v @ p[:2], w + basis_w @ p[2:])

        # Smallest p with g(p) = 0: min-norm Gauss-Newton steps with a numerical gradient.
        p = np.zeros(4)
        for _ in range(20):
            jac = np.array([(g(p + h) - g(p - h)) / 2e-7 for h in 1e-7 * np.eye(4)])
            p = jac * (jac @ p - g(p)) / (jac @ jac)
        assert abs(g(p)) < 1e-15
        exact = np.hypot(np.arctan(np.linalg.norm(p[:2])), np.arctan(np.linalg.norm(p[2:])))
        assert predicted == pytest.approx(exact, rel=1e-2)
        assert predicted > 1e-6
        checked += 1
    assert checked == 20


def test_angular_residuals_are_the_signed_paper_residuals():
    scene = ball_scene(2, 5e-4, n_points=40, seed=5)
    data = _data(scene)
    args = _args(data, scene.cam_from_gripper)
    assert np.abs(signed_plane_angles(epipolar_terms(*args))) == pytest.approx(epipolar_residuals(*args), abs=1e-12)


def test_noise_free_data_are_recovered_to_solver_precision():
    scene = ball_scene(0, 0.0, seed=51)
    data = _data(scene)
    truth = scene.cam_from_gripper
    start = _perturbed(truth, np.random.default_rng(0), 1.0, 30.0)
    for residual in ("sampson", "angular"):
        refined = refine_hand_eye(data, start, residual=residual)
        rotation_error, translation_error = _errors(refined.cam_from_gripper, truth)
        assert rotation_error < 1e-6 and translation_error < 1e-6 * MOTION_OFFSET, residual
        assert refined.residual_rms_rad < 1e-10 and refined.chirality_ok and refined.converged


@pytest.mark.parametrize("fov_level, seed", [(0, 61), (0, 62), (3, 63)])
def test_refinement_meets_the_accuracy_targets_at_the_papers_largest_noise(fov_level, seed):
    """Ball scene, noise 1e-3 rad, 100 points, 9 motions: from a start as far off as the L-inf optimum
    typically is (0.5 degree, 20 mm), the refined X is within 0.1 degree and 1% of the 500 mm motions,
    and its noise estimate and 1-sigma figures are consistent with the simulated noise and error."""
    noise = 1e-3
    scene = ball_scene(fov_level, noise, seed=seed)
    data = _data(scene)
    truth = scene.cam_from_gripper
    start = _perturbed(truth, np.random.default_rng(seed), 0.5, 20.0)
    refined = refine_hand_eye(data, start)
    rotation_error, translation_error = _errors(refined.cam_from_gripper, truth)
    assert rotation_error < 0.1
    assert translation_error < 0.01 * MOTION_OFFSET
    assert refined.noise_rad == pytest.approx(noise, rel=0.15)
    assert rotation_error < 5 * refined.rotation_std_deg * np.sqrt(3)
    assert translation_error < 5 * refined.translation_std
    # The least-squares X is not the L-inf optimum: its L-inf residual exceeds the truth's at most modestly.
    assert refined.residual_linf_rad < 2 * solution_residual(data, truth)[0]


def _tracks(scene):
    return tracks_from_observations(scene.K, scene.obs_pose, scene.obs_point, scene.obs_xy)


def test_bundle_refinement_recovers_noise_free_data_to_solver_precision():
    scene = ball_scene(1, 0.0, seed=52)
    data = _data(scene)
    truth = scene.cam_from_gripper
    refined = bundle_refine_hand_eye(data, _tracks(scene), _perturbed(truth, np.random.default_rng(1), 0.5, 20.0))
    rotation_error, translation_error = _errors(refined.cam_from_gripper, truth)
    assert rotation_error < 1e-6 and translation_error < 1e-6 * MOTION_OFFSET
    assert refined.residual == "bundle" and refined.converged and refined.residual_rms_rad < 1e-10


@pytest.mark.parametrize("fov_level, seed", [(0, 64), (7, 65), (7, 66)])
def test_bundle_refinement_meets_the_targets_and_its_error_bars_hold(fov_level, seed):
    """Noise 1e-3 rad, 100 points in 10 poses, narrowest FOV included: the bundle adjustment is within
    0.1 degree and 1% of the motions; its noise estimate and 1-sigma figures agree with the simulation."""
    noise = 1e-3
    scene = ball_scene(fov_level, noise, seed=seed)
    data = _data(scene)
    truth = scene.cam_from_gripper
    refined = bundle_refine_hand_eye(data, _tracks(scene), _perturbed(truth, np.random.default_rng(seed), 0.5, 20.0))
    rotation_error, translation_error = _errors(refined.cam_from_gripper, truth)
    assert rotation_error < 0.1 and translation_error < 0.01 * MOTION_OFFSET
    assert refined.noise_rad == pytest.approx(noise, rel=0.1)
    assert rotation_error < 5 * refined.rotation_std_deg * np.sqrt(3)
    assert translation_error < 5 * refined.translation_std
    assert refined.converged and refined.chirality_ok


def test_bundle_refinement_with_intrinsics_removes_the_bias_of_a_wrong_K():
    """The tracks' K is 1% too long with the principal point 3 px off: the bundle with K fixed is biased;
    freeing fx, fy, cx, cy recovers K and X (wide FOV, noise 3e-4 rad)."""
    scene = ball_scene(0, 3e-4, seed=67)
    data = _data(scene)
    truth = scene.cam_from_gripper
    wrong = scene.K.copy()
    wrong[:, 0, 0] *= 1.01
    wrong[:, 1, 1] *= 1.01
    wrong[:, 0, 2] += 3.0
    tracks = tracks_from_observations(wrong, scene.obs_pose, scene.obs_point, scene.obs_xy)
    start = _perturbed(truth, np.random.default_rng(67), 0.3, 10.0)
    fixed = bundle_refine_hand_eye(data, tracks, start)
    free = bundle_refine_hand_eye(data, tracks, start, refine_intrinsics=True)
    fixed_errors, free_errors = _errors(fixed.cam_from_gripper, truth), _errors(free.cam_from_gripper, truth)
    assert free.residual == "bundle_intrinsics" and free.converged
    assert free.intrinsics.shape == (1, 4)
    k = scene.K[0]
    assert free.intrinsics[0] == pytest.approx([k[0, 0], k[1, 1], k[0, 2], k[1, 2]], abs=1.0)
    assert free_errors[0] < 0.5 * fixed_errors[0] and free_errors[1] < 0.5 * fixed_errors[1]
    assert free_errors[0] < 0.05 and free_errors[1] < 0.005 * MOTION_OFFSET
    assert fixed.intrinsics is None


def test_calibration_reports_the_refined_beside_the_certified_solution():
    """Full search (coarse sigma_min, for speed) on a small scene: the certified L-inf X stays the
    contract's cam_from_gripper; the refined one is closer to the truth and is reported beside it."""
    scene = ball_scene(0, 1e-3, n_points=40, n_poses=6, seed=71)
    data = _data(scene)
    truth = scene.cam_from_gripper
    result = calibrate_hand_eye(data, sigma_min=0.3, workers=1)
    # At this coarse resolution the search ends without closing its gap: not certified, still the L-inf optimum's cube.
    assert result.stopped_by == "sigma_min" and not result.certified and result.refined is not None
    assert result.residual_linf_rad <= solution_residual(data, truth)[0] + 1e-9
    certified_errors = _errors(result.cam_from_gripper, truth)
    refined_errors = _errors(result.refined.cam_from_gripper, truth)
    assert refined_errors[0] < certified_errors[0] and refined_errors[1] < certified_errors[1]
    assert result.refined.residual_linf_rad >= result.residual_linf_rad - 1e-12  # the certified one is the L-inf optimum
    out = report(result, data)
    for key in ("cam_from_gripper", "residual_linf_rad", "nodes", "seconds", "certified"):
        assert key in out
    assert out["cam_from_gripper"] == np.round(result.cam_from_gripper, 12).tolist()
    assert out["refined"]["cam_from_gripper"] == np.round(result.refined.cam_from_gripper, 12).tolist()
    assert out["refined"]["certified"] is False
    assert out["refined"]["started_from"]
    assert result.refined.residual == "sampson"  # no tracks given
    assert calibrate_hand_eye(data, sigma_min=0.3, workers=1, refine=False).refined is None
    with_tracks = calibrate_hand_eye(data, sigma_min=0.3, workers=1, tracks=_tracks(scene))
    assert with_tracks.refined.residual == "bundle"
    bundle_errors = _errors(with_tracks.refined.cam_from_gripper, truth)
    assert bundle_errors[0] < certified_errors[0] and bundle_errors[1] < certified_errors[1]


def test_unknown_residual_is_an_error():
    scene = ball_scene(0, 0.0, n_points=20, n_poses=4, seed=81)
    with pytest.raises(AutocalError, match="unknown refinement residual"):
        refine_hand_eye(_data(scene), scene.cam_from_gripper, residual="huber")


def test_cli_reports_the_bundle_refinement_of_the_models_tracks(tmp_path, capsys):
    """`colmap-autocal handeye` on a pycolmap model: the report's refined X is the bundle adjustment of the
    model's tracks, closer to the truth than the certified L-inf X, which keeps the contract keys."""
    from test_handeye_cli import _write_scene

    from colmap_autocal_cli.main import main

    scene, model, log = _write_scene(tmp_path, noise=1e-3, seed=53)
    path = tmp_path / "handeye.json"
    # At sigma_min 0.3 the paper's lower bound is 0, but the refined X rests on the motion certificate too, which
    # holds: the result check judges that one (exit 0; before, exit 3 on the paper's gap).
    assert main(["handeye", str(model), str(log), "--report", str(path), "--workers", "1", "--sigma-min", "0.3",
                 "--refine-intrinsics"]) == 0
    out = json.loads(path.read_text())
    assert out["checks"] == [] and "motion certificate" in out["recommendation"]["rests_on"]
    truth = scene.cam_from_gripper
    assert out["stopped_by"] == "sigma_min" and out["certified"] is False  # gap not closed at sigma_min 0.3
    refined = out["refined"]
    assert refined["residual"] == "bundle_intrinsics" and refined["certified"] is False
    assert len(refined["intrinsics_fx_fy_cx_cy"]) == 1
    certified_errors = _errors(np.array(out["cam_from_gripper"]), truth)
    refined_errors = _errors(np.array(refined["cam_from_gripper"]), truth)
    assert refined_errors[0] < certified_errors[0] and refined_errors[1] < certified_errors[1]
    assert "recommended, not certified" in capsys.readouterr().out


@pytest.mark.parametrize("deformation", [0.05, 0.005])
def test_planar_scene_believed_grid_is_deformed_as_in_the_paper(deformation):
    """11 x 11 grid; the believed one is 1.005 times longer along y and bent along z by at most
    ``deformation`` of the side (Sect. 7.1), the observations are of the flat grid."""
    from colmap_autocal.testing.handeye_scenes import GRID_SIDE, planar_scene

    scene, believed = planar_scene(47.0, 0.0, seed=5, deformation=deformation)
    flat = believed.copy()
    flat[:, 1] /= 1.005
    flat[:, 2] = 0.0
    side = np.ptp(flat[:, 0])
    assert len(believed) == GRID_SIDE**2
    assert side == pytest.approx(2 * 1000.0 * np.tan(np.radians(47.0) / 2))
    assert np.abs(believed[:, 2]).max() <= deformation * side + 1e-9
    assert np.abs(believed[:, 2]).max() > 0.5 * deformation * side
    # Noise-free observations are exact projections of the flat grid, not of the believed one.
    cam = scene.true_cam_from_world[0]
    rows = scene.obs_pose == 0
    projected = flat[scene.obs_point[rows]] @ cam[:, :3].T + cam[:, 3]
    pixels = projected[:, :2] / projected[:, 2:] * scene.K[0][0, 0] + scene.K[0][:2, 2]
    assert np.allclose(pixels, scene.obs_xy[rows], atol=1e-6)
