"""A self-contained HTML report of a scene run: tables and hand-drawn inline SVG plots.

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

from colmap_autocal.io.ply import camera_centres
from colmap_autocal.io.files import write_text_atomic

WIDTH, HEIGHT = 540, 330
MARGIN = dict(left=74, right=18, top=36, bottom=52)
MAX_POINTS_DRAWN = 4000
COLOURS = dict(lower="#1f77b4", upper="#ff7f0e", gap="#555555", tolerance="#2ca02c", before="#d62728",
               after="#1f77b4", points="#7f7f7f", cameras="#d62728", bars="#9467bd")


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


# ---------------------------------------------------------------- axes and ticks


def nice_ticks(low: float, high: float, count: int = 5) -> list[float]:
    """Round tick values (steps of 1, 2 or 5 x 10^k) in [low, high], as close to ``count`` ticks as they come."""
    if not (math.isfinite(low) and math.isfinite(high)) or high <= low:
        return [low]
    magnitude = 10 ** math.floor(math.log10((high - low) / max(count, 1)))

    def ticks_for(step: float) -> list[float]:
        first = math.ceil(low / step - 1e-9)
        last = math.floor(high / step + 1e-9)
        return [0.0 if k == 0 else k * step for k in range(first, last + 1)]

    candidates = [ticks_for(m * magnitude) for m in (1, 2, 5, 10)]
    return min(candidates, key=lambda ticks: (abs(len(ticks) - count), -len(ticks)))


def log_ticks(low: float, high: float) -> list[float]:
    """Powers of ten in [low, high] (every other one when there are more than 8)."""
    first, last = math.ceil(math.log10(low) - 1e-9), math.floor(math.log10(high) + 1e-9)
    exponents = list(range(first, last + 1))
    while len(exponents) > 8:
        exponents = exponents[::2]
    return [10.0**e for e in exponents]


def format_tick(value: float) -> str:
    if value == 0:
        return "0"
    if abs(value) >= 1e4 or abs(value) < 1e-2:
        mantissa, exponent = f"{value:.0e}".split("e")
        return f"{mantissa}e{int(exponent)}"
    return f"{value:g}"


class Axes:
    """Maps data to pixels inside a plot frame; log or linear in y."""

    def __init__(self, x_range: tuple[float, float], y_range: tuple[float, float], *, log_y: bool = False,
                 width: int = WIDTH, height: int = HEIGHT, equal: bool = False, bottom_margin: int | None = None) -> None:
        self.width, self.height, self.log_y = width, height, log_y
        self.left, self.right = MARGIN["left"], width - MARGIN["right"]
        self.top, self.bottom = MARGIN["top"], height - (MARGIN["bottom"] if bottom_margin is None else bottom_margin)
        x0, x1 = x_range
        y0, y1 = y_range
        if equal:  # same scale on both axes (views of the scene)
            sx = (self.right - self.left) / max(x1 - x0, 1e-12)
            sy = (self.bottom - self.top) / max(y1 - y0, 1e-12)
            s = min(sx, sy)
            cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
            half_w, half_h = (self.right - self.left) / (2 * s), (self.bottom - self.top) / (2 * s)
            x0, x1, y0, y1 = cx - half_w, cx + half_w, cy - half_h, cy + half_h
        self.x_range, self.y_range = (x0, x1), (y0, y1)

    def x(self, value: float) -> float:
        x0, x1 = self.x_range
        return self.left + (value - x0) / (x1 - x0) * (self.right - self.left)

    def y(self, value: float) -> float:
        y0, y1 = self.y_range
        if self.log_y:
            value, y0, y1 = math.log10(value), math.log10(y0), math.log10(y1)
        return self.bottom - (value - y0) / (y1 - y0) * (self.bottom - self.top)

    def frame(self, title: str, xlabel: str, ylabel: str, x_ticks: Sequence[float], y_ticks: Sequence[float]) -> list[str]:
        parts = [
            f'<rect x="{self.left}" y="{self.top}" width="{self.right - self.left}" height="{self.bottom - self.top}" '
            'fill="#fff" stroke="#333"/>',
            f'<text x="{self.width / 2:.1f}" y="22" text-anchor="middle" font-size="15" font-weight="bold">'
            f"{html.escape(title)}</text>",
            f'<text x="{(self.left + self.right) / 2:.1f}" y="{self.height - 10}" text-anchor="middle" font-size="13">'
            f"{html.escape(xlabel)}</text>",
            f'<text x="16" y="{(self.top + self.bottom) / 2:.1f}" text-anchor="middle" font-size="13" '
            f'transform="rotate(-90 16 {(self.top + self.bottom) / 2:.1f})">{html.escape(ylabel)}</text>',
        ]
        for t in x_ticks:
            px = self.x(t)
            if self.left - 0.5 <= px <= self.right + 0.5:
                parts += tick((px, self.bottom, px, self.bottom + 5), (px, self.top, px, self.bottom),
                              (px, self.bottom + 19), "middle", t)
        for t in y_ticks:
            py = self.y(t)
            if self.top - 0.5 <= py <= self.bottom + 0.5:
                parts += tick((self.left - 5, py, self.left, py), (self.left, py, self.right, py),
                              (self.left - 8, py + 4), "end", t)
        return parts


def coordinate(value: float) -> str:
    """An SVG coordinate: computed positions (floats) to 0.1 px, the frame's integer edges as they are."""
    return f"{value:.1f}" if isinstance(value, float) else str(value)


