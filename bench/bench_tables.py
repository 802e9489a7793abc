"""Table 1, Table 2 and Fig. 7 of the paper through the WHOLE `upgrade` pipeline (issue 4).

    /tmp/venv/bin/python bench/bench_tables.py                      # all three, 50 trials (slow: ~1-2 s a run)
    /tmp/venv/bin/python bench/bench_tables.py --table1 --trials 5 --views 5 20 --sigmas 0.1 1.0
    /tmp/venv/bin/python bench/bench_tables.py --table1 --oracle --trials 5 --views 10 --sigmas 0.1
    /tmp/venv/bin/python bench/bench_tables.py --table2 --trials 5 --views 5 10 --sigmas 0 0.5
    /tmp/venv/bin/python bench/bench_tables.py --fig7 --trials 5 --sigmas 0.1 0.5 1.0

Every trial is a seeded synthetic scene (colmap_autocal.synthetic; seed = trial index,
so a trial has the same geometry at every noise level), its noisy observations as
read_model would give them, and ``upgrade_observations`` with the paper's epsilons
(1e-7 affine, 1e-5 metric) and no bundle adjustment: the raw output the paper reports.
The true K is the identity in normalized coordinates (Table 1 protocol).

Table 1 (random scene: 100 points in a cube of side 20, cameras at ~40): Delta f (30),
Delta uv (31), Delta s (32) of the certified K in normalized units; pi_inf iterations
(the affine stage runs with local refinement of the incumbent, so they compare with the
paper's pi_inf(2) column); omega iterations = branchings of the metric search, (nodes -
2) / 2 (the full box and the tightened root are one node each; the root bound
tightening rounds, 10 small conic solves each, come on top and are printed).  Delta p is
in bench/bench_affine.py (it needs the protocol's plane scale, see its docstring).

Table 2 (three orthogonal 5x5 grids): "affine parallel" is measured on the pipeline's
projective points moved to the frame where its certified plane at infinity is
(0, 0, 0, 1) (X_affine = X[:3] / (pi . X)); "metric parallel" and "metric perpendicular"
on the 3D points of the metric pycolmap model the pipeline returns (a similarity away
from eq. (4)'s frame: no angle changes).

Fig. 7 (grid scene, m = 5): deviation from orthogonality of metric points obtained with
  (a) LM, 50 random restarts, on (13) for the plane at infinity + linear DIAC (22)-(23),
  (b) the certified (global) plane at infinity + linear DIAC,
  (c) global plane + global DIAC (the pipeline's model).
The paper gives Fig. 7 only as curves (no numbers in the text); its Table 2, m = 5,
perpendicular column is the same protocol as (c) and is printed beside it.

Means (as the paper) and medians are printed: the paper notes that with 5 views the
configuration may be ill-conditioned and the algorithm "break down in some cases",
so a few trials can dominate a mean.  Timings are wall clock on a shared 2-core machine.
"""

from __future__ import annotations

import argparse
import logging
import statistics
import time

import numpy as np
import pycolmap

from colmap_autocal.errors import AutocalError
from colmap_autocal.metrics import (
    affine_points,
    delta_f,
    delta_s,
    delta_uv,
    normalized_intrinsics,
    orthogonality_deviation_deg,
    parallelism_deviation_deg,
)
from colmap_autocal.projective.chirality import input_frame_delta, quasi_affine_frames
from colmap_autocal.stratified.baselines import lm_affine_upgrade
from colmap_autocal.stratified.linear_diac import linear_diac
from colmap_autocal.stratified.metric import metric_upgrade
from colmap_autocal.stratified.metric_model import infinite_homographies, metric_points, metric_upgrade_transform
from colmap_autocal.stratified.upgrade import UpgradeOptions, UpgradeResult, bundle_adjust_model, upgrade_observations
from colmap_autocal.synthetic import SyntheticScene, grid_scene, random_scene

