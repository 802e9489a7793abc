"""Is the reported 1-sigma of the intrinsics right?  Monte Carlo through the whole upgrade.

Seeded two-camera models (colmap_autocal/testing/multi_camera.py: f 950 and 1400 px,
principal points 50 px apart, one starting guess for both, Gaussian pixel noise) are
upgraded with bundle adjustment, and each camera's (estimate - truth) / 1-sigma is
collected.  If the 1-sigma is right, its RMS is 1 for every parameter.  Printed side by
side: the reported 1-sigma (noise sigma^2 = sum r^2 / (n - p), stratified/uncertainty.py)
and the baseline the code had before, the same covariance scaled by the per-coordinate
RMS (sigma^2 = sum r^2 / n); the mean of sigma^2 / true noise^2 for both; the first-order
covariance computed with numpy (testing/first_order.py) against pycolmap's on the first
seed; time per upgrade and the peak memory.

    python bench/bench_uncertainty.py                    # 30 seeds, 0.5 px noise
    python bench/bench_uncertainty.py --seeds 60 --noise 1.0 --views 10
"""

from __future__ import annotations

import argparse
import logging
import resource
import time

import numpy as np

from colmap_autocal.io.model import observations_from_reconstruction
from colmap_autocal.stratified.upgrade import UpgradeOptions, upgrade_observations
from colmap_autocal.testing.first_order import first_order_std
from colmap_autocal.testing.multi_camera import multi_camera_model

K_TRUE = (
    np.array([[950.0, 0.0, 512.0], [0.0, 950.0, 384.0], [0.0, 0.0, 1.0]]),
    np.array([[1400.0, 0.0, 562.0], [0.0, 1400.0, 434.0], [0.0, 0.0, 1.0]]),
)
K_START = np.array([[1100.0, 0.0, 512.0], [0.0, 1100.0, 384.0], [0.0, 0.0, 1.0]])
NAMES = ("fx", "fy", "cx", "cy")


def intrinsics(K: np.ndarray) -> np.ndarray:
    return np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2]])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, default=30)
    parser.add_argument("--noise", type=float, default=0.5, help="pixel noise per coordinate")
    parser.add_argument("--views", type=int, default=8, help="views per camera")
    args = parser.parse_args()
    logging.basicConfig(level=logging.ERROR)

    z_new, z_old, ratio_new, ratio_old, seconds, certified = [], [], [], [], [], 0
    for seed in range(args.seeds):
        model = multi_camera_model(list(K_TRUE), args.views, args.noise, seed=1000 + seed, K_start=K_START)
        start = time.perf_counter()
        result = upgrade_observations(observations_from_reconstruction(model), UpgradeOptions(bundle_adjust=True))
        seconds.append(time.perf_counter() - start)
        certified += bool(result.certified)
        bundle = result.bundle_adjustment
        n, p = bundle.num_residuals, bundle.num_parameters
        shrink = np.sqrt((n - p) / n)  # RMS-scaled 1-sigma / corrected 1-sigma
        for camera, K in zip(bundle.cameras, K_TRUE):
            error = intrinsics(camera.K_after) - intrinsics(K)
            z_new.append(error / camera.K_std)
            z_old.append(error / (camera.K_std * shrink))
        ratio_new.append((bundle.sigma_pixels / args.noise) ** 2)
        ratio_old.append((bundle.rms_after / args.noise) ** 2)
        if seed == 0:
            reference, _ = first_order_std(result.reconstruction)
            agreement = max(np.max(np.abs(c.K_std / reference[c.camera_id] - 1)) for c in bundle.cameras)
    z_new, z_old = np.array(z_new), np.array(z_old)
    print(f"{args.seeds} seeds x 2 cameras, {args.views} views each, noise {args.noise} px; "
          f"{certified}/{args.seeds} upgrades certified; standard error of an RMS of 1: "
          f"{1 / np.sqrt(2 * len(z_new)):.3f}")
    print(f"{'':<6} {'RMS z (reported)':>17} {'RMS z (RMS-scaled)':>19} {'mean z':>8}")
    for k, name in enumerate(NAMES):
        print(f"{name:<6} {np.sqrt(np.mean(z_new[:, k] ** 2)):17.3f} {np.sqrt(np.mean(z_old[:, k] ** 2)):19.3f} "
              f"{np.mean(z_new[:, k]):8.3f}")
    print(f"sigma^2 / noise^2: reported {np.mean(ratio_new):.4f}, RMS-scaled {np.mean(ratio_old):.4f}")
    print(f"pycolmap covariance vs numpy first order (seed 0): max relative difference {agreement:.2e}")
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"upgrade with BA: median {np.median(seconds):.2f} s, max {np.max(seconds):.2f} s; peak memory {peak_mb:.0f} MB")


if __name__ == "__main__":
    main()
