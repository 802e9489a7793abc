"""Metric stage benchmark: time and nodes vs m, per-node overhead, global vs linear DIAC.

    /tmp/venv/bin/python bench/bench_metric.py [--trials N] [--views 5 10 20 40]

Data: true K (f = 1000/1020 px, 1024x768, principal point off centre, skew 2 px),
random rotations, H_inf^i = s_i K_n R_i K_n^-1 with random scales and signs.  Noise is
applied to the entries of H_inf (relative to each matrix's RMS entry), NOT to image
points: the paper's noise levels are on image coordinates and need the whole pipeline
(projective reconstruction, affine stage), which bench/ of the upgrade wires.  So the
node counts are beside the paper's Table 1 omega* column only as a rough reference.

Sections:
1. growth with m: nodes, seconds, Clarabel seconds, per-node time beside Clarabel's,
   how many nodes needed the SDPs (26) (the others use exact box corners);
2. the relaxation with and without the lifted equality h3^T V h3 = 1 (the paper's (28)),
   and with/without local refinement of the incumbent (the paper's omega* column has none);
3. Fig. 7 analogue at m = 5: errors of the certified global DIAC vs the linear DIAC
   (22)-(23) with PSD projection, across noise;
4. ``ml-floor``: the wrong-intrinsics COLMAP model of issue 4 (synthetic.wrong_intrinsics_model:
   true f = 1000 px, 1024x768, 0.1 % noise = 0.512 px).  (a) The error of the
   maximum-likelihood K (pycolmap BA started from the TRUE scene, f and principal point
   free, tight solver tolerances) against the number of points and views: no method can
   beat it, so "within 0.1 % after --bundle-adjust" is a property of the data's size;
   (b) whether the pipeline's --bundle-adjust reaches that same minimum on every seed.

    /tmp/venv/bin/python bench/bench_metric.py --only ml-floor --trials 20 --ml-views 20 --ml-pipeline-points
    /tmp/venv/bin/python bench/bench_metric.py --only ml-floor --trials 20 --ml-views --ml-pipeline-points 1000
"""

from __future__ import annotations

import argparse
import logging
import statistics
import time

import numpy as np
from scipy.spatial.transform import Rotation

from colmap_autocal.errors import AutocalError
from colmap_autocal.io.model import observations_from_reconstruction
from colmap_autocal.stratified.intrinsics import normalize_intrinsics
from colmap_autocal.stratified.metric import metric_upgrade
from colmap_autocal.stratified.upgrade import UpgradeOptions, upgrade_observations
from colmap_autocal.testing.linear_diac import linear_diac
from colmap_autocal.testing.synthetic import maximum_likelihood_intrinsics, random_scene, wrong_intrinsics_model

IMAGE = (1024, 768)
K_TRUE = np.array([[1000.0, 2.0, 540.0], [0.0, 1020.0, 370.0], [0.0, 0.0, 1.0]])
# Table 1, omega* iterations (mean) at 0.1 % image noise, for m = 5, 10, 20, 40
PAPER_OMEGA_ITERATIONS = {5: 36.3, 10: 44.2, 20: 33.0, 40: 30.1}
MAX_FLOOR_OBSERVATIONS = 60_000  # section 4a: a BA of 120 000 observations takes ~15 s here


def homographies(rng: np.random.Generator, m: int, noise: float, model: str = "entries") -> np.ndarray:
    """``model`` "entries": iid noise on every entry, relative to the RMS entry;
    "plane": the error an affine stage leaves, a plane at infinity off by dp (iid,
    ``noise`` per coordinate, normalized units) shared by all views:
    H_i = K R_i K^-1 - a_i dp^T with a_i = K t_i, t_i ~ N(0, I) (P_i = K [R_i | t_i])."""
    Kn = normalize_intrinsics(K_TRUE, IMAGE)
    rotations = [np.eye(3)] + [Rotation.random(random_state=rng).as_matrix() for _ in range(m - 1)]
    H = np.array([Kn @ R @ np.linalg.inv(Kn) for R in rotations])
    if model == "plane":
        t = rng.standard_normal((m, 3))
        t[0] = 0.0
        H = H - np.einsum("ij,k->ijk", t @ Kn.T, noise * rng.standard_normal(3))
    scales = rng.uniform(0.3, 3.0, m) * rng.choice([-1, 1], m)
    H = scales[:, None, None] * H
    if model == "plane":
        return H
    rms = np.linalg.norm(H, axis=(1, 2)) / 3.0
    return H + noise * rms[:, None, None] * rng.standard_normal(H.shape)


