"""Progress bars of the CLI (tqdm, stderr): a branch and bound's gap closing, one bar per stage.

The gap bar fills on a log scale, from the first finite gap of the stage down to its
tolerance, since gaps close over orders of magnitude.  The hand-eye search, breadth first,
has one bar per level of cubes instead, with the best residual, the time so far and a
projection of the time left.  Nothing is drawn when the stream is not a terminal (logs,
pipes, tests).
"""

from __future__ import annotations

import contextlib
import math
import sys
from typing import TextIO

from tqdm import tqdm
from tqdm.contrib.logging import logging_redirect_tqdm

from colmap_autocal.bnb.search import Progress
from colmap_autocal.handeye.search import SearchProgress

REFRESH_SECONDS = 0.1
GAP_STEPS = 1000  # resolution of the log-scale gap bar
GAP_FORMAT = "{desc} |{bar}| {percentage:3.0f}%{postfix}"  # n/1000 and a rate would mean nothing here
LEVEL_FORMAT = "{desc} |{bar}| {n_fmt}/{total_fmt} cubes{postfix}"


class Bar(tqdm):
    """tqdm without its monitor thread: the bars refresh on their own clock (miniters 0), and a
    thread in the parent would be copied, half-held locks and all, into the hand-eye search's
    forked workers."""

    monitor_interval = 0


def gap_fraction(first_gap: float, gap: float, tolerance: float) -> float:
    """How far the gap has closed from ``first_gap`` to ``tolerance``, in [0, 1], on a log scale."""
    if not math.isfinite(gap):
        return 0.0
    if gap <= tolerance:
        return 1.0
    if not (math.isfinite(first_gap) and first_gap > tolerance > 0):
        return 0.0
    return min(max(math.log(first_gap / gap) / math.log(first_gap / tolerance), 0.0), 1.0)


def gap_postfix(state: Progress, tolerance: float) -> str:
    gap = state.upper_bound - state.lower_bound
    gap_text = f"{gap:8.2e}" if math.isfinite(gap) else "     inf"
    return f"gap {gap_text} -> {tolerance:.0e}  nodes {state.nodes:6d}  {state.seconds:6.1f} s"


def new_bar(desc: str, total: int, stream: TextIO, bar_format: str, initial: int = 0, postfix: str = "") -> Bar:
    """A bar left on its own line when closed, redrawn at most every REFRESH_SECONDS."""
    return Bar(total=total, desc=desc, file=stream, leave=True, mininterval=REFRESH_SECONDS, miniters=0,
               bar_format=bar_format, initial=initial, postfix=postfix)


class GapProgress:
    """``progress(stage, state)`` callback drawing one bar per stage on ``stream``.

    ``state`` None means the stage is over (its bar is closed).  ``tolerances`` maps a
    stage name to its gap tolerance.  As a context manager it also sends the root
    logger's console records through ``tqdm.write``, so warnings never land in a bar.
    """

    def __init__(self, tolerances: dict[str, float], stream: TextIO | None = None, enabled: bool | None = None) -> None:
        self.stream = sys.stderr if stream is None else stream
        self.enabled = self.stream.isatty() if enabled is None else enabled
        self.tolerances = tolerances
        self.stage: str | None = None
        self.first_gap = math.inf
        self.bar: Bar | None = None
        self._logging = contextlib.ExitStack()

    def __call__(self, stage: str, state: Progress | None) -> None:
        if not self.enabled:
            return
        if state is None:
            self.break_line()
            return
        if stage != self.stage:
            self.break_line()
            self.stage, self.first_gap = stage, math.inf
        gap = state.upper_bound - state.lower_bound
        if not math.isfinite(self.first_gap) and math.isfinite(gap):
            self.first_gap = gap
        tolerance = self.tolerances.get(stage, 0.0)
        steps = round(GAP_STEPS * gap_fraction(self.first_gap, gap, tolerance))
        if self.bar is None:
            self.bar = new_bar(f"{stage:>7}", GAP_STEPS, self.stream, GAP_FORMAT, steps, gap_postfix(state, tolerance))
            return
        self.bar.set_postfix_str(gap_postfix(state, tolerance), refresh=False)
        # update() draws only when REFRESH_SECONDS have passed; close() draws the last state.
        self.bar.update(steps - self.bar.n)

    def break_line(self) -> None:
        """Close the bar being drawn (it stays, finished, on its line)."""
        if self.bar is not None:
            self.bar.close()
            self.bar = None

    def close(self) -> None:
        self.break_line()
        self.stage = None
        self._logging.close()

    def __enter__(self) -> "GapProgress":
        if self.enabled:
            self._logging.enter_context(logging_redirect_tqdm(tqdm_class=Bar))
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def search_postfix(state: SearchProgress) -> str:
    """The hand-eye search's state after its bar: eps, elapsed, the projected time left against the limit."""
    left = state.projected_seconds
    if state.max_seconds is not None and state.seconds + left > state.max_seconds:
        estimate = f"projected past the {state.max_seconds:g} s limit"
    elif math.isfinite(left):
        estimate = f"about {left:.0f} s left"
    else:
        estimate = "no estimate yet"
    return f"eps {state.eps:.3e} rad  {state.seconds:6.1f} s  {estimate}"


class SearchLevelProgress:
    """``progress(state)`` callback of the hand-eye search: one bar per level of cubes, on ``stream``."""

    def __init__(self, stream: TextIO | None = None, enabled: bool | None = None) -> None:
        self.stream = sys.stderr if stream is None else stream
        self.enabled = self.stream.isatty() if enabled is None else enabled
        self.sigma: float | None = None
        self.bar: Bar | None = None

    def __call__(self, state: SearchProgress) -> None:
        if not self.enabled:
            return
        if state.sigma != self.sigma:
            self.close()
            self.sigma = state.sigma
            self.bar = new_bar(f"hand-eye half-side {state.sigma:.2e}", state.level_cubes, self.stream, LEVEL_FORMAT)
        self.bar.set_postfix_str(search_postfix(state), refresh=False)
        self.bar.update(state.level_done - self.bar.n)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None