def line(ends: tuple[float, float, float, float], colour: str) -> str:
    x1, y1, x2, y2 = map(coordinate, ends)
    return f'<line x1="{x1}" y1="{y1}" x2="{x2}" y2="{y2}" stroke="{colour}"/>'


def tick(mark: tuple[float, float, float, float], grid: tuple[float, float, float, float],
         label_at: tuple[float, float], anchor: str, value: float) -> list[str]:
    """One axis tick: its mark and its grid line across the frame (x1, y1, x2, y2), its label."""
    x, y = map(coordinate, label_at)
    return [line(mark, "#333"), line(grid, "#eee"),
            f'<text x="{x}" y="{y}" text-anchor="{anchor}" font-size="12">{format_tick(value)}</text>']


def svg(name: str, title: str, body: list[str], width: int = WIDTH, height: int = HEIGHT) -> str:
    return (
        f'<svg class="plot" data-plot="{name}" xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" '
        f'viewBox="0 0 {width} {height}" font-family="sans-serif" role="img">'
        f"<title>{html.escape(title)}</title>" + "".join(body) + "</svg>"
    )


def legend(axes: Axes, entries: list[tuple[str, str, str]]) -> list[str]:
    """Entries (label, colour, dash) in the top-right corner of the frame."""
    parts, y = [], axes.top + 16
    box_w = 8 + max(len(label) for label, _, _ in entries) * 7 + 30
    x = axes.right - box_w - 6
    parts.append(f'<rect x="{x}" y="{axes.top + 4}" width="{box_w}" height="{18 * len(entries) + 4}" '
                 'fill="#fff" fill-opacity="0.85" stroke="#ccc"/>')
    for label, colour, dash in entries:
        parts.append(f'<line x1="{x + 6}" y1="{y}" x2="{x + 28}" y2="{y}" stroke="{colour}" stroke-width="2.5" '
                     f'stroke-dasharray="{dash}"/>')
        parts.append(f'<text x="{x + 34}" y="{y + 4}" font-size="12">{html.escape(label)}</text>')
        y += 18
    return parts


def polyline(axes: Axes, xs: Sequence[float], ys: Sequence[float], colour: str, dash: str = "", markers: bool = False) -> list[str]:
    points = " ".join(f"{axes.x(x):.1f},{axes.y(y):.1f}" for x, y in zip(xs, ys))
    parts = [f'<polyline points="{points}" fill="none" stroke="{colour}" stroke-width="2" stroke-dasharray="{dash}"/>']
    if markers:
        parts += [f'<circle cx="{axes.x(x):.1f}" cy="{axes.y(y):.1f}" r="3.5" fill="{colour}"/>' for x, y in zip(xs, ys)]
    return parts


def note(axes: Axes, text: str) -> str:
    return (f'<text x="{axes.left + 6}" y="{axes.bottom - 8}" font-size="11" fill="#555">'
            f"{html.escape(text)}</text>")


