"""`colmap-autocal batch` and run_batch: many scenes on a Dask LocalCluster and on a real scheduler.

Two tiny synthetic model scenes (4 frames, known K, different per scene) and a broken
one (no images/) run on a 2-worker LocalCluster through the library (about 20 s), then
through the CLI against a `dask scheduler` and a `dask worker` started here as
subprocesses and killed in a finally (about 25 s).  Every Dask process is checked gone
by pid afterwards.
"""

from __future__ import annotations

import contextlib
import csv
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pycolmap
import pytest

from colmap_autocal.pipeline.batch import SUMMARY_CSV, SUMMARY_HTML, BatchOptions, run_batch
from colmap_autocal.pipeline.scene import SceneOptions
from colmap_autocal.stratified.upgrade import UpgradeOptions

TRUTH = {"wide": (300.0, 300.0, 160.0, 120.0), "narrow": (420.0, 410.0, 150.0, 128.0)}
# the certified K: what the table shows; "narrow" has fx != fy, so the free K
FAST = SceneOptions(upgrade=UpgradeOptions(bundle_adjust=False, camera_model="free"))
START_SECONDS = 60.0  # a loaded 2-core machine starts a Dask process in a few seconds


@pytest.fixture(scope="module")
def scenes(tmp_path_factory) -> dict[str, Path]:
    """Two synthetic model scenes (PINHOLE, the K of TRUTH) and a scene folder without images/."""
    from conftest import write_noise_images

    root = tmp_path_factory.mktemp("batch")
    out = {}
    for seed, (name, params) in enumerate(TRUTH.items(), start=1):
        options = pycolmap.SyntheticDatasetOptions()
        options.num_rigs, options.num_cameras_per_rig, options.num_frames_per_rig = 1, 1, 4
        options.num_points3D = 60
        options.camera_width, options.camera_height = 320, 240
        options.camera_model_id = pycolmap.CameraModelId.PINHOLE
        options.camera_params = list(params)
        pycolmap.set_random_seed(seed)
        model = pycolmap.synthesize_dataset(options)
        scene = root / name
        (scene / "sparse" / "0").mkdir(parents=True)
        model.write(str(scene / "sparse" / "0"))
        write_noise_images(scene / "images", sorted(image.name for image in model.images.values()), size=(320, 240))
        out[name] = scene
    out["broken"] = root / "broken"
    out["broken"].mkdir()
    return out


def alive(pid: int) -> bool:
    try:
        return psutil.Process(pid).status() != psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return False


def resource_tracker(process: psutil.Process) -> bool:
    """Python's multiprocessing resource tracker: started by the first spawned process, it serves this
    process for its whole life (and exits when its pipe closes): not the cluster's to stop."""
    with contextlib.suppress(psutil.Error):
        return any("multiprocessing.resource_tracker" in part for part in process.cmdline())
    return False


def check_summary(folder: Path, scenes: dict[str, Path]) -> None:
    """The CSV in scene order: K of each good scene within 0.5% of its truth, the broken one failed."""
    with open(folder / SUMMARY_CSV, newline="") as stream:
        rows = {Path(row["scene"]).name: row for row in csv.DictReader(stream)}
    assert list(rows) == ["wide", "narrow", "broken"]
    for name, truth in TRUTH.items():
        row = rows[name]
        assert row["status"] == "ok" and row["error"] == ""
        for column, expected in zip(("fx", "fy", "cx", "cy"), truth):
            assert abs(float(row[column]) - expected) < 0.005 * expected, (name, column, row[column])
        assert row["affine_certified"] == row["metric_certified"] == "yes"
        assert row["handeye_certified"] == ""  # no robot log in these scenes
        assert float(row["seconds"]) > 0
    broken = rows["broken"]
    assert broken["status"] == "failed" and broken["fx"] == ""
    assert "no images/ folder" in broken["error"] and str(scenes["broken"]) in broken["error"]
    html = (folder / SUMMARY_HTML).read_text()
    assert html.count('<tr class="ok">') == 2 and html.count('<tr class="failed">') == 1
    assert "no images/ folder" in html


