"""The upgrade at COLMAP scale (issue 16): time and peak memory per stage beside pycolmap's BA.

Scene: an orbit of m cameras (radius 10, 1024x768, f 1000, principal point at the centre)
around points in a ball of radius 3; each point is seen by a run of 3-8 consecutive views
(as a sequential matcher leaves tracks, mean 5.5), pixel noise 0.5 px.  The user's model is
that scene written with a wrong K (focal 0.6x, principal point at the centre + 40 px) and
bundle-adjusted by pycolmap with the intrinsics held fixed (as COLMAP would have fitted it).

In the same run, for each m: pycolmap.bundle_adjustment of a copy of the model (intrinsics
refined, the reference) and the whole upgrade as `colmap-autocal upgrade` runs it
(:func:`upgrade_observations`, then the result checks :func:`upgrade_checks`, whose fit test
bundle-adjusts a copy of the metric model), with its stage times and the peak resident
memory above the run's baseline within each stage (RSS sampled every 5 ms by a thread).
Beside wall-clock seconds, the process's CPU seconds (all threads: pycolmap's Ceres uses
every core), the steadier figure on a shared machine.
``free_fit`` says how the ranges' free fit ran (Gauss-Newton from the held fit, or pycolmap's
adjustment where those steps failed: stratified/least_squares.py).
``projective_it`` counts the projective BA's Levenberg-Marquardt iterations, ``tightening_rounds``
the metric stage's rounds of root bound tightening (over subsets of the views, then all).  Ratios are
ours / pycolmap's.

    python bench/bench_scale.py                         # 50, 100, 200, 400 images
    python bench/bench_scale.py --views 50 100 --points-per-view 80
    python bench/bench_scale.py --views 100 --points-per-view 100 --track-lengths 20 37   # long tracks (issue 16)
    python bench/bench_scale.py --views 50 100 200 --jackknife on   # the cost of the ranges' jackknife (5.10)
"""

from __future__ import annotations

import argparse
import logging
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np
import pycolmap

from colmap_autocal.checks import upgrade_checks
from colmap_autocal.io.model import Observations, build_reconstruction, observations_from_reconstruction
from colmap_autocal.stratified.jackknife import JACKKNIFE_MODES
from colmap_autocal.stratified.upgrade import UpgradeOptions, bundle_adjustment_options, upgrade_observations

IMAGE_SIZE = (1024, 768)
F_TRUE, F_WRONG, PP_OFFSET = 1000.0, 600.0, 40.0
ORBIT_RADIUS, SCENE_RADIUS = 10.0, 3.0
TRACK_LENGTHS = (3, 8)
NOISE_PX = 0.5


def _rss_bytes() -> int:
    with open("/proc/self/statm") as statm:
        return int(statm.read().split()[1]) * 4096


@dataclass
class RssTrace:
    """(time, RSS bytes) samples of this process, taken by a thread while a block runs."""

    samples: list[tuple[float, int]] = field(default_factory=list)

    def peak_between(self, t0: float, t1: float) -> int:
        """Largest sample in [t0, t1]; for a block shorter than the sampling period, the last sample before it."""
        inside = [r for t, r in self.samples if t0 <= t <= t1]
        before = [r for t, r in self.samples if t < t0]
        return max(inside, default=before[-1] if before else self.samples[0][1])


@contextmanager
def rss_trace(period: float = 0.005):
    trace, done = RssTrace(), threading.Event()

    def sample() -> None:
        while not done.is_set():
            trace.samples.append((time.perf_counter(), _rss_bytes()))
            done.wait(period)

    thread = threading.Thread(target=sample, daemon=True)
    thread.start()
    try:
        yield trace
    finally:
        done.set()
        thread.join()
        trace.samples.append((time.perf_counter(), _rss_bytes()))


def look_at(centre: np.ndarray, target: np.ndarray) -> np.ndarray:
    """cam_from_world (3, 4) of a camera at ``centre`` looking at ``target``, y down."""
    z = target - centre
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(z, x), z])
    return np.hstack([R, -(R @ centre)[:, None]])


