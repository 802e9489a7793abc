"""Ranges of the intrinsics the tracks allow (stratified/ranges.py), weak calibrations and --strict.

Every scene is generated here with its truth (fx = fy = 500 at 640 x 480, principal
point at the centre): near-critical orbits (colmap_autocal/testing/weak_scenes.py), 15 px
noise, 3 views, 10 points.  The property tested on every seed, none chosen: a result
that exits 0 has the true K inside its ranges; one that does not is flagged (exit 3).
"""

from __future__ import annotations

import json
from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest

from colmap_autocal.io.model import Observations, build_reconstruction, observations_from_reconstruction
from colmap_autocal.reporting.html_report import render_report
from colmap_autocal.reporting.ranges_report import ranges_section
from colmap_autocal.reprojection import model_residuals
from colmap_autocal.stratified.groups import camera_groups
from colmap_autocal.stratified.ranges import MAX_FOCAL_UNCERTAINTY, camera_ranges
from colmap_autocal.stratified.restarts import best_fit, fit_rms, input_model
from colmap_autocal.testing.synthetic import wrong_intrinsics_model
from colmap_autocal.testing.weak_scenes import F_TRUE, near_orbit, pycolmap_scene, true_K

NAMES = ("fx", "fy", "cx", "cy")


def _write(observations: Observations, K: np.ndarray, folder) -> None:
    folder.mkdir(parents=True)
    build_reconstruction(observations, K, observations.cam_from_world, observations.points_xyz).write_binary(str(folder))


def _upgrade(cli, tmp_path, observations: Observations, *options: str) -> tuple[int, str, str, dict | None]:
    _write(observations, true_K(), tmp_path / "in")
    report = tmp_path / "report.json"
    code, out, err = cli("upgrade", tmp_path / "in", tmp_path / "out", "--report", report, *options)
    return code, out, err, json.loads(report.read_text()) if report.is_file() else None


def _inside(camera: dict, K: np.ndarray) -> bool:
    values = (K[0, 0], K[1, 1], K[0, 2], K[1, 2])
    return all(camera[name][0] <= value <= camera[name][1] for name, value in zip(NAMES, values))


def _check_codes(report: dict) -> set[str]:
    return {c["code"] for c in report["checks"]}


@pytest.mark.parametrize("seed", range(6))
def test_near_critical_orbit_writes_a_model_whose_ranges_hold_the_truth(tmp_path, cli, seed):
    # Cameras tilted +-3 degrees off a one-axis orbit, 1.5 px noise: the tracks fix f to +-25-85 %.
    observations, K = near_orbit(seed=seed)
    code, out, err, report = _upgrade(cli, tmp_path, observations, "--bundle-adjust", "--max-nodes", "40")
    assert (tmp_path / "out" / "cameras.bin").is_file()
    ranges = report["intrinsics_ranges"]
    (camera,) = ranges["cameras"]
    assert ranges["weak"] and camera["weak"] and camera["focal_uncertainty"] > MAX_FOCAL_UNCERTAINTY
    assert "barely fix the calibration" in out  # the summary's warning, with the ranges
    assert "[WEAK]" in out
    if code == 0:
        assert _inside(camera, K), camera  # exit 0: no confident wrong answer
    else:
        assert code == 3 and report["checks"], err  # a K outside its ranges' truth must be flagged


def test_strict_turns_a_weak_calibration_into_one_error_line_and_writes_nothing(tmp_path, cli, one_line_error):
    observations, _ = near_orbit(seed=0)
    code, out, err, report = _upgrade(cli, tmp_path, observations, "--bundle-adjust", "--max-nodes", "40", "--strict")
    one_line_error(code, err, "colmap-autocal upgrade: error: ", "barely fix the calibration", "strict")
    assert report is None and not (tmp_path / "out").exists()


def test_15_px_noise_gives_a_weak_calibration_with_the_truth_inside_its_ranges(tmp_path, cli):
    # Issue 15: fx far off and both stages certified, exit 0.  Now the ranges show how little is known.
    code, out, err, report = _upgrade(cli, tmp_path, pycolmap_scene(15.0, seed=2), "--max-nodes", "200")
    (camera,) = report["intrinsics_ranges"]["cameras"]
    assert camera["weak"] and camera["focal_uncertainty"] > 0.2
    assert _inside(camera, true_K())
    assert "barely fix the calibration" in out
    K_written = np.array(report["K"])
    assert abs(K_written[1, 1] / F_TRUE - 1) > 0.1  # the certified K is far off, as the ranges allow


