"""The report's block of the intrinsics ranges the tracks allow (stratified/ranges.py): JSON and HTML.

JSON ``intrinsics_ranges``: ``level`` (0.99, joint for the four intrinsics), ``method``
(what the ranges are), ``fit`` (the least-squares fit they come from), ``weak`` (some
camera's focal range is wider than +-``max_focal_uncertainty``), and per camera
``camera_id``, ``centre`` and ``std`` ([fx, fy, cx, cy], pixels: the larger of ``std_covariance``
and ``std_jackknife``, the latter null when the jackknife did not run), ``fx``, ``fy``, ``cx``,
``cy`` ([low, high], pixels; null when unknown), ``focal_uncertainty`` (the larger
relative half-width of fx, fy) and ``weak``.  ``jackknife``: ``groups`` of images (0 when it did
not run, ``reason`` then says why) and ``seconds``; null when not asked.
"""

from __future__ import annotations

import html
import math

from colmap_autocal.stratified.ranges import MAX_FOCAL_UNCERTAINTY, NAMES, IntrinsicsRanges

METHOD = (
    "simultaneous ranges: the projections of the confidence ellipsoid of (fx, fy, cx, cy) from the covariance of the "
    "metric bundle adjustment (first order, Gaussian image noise), each 1-sigma widened to the delete-a-group "
    "jackknife's over the images where that is larger (the fit's spread with images left out: weakly held poses, "
    "errors of single images); an error of the camera model that every image shares, such as unmodelled lens "
    "distortion, is not included"
)


def _finite(value: float) -> float | None:
    value = float(value)
    return value if math.isfinite(value) else None


def ranges_block(ranges: IntrinsicsRanges | None) -> dict | None:
    """The JSON block (module docstring); None when no ranges were computed."""
    if ranges is None:
        return None
    return {
        "level": ranges.level,
        "method": METHOD,
        "fit": ranges.fit,
        "max_focal_uncertainty": MAX_FOCAL_UNCERTAINTY,
        "weak": ranges.weak,
        "jackknife": None if ranges.jackknife is None else {
            "groups": ranges.jackknife.num_groups, "seconds": ranges.jackknife.seconds,
            "reason": ranges.jackknife.reason or None},
        "cameras": [{
            "camera_id": int(c.camera_id),
            "centre": [_finite(v) for v in c.centre],
            "std": [_finite(v) for v in c.std],
            "std_covariance": [_finite(v) for v in c.std_covariance],
            "std_jackknife": [_finite(v) for v in c.std_jackknife],
            **{name: [_finite(lo), _finite(hi)] for name, lo, hi in zip(NAMES, c.low, c.high)},
            "focal_uncertainty": _finite(c.focal_uncertainty),
            "weak": c.weak,
        } for c in ranges.cameras],
    }


def _cell(value) -> str:
    return "&ndash;" if value is None else f"{float(value):.2f}"


def ranges_section(report: dict) -> str:
    """An HTML section with the ranges of every camera from the report's block; '' when there is none."""
    block = report.get("intrinsics_ranges")
    if not block:
        return ""
    rows = []
    for c in block.get("cameras") or []:
        cells = [html.escape(str(c.get("camera_id")))]
        for name in NAMES:
            low, high = c.get(name) or (None, None)
            cells.append(f"[{_cell(low)}, {_cell(high)}]")
        uncertainty = c.get("focal_uncertainty")
        cells.append("&ndash;" if uncertainty is None else f"&plusmn;{100 * uncertainty:.1f} %")
        cells.append('<span class="bad">weak</span>' if c.get("weak") else '<span class="ok">fixed</span>')
        rows.append("<tr>" + "".join(f"<td>{cell}</td>" for cell in cells) + "</tr>")
    head = "".join(f"<th>{h}</th>" for h in (
        "camera", "f<sub>x</sub>", "f<sub>y</sub>", "c<sub>x</sub>", "c<sub>y</sub>", "focal", "calibration"))
    level = 100 * float(block.get("level", 0.0))
    verdict = (
        f"<p class='warn'>The tracks barely fix the calibration: a focal range is wider than "
        f"&plusmn;{100 * float(block.get('max_focal_uncertainty', MAX_FOCAL_UNCERTAINTY)):.0f} %. The written K is "
        "the best estimate; any K in these ranges explains the tracks about as well.</p>" if block.get("weak") else ""
    )
    return (
        f"<section id='ranges'><h2>Ranges the tracks allow ({level:.0f} %, pixels)</h2>{verdict}"
        f"<table class='numbers'><thead><tr>{head}</tr></thead><tbody>{''.join(rows)}</tbody></table>"
        f"<p>{html.escape(str(block.get('method', '')))}; from {html.escape(str(block.get('fit', '')))}."
        f"{_jackknife_note(block.get('jackknife'))}</p></section>"
    )


def _jackknife_note(jackknife: dict | None) -> str:
    """' Jackknife over N groups of images (S s).' or ' Jackknife not run: REASON.' ('' when not asked)."""
    if not jackknife:
        return ""
    if jackknife.get("groups"):
        return f" Jackknife over {int(jackknife['groups'])} groups of images ({float(jackknife.get('seconds', 0)):.1f} s)."
    return f" Jackknife not run: {html.escape(str(jackknife.get('reason')))}."