# Table 1: (sigma %, m) -> (Delta f, Delta uv, Delta s, pi_inf(2) mean, omega* mean, omega* std)
PAPER_TABLE1 = {
    (0.0, 5): (3.28e-5, 3.01e-5, 2.89e-5, 11.02, 32.1, 11.6), (0.0, 10): (2.14e-6, 2.03e-6, 2.00e-6, 4.19, 40.9, 12.5),
    (0.0, 20): (1.51e-6, 1.33e-6, 1.73e-6, 1.62, 31.8, 10.4), (0.0, 40): (8.24e-7, 7.99e-7, 7.58e-7, 1.14, 27.5, 14.3),
    (0.1, 5): (4.59e-4, 4.22e-4, 4.05e-4, 9.93, 36.3, 12.1), (0.1, 10): (3.07e-4, 2.73e-4, 2.91e-4, 3.49, 44.2, 15.7),
    (0.1, 20): (2.92e-4, 2.56e-4, 2.31e-4, 2.35, 33.0, 12.3), (0.1, 40): (2.41e-4, 2.06e-4, 1.85e-4, 7.95, 30.1, 10.6),
    (0.2, 5): (1.14e-3, 9.92e-4, 8.73e-4, 12.46, 38.4, 13.7), (0.2, 10): (7.13e-4, 7.01e-4, 6.85e-4, 4.45, 47.9, 16.9),
    (0.2, 20): (6.80e-4, 5.12e-4, 5.79e-4, 6.99, 34.5, 12.8), (0.2, 40): (6.05e-4, 4.29e-4, 5.10e-4, 10.60, 31.6, 12.1),
    (0.5, 5): (3.22e-3, 3.02e-3, 2.63e-3, 11.58, 42.7, 18.5), (0.5, 10): (2.19e-3, 1.99e-3, 2.11e-3, 6.23, 51.1, 17.2),
    (0.5, 20): (1.84e-3, 1.43e-3, 1.55e-3, 8.23, 38.2, 12.9), (0.5, 40): (1.50e-3, 1.18e-3, 9.06e-4, 20.60, 32.4, 13.4),
    (1.0, 5): (4.04e-3, 3.77e-3, 3.36e-3, 9.86, 45.5, 17.2), (1.0, 10): (2.88e-3, 2.52e-3, 2.15e-3, 9.23, 56.8, 20.6),
    (1.0, 20): (2.45e-3, 2.02e-3, 1.74e-3, 15.75, 40.9, 14.0), (1.0, 40): (2.21e-3, 1.76e-3, 1.30e-3, 23.56, 38.9, 14.3),
}
# Table 2: (noise %, m) -> (affine parallel, metric parallel, metric perpendicular), degrees
PAPER_TABLE2 = {
    (0.0, 5): (2.40e-6, 2.46e-6, 3.07e-6), (0.0, 10): (7.90e-7, 8.12e-7, 1.12e-6),
    (0.0, 20): (5.22e-7, 5.50e-7, 8.70e-7), (0.0, 40): (3.67e-7, 3.88e-7, 6.23e-7),
    (0.1, 5): (0.40, 0.40, 0.34), (0.1, 10): (0.27, 0.27, 0.23), (0.1, 20): (0.19, 0.19, 0.15), (0.1, 40): (0.13, 0.13, 0.10),
    (0.2, 5): (0.79, 0.80, 0.63), (0.2, 10): (0.54, 0.54, 0.44), (0.2, 20): (0.36, 0.36, 0.25), (0.2, 40): (0.25, 0.25, 0.19),
    (0.5, 5): (1.95, 1.96, 1.88), (0.5, 10): (1.31, 1.31, 1.02), (0.5, 20): (0.89, 0.89, 0.79), (0.5, 40): (0.64, 0.64, 0.57),
    (1.0, 5): (4.05, 4.07, 3.97), (1.0, 10): (2.63, 2.63, 2.30), (1.0, 20): (1.83, 1.83, 1.52), (1.0, 40): (1.27, 1.27, 1.09),
}
FIG7_VIEWS = 5
LM_RESTARTS = 50


def nan_mean(values: list[float]) -> float:
    return float(np.mean(values)) if values else float("nan")


def nan_median(values: list[float]) -> float:
    return float(statistics.median(values)) if values else float("nan")


def ratio(ours: float, paper: float) -> float:
    return ours / paper if paper else float("nan")


def run_pipeline(scene: SyntheticScene, options: UpgradeOptions) -> UpgradeResult | str:
    """The whole upgrade of the scene's noisy observations, or the AutocalError's message."""
    try:
        return upgrade_observations(scene.observations, options)
    except AutocalError as error:
        return str(error)


def model_points(result: UpgradeResult, num_points: int) -> np.ndarray:
    """(n, 3) points of the returned metric model in the scene's order (point id j + 1)."""
    return np.array([result.reconstruction.point3D(j + 1).xyz for j in range(num_points)])