def errors(K: np.ndarray) -> tuple[float, float, float]:
    """Delta f (30), Delta uv (31) in pixels, Delta s (32) in pixels."""
    df = abs(K[0, 0] / K_TRUE[0, 0] - 1) + abs(K[1, 1] / K_TRUE[1, 1] - 1)
    duv = abs(K[0, 2] - K_TRUE[0, 2]) + abs(K[1, 2] - K_TRUE[1, 2])
    return df, duv, abs(K[0, 1] - K_TRUE[0, 1])


def median(values):
    return statistics.median(values) if values else float("nan")


def growth(views: list[int], trials: int, noise: float) -> None:
    print(f"\n1. growth with m (noise {100 * noise:.2g} % on H_inf entries, {trials} trials, medians)")
    print("   nodes = boxes bounded (full box + search after root tightening); a tightening round is 10 conic solves")
    print(f"{'m':>4} {'nodes':>6} {'paper':>6} {'rounds':>6} {'cert':>5} {'s':>7} {'clarabel s':>10} {'overhead':>8} "
          f"{'ms/solve':>8} {'SDP nodes':>9} {'SDP s':>7} {'df':>9}")
    for m in views:
        rows = []
        for trial in range(trials):
            rng = np.random.default_rng(1000 * m + trial)
            rows.append(metric_upgrade(homographies(rng, m, noise), IMAGE, camera_model="free"))
        solves = [2 * r.nodes + 10 * r.tightening_rounds for r in rows]  # upper estimate: SDP skipped at most nodes
        print(
            f"{m:>4} {median([r.nodes for r in rows]):>6.0f} {PAPER_OMEGA_ITERATIONS.get(m, float('nan')):>6.1f} "
            f"{median([r.tightening_rounds for r in rows]):>6.0f} {sum(r.certified for r in rows):>2}/{len(rows):<2} "
            f"{median([r.seconds for r in rows]):>7.3f} {median([r.solver_seconds for r in rows]):>10.3f} "
            f"{median([1 - r.solver_seconds / r.seconds for r in rows]):>8.1%} "
            f"{median([1e3 * r.solver_seconds / n for r, n in zip(rows, solves)]):>8.2f} "
            f"{median([r.sdp_solves for r in rows]):>9.0f} {median([r.sdp_seconds for r in rows]):>7.3f} "
            f"{median([errors(r.K)[0] for r in rows]):>9.2e}"
        )


def variants(m: int, trials: int, noise: float, node_limit: int) -> None:
    print(f"\n2. relaxation variants (m = {m}, noise {100 * noise:.2g} %, {trials} trials, node limit {node_limit})")
    print(f"{'variant':<44} {'nodes':>6} {'rounds':>6} {'certified':>9} {'s':>7} {'ms/node':>8} {'clarabel ms/node':>16}")
    for label, kwargs in (
        ("default: lifted eq., refinement, tightening", {}),
        ("no root tightening", {"tighten": False}),
        ("no tightening, no refinement", {"tighten": False, "refine": False}),
        ("paper's (28), no tightening", {"lifted_equality": False, "tighten": False}),
    ):
        rows = []
        for trial in range(trials):
            rng = np.random.default_rng(2000 + trial)
            rows.append(metric_upgrade(homographies(rng, m, noise), IMAGE, max_nodes=node_limit, camera_model="free", **kwargs))
        print(f"{label:<44} {median([r.nodes for r in rows]):>6.0f} {median([r.tightening_rounds for r in rows]):>6.0f} "
              f"{sum(r.certified for r in rows):>4}/{len(rows):<4} {median([r.seconds for r in rows]):>7.3f} "
              f"{median([1e3 * r.seconds / r.nodes for r in rows]):>8.2f} "
              f"{median([1e3 * r.solver_seconds / r.nodes for r in rows]):>16.2f}")