# ---------------------------------------------------------------- plots


def convergence_plot(stage: str, report_stage: dict) -> str:
    """Lower and upper bound against nodes (log y); bounds <= 0 are drawn on the bottom edge."""
    columns = report_stage.get("history_columns", ["nodes", "lower_bound", "upper_bound", "seconds"])
    rows = [dict(zip(columns, row)) for row in report_stage.get("history", [])]
    title = f"{stage.capitalize()} stage: branch and bound convergence"
    nodes = [float(r["nodes"]) for r in rows]
    lower = [r["lower_bound"] for r in rows]
    upper = [r["upper_bound"] for r in rows]
    gap = [None if lo is None or up is None else up - lo for lo, up in zip(lower, upper)]
    epsilon = float(report_stage.get("epsilon", 0.0))
    positive = [v for v in (*lower, *upper, *gap) if v is not None and v > 0] + ([epsilon] if epsilon > 0 else [])
    if not rows or not positive:
        axes = Axes((0, 1), (1e-3, 1), log_y=True)
        body = axes.frame(title, "nodes processed", "objective bound", [], [])
        body.append(note(axes, "no bound recorded"))
        return svg(f"convergence-{stage}", title, body)
    floor = 10 ** math.floor(math.log10(min(positive)) - 0.5)
    top = 10 ** math.ceil(math.log10(max(positive)) + 0.3)
    x_max = max(nodes) if max(nodes) > min(nodes) else min(nodes) + 1
    x_min = min(nodes) if max(nodes) > min(nodes) else max(min(nodes) - 1, 0)
    axes = Axes((x_min, x_max), (floor, top), log_y=True)
    body = axes.frame(title, "nodes processed", "objective bound (log scale)",
                      nice_ticks(x_min, x_max), log_ticks(floor, top))
    markers = len(rows) <= 40
    clipped = False

    def series(values: list, colour: str, dash: str = "") -> list[str]:
        nonlocal clipped
        xs, ys = [], []
        for x, v in zip(nodes, values):
            if v is None:  # no feasible point yet: nothing to draw
                continue
            if v <= floor:
                clipped = True
            xs.append(x)
            ys.append(max(v, floor))
        return polyline(axes, xs, ys, colour, dash, markers) if xs else []

    if epsilon > 0:
        body.append(f'<line x1="{axes.left}" y1="{axes.y(epsilon):.1f}" x2="{axes.right}" y2="{axes.y(epsilon):.1f}" '
                    f'stroke="{COLOURS["tolerance"]}" stroke-width="1.5" stroke-dasharray="2 3"/>')
    body += series(gap, COLOURS["gap"], "6 4")
    body += series(upper, COLOURS["upper"])
    body += series(lower, COLOURS["lower"])
    body += legend(axes, [("upper bound", COLOURS["upper"], ""), ("lower bound", COLOURS["lower"], ""),
                          ("gap", COLOURS["gap"], "6 4"), (f"tolerance {epsilon:.0e}", COLOURS["tolerance"], "2 3")])
    if clipped:
        body.append(note(axes, "values <= 0 (or below the axis) drawn on the bottom edge"))
    return svg(f"convergence-{stage}", title, body)


def histogram_plot(name: str, title: str, values: np.ndarray, x_max: float, colour: str, *,
                   xlabel: str = "reprojection error (pixels)", bins: int = 30) -> str:
    """Histogram of ``values`` on [0, x_max] (larger values counted in the last bin), with its stats."""
    values = np.asarray(values, float)
    values = values[np.isfinite(values)]
    x_max = x_max if x_max > 0 else 1.0
    counts, edges = np.histogram(np.clip(values, 0, x_max), bins=bins, range=(0, x_max))
    y_max = max(int(counts.max()) if counts.size else 1, 1) * 1.15
    axes = Axes((0, x_max), (0, y_max))
    body = axes.frame(title, xlabel, "count", nice_ticks(0, x_max), nice_ticks(0, y_max))
    for count, a, b in zip(counts, edges[:-1], edges[1:]):
        if count:
            x0, x1, y = axes.x(a), axes.x(b), axes.y(count)
            body.append(f'<rect x="{x0 + 0.5:.1f}" y="{y:.1f}" width="{max(x1 - x0 - 1, 0.5):.1f}" '
                        f'height="{axes.bottom - y:.1f}" fill="{colour}" fill-opacity="0.8"/>')
    if values.size:
        stats = f"{values.size} values; mean {values.mean():.3g}, median {np.median(values):.3g}, max {values.max():.3g}"
        body.append(f'<text x="{axes.right - 6}" y="{axes.top + 16}" text-anchor="end" font-size="12">'
                    f"{html.escape(stats)}</text>")
    return svg(name, title, body)


