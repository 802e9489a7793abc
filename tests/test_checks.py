"""Result checks (colmap_autocal/checks.py): wrong results flagged with exit 3, clean ones not.

Every case is generated here with its ground truth: a one-axis orbit (a critical motion
of self-calibration), heavy noise, a clean model, and a hand-eye search too coarse to
certify anything.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pycolmap
import pytest
from scipy.spatial.transform import Rotation

from colmap_autocal.checks import Flag, fit_test, handeye_checks
from colmap_autocal.io.model import Observations, build_reconstruction, observations_from_reconstruction
from colmap_autocal.testing.handeye_scenes import ball_scene
from colmap_autocal.testing.render import look_at
from colmap_autocal.testing.synthetic import random_scene
from colmap_autocal.testing.weak_scenes import F_TRUE, IMAGE_SIZE, seen_by_every_camera, true_K


def _model(poses: np.ndarray, points: np.ndarray, noise_px: float, seed: int) -> tuple[Observations, np.ndarray]:
    """Observations of ``points`` by cameras ``poses`` with the true K (fx = fy = 500), Gaussian pixel noise."""
    return seen_by_every_camera(poses, points, noise_px, np.random.default_rng(seed)), true_K()


def orbit_model(num_views: int = 8, noise_px: float = 0.5, seed: int = 0) -> tuple[Observations, np.ndarray]:
    """Cameras on a quarter circle about the z axis, 15 units up, all looking at the origin.

    Every relative rotation is about z: a critical motion, the intrinsics are not fixed.
    """
    points = np.random.default_rng(seed).uniform(-5.0, 5.0, (60, 3))
    angles = np.linspace(0.0, np.pi / 2, num_views)
    poses = np.array([look_at((40 * np.cos(a), 40 * np.sin(a), 15.0), np.zeros(3), up=(0.0, 0.0, 1.0)) for a in angles])
    return _model(poses, points, noise_px, seed)


def _write(observations: Observations, K: np.ndarray, folder) -> None:
    folder.mkdir(parents=True)
    build_reconstruction(observations, K, observations.cam_from_world, observations.points_xyz).write_binary(str(folder))


def _check_lines(err: str) -> list[str]:
    return [line for line in err.splitlines() if line.startswith("colmap-autocal upgrade: check failed: ")]


@pytest.mark.parametrize("camera_model", ["auto", "free"])
def test_one_axis_orbit_is_flagged_with_exit_3_and_the_model_still_written(tmp_path, cli, camera_model):
    observations, K = orbit_model()
    _write(observations, K, tmp_path / "in")
    report = tmp_path / "report.json"
    code, _, err = cli(
        "upgrade", tmp_path / "in", tmp_path / "out", "--report", report, "--max-seconds", "5",
        "--camera-model", camera_model,
    )
    assert code == 3, err
    lines = _check_lines(err)
    assert lines and any("intrinsics ranges" in line for line in lines), err
    assert (tmp_path / "out" / "cameras.bin").is_file()
    data = json.loads(report.read_text())
    assert [c["code"] for c in data["checks"]] and {c["code"] for c in data["checks"]} <= {"bounds", "fit", "intrinsics"}
    K_out = np.array(data["K"])
    # The flag is right: the estimate is far from the truth the scene was made with.
    assert abs(K_out[1, 1] / F_TRUE - 1) > 0.2 or abs(K_out[0, 0] / F_TRUE - 1) > 0.2
    # And the ranges say the tracks leave the focal length free (a critical motion).
    assert data["intrinsics_ranges"]["weak"]
    if camera_model == "free":  # the free K's family of equal cost leaves the focal length unbounded
        assert not (data["intrinsics_ranges"]["cameras"][0]["focal_uncertainty"] or float("inf")) < 1.0


def noisy_model(noise_px: float, seed: int) -> tuple[Observations, np.ndarray]:
    """pycolmap's synthetic scene (10 views, 80 points, fx = fy = 500 at 640 x 480), Gaussian pixel noise."""
    options = pycolmap.SyntheticDatasetOptions()
    options.num_rigs, options.num_cameras_per_rig, options.num_frames_per_rig = 1, 1, 10
    options.num_points3D = 80
    options.camera_width, options.camera_height = IMAGE_SIZE
    options.camera_model_id = pycolmap.CameraModelId.PINHOLE
    options.camera_params = [F_TRUE, F_TRUE, 320.0, 240.0]
    pycolmap.set_random_seed(seed)
    observations = observations_from_reconstruction(pycolmap.synthesize_dataset(options))
    rng = np.random.default_rng(seed)
    noisy = observations.obs_xy + rng.normal(0.0, noise_px, observations.obs_xy.shape)
    return dataclasses.replace(observations, obs_xy=noisy), observations.K[0]