def true_plane(result: UpgradeResult) -> np.ndarray:
    """The input (true metric) model's plane at infinity (0, 0, 0, 1) in the pipeline's projective frame.

    Exact up to the projective BA's moves inside its fixed gauge (see ProjectiveReconstruction).
    """
    return np.linalg.solve(result.projective.from_input.T, np.array([0.0, 0.0, 0.0, 1.0]))


def omega_iterations(result: UpgradeResult) -> int:
    """Branchings of the metric search: nodes minus the full box and the tightened root, halved."""
    return max(result.metric.nodes - 2, 0) // 2


# --------------------------------------------------------------------------- Table 1


def table1(sigmas: list[float], views: list[int], trials: int, options: UpgradeOptions, oracle: bool) -> None:
    print(f"\nTable 1 (random scene, whole pipeline, {trials} trials; errors on normalized K, mean [median])")
    print("  ours / paper ratios of the means; pi it = affine branchings (paper's pi_inf(2)), "
          "w it = metric branchings (paper's omega*), rounds = root tightening rounds")
    if oracle:
        print("  'df true pi' = mean Delta f of the certified global DIAC from the TRUE plane at infinity "
              "(the metric stage alone on the same projective reconstruction); 'df ML' = mean Delta f of the "
              "maximum-likelihood K (pycolmap BA started from the true scene, f and principal point free, zero skew): "
              "what the data allow")
    print(f"{'sig%':>4} {'m':>3} | {'df':>8} {'[med]':>8} {'paper':>8} {'x':>6} | {'duv':>8} {'[med]':>8} {'paper':>8} "
          f"{'x':>6} | {'ds':>8} {'[med]':>8} {'paper':>8} {'x':>6} | {'pi it':>5} {'paper':>5} | {'w it':>10} "
          f"{'paper':>11} {'rounds':>6} | {'cert':>5} {'fail':>4} {'s/run':>5}" + (f" | {'df true pi':>10} {'df ML':>8}" if oracle else ""))
    for sigma in sigmas:
        for m in views:
            rows, failures, seconds = [], 0, []
            for trial in range(trials):
                scene = random_scene(m, sigma, seed=trial)
                result = run_pipeline(scene, options)
                if isinstance(result, str):
                    failures += 1
                    logging.getLogger(__name__).warning("table 1, sigma %g, m %d, trial %d: %s", sigma, m, trial, result)
                    continue
                K = normalized_intrinsics(result.K_certified, scene.image_size)
                df_true_plane = df_ml = float("nan")
                if oracle:
                    p_true = true_plane(result)
                    H_true = infinite_homographies(result.projective.cameras, p_true[:3] / p_true[3])
                    K_true_plane = metric_upgrade(H_true, scene.image_size, options.bounds, epsilon=options.metric_epsilon,
                                                  max_seconds=options.metric_max_seconds).K_normalized
                    df_true_plane = delta_f(K_true_plane, scene.K_normalized)
                    ml = bundle_adjust_model(pycolmap.Reconstruction(scene.reconstruction), refine_distortion=False)
                    df_ml = delta_f(normalized_intrinsics(ml.K_after, scene.image_size), scene.K_normalized)
                rows.append(
                    {
                        "df_true_plane": df_true_plane,
                        "df_ml": df_ml,
                        "df": delta_f(K, scene.K_normalized),
                        "duv": delta_uv(K, scene.K_normalized),
                        "ds": delta_s(K, scene.K_normalized),
                        "pi": result.affine.iterations,
                        "w": omega_iterations(result),
                        "rounds": result.metric.tightening_rounds,
                        "certified": result.certified,
                    }
                )
                seconds.append(result.seconds)
            paper = PAPER_TABLE1.get((sigma, m), (float("nan"),) * 6)
            column = {key: [r[key] for r in rows] for key in ("df", "duv", "ds", "pi", "w", "rounds")}
            cells = []
            for i, key in enumerate(("df", "duv", "ds")):
                mean = nan_mean(column[key])
                cells.append(f"{mean:>8.2e} {nan_median(column[key]):>8.2e} {paper[i]:>8.2e} {ratio(mean, paper[i]):>6.1f}")
            w = column["w"]
            print(
                f"{sigma:>4g} {m:>3} | " + " | ".join(cells) + f" | {nan_mean(column['pi']):>5.1f} {paper[3]:>5.1f} | "
                f"{nan_mean(w):>4.1f}+-{(np.std(w) if w else float('nan')):<4.1f} {paper[4]:>5.1f}+-{paper[5]:<4.1f} "
                f"{nan_mean(column['rounds']):>6.1f} | {sum(r['certified'] for r in rows):>2}/{len(rows):<2} "
                f"{failures:>4} {nan_median(seconds):>5.2f}"
                + (f" | {nan_mean([r['df_true_plane'] for r in rows]):>10.2e} {nan_mean([r['df_ml'] for r in rows]):>8.2e}"
                   if oracle else ""),
                flush=True,
            )


