"""The bundle adjustment in eq. (4)'s gauge (camera_model.adjust_in_canonical_gauge) against pycolmap's in the model's frame.

The same square fit (SIMPLE_PINHOLE, covariance on) of a COLMAP model, twice each way in
one run: seconds, RMS and K, and the time ratio.  On a well-conditioned model the two
agree; on 3 views of pycolmap's synthetic scene the model's frame stops in a worse
minimum (docs/design.md 5.10).

    python bench/bench_gauge.py MODEL_FOLDER          # e.g. the castle's COLMAP model
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import pycolmap

import colmap_autocal.stratified.camera_model as camera_model


def _in_model_frame(reconstruction: pycolmap.Reconstruction, options: pycolmap.BundleAdjustmentOptions) -> None:
    pycolmap.bundle_adjustment(reconstruction, options)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("model", help="a COLMAP model folder (read only)")
    args = parser.parse_args()
    canonical = camera_model.adjust_in_canonical_gauge
    seconds: dict[str, list[float]] = {"model frame": [], "eq. (4) gauge": []}
    for name, adjust in [("model frame", _in_model_frame), ("eq. (4) gauge", canonical)] * 2:
        reconstruction = pycolmap.Reconstruction(args.model)
        camera_model.adjust_in_canonical_gauge = adjust  # bundle_adjust_model calls it by name
        start = time.perf_counter()
        bundle = camera_model.bundle_adjust_model(reconstruction, False, "square")
        seconds[name].append(time.perf_counter() - start)
        print(f"{name:14s} {seconds[name][-1]:6.2f} s  RMS {bundle.rms_before:.4f} -> {bundle.rms_after:.5f} px  "
              f"fx {bundle.K_after[0, 0]:.2f}  1-sigma {np.round(bundle.K_std, 3)}", flush=True)
    camera_model.adjust_in_canonical_gauge = canonical
    ratio = min(seconds["eq. (4) gauge"]) / min(seconds["model frame"])
    print(f"time ratio (best of 2): eq. (4) gauge / model frame = {ratio:.2f}")


if __name__ == "__main__":
    main()
