"""A self-contained HTML report of a scene run: tables and inline SVG plots (svg_plots.py).

No network, no script, no plotting library: every plot is an ``<svg class="plot">``
with a ``data-plot`` name, a visible title and axis labels, so the page reads the
same in any browser, offline, years later.  Plots:

* ``convergence-affine``, ``convergence-metric``: lower and upper bound (and their
  gap, with the tolerance) of each branch and bound against nodes, log scale;
* ``reprojection-before``, ``reprojection-after``: histograms of the per-observation
  reprojection error of the input and of the calibrated model, on one pixel axis;
* ``view-top``, ``view-side``: cameras and points seen from above and from the side;
* with hand-eye: ``handeye-residuals`` (histogram over correspondences) and
  ``handeye-motions`` (largest residual of each motion against the L-inf optimum).
"""

from __future__ import annotations

import html
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from colmap_autocal.io.files import write_text_atomic
from colmap_autocal.reporting.ranges_report import ranges_section
from colmap_autocal.reporting.svg_plots import (
    COLOURS,
    bar_plot,
    convergence_plot,
    histogram_plot,
    view_basis,
    view_plot,
)


@dataclass(frozen=True)
class ReportData:
    """What the page shows beyond the JSON report: per-observation arrays and the geometry."""

    report: dict  # the scene's JSON report (scene.py)
    errors_before: np.ndarray  # (k,) pixels, input model (or projective reconstruction)
    errors_before_label: str
    errors_after: np.ndarray  # (k,) pixels, the written metric model
    points: np.ndarray  # (n, 3) metric points
    cam_from_world: np.ndarray  # (m, 3, 4) metric poses
    handeye_residuals_rad: np.ndarray | None = None  # (M,) per correspondence
    handeye_motion: np.ndarray | None = None  # (M,) motion index of each
    handeye_motion_names: tuple[str, ...] = ()  # "img_a -> img_b" per motion


# ---------------------------------------------------------------- page


def _num(value, digits: int = 3) -> str:
    if value is None:
        return "&ndash;"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    value = float(value)
    if not math.isfinite(value):
        return "&ndash;"
    if value != 0 and (abs(value) < 1e-3 or abs(value) >= 1e6):
        return f"{value:.{digits}e}"
    return f"{value:.{digits}f}"


def _table(header: Sequence[str], rows: Sequence[Sequence[str]], cls: str = "") -> str:
    head = "".join(f"<th>{h}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{c}</td>" for c in row) + "</tr>" for row in rows)
    return f'<table class="{cls}"><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>'


def _badge(certified: bool) -> str:
    return ('<span class="ok">certified</span>' if certified else '<span class="bad">NOT certified</span>')


def _k_entries(K) -> list[float | None]:
    if K is None:
        return [None] * 5
    K = np.asarray(K, float)
    return [K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]]


def _with_std(value, std) -> str:
    """'value &plusmn; std' (2 decimals), or the value alone when the std is unknown."""
    return _num(value, 2) + ("" if std is None else f" &plusmn; {_num(std, 2)}")


def _bounds_text(bounds: dict | None) -> str:
    return ", ".join(f"{html.escape(str(k))} &isin; [{float(v[0]):.4g}, {float(v[1]):.4g}]"
                     for k, v in (bounds or {}).items() if isinstance(v, (list, tuple)) and len(v) == 2)