def linear_vs_global(noises: list[float], trials: int, model: str) -> None:
    unit = "% of the RMS entry" if model == "entries" else "% of the normalized plane coordinates"
    print(f"\n3. global vs linear DIAC, m = 5, noise model '{model}' ({unit}), {trials} trials, means "
          "(Fig. 7 plots orthogonality; this prints calibration errors)")
    print(f"{'noise %':>7} | {'global df':>9} {'duv px':>7} | {'linear df':>9} {'duv px':>7} {'PSD proj':>8} | "
          f"{'ratio df lin/glob':>17} {'rejected':>8}")
    for noise in noises:
        glob, lin, projected, rejected = [], [], 0, 0
        for trial in range(trials):
            rng = np.random.default_rng(3000 + trial)
            H = homographies(rng, 5, noise, model)
            linear = linear_diac(H, IMAGE)
            projected += linear.psd_projected
            try:
                result = metric_upgrade(H, IMAGE, camera_model="free")
            except AutocalError:
                rejected += 1
                continue
            glob.append(errors(result.K))
            lin.append(errors(linear.K))
        g, li = np.mean(glob, axis=0), np.mean(lin, axis=0)
        print(f"{100 * noise:>7.2g} | {g[0]:>9.2e} {g[1]:>7.2f} | {li[0]:>9.2e} {li[1]:>7.2f} {projected:>4}/{trials:<3} | "
              f"{li[0] / g[0]:>17.2f} {rejected:>8}")


def focal_and_pp_errors(K: np.ndarray, K_true: np.ndarray) -> tuple[float, float]:
    """max(|fx/fx0 - 1|, |fy/fy0 - 1|) and the principal point distance in pixels."""
    df = max(abs(K[0, 0] / K_true[0, 0] - 1), abs(K[1, 1] / K_true[1, 1] - 1))
    return df, float(np.hypot(K[0, 2] - K_true[0, 2], K[1, 2] - K_true[1, 2]))


def ml_floor(trials: int, views: list[int], points: list[int], pipeline_points: list[int], noise: float = 0.1) -> None:
    """Section 4 (see the module docstring); sizes above MAX_FLOOR_OBSERVATIONS observations are skipped."""
    K_true = np.array([[1000.0, 0.0, 512.0], [0.0, 1000.0, 384.0], [0.0, 0.0, 1.0]])
    if views and points:
        ml_floor_table(trials, views, points, K_true, noise)
    if pipeline_points:
        ml_reached(trials, pipeline_points, noise)


def ml_floor_table(trials: int, views: list[int], points: list[int], K_true: np.ndarray, noise: float) -> None:
    print(f"\n4a. ML floor: error of the maximum-likelihood K (BA from the true scene), {noise} % noise, seeds 0..{trials - 1}")
    print("    df = max(|fx/f0 - 1|, |fy/f0 - 1|); 'P>0.1%' = share of seeds whose ML df exceeds 0.1 %")
    print(f"{'m':>4} {'n':>5} {'obs':>6} | {'df mean':>8} {'median':>8} {'max':>8} {'P>0.1%':>6} {'worst seed':>10} | "
          f"{'pp mean px':>10} {'max':>6}")
    for m in views:
        for n in points:
            if m * n > MAX_FLOOR_OBSERVATIONS:
                continue
            df, dpp = [], []
            for seed in range(trials):
                scene = random_scene(m, noise, seed, num_points=n, image_size=(1024, 768), K=K_true)
                a, b = focal_and_pp_errors(maximum_likelihood_intrinsics(scene.reconstruction)[0], K_true)
                df.append(a)
                dpp.append(b)
            df, dpp = np.array(df), np.array(dpp)
            print(f"{m:>4} {n:>5} {m * n:>6} | {df.mean():>8.2e} {np.median(df):>8.2e} {df.max():>8.2e} "
                  f"{np.mean(df > 1e-3):>6.2f} {int(np.argmax(df)):>10} | {dpp.mean():>10.2f} {dpp.max():>6.2f}", flush=True)


