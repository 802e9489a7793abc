"""Benchmark of the whole `upgrade` (issue 4): time split by stage, per-node overhead, growth with m.

Scene: the wrong-intrinsics COLMAP model of the Table 1 geometry (100 points in a cube
of side 20, cameras at ~40; true f = 1000 px, written with f = 600 px and the principal
point 80 px off, then bundle-adjusted by pycolmap with those intrinsics fixed), noise
0.1 % of the image coordinates, the paper's epsilons (1e-7 affine, 1e-5 metric).

Prints, per m: median total time and per stage, how many runs certified each stage,
nodes, and the time per node beside Clarabel's own time per node (the overhead is the
rest: Python, bounds, envelopes, vertex enumeration).  Target: a certified 20-view
upgrade under 3 s median.  Timings are noisy on a shared machine.

    /tmp/venv/bin/python bench/bench_upgrade.py                  # m = 20, 5 seeds
    /tmp/venv/bin/python bench/bench_upgrade.py --views 5 10 20 40 --seeds 3
    /tmp/venv/bin/python bench/bench_upgrade.py --bundle-adjust   # + K error after BA, and of the ML K

With --bundle-adjust the focal error after pycolmap BA is printed beside that of the
maximum-likelihood K (BA started from the true scene): what the data allow.
"""

from __future__ import annotations

import argparse
import logging
import statistics
import time

import numpy as np
import pycolmap

from colmap_autocal.io.model import observations_from_reconstruction
from colmap_autocal.stratified.intrinsics import IntrinsicsBounds
from colmap_autocal.stratified.upgrade import UpgradeOptions, bundle_adjust_model, upgrade_observations
from colmap_autocal.testing.synthetic import wrong_intrinsics_model

TARGET_SECONDS_20_VIEWS = 3.0


def run_one(m: int, seed: int, noise: float, options: UpgradeOptions) -> dict:
    model, scene = wrong_intrinsics_model(m, noise, seed=seed)
    observations = observations_from_reconstruction(model)
    start = time.perf_counter()
    result = upgrade_observations(observations, options)
    total = time.perf_counter() - start
    K, K_true = result.K_certified, scene.K

    def focal_error(K):
        return max(abs(K[0, 0] / K_true[0, 0] - 1), abs(K[1, 1] / K_true[1, 1] - 1))

    extra = {}
    if options.bundle_adjust:
        ml = bundle_adjust_model(pycolmap.Reconstruction(scene.reconstruction), refine_distortion=False)
        extra = {"df_ba": focal_error(result.K), "df_ml": focal_error(ml.K_after)}
    return {
        **extra,
        "total": total,
        "stages": dict(result.stage_seconds),
        "affine": result.affine,
        "metric": result.metric,
        "df": focal_error(K),
        "duv": float(np.hypot(K[0, 2] - K_true[0, 2], K[1, 2] - K_true[1, 2])),
    }


def per_node(stage_results) -> tuple[float, float]:
    """(median ms per node, median Clarabel ms per node) over runs."""
    total = [1e3 * r.seconds / max(r.nodes, 1) for r in stage_results]
    solver = [1e3 * r.solver_seconds / max(r.nodes, 1) for r in stage_results]
    return statistics.median(total), statistics.median(solver)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--views", type=int, nargs="+", default=[20])
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--noise", type=float, default=0.1, help="percent of image coordinates")
    parser.add_argument("--max-seconds", type=float, default=10.0, help="time limit of each stage")
    parser.add_argument("--bundle-adjust", action="store_true", help="also bundle-adjust; compare with the ML K")
    parser.add_argument("--focal-factors", type=float, nargs=2, default=(0.3, 10.0), help="focal range / larger side")
    args = parser.parse_args()
    logging.basicConfig(level=logging.ERROR)
    options = UpgradeOptions(
        bounds=IntrinsicsBounds(focal_factors=tuple(args.focal_factors)),
        affine_max_seconds=args.max_seconds,
        metric_max_seconds=args.max_seconds,
        bundle_adjust=args.bundle_adjust,
        camera_model="free",  # compared with the free model's maximum-likelihood K
    )
    print(
        f"upgrade benchmark: noise {args.noise} %, {args.seeds} seeds, focal range {args.focal_factors} x side, "
        f"stage limit {args.max_seconds} s; medians\n"
    )
    header = (
        f"{'m':>3} {'total s':>8} {'proj s':>7} {'chir s':>7} {'aff s':>6} {'met s':>6} {'model s':>7} "
        f"{'aff cert':>8} {'met cert':>8} {'aff nodes':>9} {'met nodes':>9} "
        f"{'aff ms/node':>11} {'(clarabel)':>10} {'met ms/node':>11} {'(clarabel)':>10} {'df %':>6} {'duv px':>6}"
        + (f" {'BA df %':>7} {'ML df %':>7}" if args.bundle_adjust else "")
    )
    print(header)
    for m in args.views:
        runs = [run_one(m, seed, args.noise, options) for seed in range(args.seeds)]

        def med(values):
            return statistics.median(values)

        aff_node, aff_solver = per_node([r["affine"] for r in runs])
        met_node, met_solver = per_node([r["metric"] for r in runs])
        print(
            f"{m:>3} {med([r['total'] for r in runs]):>8.2f} "
            f"{med([r['stages']['projective'] for r in runs]):>7.2f} {med([r['stages']['chirality'] for r in runs]):>7.2f} "
            f"{med([r['stages']['affine'] for r in runs]):>6.2f} {med([r['stages']['metric'] for r in runs]):>6.2f} "
            f"{med([r['stages']['metric_model'] for r in runs]):>7.2f} "
            f"{sum(r['affine'].certified for r in runs):>4}/{len(runs):<3} {sum(r['metric'].certified for r in runs):>4}/{len(runs):<3} "
            f"{med([r['affine'].nodes for r in runs]):>9.0f} {med([r['metric'].nodes for r in runs]):>9.0f} "
            f"{aff_node:>11.2f} {aff_solver:>10.2f} {met_node:>11.2f} {met_solver:>10.2f} "
            f"{100 * med([r['df'] for r in runs]):>6.3f} {med([r['duv'] for r in runs]):>6.2f}"
            + (
                f" {100 * med([r['df_ba'] for r in runs]):>7.3f} {100 * med([r['df_ml'] for r in runs]):>7.3f}"
                if args.bundle_adjust
                else ""
            ),
            flush=True,
        )
        if m == 20:
            total = med([r["total"] for r in runs])
            certified = sum(r["affine"].certified and r["metric"].certified for r in runs)
            print(
                f"    20 views: median {total:.2f} s vs target {TARGET_SECONDS_20_VIEWS:.1f} s "
                f"(ratio {total / TARGET_SECONDS_20_VIEWS:.2f}); both stages certified in {certified}/{len(runs)} runs"
            )


if __name__ == "__main__":
    main()