def test_15_px_noise_is_flagged_with_exit_3(tmp_path, cli):
    observations, K = noisy_model(15.0, seed=3)
    _write(observations, K, tmp_path / "in")
    report = tmp_path / "report.json"
    code, _, err = cli("upgrade", tmp_path / "in", tmp_path / "out", "--report", report, "--max-seconds", "5")
    assert code == 3, err
    assert _check_lines(err), err
    assert (tmp_path / "out" / "cameras.bin").is_file()
    data = json.loads(report.read_text())
    assert data["checks"]
    K_out = np.array(data["K"])
    # The flag is right: the principal point is far from the truth (the image centre).
    assert abs(K_out[1, 2] - 240.0) > 50.0 or abs(K_out[0, 2] - 320.0) > 50.0


def test_clean_model_passes_every_check_with_exit_0(tmp_path, cli):
    scene = random_scene(10, 0.2, seed=1, image_size=IMAGE_SIZE, K=np.array(
        [[F_TRUE, 0.0, 320.0], [0.0, F_TRUE, 240.0], [0.0, 0.0, 1.0]]))
    (tmp_path / "in").mkdir()
    scene.reconstruction.write_binary(str(tmp_path / "in"))
    report = tmp_path / "report.json"
    code, _, err = cli("upgrade", tmp_path / "in", tmp_path / "out", "--report", report)
    assert code == 0, err
    assert not _check_lines(err)
    data = json.loads(report.read_text())
    assert data["checks"] == []
    assert abs(data["K"][0][0] / F_TRUE - 1) < 0.02


def test_fit_test_follows_the_f_distribution_of_nested_fits():
    m, n, k = 10, 100, 1000
    p_projective, p_metric = 11 * m - 15 + 3 * n, 6 * m - 7 + 4 + 3 * n
    # RSS ratios at the F distribution's median and far in its tail.
    dof = 2 * k - p_projective
    for ratio, flagged in ((1 + (p_projective - p_metric) / dof, False), (1.2, True)):
        test = fit_test(np.sqrt(ratio), 1.0, k, m, n, 4)
        assert test.dof_difference == p_projective - p_metric and test.dof_residual == dof
        assert (test.p_value < 1e-3) is flagged, test
    # A material misfit (RMS 1.2x the noise) against a significant but tiny one (a 0.2 % RSS excess).
    assert fit_test(np.sqrt(1.25 * (1 + 0.25 * 2 * k / dof)), 1.0, k, m, n, 4).misfit_ratio > 0.5
    assert fit_test(np.sqrt(1.002), 1.0, 20 * k, m, n, 4).misfit_ratio < 0.1
    assert fit_test(4e-13, 1e-13, k, m, n, 4).p_value > 0.5  # noise-free: rounding is no evidence
    assert fit_test(1.0, 1.0, 10, m, n, 4) is None  # fewer coordinates than parameters


def _handeye_folder(tmp_path, noise_rad: float):
    scene = ball_scene(0, noise_rad, n_points=40, n_poses=6, seed=51)
    observations = scene.observations()
    model = tmp_path / "sparse"
    model.mkdir()
    build_reconstruction(observations, scene.K[0], scene.cam_from_world, scene.points_model).write_binary(str(model))
    rows = ["image_name,tx,ty,tz,qw,qx,qy,qz"]
    for name, pose in zip(scene.names, scene.base_from_gripper):
        x, y, z, w = Rotation.from_matrix(pose[:3, :3]).as_quat()
        rows.append(",".join([name] + [f"{v:.17g}" for v in (*pose[:3, 3], w, x, y, z)]))
    log = tmp_path / "robot_poses.csv"
    log.write_text("\n".join(rows) + "\n")
    return model, log


