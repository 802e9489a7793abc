"""The ranges' two fits on the same metric model: Gauss-Newton continued from the held fit against pycolmap's.

For each scene the upgrade runs without bundle adjustment (its ranges come from a copy of the
metric model); the metric model, its K and restarts are then fitted again, in the same run,
by ``ranges.least_squares_ranges`` twice: with the tracks (``observations``: the free fit
continued from the held fit by Gauss-Newton, stratified/least_squares.py, falling back to
pycolmap where its steps fail) and without (pycolmap's free fit to the chi^2 resolution and
pycolmap's covariance estimator, the former path).  Printed per scene: both ranges of fx, cx,
cy (fy is fx under square pixels), the largest difference of their ends in units of the
former half-width, the held and free RMS of both, and the seconds of each.

Scenes: the 13 of bench/bench_ranges.py (weak, critical and noisy; truth fx = fy = 500) and
the orbits of bench/bench_scale.py at the given sizes.

    python bench/bench_ranges_fit.py                   # 13 scenes and orbits of 50 and 100 images
    python bench/bench_ranges_fit.py --views 50 100 200
"""

from __future__ import annotations

import argparse
import logging
import time

import numpy as np
import pycolmap
from bench_ranges import KINDS
from bench_scale import orbit_model

from colmap_autocal.io.model import observations_from_reconstruction
from colmap_autocal.stratified import ranges, upgrade
from colmap_autocal.stratified.upgrade import UpgradeOptions, upgrade_observations


def _captured(observations) -> dict:
    """The arguments least_squares_ranges got in the upgrade of ``observations`` (its metric model copied)."""
    captured = {}
    original = upgrade.least_squares_ranges

    def spy(reconstruction, *args):
        captured["args"] = (pycolmap.Reconstruction(reconstruction), *args)
        return original(reconstruction, *args)

    upgrade.least_squares_ranges = spy
    try:
        upgrade_observations(observations, UpgradeOptions(affine_max_seconds=15.0, metric_max_seconds=15.0))
    finally:
        upgrade.least_squares_ranges = original
    return captured


def _both(captured: dict) -> tuple:
    model, bundle, camera_model, bounds, first, restarts, sizes, observations = captured["args"]
    out = []
    for tracks in (observations, None):
        start = time.perf_counter()
        fit, found, _, rms_held = ranges.least_squares_ranges(
            pycolmap.Reconstruction(model), bundle, camera_model, bounds, first, restarts, sizes, tracks)
        out.append((found.cameras[0], fit, rms_held, time.perf_counter() - start))
    return out


def _text(camera) -> str:
    return " ".join(f"[{camera.low[i]:.2f},{camera.high[i]:.2f}]" for i in (0, 2, 3))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--views", type=int, nargs="*", default=[50, 100], help="bench_scale orbits")
    args = parser.parse_args()
    logging.basicConfig(level=logging.ERROR)
    scenes = [(f"{kind}_s{seed}", lambda scene=scene, seed=seed: scene(seed))
              for kind, (scene, seeds) in KINDS.items() for seed in seeds]
    scenes += [(f"scale{m}", lambda m=m: observations_from_reconstruction(orbit_model(m, 80, 0))) for m in args.views]
    print("scene        continued: fx cx cy ranges            pycolmap's: fx cx cy ranges             max|d|/half"
          "   RMS held, free (continued | pycolmap)   s continued  s pycolmap")
    worst = 0.0
    for name, scene in scenes:
        (new, new_fit, new_held, new_s), (old, old_fit, old_held, old_s) = _both(_captured(scene()))
        half = (old.high - old.low) / 2
        difference = np.max(np.abs(np.r_[new.low - old.low, new.high - old.high]) / np.r_[half, half])
        worst = max(worst, difference) if np.isfinite(difference) else worst
        print(f"{name:12} {_text(new)}  {_text(old)}  {difference:9.2e}   {new_held:.4f} {new_fit.rms_after:.4f} | "
              f"{old_held:.4f} {old_fit.rms_after:.4f}   {new_s:8.3f}  {old_s:8.3f}", flush=True)
    print(f"largest difference of a range's end: {worst:.2e} of its half-width")


if __name__ == "__main__":
    main()
