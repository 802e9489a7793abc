"""Inline SVG plots for the HTML report, drawn by hand: no plotting library, no script.

Each plot is an ``<svg class="plot">`` with a ``data-plot`` name, a visible title and
axis labels: branch-and-bound convergence (bounds against nodes, log scale),
histograms, bar charts, and two orthographic views of cameras and points.
"""

from __future__ import annotations

import html
import math
from typing import Sequence

import numpy as np

from colmap_autocal.io.ply import camera_centres

WIDTH, HEIGHT = 540, 330
MARGIN = dict(left=74, right=18, top=36, bottom=52)
MAX_POINTS_DRAWN = 4000
COLOURS = dict(lower="#1f77b4", upper="#ff7f0e", gap="#555555", tolerance="#2ca02c", before="#d62728",
               after="#1f77b4", points="#7f7f7f", cameras="#d62728", bars="#9467bd")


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
