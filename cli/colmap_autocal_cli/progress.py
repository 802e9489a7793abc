"""A one-line progress display of a branch and bound's gap closing (carriage return, stderr).

The bar fills on a log scale, from the first finite gap of the stage down to its
tolerance, since gaps close over orders of magnitude.  Nothing is drawn when the
stream is not a terminal (logs, pipes, tests).
"""

from __future__ import annotations

import logging
import math
import sys
import time
from typing import TextIO

from colmap_autocal.bnb.search import Progress

BAR_WIDTH = 24
REFRESH_SECONDS = 0.1


def gap_fraction(first_gap: float, gap: float, tolerance: float) -> float:
    """How far the gap has closed from ``first_gap`` to ``tolerance``, in [0, 1], on a log scale."""
    if not math.isfinite(gap):
        return 0.0
    if gap <= tolerance:
        return 1.0
    if not (math.isfinite(first_gap) and first_gap > tolerance > 0):
        return 0.0
    return min(max(math.log(first_gap / gap) / math.log(first_gap / tolerance), 0.0), 1.0)


def progress_line(stage: str, state: Progress, fraction: float, tolerance: float) -> str:
    filled = int(round(fraction * BAR_WIDTH))
    gap = state.upper_bound - state.lower_bound
    gap_text = f"{gap:8.2e}" if math.isfinite(gap) else "     inf"
    return (
        f"{stage:>7} [{'#' * filled}{'.' * (BAR_WIDTH - filled)}] gap {gap_text} -> {tolerance:.0e}"
        f"  nodes {state.nodes:6d}  {state.seconds:6.1f} s"
    )


class GapProgress:
    """``progress(stage, state)`` callback drawing one line per stage on ``stream``.

    ``state`` None means the stage is over (its line is finished).  ``tolerances`` maps
    a stage name to its gap tolerance.  As a context manager it also breaks the line
    before every log record, so warnings never land in the middle of a bar.
    """

    def __init__(self, tolerances: dict[str, float], stream: TextIO | None = None, enabled: bool | None = None) -> None:
        self.stream = sys.stderr if stream is None else stream
        self.enabled = self.stream.isatty() if enabled is None else enabled
        self.tolerances = tolerances
        self.stage: str | None = None
        self.first_gap = math.inf
        self.last_draw = -math.inf
        self.last_state: Progress | None = None

    def __call__(self, stage: str, state: Progress | None) -> None:
        if not self.enabled:
            return
        if state is None:
            self.break_line()
            return
        if stage != self.stage:
            self._finish_line()
            self.stage, self.first_gap, self.last_draw = stage, math.inf, -math.inf
        gap = state.upper_bound - state.lower_bound
        if not math.isfinite(self.first_gap) and math.isfinite(gap):
            self.first_gap = gap
        self.last_state = state
        now = time.monotonic()
        if now - self.last_draw >= REFRESH_SECONDS:
            self._draw(state)
            self.last_draw = now

    def _draw(self, state: Progress) -> None:
        tolerance = self.tolerances.get(self.stage, 0.0)
        gap = state.upper_bound - state.lower_bound
        line = progress_line(self.stage, state, gap_fraction(self.first_gap, gap, tolerance), tolerance)
        self.stream.write("\r" + line)
        self.stream.flush()

    def _finish_line(self) -> None:
        if self.stage is not None and self.last_state is not None:
            self._draw(self.last_state)
            self.stream.write("\n")
            self.stream.flush()
        self.last_state = None

    def break_line(self) -> None:
        """End the line being drawn, so that other output (a log record) starts on its own."""
        if self.enabled and self.last_state is not None:
            self._finish_line()
            self.last_draw = -math.inf

    def close(self) -> None:
        if self.enabled:
            self._finish_line()
            self.stage = None
        root = logging.getLogger()
        for handler in root.handlers:
            handler.removeFilter(self._log_filter)

    def _log_filter(self, record: logging.LogRecord) -> bool:
        self.break_line()
        return True

    def __enter__(self) -> "GapProgress":
        # Log records go through the root logger's handlers: break the line before each.
        for handler in logging.getLogger().handlers:
            handler.addFilter(self._log_filter)
        return self

    def __exit__(self, *exc) -> None:
        self.close()