def test_run_batch_on_a_local_cluster_keeps_going_past_a_broken_scene(tmp_path, scenes):
    me = psutil.Process()
    before = {p.pid for p in me.children(recursive=True)}
    dask_pids: set[int] = set()
    heard = []

    def on_row(row) -> None:
        heard.append(row.scene)
        dask_pids.update(p.pid for p in me.children(recursive=True) if p.pid not in before and not resource_tracker(p))

    order = [scenes["wide"], scenes["narrow"], scenes["broken"]]
    result = run_batch(order, BatchOptions(scene=FAST, workers=2, summary_dir=tmp_path / "summary"), on_row=on_row)

    assert [row.scene for row in result.rows] == [str(s) for s in order]
    assert sorted(heard) == sorted(str(s) for s in order)
    assert [row.status for row in result.rows] == ["ok", "ok", "failed"]
    assert len(result.failed) == 1 and "no images/ folder" in result.failed[0].error
    check_summary(tmp_path / "summary", scenes)
    assert (scenes["wide"] / "autocal" / "report.json").is_file()
    # Two worker processes (and their nannies) ran, and the closed cluster took them all with it.
    assert len(dask_pids) >= 2
    assert not [pid for pid in dask_pids if alive(pid)]


def _start(argv: list[str]) -> subprocess.Popen:
    # A session of its own: the kill in the finally reaches the process and anything it started.
    return subprocess.Popen([sys.executable, "-m", *argv], start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def _wait_for(condition, what: str) -> None:
    deadline = time.monotonic() + START_SECONDS
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"{what} did not start within {START_SECONDS} s")
        time.sleep(0.2)


def test_batch_cli_on_a_dask_scheduler_subprocess(tmp_path, scenes, cli, monkeypatch):
    scheduler_file = tmp_path / "scheduler.json"
    processes: list[subprocess.Popen] = []
    pids: set[int] = set()
    try:
        processes.append(_start(["distributed.cli.dask_scheduler", "--host", "127.0.0.1", "--port", "0",
                                 "--no-dashboard", "--scheduler-file", str(scheduler_file)]))
        _wait_for(scheduler_file.is_file, "the dask scheduler")
        processes.append(_start(["distributed.cli.dask_worker", "--scheduler-file", str(scheduler_file),
                                 "--nthreads", "1", "--no-nanny", "--no-dashboard", "--host", "127.0.0.1"]))
        from distributed import Client

        with Client(scheduler_file=str(scheduler_file), timeout=START_SECONDS) as client:
            client.wait_for_workers(1, timeout=START_SECONDS)
            address = client.scheduler.address
        pids = {p.pid for proc in processes for p in [psutil.Process(proc.pid), *psutil.Process(proc.pid).children(True)]}

        monkeypatch.chdir(tmp_path)  # the default summary folder: the current one
        code, out, err = cli("batch", scenes["wide"], scenes["narrow"], scenes["broken"], "--scheduler", address,
                             "--no-bundle-adjust", "--camera-model", "free")
        assert code == 1, err
        assert "1 of 3 scene(s) failed" in err
        assert "no images/ folder" in out and "narrow" in out
        check_summary(tmp_path, scenes)
    finally:
        for proc in processes:
            _kill(proc)
    assert pids and not [pid for pid in pids if alive(pid)]


def _kill(proc: subprocess.Popen) -> None:
    """SIGKILL the session ``proc`` leads (the process and what it started), and reap it."""
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, signal.SIGKILL)
    proc.wait(timeout=30)


def test_a_summary_inside_a_scene_folder_or_a_scene_given_twice_is_refused_before_any_work(
        scenes, cli, one_line_error):
    code, _, err = cli("batch", scenes["wide"], scenes["narrow"], "--summary", scenes["narrow"] / "images")
    one_line_error(code, err, "batch_summary.csv", "lies inside", str(scenes["narrow"]))
    assert not (scenes["narrow"] / "images" / SUMMARY_CSV).exists()
    code, _, err = cli("batch", scenes["wide"], scenes["wide"] / ".", "--summary", scenes["wide"].parent / "s")
    one_line_error(code, err, "given twice")