def test_handeye_with_a_coarse_sigma_min_is_judged_on_the_certificate_the_answer_rests_on(tmp_path, cli):
    """The paper's gap is not closed at sigma_min 1 rad, but the recommended X was reached from the motion
    certificate too, which holds: the check judges that one and says so (before: exit 3 on the paper's gap)."""
    model, log = _handeye_folder(tmp_path, noise_rad=1e-3)
    report = tmp_path / "handeye.json"
    code, out, err = cli("handeye", model, log, "--sigma-min", "1", "--workers", "1", "--report", report)
    assert code == 0, err
    data = json.loads(report.read_text())
    assert data["checks"] == [] and not data["certified"]
    assert data["residual_linf_rad"] - data["lower_bound_rad"] >= data["lower_bound_rad"]  # the paper's bounds nothing
    assert "motion certificate" in data["recommendation"]["rests_on"]
    assert data["motion_certificate"]["certified"]  # the ball's model rotations are exact: residual 2e-7 rad
    assert "rests on" in out and "motion certificate" in out
    assert "hand-eye search (the paper's): at most 300 s" in err  # the default limit, said before the search


class _Rotation:
    def __init__(self, residual, lower):
        self.residual_rad, self.lower_bound_rad, self.certified = residual, lower, lower >= 0.99 * residual


class _Motion:
    unexplained, bound_exceeds_motions = (), False  # a log that describes the images

    def __init__(self, residual, lower):
        self.rotation = _Rotation(residual, lower)


class _Start:
    def __init__(self, name, reached):
        self.name, self.reached = name, reached


class _Recommended:
    """A refined result: the paper's search bounds nothing; the motion certificate is tight or not."""

    residual_linf_rad, lower_bound_rad, stopped_by, sigma_min = 1e-2, 0.0, "time_limit", 5e-4
    refined = object()

    def __init__(self, rests_on, motion_lower):
        self.rests_on = rests_on
        self.starts = [_Start(name, True) for name in rests_on] + [_Start("opencv park", True)]
        self.motion_certificate = _Motion(5e-3, motion_lower)


@pytest.mark.parametrize("rests_on, motion_lower, flagged, named", [
    (("search", "motion certificate"), 4.95e-3, False, None),  # the motion certificate holds: it is the one judged
    (("motion certificate",), 1e-3, True, "motion certificate"),  # it bounds nothing: flagged, named
    (("search",), 4.95e-3, True, "hand-eye certificate"),  # reached only from the paper's search, which bounds nothing
    ((), 4.95e-3, True, "no certificate"),  # reached from an OpenCV start only
])
def test_handeye_check_judges_the_certificates_the_recommendation_rests_on(rests_on, motion_lower, flagged, named):
    flags = handeye_checks(_Recommended(rests_on, motion_lower))
    assert bool(flags) is flagged
    assert all(f.code == "handeye_gap" and named in f.message for f in flags)


@pytest.mark.parametrize("residual, lower, flagged", [
    (np.pi / 2, 0.0, True),  # a random log: 90 degrees and nothing proven
    (1e-2, 4e-3, True),  # the gap exceeds the bound
    (1e-2, 9.9e-3, False),  # a tight certificate
    (1e-9, 0.0, False),  # noise-free: zero to rounding
])
def test_handeye_gap_rule(residual, lower, flagged):
    class Result:  # the two figures the rule reads, and the two its message names
        residual_linf_rad, lower_bound_rad, stopped_by, sigma_min = residual, lower, "sigma_min", 0.1

    flags = handeye_checks(Result())
    assert bool(flags) is flagged
    assert all(isinstance(f, Flag) and f.code == "handeye_gap" for f in flags)