# --------------------------------------------------------------------------- Table 2


def table2(sigmas: list[float], views: list[int], trials: int, options: UpgradeOptions) -> None:
    print(f"\nTable 2 (three orthogonal 5x5 grids, whole pipeline, {trials} trials; degrees, mean [median])")
    print("  'true pi' = affine parallelism of the same projective points with the TRUE plane at infinity "
          "(the data's floor; mean)")
    print(f"{'noise%':>6} {'m':>3} | {'aff par':>8} {'[med]':>8} {'paper':>8} {'x':>6} | {'met par':>8} {'[med]':>8} "
          f"{'paper':>8} {'x':>6} | {'met perp':>8} {'[med]':>8} {'paper':>8} {'x':>6} | {'true pi':>8} | {'cert':>5} "
          f"{'fail':>4}")
    for sigma in sigmas:
        for m in views:
            rows, failures = [], 0
            for trial in range(trials):
                scene = grid_scene(m, sigma, seed=trial)
                result = run_pipeline(scene, options)
                if isinstance(result, str):
                    failures += 1
                    logging.getLogger(__name__).warning("table 2, noise %g, m %d, trial %d: %s", sigma, m, trial, result)
                    continue
                X_affine = affine_points(result.projective.points, result.affine.plane_at_infinity)
                X_metric = model_points(result, scene.num_points)
                X_oracle = affine_points(result.projective.points, true_plane(result))
                rows.append(
                    (
                        parallelism_deviation_deg(X_affine, scene.grid),
                        parallelism_deviation_deg(X_metric, scene.grid),
                        orthogonality_deviation_deg(X_metric, scene.grid),
                        parallelism_deviation_deg(X_oracle, scene.grid),
                        result.certified,
                    )
                )
            paper = PAPER_TABLE2.get((sigma, m), (float("nan"),) * 3)
            cells = []
            for i in range(3):
                values = [r[i] for r in rows]
                mean = nan_mean(values)
                cells.append(f"{mean:>8.2e} {nan_median(values):>8.2e} {paper[i]:>8.2e} {ratio(mean, paper[i]):>6.1f}")
            print(
                f"{sigma:>6g} {m:>3} | " + " | ".join(cells)
                + f" | {nan_mean([r[3] for r in rows]):>8.2e} | {sum(r[4] for r in rows):>2}/{len(rows):<2} {failures:>4}",
                flush=True,
            )


# --------------------------------------------------------------------------- Fig. 7


def linear_metric_orthogonality(result: UpgradeResult, plane: np.ndarray, scene: SyntheticScene) -> tuple[float, bool]:
    """Orthogonality deviation of the metric points from ``plane`` (p, 1) and the linear DIAC; PSD projected?"""
    p = plane[:3] / plane[3]
    projective = result.projective
    linear = linear_diac(infinite_homographies(projective.cameras, p), scene.image_size)
    if np.prod(np.diag(linear.K_normalized)) == 0.0:
        raise AutocalError("linear DIAC: singular K after the PSD projection")
    X = metric_points(projective.points, metric_upgrade_transform(linear.K_normalized, p))
    return orthogonality_deviation_deg(X, scene.grid), linear.psd_projected


def lm_plane(result: UpgradeResult) -> np.ndarray:
    """Best of 50 LM restarts on (13), started in the pipeline's own chirality frames."""
    projective = result.projective
    frames = quasi_affine_frames(projective, point_subset=result.options.chirality_points,
                                 delta=input_frame_delta(projective))
    return lm_affine_upgrade(projective, frames, restarts=LM_RESTARTS).plane_at_infinity