def orbit_model(
    num_views: int, points_per_view: int, seed: int, track_lengths: tuple[int, int] = TRACK_LENGTHS
) -> pycolmap.Reconstruction:
    """The user's model of the module's docstring: orbit, tracks of ``track_lengths`` (3-8) consecutive views,
    wrong K, BA'd by pycolmap."""
    rng = np.random.default_rng(seed)
    angles = 2.0 * np.pi * np.arange(num_views) / num_views
    heights = rng.uniform(-1.0, 1.0, num_views)
    centres = np.stack([ORBIT_RADIUS * np.cos(angles), ORBIT_RADIUS * np.sin(angles), heights], axis=1)
    poses = np.array([look_at(c, rng.normal(0.0, 0.3, 3)) for c in centres])
    n = num_views * points_per_view
    direction = rng.normal(size=(n, 3))
    points = direction / np.linalg.norm(direction, axis=1, keepdims=True) * SCENE_RADIUS * rng.uniform(0, 1, (n, 1)) ** (1 / 3)
    lengths = rng.integers(track_lengths[0], min(track_lengths[1], num_views) + 1, n)
    first = rng.integers(0, num_views, n)
    obs_point = np.repeat(np.arange(n), lengths)
    obs_image = (np.repeat(first, lengths) + np.arange(len(obs_point)) - np.repeat(np.cumsum(lengths) - lengths, lengths)) % num_views
    order = np.lexsort((obs_point, obs_image))
    obs_image, obs_point = obs_image[order], obs_point[order]
    K = np.array([[F_TRUE, 0.0, IMAGE_SIZE[0] / 2], [0.0, F_TRUE, IMAGE_SIZE[1] / 2], [0.0, 0.0, 1.0]])
    cam = np.einsum("kij,kj->ki", poses[obs_image, :, :3], points[obs_point]) + poses[obs_image, :, 3]
    uv = cam @ K.T
    obs_xy = uv[:, :2] / uv[:, 2:] + rng.normal(0.0, NOISE_PX, (len(obs_image), 2))
    observations = Observations(
        image_ids=np.arange(1, num_views + 1, dtype=np.int64),
        image_names=tuple(f"image{i:04d}.png" for i in range(num_views)),
        camera_ids=np.ones(num_views, dtype=np.int64),
        image_sizes=np.tile(np.array(IMAGE_SIZE, dtype=np.int64), (num_views, 1)),
        point_ids=np.arange(1, n + 1, dtype=np.int64),
        obs_image=obs_image,
        obs_point=obs_point,
        obs_xy=obs_xy,
        cam_from_world=poses,
        K=np.tile(K, (num_views, 1, 1)),
        points_xyz=points,
    )
    wrong = K.copy()
    wrong[0, 0] = wrong[1, 1] = F_WRONG
    wrong[:2, 2] += PP_OFFSET
    model = build_reconstruction(observations, wrong, poses, points)
    pycolmap.bundle_adjustment(model, bundle_adjustment_options(refine_intrinsics=False))
    return model


def run(num_views: int, points_per_view: int, seed: int, track_lengths: tuple[int, int] = TRACK_LENGTHS,
        jackknife: str = "auto") -> dict:
    """Time and peak RSS (MB above the start) of pycolmap's BA and of each stage of the upgrade."""
    model = orbit_model(num_views, points_per_view, seed, track_lengths)
    observations = observations_from_reconstruction(model)
    row = {"views": num_views, "points": observations.num_points, "obs": len(observations.obs_image)}
    base = _rss_bytes()
    reference = pycolmap.Reconstruction(model)
    with rss_trace() as trace:
        t0, cpu0 = time.perf_counter(), time.process_time()
        pycolmap.bundle_adjustment(reference, bundle_adjustment_options(refine_intrinsics=True))
        t1, cpu1 = time.perf_counter(), time.process_time()
    row["colmap_s"], row["colmap_MB"] = t1 - t0, (trace.peak_between(t0, t1) - base) / 1e6
    row["colmap_cpu_s"] = cpu1 - cpu0
    base = _rss_bytes()
    with rss_trace() as trace:
        t0, cpu0 = time.perf_counter(), time.process_time()
        result = upgrade_observations(observations, UpgradeOptions(jackknife=jackknife))
        t_checks = time.perf_counter()
        flags = upgrade_checks(result)
        t1, cpu1 = time.perf_counter(), time.process_time()
    clock = t0
    for stage, seconds in result.stage_seconds.items():  # in the order they ran, whatever the pipeline holds
        row[f"{stage}_s"] = seconds
        row[f"{stage}_MB"] = (trace.peak_between(clock, clock + seconds) - base) / 1e6
        clock += seconds
    row["projective_it"] = result.projective.ba_iterations
    row["tightening_rounds"] = result.metric.tightening_rounds
    row["checks_s"], row["checks_MB"] = t1 - t_checks, (trace.peak_between(t_checks, t1) - base) / 1e6
    row["ours_s"], row["ours_MB"] = t1 - t0, (trace.peak_between(t0, t1) - base) / 1e6
    row["ratio_s"] = row["ours_s"] / row["colmap_s"]
    row["ours_cpu_s"] = cpu1 - cpu0
    row["ratio_cpu"] = row["ours_cpu_s"] / row["colmap_cpu_s"]
    row["fx_%"] = 100.0 * (result.K_certified[0, 0] / F_TRUE - 1.0)
    row["certified"] = f"{'y' if result.affine.certified else 'n'}/{'y' if result.metric.certified else 'n'}"
    row["free_fit"] = "gauss-newton" if "Gauss-Newton" in result.ranges.fit else "pycolmap"  # stratified/ranges.py
    row["jackknife_s"] = result.ranges.jackknife.seconds if result.ranges.jackknife.num_groups else 0.0  # in ranges_s
    row["flags"] = ",".join(flag.code for flag in flags) or "-"
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--views", type=int, nargs="+", default=[50, 100, 200, 400])
    parser.add_argument("--points-per-view", type=int, default=80)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--track-lengths", type=int, nargs=2, default=TRACK_LENGTHS, metavar=("MIN", "MAX"),
                        help="each point is seen by a run of MIN-MAX consecutive views (uniform)")
    parser.add_argument("--jackknife", choices=JACKKNIFE_MODES, default="auto",
                        help="the ranges' jackknife over images (stratified/jackknife.py; auto: at most 40 images)")
    args = parser.parse_args()
    logging.basicConfig(level=logging.ERROR)
    header = None
    for views in args.views:
        row = run(views, args.points_per_view, args.seed, tuple(args.track_lengths), args.jackknife)
        if header is None:
            header = list(row)
            print("  ".join(f"{c:>14}" for c in header))
        print("  ".join(f"{v:>14.3f}" if isinstance(v, float) else f"{v!s:>14}" for v in row.values()), flush=True)


if __name__ == "__main__":
    main()
