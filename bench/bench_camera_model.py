"""Square pixels against the free K on synthetic scenes with image noise: accuracy before and after BA.

    nice python bench/bench_camera_model.py [--seeds 20] [--views 10] [--points 250] [--noise 0.1]
        [--fy-ratios 1.0 1.01 1.03]
    nice python bench/bench_camera_model.py --metric-stage   # the metric stage alone, nodes and seconds

Each scene is ``wrong_intrinsics_model`` (true f = 1000 px, fy = ratio * f, principal point
(530, 400), the model written with f = 600 and the principal point 80 px off), upgraded
with ``--camera-model auto``, ``square`` and ``free`` on the same tracks.  Prints, per
fy ratio and model, the mean over seeds of the focal error (the larger of fx's and
fy's, percent) and of the principal point distance (pixels), for the certified K
(metric stage) and the final K (after BA), the metric stage's nodes and seconds, and
how often ``auto`` freed the aspect ratio.  ``--metric-stage``: the metric stage alone on
noisy infinite homographies of a square-pixel K (tests/test_metric.py's generator:
f = 1000 px, principal point (540, 370), 1024x768), square against free, with and without
root bound tightening: certified, nodes, seconds.
"""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

import numpy as np
import pycolmap

from colmap_autocal.io.model import observations_from_reconstruction
from colmap_autocal.stratified.metric import metric_upgrade
from colmap_autocal.stratified.upgrade import UpgradeOptions, upgrade_observations
from colmap_autocal.testing.synthetic import wrong_intrinsics_model
from colmap_autocal_cli.console import native_stderr_silenced

MODELS = ("auto", "square", "free")
# (views, seed, noise relative to each H's RMS entry) of the metric-stage section
METRIC_CASES = ((6, 4, 1e-3), (10, 5, 3e-3), (20, 6, 3e-3))


def errors(K: np.ndarray, K_true: np.ndarray) -> tuple[float, float]:
    """(larger relative focal error in percent, principal point distance in pixels)."""
    focal = 100 * max(abs(K[0, 0] / K_true[0, 0] - 1), abs(K[1, 1] / K_true[1, 1] - 1))
    return focal, float(np.hypot(*(K[:2, 2] - K_true[:2, 2])))


def metric_stage() -> None:
    """Nodes and seconds of the metric stage, square against free (module docstring)."""
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
    from test_metric import IMAGE, homographies  # the tests' generator of H_inf = s K R K^-1 (+ noise)

    K = np.array([[1000.0, 0.0, 540.0], [0.0, 1000.0, 370.0], [0.0, 0.0, 1.0]])
    print(f"{'views':>5} {'noise':>6} {'tighten':>7} {'model':>6} | {'certified':>9} {'nodes':>5} {'seconds':>7} | "
          f"{'f error %':>9} {'pp px':>6}")
    for views, seed, noise in METRIC_CASES:
        H = homographies(np.random.default_rng(seed), views, K=K, noise=noise)
        for tighten in (True, False):
            for model in ("square", "free"):
                start = time.perf_counter()
                r = metric_upgrade(H, IMAGE, camera_model=model, tighten=tighten, max_nodes=3000, max_seconds=60)
                seconds = time.perf_counter() - start
                focal, pp = errors(r.K, K)
                print(f"{views:5d} {noise:6.0e} {tighten!s:>7} {model:>6} | {r.certified!s:>9} {r.nodes:5d} "
                      f"{seconds:7.2f} | {focal:9.3f} {pp:6.2f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=20)
    parser.add_argument("--views", type=int, default=10)
    parser.add_argument("--points", type=int, default=250)
    parser.add_argument("--noise", type=float, default=0.1, help="percent of the image coordinates (0.1: 0.512 px)")
    parser.add_argument("--fy-ratios", type=float, nargs="*", default=[1.0, 1.01, 1.03])
    parser.add_argument("--metric-stage", action="store_true", help="the metric stage alone (module docstring)")
    args = parser.parse_args()
    logging.basicConfig(level=logging.ERROR)
    if args.metric_stage:
        metric_stage()
        return
    pycolmap.logging.minloglevel = 2
    print(f"{args.seeds} seeds, {args.views} views, {args.points} points, noise {args.noise} % of the image")
    print(f"{'fy/fx':>6} {'model':>7} | {'certified: focal %':>18} {'pp px':>7} | {'final: focal %':>14} {'pp px':>7} | "
          f"{'metric nodes':>12} {'metric s':>8} | freed")
    for ratio in args.fy_ratios:
        rows: dict[str, list] = {m: [] for m in MODELS}
        for seed in range(args.seeds):
            model, scene = wrong_intrinsics_model(args.views, args.noise, seed=seed, num_points=args.points,
                                                  principal_point_true=(530, 400), fy_true=1000.0 * ratio)
            observations = observations_from_reconstruction(model)
            for name in MODELS:  # COLMAP's BA log lines to /dev/null
                start = time.perf_counter()
                with native_stderr_silenced():
                    result = upgrade_observations(observations, UpgradeOptions(
                        camera_model=name, bundle_adjust=True, affine_max_seconds=30.0, metric_max_seconds=30.0))
                test = result.bundle_adjustment.aspect_test
                rows[name].append((*errors(result.K_certified, scene.K), *errors(result.K, scene.K),
                                   result.metric.nodes, result.metric.seconds,
                                   float(test is not None and test.chosen == "free"), time.perf_counter() - start))
        for name in MODELS:
            a = np.mean(rows[name], axis=0)
            freed = f"{a[6]:.0%}" if name == "auto" else "-"
            print(f"{ratio:6.3f} {name:>7} | {a[0]:18.3f} {a[1]:7.2f} | {a[2]:14.3f} {a[3]:7.2f} | {a[4]:12.1f} "
                  f"{a[5]:8.2f} | {freed}")


if __name__ == "__main__":
    main()
