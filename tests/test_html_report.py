"""The HTML report: every plot present with its title, self-contained, and drawn to scale."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

from colmap_autocal.reporting.html_report import ReportData, render_report, write_report
from colmap_autocal.reporting.svg_plots import Axes, convergence_plot, histogram_plot, log_ticks, nice_ticks, view_basis

BASE_PLOTS = ("convergence-affine", "convergence-metric", "reprojection-before", "reprojection-after", "view-top",
              "view-side")
HANDEYE_PLOTS = ("handeye-residuals", "handeye-motions")


def look_at(centre: np.ndarray, target: np.ndarray, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """cam_from_world (3, 4) of a camera at ``centre`` looking at ``target``, image y pointing down."""
    z = target - centre
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return np.hstack([R, (-R @ centre)[:, None]])


def stage(lower: list[float], upper: list[float], epsilon: float) -> dict:
    history = [[k + 1, lo, up, 0.01 * k] for k, (lo, up) in enumerate(zip(lower, upper))]
    return {"lower_bound": lower[-1], "upper_bound": upper[-1], "gap": upper[-1] - lower[-1], "epsilon": epsilon,
            "nodes": len(history), "seconds": 0.5, "certified": upper[-1] - lower[-1] <= epsilon,
            "stop_reason": "gap", "history_columns": ["nodes", "lower_bound", "upper_bound", "seconds"],
            "history": history}


@pytest.fixture
def data() -> ReportData:
    rng = np.random.default_rng(0)
    points = rng.uniform([-1, -1, 0], [1, 1, 0.5], (500, 3))
    poses = np.array([look_at(np.array([3 * np.cos(a), 3 * np.sin(a), 2.0]), np.zeros(3))
                      for a in np.linspace(0, np.pi, 8)])
    K = [[500.0, 0.0, 330.0], [0.0, 501.0, 242.0], [0.0, 0.0, 1.0]]
    report = {
        "scene_name": "synthetic", "source": "sparse/0", "source_description": "COLMAP model SCENE/sparse/0",
        "K": K, "K_certified": K, "input_K": [[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]],
        "plane_at_infinity": [0.0, 0.0, 0.0, 1.0], "certified": True,
        # The affine lower bound starts below zero: the log plot must still draw it (on the edge).
        "affine": stage([-1e-9, 2e-9, 5e-9], [1e-3, 1e-6, 6e-8], 1e-7),
        "metric": stage([1e-4, 4e-4, 5.0e-4], [9e-4, 6e-4, 5.05e-4], 1e-5),
        "bundle_adjustment": {"K_after": K, "rms_after": 0.4}, "num_images": 8, "num_points": 500,
        "num_observations": 4000, "seconds": 12.0, "warnings": ["a warning the user must see"],
        "intrinsics_bounds_pixels": {"fx": [192.0, 6400.0]}, "versions": {"pycolmap": "4.2.1"},
    }
    return ReportData(report=report, errors_before=rng.gamma(2.0, 0.5, 4000), errors_before_label="input model",
                      errors_after=rng.gamma(2.0, 0.15, 4000), points=points, cam_from_world=poses)


def plots_of(page: str) -> dict[str, str]:
    return dict(re.findall(r'<svg class="plot" data-plot="([\w-]+)".*?<title>([^<]*)</title>', page))


def test_every_plot_is_there_with_a_title_and_no_network(data, tmp_path):
    path = write_report(tmp_path / "report.html", data)
    page = path.read_text()
    titles = plots_of(page)
    assert set(titles) == set(BASE_PLOTS)
    assert all(len(t) > 10 for t in titles.values())
    assert page.count("<svg") == len(BASE_PLOTS)
    # Self-contained: nothing fetched (the only URL is the SVG namespace).
    assert re.findall(r"(?:src|href)\s*=", page) == []
    assert set(re.findall(r"https?://[^\"' ]+", page)) == {"http://www.w3.org/2000/svg"}
    assert "<script" not in page
    for text in ("nodes processed", "reprojection error (pixels)", "a warning the user must see", "certified"):
        assert text in page


def test_hand_eye_section_and_plots_appear_with_a_hand_eye_result(data):
    X = np.eye(4)
    X[:3, 3] = [0.01, -0.02, 0.1]
    report = dict(data.report, handeye={
        "cam_from_gripper": X.tolist(), "residual_linf_rad": 0.002, "lower_bound_rad": 0.0019, "certified": True,
        "stopped_by": "sigma_min", "nodes": 1000, "lps": 300, "seconds": 5.0, "motions": [["a", "b"], ["b", "c"]],
        "correspondences": 40,
        "baselines": {"TSAI": {"cam_from_gripper": X.tolist(), "residual_linf_rad": 0.003, "chirality_ok": True}},
    })
    residuals = np.r_[np.linspace(0, 0.002, 20), np.linspace(0, 0.001, 20)]
    page = render_report(ReportData(**{**data.__dict__, "report": report, "handeye_residuals_rad": residuals,
                                       "handeye_motion": np.repeat([0, 1], 20), "handeye_motion_names": ("a→b", "b→c")}))
    assert set(plots_of(page)) == set(BASE_PLOTS) | set(HANDEYE_PLOTS)
    assert "Hand-eye calibration" in page and "TSAI" in page
    # Per-motion bars: the largest residual of each motion, 0.002 and 0.001 rad, drawn 2:1 in height.
    motions = page.split('data-plot="handeye-motions"')[1].split("</svg>")[0]
    heights = [float(h) for h in re.findall(r'<rect x="[\d.]+" y="[\d.]+" width="[\d.]+" height="([\d.]+)" fill="#9467bd"', motions)]
    assert len(heights) == 2
    assert heights[0] / heights[1] == pytest.approx(2.0, rel=0.02)


def test_histogram_bars_match_numpy_counts():
    values = np.random.default_rng(1).exponential(1.0, 1000)
    x_max = 4.0
    plot = histogram_plot("h", "Histogram", values, x_max, "#123456", bins=20)
    heights = [float(h) for h in re.findall(r'height="([\d.]+)" fill="#123456"', plot)]
    counts, _ = np.histogram(np.clip(values, 0, x_max), bins=20, range=(0, x_max))
    nonzero = counts[counts > 0]
    assert len(heights) == len(nonzero)
    # Heights are proportional to the counts (one pixel scale for all bars).
    np.testing.assert_allclose(np.array(heights) / heights[0], nonzero / nonzero[0], rtol=0.02, atol=0.02)


def test_convergence_plot_log_axis_and_clipped_lower_bounds():
    plot = convergence_plot("affine", stage([-1e-9, 2e-9, 5e-9], [1e-3, 1e-6, 6e-8], 1e-7))
    assert "drawn on the bottom edge" in plot  # the negative lower bound
    assert plot.count("<polyline") == 3  # gap, upper, lower
    axes = Axes((0, 1), (1e-9, 1e-3), log_y=True)
    # Powers of ten are evenly spaced on the log axis.
    steps = np.diff([axes.y(10.0**k) for k in range(-9, -2)])
    np.testing.assert_allclose(steps, steps[0])


def test_ticks():
    assert nice_ticks(0, 10) == [0, 2, 4, 6, 8, 10]
    assert nice_ticks(0.0, 1.0, 4) == pytest.approx([0, 0.5, 1.0])  # step 0.25 rounds up to 0.5
    assert nice_ticks(-3.2, 7.9) == pytest.approx([-2, 0, 2, 4, 6])
    assert log_ticks(1e-9, 1e-3) == pytest.approx([10.0**k for k in range(-9, -2)])
    assert len(log_ticks(1e-20, 1.0)) <= 8


def test_view_basis_looks_down_at_the_flat_scene_from_the_cameras_side(data):
    e1, e2, up = view_basis(data.cam_from_world, data.points)
    # The points fill a 2 x 2 x 0.5 slab; the cameras are above it at z = 2: the top view looks down z.
    assert up @ np.array([0, 0, 1.0]) > 0.95
    below = np.array([look_at(np.array([3 * np.cos(a), 3 * np.sin(a), -2.0]), np.zeros(3))
                      for a in np.linspace(0, np.pi, 8)])
    assert view_basis(below, data.points * [1, 1, -1])[2] @ np.array([0, 0, -1.0]) > 0.95  # up follows the cameras
    assert abs(e1 @ up) < 1e-9 and abs(e2 @ up) < 1e-9 and abs(e1 @ e2) < 1e-9
    assert math.isclose(np.linalg.norm(np.cross(e1, e2) - up), 0.0, abs_tol=1e-9)


def test_hand_eye_section_shows_the_recommended_x_and_what_it_rests_on(data):
    X, refined = np.eye(4), np.eye(4)
    X[:3, 3], refined[:3, 3] = [0.01, -0.02, 0.1], [0.0123456, -0.02, 0.1]
    report = dict(data.report, handeye={
        "cam_from_gripper": X.tolist(), "residual_linf_rad": 0.002, "lower_bound_rad": 0.0, "certified": False,
        "stopped_by": "time_limit", "nodes": 10, "lps": 3, "seconds": 10.0, "motions": [["a", "b"]], "correspondences": 9,
        "refined": {"cam_from_gripper": refined.tolist(), "residual": "bundle_robot_errors", "started_from": "search",
                    "rotation_std_deg": 0.25, "translation_std": 0.004},
        "recommendation": {"rests_on": ["motion certificate"]},
    })
    page = render_report(ReportData(**{**data.__dict__, "report": report}))
    section = page.split("Recommended cam_from_gripper")[1].split("The paper's L-inf optimum")[0]
    assert "0.012346" in section and "bundle_robot_errors" in section and "motion certificate" in section
