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
   (22)-(23) with PSD projection, across noise.
"""

from __future__ import annotations

import argparse
import logging
import statistics
import time

import numpy as np
from scipy.spatial.transform import Rotation

from colmap_autocal.errors import AutocalError
from colmap_autocal.stratified.intrinsics import normalize_intrinsics
from colmap_autocal.stratified.linear_diac import linear_diac
from colmap_autocal.stratified.metric import metric_upgrade

IMAGE = (1024, 768)
K_TRUE = np.array([[1000.0, 2.0, 540.0], [0.0, 1020.0, 370.0], [0.0, 0.0, 1.0]])
# Table 1, omega* iterations (mean) at 0.1 % image noise, for m = 5, 10, 20, 40
PAPER_OMEGA_ITERATIONS = {5: 36.3, 10: 44.2, 20: 33.0, 40: 30.1}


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
            rows.append(metric_upgrade(homographies(rng, m, noise), IMAGE))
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
            rows.append(metric_upgrade(homographies(rng, m, noise), IMAGE, max_nodes=node_limit, **kwargs))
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
                result = metric_upgrade(H, IMAGE)
            except AutocalError:
                rejected += 1
                continue
            glob.append(errors(result.K))
            lin.append(errors(linear.K))
        g, li = np.mean(glob, axis=0), np.mean(lin, axis=0)
        print(f"{100 * noise:>7.2g} | {g[0]:>9.2e} {g[1]:>7.2f} | {li[0]:>9.2e} {li[1]:>7.2f} {projected:>4}/{trials:<3} | "
              f"{li[0] / g[0]:>17.2f} {rejected:>8}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--trials", type=int, default=5)
    parser.add_argument("--views", type=int, nargs="+", default=[5, 10, 20, 30, 40])
    parser.add_argument("--noise", type=float, default=1e-3, help="relative noise on H_inf entries for 1. and 2.")
    parser.add_argument("--skip", nargs="*", default=[], choices=["growth", "variants", "linear"])
    args = parser.parse_args()
    logging.basicConfig(level=logging.ERROR)
    start = time.perf_counter()
    if "growth" not in args.skip:
        growth(args.views, args.trials, args.noise)
    if "variants" not in args.skip:
        variants(10, args.trials, args.noise, node_limit=2000)
    if "linear" not in args.skip:
        for model in ("entries", "plane"):
            linear_vs_global([1e-3, 2e-3, 5e-3, 1e-2], max(args.trials, 10), model)
    print(f"\n(total {time.perf_counter() - start:.1f} s; timings are wall clock on a shared, loaded 2-core machine)")


if __name__ == "__main__":
    main()