@pytest.mark.parametrize("seed", range(3))
def test_three_views_certified_far_from_what_the_tracks_allow_is_flagged(tmp_path, cli, seed):
    # Issue 15: 3 views certified 20 % off where the tracks allow about 1 %.
    code, out, err, report = _upgrade(cli, tmp_path, pycolmap_scene(0.5, seed, views=3), "--max-nodes", "200")
    K_written = np.array(report["K"])
    # the algebraic optimum is far from the truth (3 views: (13) vanishes on a curve of planes, and which of
    # them the affine search returns decides whether the focal length or the principal point is off)
    K_true = true_K()
    off = max(abs(K_written[0, 0] / F_TRUE - 1), *(abs(K_written[:2, 2] - K_true[:2, 2]) / F_TRUE))
    assert off > 0.3
    assert code == 3 and "intrinsics" in _check_codes(report), err
    assert any("the tracks contradict the written K" in line and "99 % ranges" in line for line in err.splitlines())
    (camera,) = report["intrinsics_ranges"]["cameras"]
    assert not _inside(camera, K_written)
    assert abs(camera["centre"][0] / F_TRUE - 1) < 0.1  # the fit the flag points to is near the truth


@pytest.mark.parametrize("seed", range(3))
def test_ten_points_give_no_confident_wrong_answer(tmp_path, cli, seed):
    # Issue 15: 10 points certified 5 % / 35 px off.  Exit 0 only with the truth inside the ranges, and a
    # written K outside them is said.
    code, out, err, report = _upgrade(cli, tmp_path, pycolmap_scene(0.5, seed, points=10), "--max-nodes", "200")
    (camera,) = report["intrinsics_ranges"]["cameras"]
    K_written = np.array(report["K"])
    if code == 0:
        assert _inside(camera, true_K()), camera
    else:
        assert code == 3 and "intrinsics" in _check_codes(report), err
    if not _inside(camera, K_written):
        assert "lies outside the ranges its tracks allow" in out


def test_clean_tracks_fix_the_calibration_and_hold_the_truth(tmp_path, cli):
    code, out, err, report = _upgrade(cli, tmp_path, pycolmap_scene(0.5, seed=4), "--bundle-adjust")
    assert code == 0, err
    (camera,) = report["intrinsics_ranges"]["cameras"]
    assert not report["intrinsics_ranges"]["weak"] and camera["focal_uncertainty"] < 0.05
    assert _inside(camera, true_K())
    assert "barely fix" not in out


def test_ranges_are_the_joint_99_percent_projections():
    ranges = camera_ranges(1, true_K(), np.array([10.0, 20.0, 5.0, np.nan]))
    half = (ranges.high - ranges.low) / 2
    np.testing.assert_allclose(half[:3], np.array([10.0, 20.0, 5.0]) * np.sqrt(13.2767), rtol=1e-4)  # chi2_4(0.99)
    assert ranges.focal_uncertainty == pytest.approx(20.0 * np.sqrt(13.2767) / F_TRUE, rel=1e-4)
    assert not ranges.contains(true_K())[3]  # an unknown range holds nothing
    unknown = camera_ranges(1, true_K(), np.full(4, np.nan))
    assert unknown.weak and unknown.focal_uncertainty == np.inf


def test_html_report_shows_the_ranges():
    block = {"level": 0.99, "method": "m", "fit": "f", "max_focal_uncertainty": 0.1, "weak": True, "cameras": [
        {"camera_id": 1, "fx": [381.1, 576.9], "fy": [290.8, 644.9], "cx": [251.9, 387.3], "cy": [None, None],
         "focal_uncertainty": 0.378, "weak": True}]}
    section = ranges_section({"intrinsics_ranges": block})
    assert "id='ranges'" in section and "[381.10, 576.90]" in section and "&plusmn;37.8 %" in section
    assert "barely fix" in section and "weak" in section
    assert ranges_section({"intrinsics_ranges": None}) == ""
    assert "Jackknife over 10 groups of images (5.4 s)" in ranges_section(
        {"intrinsics_ranges": {**block, "jackknife": {"groups": 10, "seconds": 5.4, "reason": None}}})
    assert "Jackknife not run: off" in ranges_section(
        {"intrinsics_ranges": {**block, "jackknife": {"groups": 0, "seconds": 0.0, "reason": "off"}}})
    page = render_report(_report_data({"intrinsics_ranges": block}))
    assert "Ranges the tracks allow (99 %" in page


def _report_data(report: dict):
    from colmap_autocal.reporting.html_report import ReportData

    return ReportData(report=report, errors_before=np.ones(3), errors_before_label="input", errors_after=np.ones(3),
                      points=np.random.default_rng(0).normal(size=(5, 3)), cam_from_world=np.tile(np.eye(3, 4), (2, 1, 1)))


