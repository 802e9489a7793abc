"""The ranges' 1-sigma on real photos: the bundle adjustment's covariance beside a jackknife over images.

    nice python bench/bench_ranges_jackknife.py MODEL --truth TRUTH_JSON

MODEL is a metric model colmap-autocal wrote (``SCENE/autocal/sparse`` of a ``run``, PINHOLE or
SIMPLE_PINHOLE); TRUTH_JSON holds the measured ``fx fy cx cy`` (the data set's truth.json, or the
one ``bench/bench_real.py --crop`` writes for its window).  Prints, per intrinsic:

- the fitted K against the truth;
- the covariance's 1-sigma, as the ranges use it (stratified/uncertainty.py, the model refitted
  in place first so that it is at its optimum);
- the delete-one jackknife over images: the model refitted without each image in turn (same
  camera model, from the written poses and points), sqrt((m - 1) / m sum (K_i - mean K)^2);
- the error in units of each.

Nothing here is used by the product: it is the study behind docs/design.md 5.10's paragraph on
real photos, where the covariance is too small.  One refit per image: about a second per image
for the castle's 19 photos on 2 shared cores.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import pycolmap

from colmap_autocal.stratified.camera_model import (
    adjust_in_canonical_gauge,
    bundle_adjustment_options,
    canonical_from_world,
)
from colmap_autocal.stratified.jackknife import jackknife_std
from colmap_autocal.stratified.uncertainty import intrinsics_uncertainty

NAMES = ("fx", "fy", "cx", "cy")


def intrinsics(reconstruction: pycolmap.Reconstruction) -> np.ndarray:
    """(4,) fx, fy, cx, cy of the model's first camera."""
    K = reconstruction.camera(min(reconstruction.cameras)).calibration_matrix()
    return np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2]])


def refit(reconstruction: pycolmap.Reconstruction) -> None:
    """Poses, points and intrinsics adjusted in place, as the written model's bundle adjustment ran."""
    adjust_in_canonical_gauge(reconstruction, bundle_adjustment_options(refine_intrinsics=True))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("model")
    parser.add_argument("--truth", required=True)
    args = parser.parse_args()
    truth_json = json.loads(open(args.truth).read())
    truth = np.array([truth_json[name] for name in NAMES], float)

    start = time.perf_counter()
    full = pycolmap.Reconstruction(args.model)
    refit(full)
    K = intrinsics(full)
    canonical = canonical_from_world(full)  # the gauge the product's covariance is computed in (with_uncertainty)
    full.transform(canonical)
    uncertainty = intrinsics_uncertainty(full, bundle_adjustment_options(refine_intrinsics=True))
    full.transform(canonical.inverse())
    std_covariance = np.asarray(uncertainty.std[min(full.cameras)], float)

    leave_out = []
    for image_id in sorted(full.reg_image_ids()):
        model = pycolmap.Reconstruction(full)
        model.deregister_frame(model.image(image_id).frame_id)
        refit(model)
        leave_out.append(intrinsics(model))
    leave_out = np.array(leave_out)
    std_jackknife = jackknife_std(leave_out)

    print(f"{args.model}: {full.num_reg_images()} images, {full.num_points3D()} points, "
          f"{full.camera(min(full.cameras)).model_name}, noise {uncertainty.sigma:.3f} px")
    print(f"{'':6s} {'fitted':>10s} {'truth':>10s} {'error':>8s} {'sigma cov':>10s} {'sigma jack':>11s} "
          f"{'err/cov':>8s} {'err/jack':>9s} {'jack/cov':>9s}")
    for i, name in enumerate(NAMES):
        error = K[i] - truth[i]
        print(f"{name:6s} {K[i]:10.2f} {truth[i]:10.2f} {error:+8.2f} {std_covariance[i]:10.3f} "
              f"{std_jackknife[i]:11.3f} {error / std_covariance[i]:+8.1f} {error / std_jackknife[i]:+9.1f} "
              f"{std_jackknife[i] / std_covariance[i]:9.1f}")
    moves = np.abs(leave_out - K).max(axis=0)
    print("largest move of one image left out: " + ", ".join(f"{n} {v:.2f}" for n, v in zip(NAMES, moves))
          + f"  ({time.perf_counter() - start:.1f} s)")


if __name__ == "__main__":
    main()
