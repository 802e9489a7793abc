"""Which ranges of K are honest: the search's (24) sublevel box against the tracks' 99 % ranges.

Scenes (colmap_autocal/testing/weak_scenes.py, truth fx = fy = 500, cx = 320, cy = 240):
15 px noise (10 views), 3 views, 10 points (0.5 px noise) and orbits tilted +-0.15 rad
(0.5 px), seeds as given.  For each, the upgrade runs without bundle adjustment, then:

* search: the DIAC box that root bound tightening (DiacRelaxation.tighten) proves to hold
  every DIAC whose (24) is below f* (1 + q / (N - q) F_{q, N - q}(0.99)) (q = 5 entries,
  N = 8 (m - 1) residuals: the likelihood-ratio region of (24) read as least squares),
  mapped to K by interval arithmetic;
* tracks: the upgrade's own ``intrinsics_ranges`` (stratified/ranges.py: the bundle
  adjustment's covariance, 99 % joint).

Printed per scene: the certified K, both sets of ranges, whether each holds the truth
(all four intrinsics), whether the tracks' ranges are weak, and the result checks.

    python bench/bench_ranges.py                # 13 scenes (seeds 1-3, 0-2, 0-2, 0-3)
    python bench/bench_ranges.py --seeds 0 1    # every kind on these seeds
    python bench/bench_ranges.py --camera-model free   # the free K (default: auto, square pixels unless rejected)
"""

from __future__ import annotations

import argparse
import logging
import math
import time

import numpy as np
import scipy.stats

from colmap_autocal.checks import upgrade_checks
from colmap_autocal.projective.normalization import image_normalization
from colmap_autocal.stratified import intrinsics as K_box
from colmap_autocal.stratified.camera_model import CAMERA_MODELS
from colmap_autocal.stratified.diac_relaxation import DiacRelaxation
from colmap_autocal.stratified.metric import normalize_homographies
from colmap_autocal.stratified.metric_model import infinite_homographies
from colmap_autocal.stratified.upgrade import UpgradeOptions, upgrade_observations
from colmap_autocal.testing.weak_scenes import near_orbit, pycolmap_scene, true_K

KINDS = {
    "noise15": (lambda seed: pycolmap_scene(15.0, seed), (1, 2, 3)),
    "3views": (lambda seed: pycolmap_scene(0.5, seed, views=3), (0, 1, 2)),
    "10points": (lambda seed: pycolmap_scene(0.5, seed, points=10), (0, 1, 2)),
    "orbit": (lambda seed: near_orbit(seed=seed, tilt=0.15, noise_px=0.5)[0], (0, 1, 2, 3)),
}
LEVEL = 0.99
MAX_ROUNDS = 40


def search_ranges(result, level: float = LEVEL) -> np.ndarray:
    """(4, 2) pixel ranges of fx, fy, cx, cy of the DIACs whose (24) is in the likelihood-ratio region."""
    size = result.image_size
    p = result.affine.plane_at_infinity[:3] / result.affine.plane_at_infinity[3]
    H = normalize_homographies(infinite_homographies(result.projective.cameras, p))
    bounds = result.options.bounds
    lower, upper = K_box.diac_box(bounds, size)
    p_lower, p_upper = K_box.parameter_box(bounds, size)
    relaxation = DiacRelaxation(H, K_box.diac_min_eigenvalue(bounds, size))
    n, q = 8 * (len(H) - 1), 5
    cap = result.metric.upper_bound * (1 + q / (n - q) * scipy.stats.f.ppf(level, q, n - q))
    for _ in range(MAX_ROUNDS):
        new_lower, new_upper, _ = relaxation.tighten(lower, upper, cap)
        new_lower, new_upper = K_box.contract_diac_box(new_lower, new_upper, p_lower, p_upper)
        stalled = np.max((new_upper - new_lower) / np.maximum(upper - lower, 1e-300)) > 0.98
        lower, upper = new_lower, new_upper
        if stalled:
            break
    # K from the DIAC box by intervals: u = w13, v = w23, b^2 = w22 - v^2, a^2 (1 + s^2) = w11 - u^2.
    w = list(zip(lower, upper))
    u, v, s = w[2], w[4], (p_lower[4], p_upper[4])
    b = _sqrt(_minus(w[3], _square(v)))
    a = _sqrt(_divide(_minus(w[0], _square(u)), (1.0 + _square(s)[0], 1.0 + _square(s)[1])))
    T_inv = np.linalg.inv(image_normalization(*size))
    scale, ox, oy = T_inv[0, 0], T_inv[0, 2], T_inv[1, 2]
    return np.array([[a[0] * scale, a[1] * scale], [b[0] * scale, b[1] * scale],
                     [u[0] * scale + ox, u[1] * scale + ox], [v[0] * scale + oy, v[1] * scale + oy]])