def ml_reached(trials: int, pipeline_points: list[int], noise: float, m: int = 20) -> None:
    print(f"\n4b. the pipeline's --bundle-adjust against the ML minimum, wrong-intrinsics model (f 600 px, pp +80 px), "
          f"m = {m}, seeds 0..{trials - 1}")
    print("    'cert' = certified K before BA; |K-K_ml| = largest entry difference, px; drms = our RMS - ML RMS, px;")
    print("    'cert ok' = seeds with df < 0.5 % and pp < 5 px before BA, 'BA ok' = seeds with df < 0.1 % after it, "
          "'reached' = seeds where BA reached the ML minimum (|K-K_ml| < 0.01 px, |drms| < 1e-6 px)")
    print(f"{'n':>5} | {'cert df max':>11} {'cert pp max':>11} {'cert ok':>7} | {'BA df max':>9} {'ML df max':>9} "
          f"{'BA ok':>5} | {'|K-K_ml| max':>12} {'drms max':>9} | {'reached':>7}")
    options = UpgradeOptions(bundle_adjust=True, affine_max_seconds=10.0, metric_max_seconds=1.5, camera_model="free")
    for n in pipeline_points:
        cert, ours, ml, gaps, drms = [], [], [], [], []
        for seed in range(trials):
            model, scene = wrong_intrinsics_model(m, noise, seed=seed, num_points=n)
            result = upgrade_observations(observations_from_reconstruction(model), options)
            K_ml, rms_ml = maximum_likelihood_intrinsics(scene.reconstruction)
            cert.append(focal_and_pp_errors(result.K_certified, scene.K))
            ours.append(focal_and_pp_errors(result.K, scene.K))
            ml.append(focal_and_pp_errors(K_ml, scene.K))
            gaps.append(float(np.max(np.abs(result.K - K_ml))))
            drms.append(result.bundle_adjustment.rms_after - rms_ml)
        reached = sum(g < 0.01 and abs(d) < 1e-6 for g, d in zip(gaps, drms))
        cert_ok = sum(c[0] < 5e-3 and c[1] < 5.0 for c in cert)
        print(f"{n:>5} | {max(c[0] for c in cert):>11.2e} {max(c[1] for c in cert):>11.2f} {cert_ok:>4}/{trials:<2} | "
              f"{max(o[0] for o in ours):>9.2e} {max(o[0] for o in ml):>9.2e} {sum(o[0] < 1e-3 for o in ours):>2}/{trials:<2} "
              f"| {max(gaps):>12.2e} "
              f"{max(drms, key=abs):>9.1e} | {reached:>3}/{trials:<3}", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--trials", type=int, default=5)
    parser.add_argument("--views", type=int, nargs="+", default=[5, 10, 20, 30, 40])
    parser.add_argument("--noise", type=float, default=1e-3, help="relative noise on H_inf entries for 1. and 2.")
    sections = ["growth", "variants", "linear", "ml-floor"]
    parser.add_argument("--skip", nargs="*", default=[], choices=sections)
    parser.add_argument("--only", nargs="*", default=None, choices=sections)
    parser.add_argument("--ml-views", type=int, nargs="*", default=[10, 20, 40], help="4a")
    parser.add_argument("--ml-points", type=int, nargs="*", default=[100, 300, 1000, 3000], help="4a")
    parser.add_argument("--ml-pipeline-points", type=int, nargs="*", default=[100, 1000], help="4b (m = 20)")
    args = parser.parse_args()
    if args.only is not None:
        args.skip = [s for s in sections if s not in args.only]
    logging.basicConfig(level=logging.ERROR)
    start = time.perf_counter()
    if "growth" not in args.skip:
        growth(args.views, args.trials, args.noise)
    if "variants" not in args.skip:
        variants(10, args.trials, args.noise, node_limit=2000)
    if "linear" not in args.skip:
        for model in ("entries", "plane"):
            linear_vs_global([1e-3, 2e-3, 5e-3, 1e-2], max(args.trials, 10), model)
    if "ml-floor" not in args.skip:
        ml_floor(args.trials, args.ml_views, args.ml_points, args.ml_pipeline_points)
    print(f"\n(total {time.perf_counter() - start:.1f} s; timings are wall clock on a shared, loaded 2-core machine)")


if __name__ == "__main__":
    main()
