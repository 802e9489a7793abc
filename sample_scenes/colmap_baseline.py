"""What COLMAP itself gets for K on the sample scenes and the synthetic failure cases.

    /tmp/venv/bin/python sample_scenes/colmap_baseline.py [--work /tmp/colmap_baseline] [--scenes ...] [--cases ...]

For each sample scene: SIFT + exhaustive matching, then COLMAP's two self-calibrating
peers (incremental mapper refining the focal from the default prior; view-graph
calibration + global mapping), and, as a stronger local baseline that COLMAP offers
but does not run by default, a bundle adjustment of the incremental model with the
principal point freed. For each synthetic case the same peers on the synthetic
database. Prints intrinsics, their errors against the truth, reprojection errors,
registered images and times (noisy on a shared machine).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import pycolmap

from colmap_autocal.errors import AutocalError
from colmap_autocal.pipeline.colmap import Intrinsics, build_database, colmap_global, colmap_incremental
from colmap_autocal.reprojection import model_reprojection_errors as reprojection_errors
from colmap_autocal.testing.datasets import SYNTHETIC_CASES, synthesize_case

HERE = Path(__file__).resolve().parent
HEADER = (
    f"{'scene':22s} {'method':22s} {'fx':>8s} {'fy':>8s} {'cx':>7s} {'cy':>7s} {'df/f%':>6s} {'dpp px':>6s}"
    f" {'mean px':>7s} {'rms px':>6s} {'reg':>5s} {'sec':>6s}"
)


def row(scene: str, method: str, k: Intrinsics | None, truth: Intrinsics, mean: float, rms: float, reg: str, sec: float) -> str:
    if k is None:
        return f"{scene:22s} {method:22s} {'failed':>8s}"
    df = 100 * max(abs(k.fx / truth.fx - 1), abs(k.fy / truth.fy - 1))
    dpp = np.hypot(k.cx - truth.cx, k.cy - truth.cy)
    return (
        f"{scene:22s} {method:22s} {k.fx:8.1f} {k.fy:8.1f} {k.cx:7.1f} {k.cy:7.1f} {df:6.2f} {dpp:6.1f}"
        f" {mean:7.3f} {rms:6.3f} {reg:>5s} {sec:6.1f}"
    )


def peers(scene: str, database: Path, work: Path, truth: Intrinsics, image_dir: Path | None) -> None:
    for peer in (colmap_incremental, colmap_global):
        try:
            result = peer(database, work / peer.__name__, image_dir=image_dir)
        except AutocalError as error:
            print(row(scene, peer.__name__, None, truth, 0, 0, "", 0), f"({error.problem})")
            continue
        print(row(
            scene, peer.__name__, result.intrinsics[0], truth, result.mean_reprojection_error,
            result.rms_reprojection_error, f"{result.num_registered}/{result.num_images}", result.seconds,
        ))
        if result.view_graph_intrinsics:
            print(row(scene, "  (view-graph calib.)", result.view_graph_intrinsics[0], truth, float("nan"), float("nan"), "", 0))
        if peer is colmap_incremental:
            model = result.reconstruction
            options = pycolmap.BundleAdjustmentOptions()
            options.refine_principal_point = True
            options.print_summary = False
            start = time.perf_counter()
            pycolmap.bundle_adjustment(model, options)
            seconds = time.perf_counter() - start
            errors = reprojection_errors(model)
            print(row(
                scene, "incremental+BA(pp)", Intrinsics.from_camera(next(iter(model.cameras.values()))), truth,
                errors.mean(), np.sqrt(np.mean(errors**2)), f"{model.num_reg_images()}/{result.num_images}", seconds,
            ))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", type=Path, default=Path("/tmp/colmap_baseline"))
    parser.add_argument("--scenes", nargs="*", default=["corner", "robot_arm"])
    parser.add_argument("--cases", nargs="*", default=list(SYNTHETIC_CASES))
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    pycolmap.logging.minloglevel = 2
    print(HEADER)
    for scene in args.scenes:
        truth_json = json.loads((HERE / scene / "truth.json").read_text())
        truth = Intrinsics(*truth_json["params"])
        print(row(scene, "truth", truth, truth, float("nan"), float("nan"), "", 0))
        start = time.perf_counter()
        database = build_database(HERE / scene / "images", args.work / scene)
        print(f"{scene:22s} {'features+matching':22s} {time.perf_counter() - start:6.1f} s")
        peers(scene, database, args.work / scene, truth, HERE / scene / "images")
    for case in args.cases:
        data = synthesize_case(case, args.work / case, seed=args.seed)
        print(row(case, "truth", data.true_intrinsics, data.true_intrinsics, float("nan"), float("nan"), "", 0))
        peers(case, data.database_path, args.work / case, data.true_intrinsics, None)


if __name__ == "__main__":
    main()