def cameras_and_submodels(report: dict) -> str:
    """Tables of the physical cameras (when several: each K with its 1-sigma, certificate and search region)
    and of the sub-models (when several); '' otherwise."""
    parts = []
    cameras = report.get("cameras") or []
    if len(cameras) > 1:
        rows = []
        for c in cameras:
            std = c.get("K_std_pixels") or [None] * 4
            certified_K = _k_entries(c.get("K_certified"))
            rows.append(
                [_num(c["camera_id"]), html.escape(c.get("group_key") or ""), _num(c["num_images"])]
                + [_with_std(v, e) for v, e in zip(_k_entries(c["K"])[:4], std)]
                + [", ".join(_num(v, 2) for v in certified_K[:4]), _badge(bool(c["certified"])),
                   _bounds_text(c.get("intrinsics_bounds_pixels")), html.escape(c.get("message") or "")]
            )
        parts.append(
            "<h3>Cameras (one K each, one plane at infinity)</h3><p>Written K (pixels) &plusmn; 1-sigma of the final "
            "bundle adjustment's covariance; the metric stage's certified f<sub>x</sub>, f<sub>y</sub>, "
            "c<sub>x</sub>, c<sub>y</sub>; the search region its certificate holds for.</p>"
            + _table(["camera", "images of", "images", "f<sub>x</sub>", "f<sub>y</sub>", "c<sub>x</sub>",
                      "c<sub>y</sub>", "certified K", "certificate", "search region", "message"], rows, "numbers"))
    submodels = report.get("submodels") or []
    if len(submodels) > 1:
        rows = [[html.escape(s["name"]), _num(s["registered_images"]), _badge(bool(s["certified"])),
                 html.escape(s.get("output") or s.get("error") or "")] for s in submodels]
        parts.append("<h3>Sub-models (each its own certificate)</h3>"
                     + _table(["sub-model", "images", "certificate", "output or error"], rows, "numbers"))
    return "".join(parts)


def intrinsics_section(report: dict) -> str:
    bundle = report.get("bundle_adjustment")
    cameras = report.get("cameras") or []
    if len(cameras) > 1:  # each camera's K and 1-sigma are in the cameras table
        k_table = ""
    else:
        columns = [("input model (COLMAP's guess)", report.get("input_K")),
                   ("certified optimum (metric stage)", report.get("K_certified"))]
        if bundle is not None:
            columns.append(("after bundle adjustment (written)", bundle.get("K_after")))
        else:
            columns.append(("written model", report.get("K")))
        names = ["f<sub>x</sub>", "f<sub>y</sub>", "c<sub>x</sub>", "c<sub>y</sub>", "skew"]
        values = [_k_entries(K) for _, K in columns]
        std = (bundle or {}).get("K_std_pixels")
        rows = [[names[i]] + [_num(v[i], 2) for v in values] for i in range(5)]
        header = ["pixels"] + [html.escape(c) for c, _ in columns]
        if std is not None:
            header.append("1-sigma (bundle adjustment)")
            rows = [row + [_num(std[i], 2) if i < 4 else "&ndash;"] for i, row in enumerate(rows)]
        k_table = _table(header, rows, "numbers")
    stage_rows = []
    for stage in ("affine", "metric"):
        s = report.get(stage) or {}
        stage_rows.append([
            stage, _badge(bool(s.get("certified"))), _num(s.get("lower_bound"), 4), _num(s.get("upper_bound"), 4),
            _num(s.get("gap"), 2), _num(s.get("epsilon"), 0), _num(s.get("nodes")), _num(s.get("seconds"), 2),
            html.escape(str(s.get("stop_reason", ""))),
        ])
    certificate = _table(["stage", "certificate", "lower bound", "upper bound", "gap", "tolerance", "nodes",
                          "seconds", "stopped by"], stage_rows, "numbers")
    bounds_text = _bounds_text(report.get("intrinsics_bounds_pixels")) or (
        "per camera, in the cameras table" if len(cameras) > 1 else "")
    plane = report.get("plane_at_infinity")
    plane_text = "" if plane is None else ", ".join(_num(v, 6) for v in plane)
    verdict = _badge(bool(report.get("certified")))
    frame = "projective frame" if report.get("plane_at_infinity_frame") == "projective" else "input model frame"
    return (
        "<section><h2>Intrinsics</h2>"
        f"<p>Whole upgrade: {verdict} &mdash; the certified K is the global optimum of the paper's objectives "
        "within the search region below, to the stated gaps.</p>"
        f"{k_table}{cameras_and_submodels(report)}<h3>Certificates</h3>{certificate}"
        f"<p>Search region (pixels): {bounds_text or '&ndash;'}.<br>Plane at infinity ({frame}): ({plane_text}).</p>"
        "</section>"
    )