def view_basis(cam_from_world: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(e1, e2, e3): the points' principal axes, most spread first, right-handed, e3 towards the cameras.

    A model's gauge has no 'up'; the least-spread axis of the points is the normal of
    a table, floor or facade, and the cameras look at it from their side: looking down
    e3 is a top view whatever way the cameras were held (down at a table or level).
    """
    centres = camera_centres(cam_from_world)
    cloud = points if len(points) >= 3 else centres
    mean = cloud.mean(axis=0)
    _, _, vt = np.linalg.svd(cloud - mean, full_matrices=False)
    e1 = vt[0]
    e3 = vt[2] if len(vt) > 2 else np.cross(vt[0], vt[1])
    if np.mean((centres - mean) @ e3) < 0:
        e3 = -e3
    return e1, np.cross(e3, e1), e3


def view_plot(name: str, title: str, points: np.ndarray, cam_from_world: np.ndarray,
              axis_x: np.ndarray, axis_y: np.ndarray, xlabel: str, ylabel: str) -> str:
    """Points and cameras projected on (axis_x, axis_y), equal scale; each camera with its viewing direction."""
    centres = camera_centres(cam_from_world)
    directions = cam_from_world[:, 2, :3]  # optical axes in world coordinates
    if len(points) > MAX_POINTS_DRAWN:
        points = points[np.random.default_rng(0).choice(len(points), MAX_POINTS_DRAWN, replace=False)]
    p2 = np.c_[points @ axis_x, points @ axis_y] if len(points) else np.zeros((0, 2))
    c2 = np.c_[centres @ axis_x, centres @ axis_y]
    # Robust extent: a few far outlier points must not shrink the scene to a dot.
    core = np.vstack([np.percentile(p2, [2, 98], axis=0) if len(p2) else c2[:1], c2])
    low, high = core.min(axis=0), core.max(axis=0)
    pad = 0.08 * max(float(np.max(high - low)), 1e-9)
    axes = Axes((low[0] - pad, high[0] + pad), (low[1] - pad, high[1] + pad), equal=True)
    (x0, x1), (y0, y1) = axes.x_range, axes.y_range
    body = axes.frame(title, xlabel, ylabel, nice_ticks(x0, x1), nice_ticks(y0, y1))
    inside = (p2[:, 0] >= x0) & (p2[:, 0] <= x1) & (p2[:, 1] >= y0) & (p2[:, 1] <= y1)
    body += [f'<circle cx="{axes.x(x):.1f}" cy="{axes.y(y):.1f}" r="1.1" fill="{COLOURS["points"]}"/>'
             for x, y in p2[inside]]
    arrow = 0.06 * (x1 - x0)
    for (cx, cy), d in zip(c2, directions):
        dx, dy = d @ axis_x, d @ axis_y
        body.append(f'<line x1="{axes.x(cx):.1f}" y1="{axes.y(cy):.1f}" x2="{axes.x(cx + arrow * dx):.1f}" '
                    f'y2="{axes.y(cy + arrow * dy):.1f}" stroke="{COLOURS["cameras"]}" stroke-width="1.5"/>')
        body.append(f'<circle cx="{axes.x(cx):.1f}" cy="{axes.y(cy):.1f}" r="3.5" fill="{COLOURS["cameras"]}"/>')
    body.append(note(axes, f"{len(c2)} cameras (red, line = viewing direction), {int(inside.sum())} points (grey)"))
    return svg(name, title, body)


def bar_plot(name: str, title: str, values: Sequence[float], labels: Sequence[str], line: float | None,
             xlabel: str, ylabel: str, line_label: str = "") -> str:
    """One bar per entry, labels slanted below; ``line`` a horizontal reference (e.g. the L-inf residual)."""
    values = np.asarray(values, float)
    y_max = max(float(values.max()) if values.size else 1.0, line or 0.0) * 1.3 or 1.0
    longest = max((len(label) for label in labels), default=1)
    label_room = int(12 + 6.2 * longest * math.sin(math.radians(40)))  # slanted text's height at 11 px
    height = HEIGHT + label_room - MARGIN["bottom"] + 36
    axes = Axes((0, max(len(values), 1)), (0, y_max), height=height, bottom_margin=label_room + 36)
    body = axes.frame(title, xlabel, ylabel, [], nice_ticks(0, y_max))
    width = (axes.right - axes.left) / max(len(values), 1)
    for k, (value, label) in enumerate(zip(values, labels)):
        x, y = axes.x(k) + 0.15 * width, axes.y(value)
        body.append(f'<rect x="{x:.1f}" y="{y:.1f}" width="{0.7 * width:.1f}" height="{axes.bottom - y:.1f}" '
                    f'fill="{COLOURS["bars"]}"/>')
        tx = axes.x(k + 0.5)
        body.append(f'<text x="{tx:.1f}" y="{axes.bottom + 14}" font-size="11" text-anchor="end" '
                    f'transform="rotate(-40 {tx:.1f} {axes.bottom + 14})">{html.escape(label)}</text>')
    if line is not None:
        body.append(f'<line x1="{axes.left}" y1="{axes.y(line):.1f}" x2="{axes.right}" y2="{axes.y(line):.1f}" '
                    f'stroke="{COLOURS["tolerance"]}" stroke-width="2" stroke-dasharray="6 3"/>')
        body += legend(axes, [(line_label, COLOURS["tolerance"], "6 3")])
    return svg(name, title, body, height=height)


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


def intrinsics_section(report: dict) -> str:
    bundle = report.get("bundle_adjustment")
    columns = [("input model (COLMAP's guess)", report.get("input_K")),
               ("certified optimum (metric stage)", report.get("K_certified"))]
    if bundle is not None:
        columns.append(("after bundle adjustment (written)", bundle.get("K_after")))
    else:
        columns.append(("written model", report.get("K")))
    names = ["f<sub>x</sub>", "f<sub>y</sub>", "c<sub>x</sub>", "c<sub>y</sub>", "skew"]
    values = [_k_entries(K) for _, K in columns]
    rows = [[names[i]] + [_num(v[i], 2) for v in values] for i in range(5)]
    k_table = _table(["pixels"] + [html.escape(c) for c, _ in columns], rows, "numbers")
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
    bounds = report.get("intrinsics_bounds_pixels") or {}
    bounds_text = ", ".join(f"{html.escape(str(k))} &isin; [{float(v[0]):.4g}, {float(v[1]):.4g}]"
                            for k, v in bounds.items() if isinstance(v, (list, tuple)) and len(v) == 2)
    plane = report.get("plane_at_infinity")
    plane_text = "" if plane is None else ", ".join(_num(v, 6) for v in plane)
    verdict = _badge(bool(report.get("certified")))
    return (
        "<section><h2>Intrinsics</h2>"
        f"<p>Whole upgrade: {verdict} &mdash; the certified K is the global optimum of the paper's objectives "
        "within the search region below, to the stated gaps.</p>"
        f"{k_table}<h3>Certificates</h3>{certificate}"
        f"<p>Search region (pixels): {bounds_text or '&ndash;'}.<br>Plane at infinity ({'projective frame' if report.get('plane_at_infinity_frame') == 'projective' else 'input model frame'}): ({plane_text}).</p>"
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
        "<section><h2>Hand-eye calibration</h2>"
        "<p>cam_from_gripper (translation in robot units):</p>"
        f"{matrix}{facts}{baseline_table}<div class='plots'>{''.join(plots)}</div></section>"
    )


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
    versions = ", ".join(f"{k} {v}" for k, v in (report.get("versions") or {}).items())
    return (
        "<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>"
        f"<title>{html.escape(title)}</title><style>{CSS}</style></head><body>"
        f"<h1>{html.escape(title)}</h1>{summary}"
        + intrinsics_section(report)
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
