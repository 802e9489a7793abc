"""Benchmark of the robust projective re-expression on a real COLMAP model with outliers.

Scene: sample_scenes/corner (rendered room corner, 640x480, true K in truth.json).  Its
COLMAP model is built once from a copy of the images in a temporary folder
(:func:`colmap_autocal.pipeline.colmap.reconstruct_from_images`, COLMAP's K guess).  For
each outlier fraction, that fraction of the model's observations is moved to uniform
random pixels of the image and the model is bundle-adjusted again by pycolmap with its
intrinsics held fixed (as COLMAP would have fitted the corrupted tracks); then the
upgrade runs.  Printed side by side with the clean run (fraction 0): the certified K's
errors before any bundle adjustment (focal in %, principal point in px), the outliers
counted against those injected, what was dropped, the robust noise, both certificates
and the times (projective stage and total).

    python bench/bench_outliers.py                       # fractions 0, 0.05, 0.1, 0.2
    python bench/bench_outliers.py --fractions 0 0.3 --seed 2
"""

from __future__ import annotations

import argparse
import json
import logging
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pycolmap

from colmap_autocal.errors import AutocalError
from colmap_autocal.io.model import observations_from_reconstruction
from colmap_autocal.pipeline.colmap import reconstruct_from_images
from colmap_autocal.stratified.upgrade import UpgradeOptions, upgrade_observations
from colmap_autocal.testing.outliers import with_random_pixel_outliers

COLUMNS = ("fraction", "injected", "counted", "dropped", "sigma_px", "fx_%", "fy_%", "cx_px", "cy_px",
           "certified", "projective_s", "total_s")
SCENE = Path(__file__).resolve().parents[1] / "sample_scenes" / "corner"


def corrupted(model: pycolmap.Reconstruction, fraction: float, seed: int) -> tuple[pycolmap.Reconstruction, int]:
    """A copy of ``model`` with ``fraction`` of its observations at random pixels, re-adjusted (K fixed)."""
    return with_random_pixel_outliers(model, fraction, np.random.default_rng(seed))


def run(model: pycolmap.Reconstruction, K_true: np.ndarray, fraction: float, seed: int) -> dict:
    model, injected = corrupted(model, fraction, seed)
    result = upgrade_observations(observations_from_reconstruction(model), UpgradeOptions())
    K = result.K_certified
    rejection = result.outliers
    return {
        "fraction": fraction,
        "injected": injected,
        "counted": rejection.num_outliers,
        "dropped": f"{rejection.num_dropped_observations}/{rejection.num_points_dropped}/{rejection.num_images_dropped}",
        "sigma_px": rejection.sigma_pixels,
        "fx_%": 100.0 * (K[0, 0] / K_true[0, 0] - 1.0),
        "fy_%": 100.0 * (K[1, 1] / K_true[1, 1] - 1.0),
        "cx_px": K[0, 2] - K_true[0, 2],
        "cy_px": K[1, 2] - K_true[1, 2],
        "certified": f"{'y' if result.affine.certified else 'n'}/{'y' if result.metric.certified else 'n'}",
        "projective_s": result.stage_seconds["projective"],
        "total_s": result.seconds,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--fractions", type=float, nargs="+", default=[0.0, 0.05, 0.10, 0.20])
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args()
    logging.basicConfig(level=logging.ERROR)
    K_true = np.array(json.loads((SCENE / "truth.json").read_text())["K"], float)
    with tempfile.TemporaryDirectory() as folder:
        images = Path(folder) / "images"
        shutil.copytree(SCENE / "images", images)
        model = reconstruct_from_images(images, Path(folder) / "work")
    observations = sum(len(p.track.elements) for p in model.points3D.values())
    print(f"corner: {model.num_reg_images()} images, {len(model.points3D)} points, {observations} observations")
    print("  ".join(f"{c:>12}" for c in COLUMNS))
    for fraction in args.fractions:
        try:
            row = run(model, K_true, fraction, args.seed)
        except AutocalError as error:  # a failure is a result of the study: print it and go on
            print(f"{fraction:>12.3f}  error: {error}", flush=True)
            continue
        print("  ".join(f"{v:>12.3f}" if isinstance(v, float) else f"{v!s:>12}" for v in row.values()), flush=True)


if __name__ == "__main__":
    main()