def fig7(sigmas: list[float], trials: int, options: UpgradeOptions) -> None:
    m = FIG7_VIEWS
    print(f"\nFig. 7 (grids, m = {m}, {trials} trials): deviation from orthogonality, degrees, mean [median]")
    print("  (a) LM-50 plane + linear DIAC, (b) global plane + linear DIAC, (c) global plane + global DIAC (pipeline);"
          " 'paper (c)' = Table 2, m = 5, perpendicular")
    print(f"{'noise%':>6} | {'(a)':>8} {'[med]':>8} | {'(b)':>8} {'[med]':>8} | {'(c)':>8} {'[med]':>8} "
          f"{'paper (c)':>9} {'x':>5} | {'a/c':>5} {'b/c':>5} | {'PSD proj a,b':>12} {'fail a,b,c':>10}")
    for sigma in sigmas:
        values = {"a": [], "b": [], "c": []}
        projected = {"a": 0, "b": 0}
        failed = {"a": 0, "b": 0, "c": 0}
        for trial in range(trials):
            scene = grid_scene(m, sigma, seed=trial)
            result = run_pipeline(scene, options)
            if isinstance(result, str):
                failed["c"] += 1
                logging.getLogger(__name__).warning("fig 7, noise %g, trial %d: %s", sigma, trial, result)
                continue
            values["c"].append(orthogonality_deviation_deg(model_points(result, scene.num_points), scene.grid))
            for key, plane_of in (("a", lm_plane), ("b", lambda r: r.affine.plane_at_infinity)):
                try:
                    deviation, psd = linear_metric_orthogonality(result, plane_of(result), scene)
                except (AutocalError, np.linalg.LinAlgError) as error:
                    failed[key] += 1
                    logging.getLogger(__name__).warning("fig 7 (%s), noise %g, trial %d: %s", key, sigma, trial, error)
                    continue
                values[key].append(deviation)
                projected[key] += psd
        mean = {key: nan_mean(v) for key, v in values.items()}
        paper = PAPER_TABLE2.get((sigma, m), (float("nan"),) * 3)[2]
        print(
            f"{sigma:>6g} | " + " | ".join(f"{mean[k]:>8.3f} {nan_median(values[k]):>8.3f}" for k in ("a", "b"))
            + f" | {mean['c']:>8.3f} {nan_median(values['c']):>8.3f} {paper:>9.2f} {ratio(mean['c'], paper):>5.1f} | "
            f"{ratio(mean['a'], mean['c']):>5.1f} {ratio(mean['b'], mean['c']):>5.1f} | "
            f"{projected['a']:>5},{projected['b']:<6} {failed['a']:>4},{failed['b']},{failed['c']}",
            flush=True,
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--table1", action="store_true")
    parser.add_argument("--table2", action="store_true")
    parser.add_argument("--fig7", action="store_true")
    parser.add_argument("--trials", type=int, default=50)
    parser.add_argument("--views", type=int, nargs="+", default=[5, 10, 20, 40], help="Tables 1 and 2")
    parser.add_argument("--sigmas", type=float, nargs="+", default=None,
                        help="noise, %% of image coordinates (default: 0 0.1 0.2 0.5 1; Fig. 7 without 0)")
    parser.add_argument("--oracle", action="store_true",
                        help="Table 1: also the metric stage alone from the true plane at infinity")
    parser.add_argument("--max-seconds", type=float, default=60.0, help="time limit of each branch and bound stage")
    args = parser.parse_args()
    logging.basicConfig(level=logging.ERROR)
    if not (args.table1 or args.table2 or args.fig7):
        args.table1 = args.table2 = args.fig7 = True
    sigmas = args.sigmas if args.sigmas is not None else [0.0, 0.1, 0.2, 0.5, 1.0]
    options = UpgradeOptions(bundle_adjust=False, affine_max_seconds=args.max_seconds, metric_max_seconds=args.max_seconds)
    start = time.perf_counter()
    if args.table1:
        table1(sigmas, args.views, args.trials, options, args.oracle)
    if args.table2:
        table2(sigmas, args.views, args.trials, options)
    if args.fig7:
        fig7([s for s in sigmas if s > 0], args.trials, options)
    print(f"\n(total {time.perf_counter() - start:.1f} s wall clock on a shared, loaded 2-core machine)")


if __name__ == "__main__":
    main()
