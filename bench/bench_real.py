"""colmap-autocal on real photos with a measured K: certified K before BA and final K against the truth.

    nice python bench/bench_real.py [../shared/data/strecha-castle-P19] [--work DIR] [--crop W H [DX DY]]

Copies the data set (images/ and truth.json, which the run never reads) to a fresh work
folder, runs ``colmap-autocal run`` on the copy (the default camera model: square pixels,
the aspect ratio freed by the likelihood-ratio test; two-view tracks dropped), ``colmap-autocal
upgrade --modulus-pairs all`` on the COLMAP model that run made, then ``colmap-autocal compare
--truth --camera-model free`` on the same matches: COLMAP's incremental and global
mappers' own self-calibration and the free-K model (the paper's five-parameter DIAC, then
fx, fy apart in the BA) in the same run.  Prints every K against the truth (focal error
of fx and fy in percent, principal point distance in pixels), the aspect ratio test, the
two-view tracks dropped, the affine stage's root lower bound and nodes, the time per stage and the peak memory of
each command (max RSS of the child process).  ~6-10 min on 2 shared cores.

``--crop W H [DX DY]`` runs on every photo cut to the same W x H window, its centre DX, DY
pixels from the image centre: real photos of a narrower lens (the focal in pixels is kept,
the field of view shrinks) whose principal point is off the centre by -DX, -DY; the truth's K
is moved by the window's corner.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

# The development data live beside the repository (read-only there: the bench works on a copy).
DEFAULT_DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "strecha-castle-P19"
CLI = [sys.executable, "-m", "colmap_autocal_cli.main"]
TARGETS = {"certified": (2.0, 10.0), "final": (0.1, 3.0)}  # issue 12: focal percent, principal point px


def command(args: list[str], log: Path) -> tuple[float, float]:
    """Run the CLI with ``args`` (output to ``log``): (seconds, peak memory of the children so far, MiB)."""
    start = time.perf_counter()
    with open(log, "w") as out:
        code = subprocess.call(CLI + args, stdout=out, stderr=subprocess.STDOUT, env=os.environ.copy())
    seconds = time.perf_counter() - start
    if code not in (0, 3):  # 3: a result check failed, the outputs are still written
        sys.exit(f"{' '.join(args)} failed with exit code {code}; see {log}")
    return seconds, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0


def errors(K, truth: np.ndarray) -> str:
    K = np.asarray(K, float)
    fx, fy = 100 * (K[0, 0] / truth[0, 0] - 1), 100 * (K[1, 1] / truth[1, 1] - 1)
    pp = math.hypot(K[0, 2] - truth[0, 2], K[1, 2] - truth[1, 2])
    return (f"fx {K[0, 0]:8.2f} ({fx:+6.2f} %)  fy {K[1, 1]:8.2f} ({fy:+6.2f} %)  "
            f"cx {K[0, 2]:7.2f} cy {K[1, 2]:7.2f} (pp {pp:5.1f} px)  max focal {max(abs(fx), abs(fy)):.2f} %")


def within(K, truth: np.ndarray, target: tuple[float, float]) -> str:
    K = np.asarray(K, float)
    focal = 100 * max(abs(K[0, 0] / truth[0, 0] - 1), abs(K[1, 1] / truth[1, 1] - 1))
    pp = math.hypot(K[0, 2] - truth[0, 2], K[1, 2] - truth[1, 2])
    return "met" if focal <= target[0] and pp <= target[1] else "MISSED"


def intrinsics_matrix(entry: dict) -> np.ndarray:
    k = entry["intrinsics"]
    return np.array([[k["fx"], k["skew"], k["cx"]], [0.0, k["fy"], k["cy"]], [0.0, 0.0, 1.0]])


def copy_images(source: Path, target: Path, crop: list[int] | None) -> tuple[int, int] | None:
    """Copy the photos to ``target``, each cut to the ``crop`` window (W H [DX DY]); its corner (x0, y0) or None."""
    if crop is None:
        shutil.copytree(source, target)
        return None
    import cv2

    width, height, dx, dy = (crop + [0, 0])[:4]
    target.mkdir(parents=True)
    corner = None
    for path in sorted(source.iterdir()):
        image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if image is None:
            continue
        x0, y0 = (image.shape[1] - width) // 2 + dx, (image.shape[0] - height) // 2 + dy
        if x0 < 0 or y0 < 0 or x0 + width > image.shape[1] or y0 + height > image.shape[0]:
            sys.exit(f"--crop {crop}: the window leaves {path} ({image.shape[1]} x {image.shape[0]})")
        cv2.imwrite(str(target / (path.stem + ".png")), image[y0:y0 + height, x0:x0 + width])  # lossless
        corner = (x0, y0)
    return corner


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("data", nargs="?", type=Path, default=DEFAULT_DATA, help="images/ and truth.json (only read)")
    parser.add_argument("--work", type=Path, help="work folder (default: a new temporary one)")
    parser.add_argument("--crop", type=int, nargs="+", metavar="N",
                        help="W H [DX DY]: cut every photo to a W x H window centred DX, DY px from the image centre")
    args = parser.parse_args()
    work = args.work or Path(tempfile.mkdtemp(prefix="bench_real_"))
    scene = work / args.data.name
    if scene.exists():
        sys.exit(f"{scene} exists: give a fresh --work folder")
    if args.crop is not None and len(args.crop) not in (2, 4):
        parser.error("--crop takes W H or W H DX DY")
    corner = copy_images(args.data / "images", scene / "images", args.crop)
    truth_path = work / "truth.json"  # outside the scene: the run sees only the images
    truth_data = json.loads((args.data / "truth.json").read_text())
    if corner is not None:  # the window's pixel (0, 0) is the photo's corner: the principal point moves by it
        truth_data["K"] = (np.asarray(truth_data["K"], float) - [[0, 0, corner[0]], [0, 0, corner[1]], [0, 0, 0]]).tolist()
        truth_data["cameras"] = {Path(name).stem + ".png": camera for name, camera in truth_data["cameras"].items()}
        K = truth_data["K"]
        truth_data.update(width=args.crop[0], height=args.crop[1], cx=K[0][2], cy=K[1][2],
                          params=[K[0][0], K[1][1], K[0][2], K[1][2]])
    truth_path.write_text(json.dumps(truth_data))
    truth = np.asarray(truth_data["K"], float)

    run_seconds, run_memory = command(["run", str(scene)], work / "run.log")
    report = json.loads((scene / "autocal" / "report.json").read_text())
    # The same COLMAP model with the affine objective over every pair of views (--modulus-pairs all).
    colmap_model = scene / "autocal" / "colmap" / "incremental" / "sparse" / "0"
    pairs_report_path = work / "all_pairs.json"
    pairs_seconds, _ = command(["upgrade", str(colmap_model), str(work / "all_pairs"), "--bundle-adjust",
                                "--modulus-pairs", "all", "--report", str(pairs_report_path)], work / "all_pairs.log")
    pairs_report = json.loads(pairs_report_path.read_text())
    compare_seconds, peak_memory = command(
        ["compare", str(scene), "--truth", str(truth_path), "--camera-model", "free"], work / "compare.log"
    )
    methods = {m["method"]: m for m in json.loads((scene / "autocal" / "compare.json").read_text())["methods"]}

    bundle = report["bundle_adjustment"]
    test = bundle["aspect_test"]
    print(f"{args.data.name}: {report['num_images']} images, {report['num_points']} points; truth {errors(truth, truth)}")
    print("K against the truth (targets: certified within 2 % and 10 px, final within 0.1 % and 3 px):")
    rows = [
        ("auto (default), certified, before BA", report["K_certified"], "certified"),
        (f"auto (default), final ({bundle['camera_model']})", report["K"], "final"),
        ("square pixels, final (SIMPLE_PINHOLE)", test["K_square"], "final"),
        ("free, final (PINHOLE)", test["K_free"], "final"),
        ("all view pairs, certified, before BA", pairs_report["K_certified"], "certified"),
        ("all view pairs, final", pairs_report["K"], "final"),
    ]
    for method, label, kind in (("colmap_autocal_certified", "free K, certified, before BA", "certified"),
                                ("colmap_autocal", "free K, final (compare run)", "final"),
                                ("colmap_incremental", "COLMAP incremental mapper", "final"),
                                ("colmap_global", "COLMAP global mapper", "final")):
        entry = methods.get(method)
        if entry is None or entry["intrinsics"] is None:
            print(f"  {label:<40} failed: {'' if entry is None else entry['note']}")
            continue
        rows.append((label, intrinsics_matrix(entry), kind))
    for label, K, kind in rows:
        print(f"  {label:<40} {errors(K, truth)}  [{kind} target {within(K, truth, TARGETS[kind])}]")
    decision = "aspect ratio freed" if test["chosen"] == "free" else "square pixels kept"
    print(f"aspect ratio test: F = {test['statistic']:.4g} on ({test['dof']}, {test['dof_residual']}) dof, "
          f"{test['num_residuals']} residuals (RSS {test['rss_square']:.2f} -> {test['rss_free']:.2f} px^2), "
          f"p = {test['p_value']:.3g}: {decision}")
    tracks = report["tracks"]
    print(f"tracks: {tracks['points_dropped']} of {tracks['points']} seen in fewer than {tracks['min_track_length']} "
          f"images dropped ({tracks['observations_dropped']} observations; applied {tracks['applied']})")
    linked = report.get("linked_views") or {"parts": 1, "images": report["num_images"], "left_out": []}
    left_out = ", ".join(f"{e['image']} ({e['shared_points']} shared)" for e in linked["left_out"]) or "none"
    print(f"linked views: the model falls into {linked['parts']} part(s); upgraded {report['num_images']} of "
          f"{linked['images']} images; left out: {left_out}")
    affine, metric = report["affine"], report["metric"]
    root = affine["history"][0] if affine["history"] else [math.nan] * 4
    print(f"affine stage: root lower bound {root[1]:.3g} (upper {root[2]:.3g}), {affine['nodes']} nodes, "
          f"{affine['seconds']:.2f} s, certified {affine['certified']}, gap {affine['gap']:.3g}")
    print(f"metric stage ({metric.get('camera_model', '?')}): {metric['nodes']} nodes, {metric['seconds']:.2f} s, "
          f"certified {metric['certified']}; scope: {metric['scope']}")
    pairs_affine = pairs_report["affine"]
    print(f"all view pairs: affine stage {pairs_affine['nodes']} nodes, {pairs_affine['seconds']:.2f} s ("
          f"{pairs_affine['seconds'] / max(affine['seconds'], 1e-9):.2f}x the paper's pairs), certified "
          f"{pairs_affine['certified']}, metric certified {pairs_report['metric']['certified']}; upgrade {pairs_seconds:.1f} s")
    stages = ", ".join(f"{k} {v:.1f}" for k, v in report["stage_seconds"].items())
    scene_stages = ", ".join(f"{k} {v:.1f}" for k, v in report.get("scene_stage_seconds", {}).items())
    print(f"time: run {run_seconds:.1f} s ({scene_stages}; upgrade stages: {stages}); compare {compare_seconds:.1f} s")
    print(f"peak memory (max RSS of a child): run {run_memory:.0f} MiB, run and compare {peak_memory:.0f} MiB")
    print(f"work folder: {work}")


if __name__ == "__main__":
    main()
