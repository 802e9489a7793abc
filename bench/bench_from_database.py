"""Benchmark of the database input: projective SfM from matches alone vs starting from a model.

Scene: Table 1 geometry (100 points in a cube of side 20, cameras at ~40, true K the
identity in normalized coordinates), written as a COLMAP database with verified inlier
matches plus outliers (5 spurious tracks through every view, wrong matches in 3 pairs).
The same scene given as a COLMAP model (true poses, true K) is the baseline: the
database path should reach the same reprojection RMS and the same K.

Prints, per m: views registered, points kept, median SfM time, projective RMS / noise,
median (and worst) focal error (relative) and median principal point error (pixels)
from the database and from the model, the ratio of the medians; how many runs
certified both stages, from the database and from the model.  Timings
are noisy on a shared machine (set OPENBLAS_NUM_THREADS=1 there: the BA's dense
Cholesky is ~15x slower with oversubscribed BLAS threads).

    /tmp/venv/bin/python bench/bench_from_database.py                 # m = 5 10 20, 3 seeds
    /tmp/venv/bin/python bench/bench_from_database.py --views 10 --seeds 10 --noise 0.1
"""

from __future__ import annotations

import argparse
import logging
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from colmap_autocal.projective.incremental import read_input
from colmap_autocal.stratified.upgrade import upgrade_observations
from colmap_autocal.testing.synthetic import random_scene, write_database


def k_errors(K: np.ndarray, K_true: np.ndarray) -> tuple[float, float]:
    """(max relative focal error, principal point error in pixels)."""
    focal = max(abs(K[0, 0] - K_true[0, 0]), abs(K[1, 1] - K_true[1, 1])) / K_true[0, 0]
    return float(focal), float(np.hypot(K[0, 2] - K_true[0, 2], K[1, 2] - K_true[1, 2]))


def run_one(m: int, seed: int, noise: float, folder: Path) -> dict:
    scene = random_scene(m, noise, seed)
    path = write_database(scene, folder / f"m{m}_s{seed}.db", seed=seed, wrong_matches=3, spurious_tracks=5)
    start = time.perf_counter()
    observations = read_input(path)
    sfm_seconds = time.perf_counter() - start
    from_database = upgrade_observations(observations)
    from_model = upgrade_observations(scene.observations)
    return {
        "registered": observations.num_images,
        "points": observations.num_points,
        "sfm_seconds": sfm_seconds,
        "rms_ratio": from_database.projective.rms_pixels / scene.noise_pixels if noise > 0 else float("nan"),
        "db": k_errors(from_database.K_certified, scene.K),
        "model": k_errors(from_model.K_certified, scene.K),
        "certified": from_database.certified,
        "certified_model": from_model.certified,
        "upgrade_seconds": from_database.seconds,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--views", type=int, nargs="+", default=[5, 10, 20])
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--noise", type=float, default=0.1, help="percent of image coordinates")
    args = parser.parse_args()
    logging.basicConfig(level=logging.ERROR)
    print(f"noise {args.noise}% ; medians over {args.seeds} seeds")
    print(" m  reg/m  points  sfm[s]  rms/noise  df_db     df_model  ratio  max df_db  max df_model  duv_db[px] "
          "duv_model[px]  certified db/model  upgrade[s]")
    with tempfile.TemporaryDirectory() as folder:
        for m in args.views:
            runs = [run_one(m, seed, args.noise, Path(folder)) for seed in range(args.seeds)]
            med = lambda key, i=None: statistics.median(r[key] if i is None else r[key][i] for r in runs)  # noqa: E731
            df_db, df_model = med("db", 0), med("model", 0)
            print(
                f"{m:2d}  {med('registered'):4.1f}/{m:<2d} {med('points'):6.0f}  {med('sfm_seconds'):6.2f}  "
                f"{med('rms_ratio'):9.3f}  {df_db:.2e}  {df_model:.2e}  {df_db / max(df_model, 1e-300):5.2f}  "
                f"{max(r['db'][0] for r in runs):9.2e}  {max(r['model'][0] for r in runs):12.2e}  "
                f"{med('db', 1):10.3f} {med('model', 1):13.3f}  {sum(r['certified'] for r in runs):7d}/"
                f"{sum(r['certified_model'] for r in runs)}/{len(runs):<4d}"
                f"  {med('upgrade_seconds'):9.2f}"
            )


if __name__ == "__main__":
    main()