def handeye_section(data: ReportData) -> str:
    he = data.report.get("handeye")
    if not he:
        return ""
    X = np.asarray(he["cam_from_gripper"], float)
    matrix = _table(["", "", "", ""], [[_num(v, 6) for v in row] for row in X], "numbers matrix")
    facts = _table(["L-inf residual (rad)", "(degrees)", "lower bound (rad)", "certificate", "cubes", "LPs",
                    "seconds", "motions", "correspondences"], [[
        _num(he.get("residual_linf_rad"), 6), _num(np.degrees(he.get("residual_linf_rad") or float("nan")), 4),
        _num(he.get("lower_bound_rad"), 6), _badge(bool(he.get("certified"))) + f" ({html.escape(str(he.get('stopped_by')))})",
        _num(he.get("nodes")), _num(he.get("lps")), _num(he.get("seconds"), 1), _num(len(he.get("motions", []))),
        _num(he.get("correspondences")),
    ]], "numbers")
    baselines = he.get("baselines") or {}
    baseline_rows = [[html.escape(name), _num(b.get("residual_linf_rad"), 6), "yes" if b.get("chirality_ok") else "no",
                      _num(np.linalg.norm(np.asarray(b["cam_from_gripper"])[:3, 3] - X[:3, 3]), 4)]
                     for name, b in baselines.items()]
    baseline_table = "" if not baseline_rows else (
        "<h3>Classical methods (OpenCV calibrateHandEye)</h3>"
        + _table(["method", "L-inf residual (rad)", "chirality ok", "|t &minus; t<sub>solution</sub>| (robot units)"],
                 baseline_rows, "numbers"))
    plots = []
    if data.handeye_residuals_rad is not None and len(data.handeye_residuals_rad):
        residuals_deg = np.degrees(np.asarray(data.handeye_residuals_rad, float))
        plots.append(histogram_plot("handeye-residuals", "Hand-eye: epipolar residual per correspondence",
                                    residuals_deg, float(residuals_deg.max()) * 1.05, COLOURS["bars"],
                                    xlabel="residual (degrees)"))
        motion = np.asarray(data.handeye_motion)
        per_motion = [float(residuals_deg[motion == k].max()) if np.any(motion == k) else 0.0
                      for k in range(int(motion.max()) + 1)]
        labels = list(data.handeye_motion_names) or [str(k) for k in range(len(per_motion))]
        plots.append(bar_plot("handeye-motions", "Hand-eye: largest residual of each motion", per_motion, labels,
                              np.degrees(he.get("residual_linf_rad") or 0.0), "motion (image pair)", "residual (degrees)",
                              "L-inf residual of the solution"))
    return (
        "<section><h2>Hand-eye calibration</h2>" + recommended_section(he)
        + "<h3>The paper's L-inf optimum (Problem 1) and its certificate</h3>"
        "<p>cam_from_gripper (translation in robot units):</p>"
        f"{matrix}{facts}{baseline_table}<div class='plots'>{''.join(plots)}</div></section>"
    )


def recommended_section(he: dict) -> str:
    """The recommended X (the report's ``refined``: the one to give the robot) and the certificates it rests on."""
    refined = he.get("refined")
    if not refined:
        return ""
    X = np.asarray(refined["cam_from_gripper"], float)
    rests = (he.get("recommendation") or {}).get("rests_on") or []
    facts = _table(["objective", "started from", "1-sigma rotation (deg)", "1-sigma translation (robot units)",
                    "rests on"], [[
        html.escape(str(refined.get("residual"))), html.escape(str(refined.get("started_from"))),
        _num(refined.get("rotation_std_deg"), 3), _num(refined.get("translation_std"), 3),
        html.escape(", ".join(rests) or "no certificate"),
    ]], "numbers")
    return ("<h3>Recommended cam_from_gripper (least squares, not certified)</h3>"
            + _table(["", "", "", ""], [[_num(v, 6) for v in row] for row in X], "numbers matrix") + facts)