def _square(x: tuple[float, float]) -> tuple[float, float]:
    low = 0.0 if x[0] <= 0.0 <= x[1] else min(x[0] ** 2, x[1] ** 2)
    return low, max(x[0] ** 2, x[1] ** 2)


def _minus(x: tuple[float, float], y: tuple[float, float]) -> tuple[float, float]:
    return x[0] - y[1], x[1] - y[0]


def _divide(x: tuple[float, float], y: tuple[float, float]) -> tuple[float, float]:
    """x / y for y > 0 and x >= 0 at its upper end."""
    return x[0] / (y[1] if x[0] >= 0 else y[0]), x[1] / y[0]


def _sqrt(x: tuple[float, float]) -> tuple[float, float]:
    return math.sqrt(max(x[0], 0.0)), math.sqrt(max(x[1], 0.0))


def _holds(ranges: np.ndarray, K: np.ndarray) -> bool:
    values = np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2]])
    return bool(np.all((ranges[:, 0] <= values) & (values <= ranges[:, 1])))


def _text(ranges: np.ndarray) -> str:
    return " ".join(f"[{lo:.0f},{hi:.0f}]" for lo, hi in ranges)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, nargs="*", help="seeds for every kind (default: each kind's own)")
    parser.add_argument("--max-seconds", type=float, default=15.0, help="limit of each search stage")
    parser.add_argument("--camera-model", default="auto", choices=CAMERA_MODELS, help="UpgradeOptions.camera_model")
    args = parser.parse_args()
    logging.basicConfig(level=logging.ERROR)
    truth = true_K()
    held = {"search": 0, "tracks": 0}
    total = 0
    print("scene        certified K (fx fy cx cy)   search ranges fx fy cx cy  holds | tracks ranges  holds weak | checks  s")
    for kind, (scene, seeds) in KINDS.items():
        for seed in args.seeds if args.seeds is not None else seeds:
            start = time.perf_counter()
            result = upgrade_observations(scene(seed), UpgradeOptions(
                affine_max_seconds=args.max_seconds, metric_max_seconds=args.max_seconds, camera_model=args.camera_model))
            search = search_ranges(result)
            camera = result.ranges.cameras[0]
            tracks = np.stack([camera.low, camera.high], axis=1)
            flags = [flag.code for flag in upgrade_checks(result)]
            K = result.K_certified
            holds = {"search": _holds(search, truth), "tracks": _holds(tracks, truth)}
            for name, value in holds.items():
                held[name] += value
            total += 1
            print(f"{kind}_s{seed:<3} {K[0, 0]:6.1f} {K[1, 1]:6.1f} {K[0, 2]:6.1f} {K[1, 2]:6.1f}   {_text(search)} "
                  f"{holds['search']!s:5} | {_text(tracks)} {holds['tracks']!s:5} {camera.weak!s:5} | "
                  f"{','.join(flags) or '-'}  {time.perf_counter() - start:.1f}", flush=True)
    print(f"truth inside all four ranges: search {held['search']}/{total}, tracks {held['tracks']}/{total}")


if __name__ == "__main__":
    main()
