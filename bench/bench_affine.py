"""Affine stage benchmark: Table 1 (Delta p, iterations pi_inf(1), pi_inf(2)), Fig. 6, timing.

    python bench/bench_affine.py --trials 50                 # the paper's protocol (slow)
    python bench/bench_affine.py --trials 3 --views 5 10 20  # a reduced run
    python bench/bench_affine.py --fig6 --trials 5
    python bench/bench_affine.py --timing --trials 10
    python bench/bench_affine.py --scaling-study --trials 10 --views 5 10 20 --sigmas 0.1

Each trial: a seeded random scene (100 points in a cube of side 20, cameras at ~40,
image noise sigma % of the half image size), projective bundle adjustment of the
noisy observations, chirality frames, then the branch and bound at epsilon = 1e-7
(absolute on (13), unit-norm cameras).  Delta p (29) is measured in the scene's own
projective frame (where the true plane is the random (p, 1) of the protocol): the
estimated reconstruction is aligned to it by the 4x4 homography fitted to the points.
The error of an estimated plane there is p_est - p = K_n^-T delta, with (delta, 1) the
estimate in the metric frame: it does not depend on p, so the relative Delta p scales as
1 / |p|.  The protocol keeps H quasi-affine, which forces |p| <= 1 / (scene extent),
about 3e-3 here; the paper does not state its plane's scale, but a relative error as
small as its Delta f needs a larger p.  "|dp| abs" = ||p_est - p|| (K_n = I) is the
scale-free error: Delta p for a plane with entries of order one.
"Iterations" are branchings, (nodes - 1) / 2, as in the paper; "solves" counts every
conic solve, bounds tightening included (a node costs 1 solve without it).

--scaling-study: the weights of the views in (13) (``view_scaling`` of affine_upgrade,
see the module docstring of colmap_autocal.stratified.affine).  Per scaling, the
certified plane, then the certified global DIAC from it (the metric stage of the
pipeline); Delta f, Delta uv, Delta s of that K, beside the same metric stage run from
the TRUE plane at infinity (the affine stage's floor).  Measured on this machine
(loaded; sigma 0.1 %, 10 seeds, image-relative noise), mean Delta f [Delta uv]:

      m   unit                 determinant (default)   true plane
      5   1.63e-2 [1.52e-2]    1.70e-2 [1.55e-2]       5.38e-3 [4.77e-3]
     10   4.47e-3 [6.70e-3]    3.68e-3 [5.14e-3]       2.06e-3 [2.76e-3]
     20   3.10e-3 [2.68e-3]    2.99e-3 [2.45e-3]       1.85e-3 [2.60e-3]

affine nodes unchanged (m = 5: 19.8 vs 19.4, m = 10: 5.2 vs 5.6, m = 20: 3.0 vs 3.0), all
certified.  The scaling is not what the affine stage loses over the true plane (3.2x
at m = 5, 1.8x at m = 10, 1.6x at m = 20 in Delta f): per-view weights of (13) move
Delta f by 20 % at most (a noise-variance weighting by 1 / (3 - alpha_i) at the
estimate, from the first-order noise of alpha - beta ~ (1 - cos theta_i), did no
better in a local study); the rest is the modulus objective's own statistical
inefficiency against the reprojection error.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from colmap_autocal.projective.chirality import input_frame_delta, quasi_affine_frames
from colmap_autocal.projective.reconstruction import projective_reconstruction
from colmap_autocal.stratified.affine import RELAXATIONS, affine_upgrade
from colmap_autocal.stratified.intrinsics import IntrinsicsBounds
from colmap_autocal.stratified.metric import metric_upgrade
from colmap_autocal.stratified.metric_model import infinite_homographies
from colmap_autocal.stratified.modulus import VIEW_SCALINGS
from colmap_autocal.testing.baselines import lm_affine_upgrade
from colmap_autocal.testing.metrics import delta_f, delta_p, delta_s, delta_uv, parallelism_deviation_deg
from colmap_autocal.testing.synthetic import grid_scene, random_scene

# Table 1 of the paper: (sigma %, m) -> (Delta p, pi_inf(1) mean, std, pi_inf(2) mean, std)
PAPER_TABLE1 = {
    (0.0, 5): (3.65e-5, 31.1, 16.2, 11.02, 7.96), (0.0, 10): (2.51e-6, 18.7, 11.8, 4.19, 2.26),
    (0.0, 20): (1.28e-6, 21.4, 12.5, 1.62, 0.81), (0.0, 40): (9.08e-7, 23.8, 10.8, 1.14, 0.45),
    (0.1, 5): (4.76e-4, 27.3, 15.1, 9.93, 6.41), (0.1, 10): (3.44e-4, 17.2, 9.0, 3.49, 2.33),
    (0.1, 20): (2.75e-4, 16.1, 8.7, 2.35, 1.94), (0.1, 40): (2.55e-4, 23.2, 11.6, 7.95, 5.79),
    (0.5, 5): (3.29e-3, 63.2, 26.7, 11.58, 8.18), (0.5, 10): (1.66e-3, 29.8, 12.7, 6.23, 4.75),
    (0.5, 20): (1.41e-3, 22.3, 11.9, 8.23, 5.35), (0.5, 40): (1.25e-3, 46.6, 19.0, 20.60, 7.23),
    (1.0, 5): (4.68e-3, 74.1, 28.1, 9.86, 8.42), (1.0, 10): (3.15e-3, 36.4, 14.2, 9.23, 7.17),
    (1.0, 20): (2.86e-3, 31.0, 12.8, 15.75, 7.30), (1.0, 40): (2.79e-3, 56.4, 19.8, 23.56, 8.34),
}
# Table 2, affine parallelism deviation (degrees) at m = 20: the global method's Fig. 6 curve.
PAPER_PARALLEL_M20 = {0.0: 5.22e-7, 0.1: 0.19, 0.2: 0.36, 0.5: 0.89, 1.0: 1.83}


def align_homography(X_from: np.ndarray, X_to: np.ndarray) -> np.ndarray:
    """G (4, 4) with X_to ~ G X_from (homogeneous points, up to scale), linear least squares.

    Each point gives (I - x x^T) G X = 0 for the unit x = X_to: 16 unknowns, SVD.
    """
    x = X_to / np.linalg.norm(X_to, axis=1, keepdims=True)
    rows = []
    for xt, X in zip(x, X_from / np.linalg.norm(X_from, axis=1, keepdims=True)):
        projector = np.eye(4) - np.outer(xt, xt)
        rows.append(np.kron(projector, X[None, :]))  # vec(G) row-major
    _, _, Vt = np.linalg.svd(np.vstack(rows))
    return Vt[-1].reshape(4, 4)


def plane_in_scene_frame(reconstruction, scene, plane: np.ndarray) -> np.ndarray:
    G = align_homography(scene.projective_points, reconstruction.points)  # X_rec ~ G X_scene
    pi = G.T @ plane
    return pi / pi[3]


def run_trial(m: int, sigma: float, seed: int, refine: bool, max_seconds: float, tighten: bool = True,
              relaxation: str = "residual"):
    scene = random_scene(m, sigma, seed)
    reconstruction = projective_reconstruction(scene.observations)
    frames = quasi_affine_frames(reconstruction)
    result = affine_upgrade(reconstruction, frames, refine=refine, tighten=tighten, max_seconds=max_seconds,
                            relaxation=relaxation)
    plane = plane_in_scene_frame(reconstruction, scene, result.plane_at_infinity)
    error = delta_p(plane, scene.plane_at_infinity)
    return result, error, float(np.linalg.norm(plane[:3] - scene.plane_at_infinity[:3]))


def mean_std(values):
    return (statistics.fmean(values), statistics.pstdev(values)) if values else (float("nan"), float("nan"))


def table1(args) -> list:
    print("Table 1 (affine columns): ours beside the paper's; epsilon = %.0e absolute on (13); relaxation %s"
          % (args.epsilon, args.relaxation))
    print(f"{'sigma%':>6} {'m':>3} | {'dp ours':>9} {'|dp| abs':>9} {'paper':>9} | {'pi(1) iter ours':>17} {'paper':>13} | "
          f"{'pi(2) iter ours':>17} {'paper':>13} | cert  s/trial(pi2) solves(pi2) | objective")
    timings = []
    for sigma in args.sigmas:
        for m in args.views:
            errors, absolute, it1, it2, certified, seconds, objective, solves = [], [], [], [], 0, [], [], []
            for seed in range(args.trials):
                r1, _, _ = run_trial(m, sigma, seed, False, args.max_seconds, not args.no_tighten, args.relaxation)
                r2, e2, a2 = run_trial(m, sigma, seed, True, args.max_seconds, not args.no_tighten, args.relaxation)
                errors.append(e2)
                absolute.append(a2)
                it1.append(r1.iterations)
                it2.append(r2.iterations)
                certified += int(r1.certified) + int(r2.certified)
                seconds.append(r2.seconds)
                solves.append(r2.conic_solves)
                objective.append(r2.upper_bound)
                timings.append((m, r2))
            paper = PAPER_TABLE1.get((sigma, m))
            p = paper if paper else (float("nan"),) * 5
            (m1, s1), (m2, s2) = mean_std(it1), mean_std(it2)
            print(f"{sigma:6.1f} {m:3d} | {statistics.fmean(errors):9.2e} {statistics.fmean(absolute):9.2e} {p[0]:9.2e} | "
                  f"{m1:8.1f} +- {s1:5.1f} {p[1]:6.1f}+-{p[2]:5.1f} | {m2:8.1f} +- {s2:5.1f} {p[3]:6.2f}+-{p[4]:5.2f} | "
                  f"{certified:2d}/{2 * args.trials:<2d} {statistics.median(seconds):8.2f} {statistics.fmean(solves):8.1f} | "
                  f"{statistics.fmean(objective):.2e}", flush=True)
    return timings


def timing_report(timings) -> None:
    if not timings:
        return
    print("\nTiming (pi_inf(2) runs): wall time per node beside Clarabel's own time per node and per solve")
    for m in sorted({m for m, _ in timings}):
        runs = [r for mm, r in timings if mm == m]
        per_node = [r.seconds / r.nodes for r in runs]
        solver = [r.solver_seconds / r.nodes for r in runs]
        per_solve = [r.solver_seconds / max(r.conic_solves, 1) for r in runs]
        print(f"  m = {m:2d}: {1e3 * statistics.median(per_node):6.2f} ms/node, Clarabel "
              f"{1e3 * statistics.median(solver):6.2f} ms/node, {1e3 * statistics.median(per_solve):5.2f} ms/solve "
              f"(overhead {statistics.median(per_node) / statistics.median(solver) - 1:4.2f}x), "
              f"affine stage median {statistics.median([r.seconds for r in runs]):.2f} s over {len(runs)} runs")


def fig6(args) -> None:
    print("\nFig. 6: parallelism deviation (deg) after the affine upgrade, grid scene, m = 20")
    print(f"{'sigma%':>6} | {'global':>8} {'LM best':>8} {'LM feas.':>8} | {'paper global (Tab. 2)':>22} | "
          f"{'LM restarts outside chirality':>30}")
    for sigma in args.fig6_sigmas:
        ours, lm_best, lm_feasible, outside = [], [], [], 0
        for seed in range(args.trials):
            scene = grid_scene(20, sigma, seed)
            reconstruction = projective_reconstruction(scene.observations)
            frames = quasi_affine_frames(reconstruction)
            result = affine_upgrade(reconstruction, frames, max_seconds=args.max_seconds)
            lm = lm_affine_upgrade(reconstruction, frames, restarts=50, seed=seed)

            def deviation(plane):
                X = reconstruction.points
                affine = np.hstack([X[:, :3], (X @ plane)[:, None]])
                return parallelism_deviation_deg(affine, scene.grid)

            ours.append(deviation(result.plane_at_infinity))
            lm_best.append(deviation(lm.plane_at_infinity))
            if lm.feasible_plane is not None:
                lm_feasible.append(deviation(lm.feasible_plane))
            outside += int(not lm.chirality_feasible)
        paper = PAPER_PARALLEL_M20.get(sigma, float("nan"))
        lm_f = statistics.fmean(lm_feasible) if lm_feasible else float("nan")
        print(f"{sigma:6.2f} | {statistics.fmean(ours):8.3f} {statistics.fmean(lm_best):8.3f} {lm_f:8.3f} | "
              f"{paper:22.3g} | {outside:3d}/{args.trials}", flush=True)


def scaling_study(args) -> None:
    print("\nView scaling of (13): certified plane -> certified DIAC, mean Delta f [median] Delta uv Delta s; "
          "affine nodes, seconds; 'true pi' = the DIAC from the true plane")
    print(f"{'sigma%':>6} {'m':>3} | {'scaling':>11} | {'df':>8} {'[med]':>8} {'duv':>8} {'ds':>8} | {'nodes':>5} "
          f"{'s':>5} {'cert':>5} | {'df true pi':>10} {'duv':>8}")
    for sigma in args.sigmas:
        for m in args.views:
            rows = {scaling: [] for scaling in VIEW_SCALINGS}
            oracle = []
            for seed in range(args.trials):
                scene = random_scene(m, sigma, seed)
                reconstruction = projective_reconstruction(scene.observations)
                frames = quasi_affine_frames(reconstruction, delta=input_frame_delta(reconstruction))

                def errors(plane):
                    p = plane[:3] / plane[3]
                    H = infinite_homographies(reconstruction.cameras, p)
                    K = metric_upgrade(H, scene.image_size, IntrinsicsBounds(), max_seconds=args.max_seconds,
                                     camera_model="free").K_normalized
                    return delta_f(K, scene.K_normalized), delta_uv(K, scene.K_normalized), delta_s(K, scene.K_normalized)

                for scaling in VIEW_SCALINGS:
                    result = affine_upgrade(reconstruction, frames, view_scaling=scaling, max_seconds=args.max_seconds)
                    rows[scaling].append((*errors(result.plane_at_infinity), result.nodes, result.seconds,
                                          result.certified))
                oracle.append(errors(np.linalg.solve(reconstruction.from_input.T, np.array([0.0, 0.0, 0.0, 1.0]))))
            truth = np.mean(oracle, axis=0)
            for scaling, values in rows.items():
                v = np.array(values, dtype=float)
                print(f"{sigma:6.1f} {m:3d} | {scaling:>11} | {v[:, 0].mean():8.2e} {np.median(v[:, 0]):8.2e} "
                      f"{v[:, 1].mean():8.2e} {v[:, 2].mean():8.2e} | {v[:, 3].mean():5.1f} {np.median(v[:, 4]):5.2f} "
                      f"{int(v[:, 5].sum()):>2}/{len(v):<2} | {truth[0]:10.2e} {truth[1]:8.2e}", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--trials", type=int, default=50)
    parser.add_argument("--sigmas", type=float, nargs="+", default=[0.0, 0.1, 0.5, 1.0])
    parser.add_argument("--views", type=int, nargs="+", default=[5, 10, 20, 40])
    parser.add_argument("--epsilon", type=float, default=1e-7)
    parser.add_argument("--max-seconds", type=float, default=120.0)
    parser.add_argument("--fig6", action="store_true", help="run Fig. 6 instead of Table 1")
    parser.add_argument("--fig6-sigmas", type=float, nargs="+", default=[0.1, 0.2, 0.5, 1.0])
    parser.add_argument("--timing", action="store_true", help="only the m = 20 timing (sigma 0.1 %%)")
    parser.add_argument("--no-tighten", action="store_true", help="no bounds tightening (the plain search)")
    parser.add_argument("--relaxation", choices=RELAXATIONS, default="residual",
                        help="the nodes' relaxation: each residual as a whole (default) or the paper's (21)")
    parser.add_argument("--scaling-study", action="store_true",
                        help="compare the view scalings of (13) through the certified DIAC (Delta f, Delta uv, Delta s)")
    args = parser.parse_args()
    start = time.perf_counter()
    if args.scaling_study:
        scaling_study(args)
    elif args.fig6:
        fig6(args)
    elif args.timing:
        args.sigmas, args.views = [0.1], [20]
        timing_report(table1(args))
    else:
        timing_report(table1(args))
    print(f"\n(total {time.perf_counter() - start:.0f} s; timings are noisy on a shared machine)")


if __name__ == "__main__":
    main()