CSS = """
body { font-family: sans-serif; margin: 24px; color: #222; max-width: 1150px; }
h1 { font-size: 24px; } h2 { font-size: 20px; border-bottom: 1px solid #ccc; padding-bottom: 4px; margin-top: 32px; }
table { border-collapse: collapse; margin: 8px 0 12px 0; }
th, td { border: 1px solid #ccc; padding: 4px 10px; font-size: 14px; }
th { background: #f2f2f2; }
table.numbers td { text-align: right; font-variant-numeric: tabular-nums; }
table.matrix thead { display: none; }
.ok { color: #fff; background: #2a7d2e; padding: 1px 6px; border-radius: 3px; }
.bad { color: #fff; background: #b3261e; padding: 1px 6px; border-radius: 3px; }
.plots { display: flex; flex-wrap: wrap; gap: 12px; }
.plots svg { border: 1px solid #ddd; background: #fff; }
.warn { color: #8a4b00; }
footer { margin-top: 32px; font-size: 12px; color: #666; }
"""


def render_report(data: ReportData) -> str:
    """The whole page as one string."""
    report = data.report
    title = f"colmap-autocal report: {report.get('scene_name', 'scene')}"
    summary = _table(["input", "images", "points", "observations", "reprojection RMS after (px per coordinate)", "total seconds"], [[
        html.escape(str(report.get("source_description", report.get("source", "")))), _num(report.get("num_images")),
        _num(report.get("num_points")), _num(report.get("num_observations")),
        _num((report.get("bundle_adjustment") or {}).get("rms_after", (report.get("reprojection_rms_pixels") or {}).get("metric")), 3),
        _num(report.get("seconds"), 1),
    ]], "numbers")
    convergence = "".join(convergence_plot(stage, report.get(stage) or {}) for stage in ("affine", "metric"))
    before, after = np.asarray(data.errors_before, float), np.asarray(data.errors_after, float)
    finite = np.concatenate([before[np.isfinite(before)], after[np.isfinite(after)]])
    x_max = float(np.percentile(finite, 99.5)) * 1.05 if finite.size else 1.0
    histograms = (
        histogram_plot("reprojection-before", f"Reprojection error before: {data.errors_before_label}", before, x_max,
                       COLOURS["before"])
        + histogram_plot("reprojection-after", "Reprojection error after: calibrated metric model", after, x_max,
                         COLOURS["after"])
    )
    points, poses = np.asarray(data.points, float).reshape(-1, 3), np.asarray(data.cam_from_world, float)
    e1, e2, e3 = view_basis(poses, points)
    views = (
        view_plot("view-top", "Top view: along the points' least-spread axis", points, poses, e1, e2,
                  "points' main axis (model units)", "points' second axis")
        + view_plot("view-side", "Side view: cameras and points", points, poses, e1, e3,
                    "points' main axis (model units)", "least-spread axis, towards the cameras")
    )
    warnings = "".join(f"<li class='warn'>{html.escape(w)}</li>" for w in report.get("warnings", []))
    # Failed result checks go right under the title: the certificates below do not outweigh them.
    checks = "".join(f"<li class='bad'>{html.escape(c['message'])}</li>" for c in report.get("checks") or [])
    versions = ", ".join(f"{k} {v}" for k, v in (report.get("versions") or {}).items())
    return (
        "<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>"
        f"<title>{html.escape(title)}</title><style>{CSS}</style></head><body>"
        f"<h1>{html.escape(title)}</h1>"
        + (f"<section id='checks'><h2 class='bad'>Checks failed: do not trust this result</h2><ul>{checks}</ul>"
           "</section>" if checks else "")
        + summary
        + intrinsics_section(report)
        + ranges_section(report)
        + f"<section><h2>Branch and bound convergence</h2><div class='plots'>{convergence}</div></section>"
        + "<section><h2>Reprojection errors</h2><p>Per observation, pixels; errors above the axis are counted "
        f"in the last bin.</p><div class='plots'>{histograms}</div></section>"
        + f"<section><h2>Cameras and points (metric model)</h2><div class='plots'>{views}</div></section>"
        + handeye_section(data)
        + (f"<section><h2>Warnings</h2><ul>{warnings}</ul></section>" if warnings else "")
        + f"<footer>{html.escape(versions)}</footer></body></html>\n"
    )


def write_report(path: str | Path, data: ReportData) -> Path:
    """Render and write the page atomically."""
    write_text_atomic(path, render_report(data))
    return Path(path)
