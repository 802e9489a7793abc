"""Projective stage benchmark: projective BA time and accuracy, chirality boxes, vs m.

    python bench/bench_projective.py                           # 10 seeds, random + grid, 0/0.1/1 %
    python bench/bench_projective.py --seeds 50 --scenes random --noise 1.0   # one 50-seed sweep
    python bench/bench_projective.py --blas-threads 1          # BLAS single-threaded (shared machine)

Each trial: a seeded scene (Table 1 random scene or Table 2 grids), its COLMAP-like
model given a wrong K (focal x1.3, principal point moved by (40, -30) px) as the
start, projective BA, then the quasi-affine frames. The true plane at infinity in
the reconstruction's frame is H^-T (0,0,0,1) with H fitted to the true points;
"inside" counts the trials whose true plane lies in the chirality polytope (and
box) of the delta that contains it, for three constraint sets: all points, camera
centres alone (the paper's choice for noisy data, Nister 2004), centres + the 10
most stably tracked points. Widths are those of that frame's box (centred frame,
RMS distance of the constraint points sqrt 3). RMS/floor compares the BA's RMS
with sigma sqrt(1 - dof / #residuals), the optimum's expected value.
"""

from __future__ import annotations

import argparse
import os
import sys


def parse() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--views", type=int, nargs="+", default=[5, 10, 20, 40])
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--noise", type=float, nargs="+", default=[0.0, 0.1, 1.0], help="percent")
    parser.add_argument("--scenes", nargs="+", choices=["random", "grid"], default=["random", "grid"])
    parser.add_argument("--blas-threads", type=int, default=None, help="set before numpy is imported")
    return parser.parse_args()


args = parse()
if args.blas_threads is not None:
    for name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[name] = str(args.blas_threads)

import dataclasses  # noqa: E402
import logging  # noqa: E402
import statistics  # noqa: E402

import numpy as np  # noqa: E402

from colmap_autocal.errors import AutocalError  # noqa: E402
from colmap_autocal.projective.chirality import quasi_affine_frames  # noqa: E402
from colmap_autocal.projective.reconstruction import point_homography, projective_reconstruction  # noqa: E402
from colmap_autocal.testing.synthetic import grid_scene, random_scene  # noqa: E402

GENERATORS = {"random": random_scene, "grid": grid_scene}
SUBSETS = {"all": "all", "centres": None, "c+10": 10}


def wrong_start(scene):
    K = scene.observations.K.copy()
    K[:, 0, 0] *= 1.3
    K[:, 1, 1] *= 1.3
    K[:, 0, 2] += 40.0
    K[:, 1, 2] -= 30.0
    return dataclasses.replace(scene.observations, K=K)


def trial(generator, m: int, noise: float, seed: int) -> dict:
    scene = generator(m, noise, seed)
    observations = wrong_start(scene)
    rec = projective_reconstruction(observations)
    X_true = np.hstack([scene.points, np.ones((scene.num_points, 1))])
    pi = np.linalg.solve(point_homography(X_true, rec.points).T, [0.0, 0.0, 0.0, 1.0])
    dof = 11 * m + 3 * scene.num_points - 15
    floor = scene.noise_normalized * np.sqrt(1.0 - dof / (2.0 * len(observations.obs_image)))
    out = {
        "ba_seconds": rec.ba_seconds,
        "iterations": rec.ba_iterations,
        "rms_px": rec.rms_pixels,
        "input_rms_px": rec.input_rms_pixels,
        "rms_over_noise": rec.rms_normalized / scene.noise_normalized if noise > 0 else np.nan,
        "rms_over_floor": rec.rms_normalized / floor if noise > 0 else np.nan,
    }
    for name, subset in SUBSETS.items():
        try:
            frames = quasi_affine_frames(rec, point_subset=subset)
        except AutocalError:
            out[f"inside_{name}"], out[f"widths_{name}"] = False, np.full(3, np.inf)
            continue
        holding = [f for f in frames if f.contains(f.plane_in_frame(pi))]
        out[f"inside_{name}"] = len(holding) == 1
        frame = holding[0] if holding else frames[0]
        out[f"widths_{name}"] = frame.box_upper - frame.box_lower
        if name == "all":
            out["both_feasible"] = len(frames) == 2
    return out


def median(values) -> float:
    values = [v for v in values if np.isfinite(v)]
    return statistics.median(values) if values else float("nan")


def main() -> int:
    logging.basicConfig(level=logging.WARNING)
    print(f"projective stage, {args.seeds} seeds per row, median over seeds; BLAS threads: "
          f"{os.environ.get('OPENBLAS_NUM_THREADS', 'default')} (2-core machine shared with others: times are noisy)")
    header = (f"{'scene':6s} {'noise%':>6s} {'m':>3s} {'BA s':>6s} {'iters':>5s} {'in px':>6s} {'RMS px':>8s} "
              f"{'RMS/sig':>7s} {'RMS/flr':>7s} {'both d':>6s} "
              + " ".join(f"{'in ' + n:>8s}" for n in SUBSETS)
              + f" {'widths all (v1 v2 v3)':>22s} {'max w cent':>10s} {'max w c+10':>10s}")
    timing = {}
    for scene_name in args.scenes:
        print()
        print(header)
        for noise in args.noise:
            for m in args.views:
                rows = [trial(GENERATORS[scene_name], m, noise, seed) for seed in range(args.seeds)]
                widths = np.array([r["widths_all"] for r in rows])
                line = (
                    f"{scene_name:6s} {noise:6.2f} {m:3d} {median(r['ba_seconds'] for r in rows):6.3f} "
                    f"{median(r['iterations'] for r in rows):5.0f} {median(r['input_rms_px'] for r in rows):6.1f} "
                    f"{median(r['rms_px'] for r in rows):8.3g} {median(r['rms_over_noise'] for r in rows):7.3f} "
                    f"{median(r['rms_over_floor'] for r in rows):7.3f} "
                    f"{sum(r.get('both_feasible', False) for r in rows):3d}/{len(rows):<2d} "
                    + " ".join(f"{sum(r[f'inside_{n}'] for r in rows):5d}/{len(rows):<2d}" for n in SUBSETS)
                    + "  " + " ".join(f"{w:6.3f}" for w in np.median(widths, axis=0))
                    + f"     {median(max(r['widths_centres']) for r in rows):9.3f}"
                    + f"  {median(max(r['widths_c+10']) for r in rows):9.3f}"
                )
                print(line, flush=True)
                timing.setdefault((scene_name, noise), {})[m] = median(r["ba_seconds"] for r in rows)
    print()
    print("growth of the projective BA time with m (median seconds, ratio to the smallest m; "
          "random: 100 points, grid: 75):")
    for (scene_name, noise), by_m in timing.items():
        base = by_m[min(by_m)]
        print(f"  {scene_name:6s} {noise:5.2f}%  " + "  ".join(
            f"m={m}: {t:.3f} s (x{t / base:.1f})" for m, t in sorted(by_m.items())))
    if 40 in args.views:
        worst = max(by_m.get(40, 0.0) for by_m in timing.values())
        print(f"target: 40 views x 100 points under 2 s -> worst median over the rows {worst:.3f} s: "
              f"{'met' if worst < 2.0 else 'NOT met'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
