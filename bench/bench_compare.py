"""colmap-autocal against COLMAP's self-calibration where COLMAP's assumptions fail.

    /tmp/venv/bin/python bench/bench_compare.py [--cases principal_point_100px telephoto prior_5x_off]
        [--seeds 0 1] [--scenes corner robot_arm] [--work /tmp/bench_compare] [--json out.json]

Synthetic cases are seeded ``pycolmap.synthesize_dataset`` scenes (colmap_autocal.testing.datasets.SYNTHETIC_CASES:
principal point 100 px off centre, telephoto, a focal prior 5x off) with noisy
keypoints and re-verified matches; sample scenes (optional, slow: SIFT and matching of
their images) are copied to the work folder first, so sample_scenes/ is only read.
Prints the comparison table (intrinsics, errors against the truth, mean reprojection
error, time) and, per scene, whether colmap-autocal's focal and principal point errors
are no worse than the best COLMAP peer's.  Times are noisy on a shared machine.
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

import pycolmap

from colmap_autocal.errors import AutocalError
from colmap_autocal.pipeline.compare import Comparison, compare_scene, comparison_dict, format_table, intrinsics_errors
from colmap_autocal.testing.datasets import SYNTHETIC_CASES, compare_synthetic
from colmap_autocal_cli.console import native_stderr_silenced

HERE = Path(__file__).resolve().parent
SAMPLES = HERE.parent / "sample_scenes"
PEERS = ("colmap_incremental", "colmap_global")


def verdict(comparison: Comparison) -> str:
    """colmap-autocal's focal / principal point errors beside the best COLMAP peer's."""
    errors = {r.method: intrinsics_errors(r.intrinsics, comparison.truth) for r in comparison.rows if r.intrinsics}
    if "colmap_autocal" not in errors:
        return f"{comparison.scene}: colmap-autocal failed"
    peers = [errors[m] for m in PEERS if m in errors]
    if not peers:
        return f"{comparison.scene}: every COLMAP peer failed; colmap-autocal focal {errors['colmap_autocal']['focal_percent']:.2f}%"
    ours = errors["colmap_autocal"]
    best_f = min(p["focal_percent"] for p in peers)
    best_pp = min(p["principal_point_px"] for p in peers)
    ok = ours["focal_percent"] <= best_f + 1e-9 and ours["principal_point_px"] <= best_pp + 1e-9
    return (f"{comparison.scene}: focal error {ours['focal_percent']:.2f}% vs best peer {best_f:.2f}% "
            f"(ratio {ours['focal_percent'] / max(best_f, 1e-12):.2f}); principal point {ours['principal_point_px']:.1f} px "
            f"vs {best_pp:.1f} px -> {'no worse' if ok else 'WORSE'}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", nargs="*", default=list(SYNTHETIC_CASES))
    parser.add_argument("--seeds", nargs="*", type=int, default=[0])
    parser.add_argument("--scenes", nargs="*", default=[], help="sample scenes too (corner, robot_arm): slow")
    parser.add_argument("--work", type=Path, default=Path("/tmp/bench_compare"))
    parser.add_argument("--json", type=Path, help="write all comparisons to this file")
    parser.add_argument("-v", "--verbose", action="store_true", help="let COLMAP's own log lines through")
    args = parser.parse_args()
    pycolmap.logging.minloglevel = 2
    with native_stderr_silenced(not args.verbose):
        comparisons = run_all(args)
    print("\n" + format_table(comparisons))
    print()
    for comparison in comparisons:
        print(verdict(comparison))
    if args.json:
        args.json.write_text(json.dumps([comparison_dict(c) for c in comparisons], indent=2))


def run_all(args: argparse.Namespace) -> list[Comparison]:
    comparisons: list[Comparison] = []
    for case in args.cases:
        for seed in args.seeds:
            try:
                comparisons.append(compare_synthetic(case, args.work / f"{case}_{seed}", seed=seed))
            except AutocalError as error:
                print(f"{case} seed {seed}: {error}")
                continue
            print(format_table(comparisons[-1:]), flush=True)
    for scene in args.scenes:
        copy = args.work / scene
        if copy.exists():
            shutil.rmtree(copy)
        copy.mkdir(parents=True)
        shutil.copytree(SAMPLES / scene / "images", copy / "images")
        comparisons.append(compare_scene(copy, truth_path=SAMPLES / scene / "truth.json"))
        print(format_table(comparisons[-1:]), flush=True)
    return comparisons


if __name__ == "__main__":
    main()
