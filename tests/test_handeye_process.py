"""The hand-eye search's processes and options: workers die with their parent, bad options are AutocalErrors."""

import logging
import math
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from colmap_autocal.errors import AutocalError
from colmap_autocal.handeye.calibrate import DEFAULT_MAX_SECONDS, calibrate_hand_eye
from colmap_autocal.handeye.motions import build_handeye_data
from colmap_autocal.handeye.search import solve_branch_and_bound
from colmap_autocal.testing.handeye_scenes import ball_scene

# Runs the full search (no start: no pruning until it finds candidates) on two workers: it lasts minutes.
_CHILD = textwrap.dedent(
    """
    from colmap_autocal.handeye.search import solve_branch_and_bound
    from colmap_autocal.handeye.motions import build_handeye_data
    from colmap_autocal.testing.handeye_scenes import ball_scene

    scene = ball_scene(0, 5e-4, n_points=100, seed=61)
    data = build_handeye_data(scene.base_from_gripper, scene.cam_from_world, scene.K, scene.obs_pose,
                              scene.obs_point, scene.obs_xy, consecutive=True)
    solve_branch_and_bound(data, initial=None, workers=2, max_seconds=120, lower_bound=False)
    """
)


def _stat(pid: int) -> tuple[str, int, int] | None:
    """(state, parent pid, start time) from /proc/PID/stat, None when the process is gone."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = text[text.rindex(")") + 2:].split()  # the command name may hold spaces and parentheses
    return fields[0], int(fields[1]), int(fields[19])


def _children(parent: int) -> dict[int, int]:
    """Live children of ``parent``: pid -> start time."""
    found = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            stat = _stat(int(entry.name))
            if stat is not None and stat[1] == parent and stat[0] not in "ZX":
                found[int(entry.name)] = stat[2]
    return found


def _alive(pid: int, start: int) -> bool:
    stat = _stat(pid)
    # A zombie is dead (its new parent may never reap it); the start time rules out a reused pid.
    return stat is not None and stat[2] == start and stat[0] not in "ZX"


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the death signal is Linux only")
def test_workers_die_when_the_search_is_killed():
    child = subprocess.Popen([sys.executable, "-c", _CHILD], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    workers: dict[int, int] = {}
    try:
        deadline = time.monotonic() + 8
        while len(workers) < 2 and time.monotonic() < deadline and child.poll() is None:
            workers = _children(child.pid)
            time.sleep(0.05)
        assert child.poll() is None, child.stderr.read().decode()
        assert len(workers) >= 2, "the search's worker processes never appeared"
        child.send_signal(signal.SIGKILL)
        child.wait(5)
        deadline = time.monotonic() + 5
        while any(_alive(pid, start) for pid, start in workers.items()) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not [pid for pid, start in workers.items() if _alive(pid, start)], "orphaned workers left running"
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
        for pid, start in workers.items():
            if _alive(pid, start):
                os.kill(pid, signal.SIGKILL)


@pytest.fixture(scope="module")
def data():
    scene = ball_scene(0, 5e-4, n_points=20, n_poses=4, seed=62)
    return build_handeye_data(scene.base_from_gripper, scene.cam_from_world, scene.K, scene.obs_pose,
                              scene.obs_point, scene.obs_xy, consecutive=True)


@pytest.mark.parametrize(
    "option, value",
    [("sigma_min", 0.0), ("sigma_min", -1.0), ("sigma_min", math.nan), ("sigma_min", math.inf),
     ("workers", 0), ("workers", -1), ("workers", 2.5),
     ("max_seconds", 0.0), ("max_seconds", -1.0), ("max_seconds", math.nan), ("max_seconds", math.inf)],
)
@pytest.mark.parametrize("entry", [calibrate_hand_eye, solve_branch_and_bound])
def test_bad_search_options_are_errors_naming_the_option(data, entry, option, value):
    started = time.monotonic()
    with pytest.raises(AutocalError, match=option):
        entry(data, **{option: value})
    assert time.monotonic() - started < 1  # before any work


@pytest.mark.parametrize("value", [0, -1, 1.5])
def test_bad_max_correspondences_is_an_error_naming_it(value):
    scene = ball_scene(0, 0.0, n_points=20, n_poses=4, seed=63)
    with pytest.raises(AutocalError, match="max_correspondences"):
        build_handeye_data(scene.base_from_gripper, scene.cam_from_world, scene.K, scene.obs_pose,
                           scene.obs_point, scene.obs_xy, max_correspondences=value)


def test_workers_are_capped_at_the_cpu_count(data, caplog):
    with caplog.at_level(logging.WARNING, logger="colmap_autocal.handeye.search"):
        result = solve_branch_and_bound(data, workers=1000, sigma_min=0.3, lower_bound=False)
    assert result.workers == (os.cpu_count() or 1)
    assert "workers=1000 capped" in caplog.text


def test_calibration_has_a_default_time_limit():
    assert calibrate_hand_eye.__kwdefaults__["max_seconds"] == DEFAULT_MAX_SECONDS == 300.0


def test_batches_shrink_near_a_time_limit_and_stop_when_asked():
    """Tester.run: far from a limit the batches keep their size; near it (seconds_left) they shrink to what the two
    batches each worker may hold can do by then, at the rate measured last; once should_stop holds nothing more is
    submitted, and the cubes of batches never run stay untested (no on_done)."""
    import numpy as np

    from colmap_autocal.handeye.algorithms import FeasibilityProblem
    from colmap_autocal.handeye.outcome import no_hints
    from colmap_autocal.handeye.pool import Tester

    scene = ball_scene(0, 5e-4, n_points=30, n_poses=4, seed=3)
    data = build_handeye_data(scene.base_from_gripper, scene.cam_from_world, scene.K, scene.obs_pose,
                              scene.obs_point, scene.obs_xy, consecutive=True)
    centers = np.random.default_rng(0).uniform(-1, 1, (400, 3))
    tester = Tester(FeasibilityProblem(data), 2)
    try:
        sizes = {}
        for name, left in (("far", lambda: 1e6), ("near", lambda: 0.4)):
            tester.seconds_per_cube = 0.01  # a rate measured before; it is updated as batches return
            seen = []
            tester.run(centers, no_hints(len(centers)), 0.05, lambda: 0.01, lambda sl, out: seen.append(sl),
                       lambda: False, left)
            assert sorted(cube for sl in seen for cube in range(sl.start, sl.stop)) == list(range(len(centers)))
            first = next(sl for sl in seen if sl.start == 0)  # submitted at that rate
            sizes[name] = first.stop - first.start
        assert sizes["far"] == 50  # 400 cubes / (4 x 2 workers)
        assert sizes["near"] == 10  # 0.4 s / (2 batches x 2 (the rate's spread) x 0.01 s)
        seen = []
        tester.run(centers, no_hints(len(centers)), 0.05, lambda: 0.01, lambda sl, out: seen.append(sl),
                   lambda: len(seen) > 0, None)
        assert 1 <= len(seen) <= 4  # the first result stops it: at most the batches already running end
    finally:
        tester.close()
