"""The CLI's progress bars (tqdm): steps and searches of a scene run, log records kept out of bars."""

from __future__ import annotations

import io
import logging
import sys

import pytest

from colmap_autocal.bnb.search import Progress
from colmap_autocal.handeye.search import SearchProgress
from colmap_autocal_cli.progress import GapProgress, SearchLevelProgress, search_postfix
from colmap_autocal_cli.run import ConsoleProgress


def _states(gaps):
    return [Progress(nodes=i + 1, lower_bound=0.0, upper_bound=g, open_boxes=1, seconds=0.1 * i) for i, g in enumerate(gaps)]


def _shown(line: str) -> str:
    """What a terminal shows of one line: the text after its last carriage return."""
    return line.rsplit("\r", 1)[-1]


def test_scene_steps_and_searches_each_end_on_their_own_line():
    stream = io.StringIO()
    with GapProgress({"affine": 1e-7, "metric": 1e-5}, stream=stream, enabled=True) as gap:
        progress = ConsoleProgress(gap, stream=stream, enabled=True)
        progress.step("extract features", 0, 3)
        progress.step("extract features", 3, 3)
        progress.step("stratified upgrade", 0, 1)
        for state in _states([1e-1, 1e-4, 1e-8]):
            progress.search("affine", state)
        progress.search("affine", None)
        progress.step("stratified upgrade", 1, 1)
    lines = [_shown(line) for line in stream.getvalue().split("\n")]
    assert len(lines) == 5 and lines[-1] == ""
    assert "extract features" in lines[0] and " 3/3, " in lines[0] and lines[0].endswith(" s")
    assert "stratified upgrade" in lines[1] and " 0/1, " in lines[1]
    assert "affine" in lines[2] and "100%" in lines[2]
    assert "stratified upgrade" in lines[3] and " 1/1, " in lines[3]


def test_log_records_start_on_a_cleared_line_and_the_handlers_come_back(capsys):
    handler = logging.StreamHandler(sys.stderr)  # the console handler basicConfig would install
    handler.setFormatter(logging.Formatter("%(levelname)s %(message)s"))
    root = logging.getLogger()
    root.addHandler(handler)
    try:
        with GapProgress({"affine": 1e-7}, enabled=True) as gap:
            states = _states([1e-1, 1e-4])
            gap("affine", states[0])
            logging.getLogger("colmap_autocal.test").warning("between two snapshots")
            gap("affine", states[1])
        assert handler in root.handlers
    finally:
        root.removeHandler(handler)
    lines = capsys.readouterr().err.split("\n")
    (record,) = [line for line in lines if "between two snapshots" in line]
    assert _shown(record) == "WARNING between two snapshots"
    assert "affine" in _shown(lines[-2])  # the bar is drawn again below the record, and closed


@pytest.mark.parametrize("enabled", [None, False])
def test_nothing_is_drawn_when_not_a_terminal(enabled):
    stream = io.StringIO()  # isatty() is False
    with GapProgress({"affine": 1e-7}, stream=stream, enabled=enabled) as gap:
        progress = ConsoleProgress(gap, stream=stream, enabled=enabled)
        progress.step("extract features", 0, 2)
        for state in _states([1e-1, 1e-8]):
            progress.search("affine", state)
        progress.step("extract features", 2, 2)
    assert stream.getvalue() == ""


def _search_state(sigma, done, cubes, seconds, left, limit=60.0):
    return SearchProgress(sigma=sigma, level_done=done, level_cubes=cubes, eps=1.5e-3, seconds=seconds,
                          projected_seconds=left, max_seconds=limit)


def test_hand_eye_search_draws_one_line_per_level_with_eps_time_and_estimate():
    stream = io.StringIO()
    levels = SearchLevelProgress(stream=stream, enabled=True)
    levels(_search_state(0.5, 4, 8, 1.0, 3.0))
    levels(_search_state(0.5, 8, 8, 2.0, 10.0))
    levels(_search_state(0.25, 30, 40, 5.0, 90.0))
    levels.close()
    lines = [_shown(line) for line in stream.getvalue().split("\n")]
    assert len(lines) == 3 and lines[-1] == ""
    assert "5.00e-01" in lines[0] and " 8/8 cubes" in lines[0] and "about 10 s left" in lines[0]
    assert "eps 1.500e-03 rad" in lines[0] and "2.0 s" in lines[0]
    assert "2.50e-01" in lines[1] and " 30/40 cubes" in lines[1] and "past the 60 s limit" in lines[1]


def test_hand_eye_estimate_without_a_limit_or_a_rate():
    assert "about 100 s left" in search_postfix(_search_state(0.5, 1, 8, 1.0, 100.0, limit=None))
    assert "no estimate yet" in search_postfix(_search_state(0.5, 0, 8, 0.0, float("inf"), limit=None))
