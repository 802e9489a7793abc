"""Table 1, Table 2 and Fig. 7 of the paper through the WHOLE `upgrade` pipeline (issue 4).

    /tmp/venv/bin/python bench/bench_tables.py                      # all three, 50 trials (slow: ~1-2 s a run)
    /tmp/venv/bin/python bench/bench_tables.py --table1 --trials 5 --views 5 20 --sigmas 0.1 1.0
    /tmp/venv/bin/python bench/bench_tables.py --table1 --oracle --trials 5 --views 10 --sigmas 0.1
    /tmp/venv/bin/python bench/bench_tables.py --table1 --oracle --trials 10 --views 10 --sigmas 0.1 --noise-reference all
    /tmp/venv/bin/python bench/bench_tables.py --table2 --trials 5 --views 5 10 --sigmas 0 0.5
    /tmp/venv/bin/python bench/bench_tables.py --fig7 --trials 5 --sigmas 0.1 0.5 1.0

Every trial is a seeded synthetic scene (colmap_autocal.testing.synthetic; seed = trial index,
so a trial has the same geometry at every noise level), its noisy observations as
read_model would give them, and ``upgrade_observations`` with the paper's epsilons
(1e-7 affine, 1e-5 metric) and no bundle adjustment: the raw output the paper reports.
The true K is the identity in normalized coordinates (Table 1 protocol).

Noise convention (--noise-reference, colmap_autocal.testing.synthetic.noise_scale).  The paper
says "percentage noise in image coordinates"; sigma % is taken of: "image" (half the
larger image side, the default elsewhere), "projections" (the projections' half
extent, ~0.44 of it here) or "rms" (the RMS of the exact image coordinates, ~0.15).
Each Table 1 row also prints the maximum-likelihood K's errors (pycolmap BA from the
true scene), the floor of what the data allow.  Measured, sigma 0.1 %, m = 10, 10
trials (seeds 0..9), mean Delta f / Delta uv / Delta s (paper 3.07e-4 / 2.73e-4 / 2.91e-4):

    convention    ours                         ML floor           ours/ML (f)  ML/paper (f, uv)
    image         3.68e-3 / 5.14e-3 / 1.42e-3  1.75e-3 / 1.94e-3  2.1          5.7, 7.1
    projections   1.68e-3 / 2.38e-3 / 6.29e-4  7.58e-4 / 8.39e-4  2.2          2.5, 3.1
    rms           5.36e-4 / 7.86e-4 / 2.10e-4  2.58e-4 / 2.86e-4  2.1          0.84, 1.05

Only "rms" puts the data's floor at the paper's row (an estimator cannot beat ML by
2.5-7x on average, so the paper's noise cannot have been as large as the other two
readings give); tests/test_table1_accuracy.py checks the issue's "within 3x of Table
1" under it (ratios 1.7 / 2.9 / 0.7: Delta uv is close to the limit).  Under "rms",
other m (10 trials): m = 5 2.47e-3 / 2.34e-3 / 6.33e-4 (5.4x / 5.5x / 1.6x the paper;
ML 6.16e-4 / 4.05e-4), m = 20 4.41e-4 / 3.65e-4 / 9.67e-5 (1.5x / 1.4x / 0.4x; ML
3.36e-4 / 1.82e-4), m = 40 2.41e-4 / 2.78e-4 / 8.67e-5 (1.0x / 1.3x / 0.5x; ML 7.68e-5 /
9.90e-5).  The ML floor has no Delta s (skew fixed at zero).  "df true pi" (--oracle):
the metric stage from the true plane, m = 5 / 10 / 20 / 40 under "rms": 7.95e-4 /
3.04e-4 / 2.72e-4 / 1.88e-4, so the affine stage costs 3.1x / 1.8x / 1.6x / 1.3x in
Delta f (see bench/bench_affine.py --scaling-study).

Table 2 does not pick the same reading.  Measured, sigma 0.1 %, m = 10, 10 trials, mean
affine parallelism / metric perpendicularity in degrees (paper 0.27 / 0.23) and the
floor 'true pi' (parallelism with the true plane):

    image         0.648 / 1.09    floor 0.337  (paper 0.80x the floor)
    projections   0.365 / 0.628   floor 0.192  (paper 1.4x the floor)
    rms           0.143 / 0.251   floor 0.075  (paper 3.6x the floor)

so "image" is excluded here too, but "projections" fits Table 2 best while only "rms"
fits Table 1's ML floor: the paper's scenes must differ from ours in more than the
noise definition (camera placement, grid size), which it does not state.
    /tmp/venv/bin/python bench/bench_tables.py --table2 --trials 10 --views 10 --sigmas 0.1 --noise-reference all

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
  (c) global plane + global DIAC (the pipeline's model),
  (d) the TRUE plane + linear DIAC, (e) the true plane + global DIAC (the DIAC stage
      alone: the plane's error, shared by (b) and (c), would otherwise dominate).
(b) and (c) start from the same certified plane and the same infinite homographies;
"(24) l/g" is the objective (24) at the linear omega over its value at the global one.
The paper gives Fig. 7 only as curves (no numbers in the text); its Table 2, m = 5,
perpendicular column is the same protocol as (c) and is printed beside it.  The same
comparison on Table 1's random scene (Delta f, Delta uv, with the true and with the
certified plane) follows it.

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
from colmap_autocal.projective.chirality import input_frame_delta, quasi_affine_frames
from colmap_autocal.stratified.intrinsics import diac_box, diac_vector
from colmap_autocal.stratified.metric import MetricResult, diac_objective, metric_upgrade, normalize_homographies
from colmap_autocal.stratified.metric_model import infinite_homographies, metric_points, metric_upgrade_transform
from colmap_autocal.stratified.upgrade import UpgradeOptions, UpgradeResult, bundle_adjust_model, upgrade_observations
from colmap_autocal.testing.baselines import lm_affine_upgrade
from colmap_autocal.testing.linear_diac import linear_diac
from colmap_autocal.testing.metrics import (
    affine_points,
    delta_f,
    delta_s,
    delta_uv,
    normalized_intrinsics,
    orthogonality_deviation_deg,
    parallelism_deviation_deg,
)
from colmap_autocal.testing.synthetic import NOISE_REFERENCES, SyntheticScene, grid_scene, random_scene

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


def ml_intrinsics(scene: SyntheticScene) -> np.ndarray:
    """Normalized K of maximum likelihood: pycolmap BA from the true scene, f and principal point free, zero skew."""
    ml = bundle_adjust_model(pycolmap.Reconstruction(scene.reconstruction), refine_distortion=False)
    return normalized_intrinsics(ml.K_after, scene.image_size)


def table1(
    sigmas: list[float], views: list[int], trials: int, options: UpgradeOptions, oracle: bool,
    noise_reference: str = "image",
) -> None:
    print(f"\nTable 1 (random scene, whole pipeline, {trials} trials, noise relative to the {noise_reference}; "
          "errors on normalized K, mean [median])")
    print("  'ML' = mean errors of the maximum-likelihood K (pycolmap BA started from the true scene, f and principal "
          "point free, skew fixed at zero, so it has no Delta s): the data's floor; 'df/ML' = ratio of the mean Delta f, "
          "ours over ML")
    print("  ours / paper ratios of the means; pi it = affine branchings (paper's pi_inf(2)), "
          "w it = metric branchings (paper's omega*), rounds = root tightening rounds")
    if oracle:
        print("  'df true pi' = mean Delta f of the certified global DIAC from the TRUE plane at infinity "
              "(the metric stage alone on the same projective reconstruction)")
    print(f"{'sig%':>4} {'m':>3} | {'df':>8} {'[med]':>8} {'paper':>8} {'x':>6} | {'duv':>8} {'[med]':>8} {'paper':>8} "
          f"{'x':>6} | {'ds':>8} {'[med]':>8} {'paper':>8} {'x':>6} | {'pi it':>5} {'paper':>5} | {'w it':>10} "
          f"{'paper':>11} {'rounds':>6} | {'cert':>5} {'fail':>4} {'s/run':>5} | {'ML df':>8} {'ML duv':>8} "
          f"{'df/ML':>6}" + (f" | {'df true pi':>10}" if oracle else ""))
    for sigma in sigmas:
        for m in views:
            rows, failures, seconds = [], 0, []
            for trial in range(trials):
                scene = random_scene(m, sigma, seed=trial, noise_reference=noise_reference)
                result = run_pipeline(scene, options)
                if isinstance(result, str):
                    failures += 1
                    logging.getLogger(__name__).warning("table 1, sigma %g, m %d, trial %d: %s", sigma, m, trial, result)
                    continue
                K = normalized_intrinsics(result.K_certified, scene.image_size)
                df_true_plane = float("nan")
                K_ml = ml_intrinsics(scene)
                if oracle:
                    p_true = true_plane(result)
                    H_true = infinite_homographies(result.projective.cameras, p_true[:3] / p_true[3])
                    K_true_plane = metric_upgrade(H_true, scene.image_size, options.bounds, epsilon=options.metric_epsilon,
                                                  max_seconds=options.metric_max_seconds,
                                                  camera_model="free").K_normalized
                    df_true_plane = delta_f(K_true_plane, scene.K_normalized)
                rows.append(
                    {
                        "df_true_plane": df_true_plane,
                        "ml_df": delta_f(K_ml, scene.K_normalized),
                        "ml_duv": delta_uv(K_ml, scene.K_normalized),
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
                f"{failures:>4} {nan_median(seconds):>5.2f} | "
                + " ".join(f"{nan_mean([r[key] for r in rows]):>8.2e}" for key in ("ml_df", "ml_duv"))
                + f" {ratio(nan_mean(column['df']), nan_mean([r['ml_df'] for r in rows])):>6.1f}"
                + (f" | {nan_mean([r['df_true_plane'] for r in rows]):>10.2e}" if oracle else ""),
                flush=True,
            )


# --------------------------------------------------------------------------- Table 2


def table2(
    sigmas: list[float], views: list[int], trials: int, options: UpgradeOptions, noise_reference: str = "image"
) -> None:
    print(f"\nTable 2 (three orthogonal 5x5 grids, whole pipeline, {trials} trials, noise relative to the "
          f"{noise_reference}; degrees, mean [median])")
    print("  'true pi' = affine parallelism of the same projective points with the TRUE plane at infinity "
          "(the data's floor; mean)")
    print(f"{'noise%':>6} {'m':>3} | {'aff par':>8} {'[med]':>8} {'paper':>8} {'x':>6} | {'met par':>8} {'[med]':>8} "
          f"{'paper':>8} {'x':>6} | {'met perp':>8} {'[med]':>8} {'paper':>8} {'x':>6} | {'true pi':>8} | {'cert':>5} "
          f"{'fail':>4}")
    for sigma in sigmas:
        for m in views:
            rows, failures = [], 0
            for trial in range(trials):
                scene = grid_scene(m, sigma, seed=trial, noise_reference=noise_reference)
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


def diac_estimates(
    result: UpgradeResult, plane: np.ndarray, options: UpgradeOptions, metric: MetricResult | None = None
) -> dict[str, tuple]:
    """Linear and global DIAC from the infinite homographies of ``plane`` (p, 1), on the pipeline's projective cameras.

    ``metric``: the global DIAC already computed from these homographies (the pipeline's
    ``result.metric`` for its own plane), else it is computed here.  Returns
    {"linear": (K_normalized, (24) at its omega, PSD projected?, omega outside the intrinsics box?),
    "global": (K_normalized, (24), certified)}; both use the SAME homographies, so (24) global <= (24) linear
    (up to the certificate's epsilon) whenever the linear omega lies in the box the global search is confined to.
    """
    p = plane[:3] / plane[3]
    H_inf = infinite_homographies(result.projective.cameras, p)
    H = normalize_homographies(H_inf)
    linear = linear_diac(H_inf, result.image_size)
    if np.prod(np.diag(linear.K_normalized)) == 0.0:
        raise AutocalError("linear DIAC: singular K after the PSD projection")
    if metric is None:
        metric = metric_upgrade(H_inf, result.image_size, options.bounds, epsilon=options.metric_epsilon,
                                max_seconds=options.metric_max_seconds, camera_model="free")
    lower, upper = diac_box(options.bounds, result.image_size)
    w = diac_vector(linear.omega)
    outside = bool(np.any(w < lower) or np.any(w > upper))
    return {
        "linear": (linear.K_normalized, diac_objective(linear.omega, H), linear.psd_projected, outside),
        "global": (metric.K_normalized, diac_objective(metric.omega, H), metric.certified),
    }


def metric_orthogonality(result: UpgradeResult, plane: np.ndarray, K_normalized: np.ndarray, grid) -> float:
    """Orthogonality deviation of the projective points upgraded by eq. (4) with ``plane`` and ``K_normalized``."""
    p = plane[:3] / plane[3]
    return orthogonality_deviation_deg(metric_points(result.projective.points, metric_upgrade_transform(K_normalized, p)), grid)


def lm_plane(result: UpgradeResult) -> np.ndarray:
    """Best of 50 LM restarts on (13), started in the pipeline's own chirality frames."""
    projective = result.projective
    frames = quasi_affine_frames(projective, point_subset=result.options.chirality_points,
                                 delta=input_frame_delta(projective))
    return lm_affine_upgrade(projective, frames, restarts=LM_RESTARTS).plane_at_infinity


def _cell(values: list[float], digits: int = 3) -> str:
    return f"{nan_mean(values):>8.{digits}f} {nan_median(values):>8.{digits}f}"


def fig7(sigmas: list[float], trials: int, options: UpgradeOptions) -> None:
    m = FIG7_VIEWS
    log = logging.getLogger(__name__)
    print(f"\nFig. 7 (grids, m = {m}, {trials} trials): deviation from orthogonality, degrees, mean [median]")
    print("  (a) LM-50 plane + linear DIAC, (b) global plane + linear DIAC, (c) global plane + global DIAC (pipeline);"
          " 'paper (c)' = Table 2, m = 5, perpendicular")
    print("  (d) TRUE plane + linear DIAC, (e) TRUE plane + global DIAC: the DIAC stage alone, without the plane's error")
    print("  (b) and (c) use the same certified plane and the same homographies; '(24) l/g' = median of (24) at the "
          "linear omega over (24) at the global one (>= 1 unless the PSD projection or the box intervenes); "
          "'box b,d' = trials whose linear omega lies outside the intrinsics box the global search is confined to")
    print(f"{'noise%':>6} | {'(a)':>8} {'[med]':>8} | {'(b)':>8} {'[med]':>8} | {'(c)':>8} {'[med]':>8} "
          f"{'paper (c)':>9} {'x':>5} | {'a/c':>5} {'b/c':>5} | {'(d)':>8} {'[med]':>8} | {'(e)':>8} {'[med]':>8} "
          f"{'d/e':>5} | {'(24) l/g':>9} {'box b,d':>7} | {'PSD proj a,b,d':>14} {'fail a,b,c,d,e':>14}")
    for sigma in sigmas:
        values = {key: [] for key in "abcde"}
        objective_ratio, projected, outside = [], {"a": 0, "b": 0, "d": 0}, {"b": 0, "d": 0}
        failed = dict.fromkeys("abcde", 0)
        for trial in range(trials):
            scene = grid_scene(m, sigma, seed=trial)
            result = run_pipeline(scene, options)
            if isinstance(result, str):
                for key in failed:
                    failed[key] += 1
                log.warning("fig 7, noise %g, trial %d: %s", sigma, trial, result)
                continue
            values["c"].append(orthogonality_deviation_deg(model_points(result, scene.num_points), scene.grid))
            for key, plane_of, metric in (("b", lambda r: r.affine.plane_at_infinity, result.metric),
                                          ("a", lm_plane, None), ("d", true_plane, None)):
                try:
                    plane = plane_of(result)
                    estimates = diac_estimates(result, plane, options, metric)
                except (AutocalError, np.linalg.LinAlgError) as error:
                    failed[key] += 1
                    failed["e"] += key == "d"
                    log.warning("fig 7 (%s), noise %g, trial %d: %s", key, sigma, trial, error)
                    continue
                values[key].append(metric_orthogonality(result, plane, estimates["linear"][0], scene.grid))
                projected[key] += estimates["linear"][2]
                if key == "b":
                    outside["b"] += estimates["linear"][3]
                    objective_ratio.append(estimates["linear"][1] / estimates["global"][1])
                if key == "d":
                    outside["d"] += estimates["linear"][3]
                    values["e"].append(metric_orthogonality(result, plane, estimates["global"][0], scene.grid))
        mean = {key: nan_mean(v) for key, v in values.items()}
        paper = PAPER_TABLE2.get((sigma, m), (float("nan"),) * 3)[2]
        print(
            f"{sigma:>6g} | {_cell(values['a'])} | {_cell(values['b'])} | {_cell(values['c'])} {paper:>9.2f} "
            f"{ratio(mean['c'], paper):>5.1f} | {ratio(mean['a'], mean['c']):>5.2f} {ratio(mean['b'], mean['c']):>5.2f} | "
            f"{_cell(values['d'])} | {_cell(values['e'])} {ratio(mean['d'], mean['e']):>5.2f} | "
            f"{nan_median(objective_ratio):>9.5f} {outside['b']:>3},{outside['d']:<3} | "
            f"{projected['a']:>4},{projected['b']},{projected['d']:<6} "
            f"{','.join(str(failed[k]) for k in 'abcde'):>14}",
            flush=True,
        )


def fig7_random(sigmas: list[float], trials: int, options: UpgradeOptions) -> None:
    """Linear vs global DIAC on Table 1's random scene, m = 5: Delta f (30), Delta uv (31), normalized units."""
    m = FIG7_VIEWS
    log = logging.getLogger(__name__)
    print(f"\nFig. 7 on Table 1's random scene (m = {m}, {trials} trials): Delta f, Delta uv of the linear and the "
          "global DIAC from the same homographies, mean [median]")
    print("  'true pi' = the TRUE plane at infinity (the DIAC stage alone), 'cert pi' = the pipeline's certified plane; "
          "'l/g' = ratio of the means, linear over global (> 1: the global DIAC is better); 'box t,c' = trials whose "
          "linear omega lies outside the intrinsics box (true, certified plane)")
    header = " | ".join(f"{plane + ' ' + est + ' ' + q:>17}" for plane in ("true pi", "cert pi") for q in ("df", "duv")
                        for est in ("lin", "glob"))
    print(f"{'noise%':>6} | {header} | {'l/g df true':>11} {'cert':>5} | {'l/g duv true':>12} {'cert':>5} | "
          f"{'PSD proj':>8} {'box t,c':>7} {'fail':>4}")
    for sigma in sigmas:
        rows, projected, failures, outside = {}, 0, 0, {"true": 0, "cert": 0}
        for trial in range(trials):
            scene = random_scene(m, sigma, seed=trial)
            result = run_pipeline(scene, options)
            try:
                if isinstance(result, str):
                    raise AutocalError(result)
                for name, plane, metric in (("true", true_plane(result), None),
                                            ("cert", result.affine.plane_at_infinity, result.metric)):
                    estimates = diac_estimates(result, plane, options, metric)
                    projected += estimates["linear"][2]
                    outside[name] += estimates["linear"][3]
                    for est in ("linear", "global"):
                        K = estimates[est][0]
                        rows.setdefault((name, est, "df"), []).append(delta_f(K, scene.K_normalized))
                        rows.setdefault((name, est, "duv"), []).append(delta_uv(K, scene.K_normalized))
            except (AutocalError, np.linalg.LinAlgError) as error:
                failures += 1
                log.warning("fig 7 random, noise %g, trial %d: %s", sigma, trial, error)
        cells = [f"{nan_mean(rows.get((name, est, q), [])):>8.2e} {nan_median(rows.get((name, est, q), [])):>8.2e}"
                 for name in ("true", "cert") for q in ("df", "duv") for est in ("linear", "global")]
        lg = {(name, q): ratio(nan_mean(rows.get((name, "linear", q), [])), nan_mean(rows.get((name, "global", q), [])))
              for name in ("true", "cert") for q in ("df", "duv")}
        print(f"{sigma:>6g} | " + " | ".join(cells) + f" | {lg['true', 'df']:>11.2f} {lg['cert', 'df']:>5.2f} | "
              f"{lg['true', 'duv']:>12.2f} {lg['cert', 'duv']:>5.2f} | {projected:>8} {outside['true']:>3},{outside['cert']:<3} "
              f"{failures:>4}", flush=True)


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
    parser.add_argument("--noise-reference", choices=[*NOISE_REFERENCES, "all"], default="image",
                        help="Tables 1 and 2: what the noise is a percentage of (colmap_autocal.testing.synthetic.noise_scale): "
                        "half the image side, the projections' half extent, the RMS of the image coordinates, or all "
                        "three one after the other")
    parser.add_argument("--max-seconds", type=float, default=60.0, help="time limit of each branch and bound stage")
    args = parser.parse_args()
    logging.basicConfig(level=logging.ERROR)
    if not (args.table1 or args.table2 or args.fig7):
        args.table1 = args.table2 = args.fig7 = True
    sigmas = args.sigmas if args.sigmas is not None else [0.0, 0.1, 0.2, 0.5, 1.0]
    # Tables 1-2 report skew and aspect errors: the paper's general K
    options = UpgradeOptions(bundle_adjust=False, affine_max_seconds=args.max_seconds, metric_max_seconds=args.max_seconds,
                             camera_model="free")
    start = time.perf_counter()
    references = list(NOISE_REFERENCES) if args.noise_reference == "all" else [args.noise_reference]
    for reference in references:
        if args.table1:
            table1(sigmas, args.views, args.trials, options, args.oracle, reference)
        if args.table2:
            table2(sigmas, args.views, args.trials, options, reference)
    if args.fig7:
        fig7([s for s in sigmas if s > 0], args.trials, options)
        fig7_random([s for s in sigmas if s > 0], args.trials, options)
    print(f"\n(total {time.perf_counter() - start:.1f} s wall clock on a shared, loaded 2-core machine)")


if __name__ == "__main__":
    main()