@pytest.mark.parametrize("camera_model", ["auto", "free"])
@pytest.mark.parametrize("seed", range(3))
def test_three_views_bundle_adjusted_never_exit_0_with_the_truth_outside_the_ranges(tmp_path, cli, seed, camera_model):
    # From a certified K on the range edge the bundle adjustment could stop in a worse minimum (seed 1, in the
    # input's frame: square fx 471.7 +- 3.5, free 475.3 +- 3.4, where the tracks' best fit is 501); it runs in eq. (4)'s
    # gauge and is restarted from a ladder of K (stratified/restarts.py), so the written fit is the best one.
    code, out, err, report = _upgrade(cli, tmp_path, pycolmap_scene(0.5, seed, views=3), "--bundle-adjust",
                                      "--max-nodes", "200", "--camera-model", camera_model)
    (camera,) = report["intrinsics_ranges"]["cameras"]
    if code == 0:
        assert _inside(camera, true_K()), camera
    else:
        assert code == 3 and report["checks"], err
    if seed == 1:  # the case measured: the written fit is the tracks' best, near the truth
        K_written = np.array(report["K"])
        assert abs(K_written[0, 0] / F_TRUE - 1) < 0.01 and abs(K_written[1, 1] / F_TRUE - 1) < 0.01, K_written


def test_restarts_keep_the_lowest_fit_inside_the_ranges_that_leaves_no_observation_behind():
    # Fits as (rms, inside the intrinsics ranges, fx); best_fit compares them as the upgrade does.
    def pick(certified, restarts):
        return best_fit(certified, lambda: restarts, lambda f: f[0], lambda f: f[1], lambda f: np.diag([f[2], f[2], 1.0]))

    certified = (5.35, True, 158.0)
    fit, restart = pick(certified, [("fx 192", (0.3032, True, 500.7)), ("fx 344", (0.2, False, 90.0)),
                                    ("fx 618", (35.0, True, 171.5))])
    assert fit == (0.3032, True, 500.7) and restart.start == "fx 192"  # the 0.2 px fit is outside the ranges
    assert restart.rms_certified_start == 5.35 and restart.K_certified_start[0, 0] == 158.0
    assert "that fit is written" in restart.message(written=True) and "ranges come" in restart.message(written=False)
    assert pick((np.nan, True, 158.0), [("fx 192", (0.4, True, 480.0))])[0] == (0.4, True, 480.0)  # a failed fit loses
    same = (0.3032 * (1 + 1e-7), True, 500.6)
    assert pick(same, [("fx 192", (0.3032, True, 500.7))]) == (same, None)  # one minimum: no restart
    assert pick(certified, [("fx 192", (np.nan, True, 500.0))]) == (certified, None)


def test_a_fit_with_an_observation_behind_its_camera_has_no_rms(tmp_path):
    observations, K = near_orbit(seed=0)
    model = build_reconstruction(observations, K, observations.cam_from_world, observations.points_xyz)
    figures = SimpleNamespace(rms_after=1.5)
    assert fit_rms(model, figures) == 1.5  # every point in front of every camera
    R, t = observations.cam_from_world[0, :, :3], observations.cam_from_world[0, :, 3]
    point_id = int(observations.point_ids[0])
    model.points3D[point_id].xyz = R.T @ (np.array([0.0, 0.0, -10.0]) - t)  # 10 units behind the first camera
    assert np.isnan(fit_rms(model, figures))


def test_the_input_model_is_a_start_that_needs_no_plane_at_infinity():
    """The restart from the input model (stratified/restarts.input_model) is that model: its poses, points and
    K give back the input's reprojection error; a database's tracks have no such model."""
    given, _ = wrong_intrinsics_model(6, 0.1, seed=1, num_points=40)  # a wrong K, poses and points fitted to it
    observations = observations_from_reconstruction(given)
    start = input_model(observations, camera_groups(observations, single_camera=False))
    np.testing.assert_allclose(next(iter(start.cameras.values())).calibration_matrix(),
                               next(iter(given.cameras.values())).calibration_matrix())
    np.testing.assert_allclose(np.sqrt(np.mean(np.sum(model_residuals(start) ** 2, axis=1))),
                               np.sqrt(np.mean(np.sum(model_residuals(given) ** 2, axis=1))), rtol=1e-9)
    assert len(start.images) == 6 and len(start.points3D) == 40
    assert input_model(replace(observations, model_frame=False), camera_groups(observations, False)) is None
