"""`colmap-autocal upgrade`: upgrade an uncalibrated COLMAP model to metric with certified intrinsics."""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

from colmap_autocal.checks import Flag, flags_report, upgrade_checks
from colmap_autocal.errors import AutocalError, naming
from colmap_autocal.io.files import check_outputs_apart, check_replaceable_json, check_writable
from colmap_autocal.io.model import check_model_output
from colmap_autocal.io.undistort import Undistorted, check_image_folder, check_undistort_output, undistort_model
from colmap_autocal.reporting.json_report import REPORT_MARKERS, upgrade_report, write_json_atomic
from colmap_autocal.stratified.camera_model import CAMERA_MODELS
from colmap_autocal.stratified.groups import GROUP_BY, MODULUS_PAIRS
from colmap_autocal.stratified.intrinsics import IntrinsicsBounds
from colmap_autocal.stratified.jackknife import JACKKNIFE_MODES, MAX_AUTO_IMAGES, MAX_GROUPS
from colmap_autocal.stratified.ranges import MAX_FOCAL_UNCERTAINTY, NAMES, RANGE_LEVEL
from colmap_autocal.stratified.submodels import submodel_folders, upgrade_submodels
from colmap_autocal.stratified.upgrade import UpgradeOptions, UpgradeResult, check_output_path, upgrade_model
from colmap_autocal_cli.console import native_stderr_silenced
from colmap_autocal_cli.progress import GapProgress

DESCRIPTION = "upgrade an uncalibrated COLMAP model to metric with certified intrinsics"
# Exit code of a result written out but failing a check (colmap_autocal.checks); bad input is 2.
EXIT_CHECK_FAILED = 3

EPILOG = """\
Ranges of the intrinsics (the search region of the metric stage; the result is
globally optimal within it):
  --focal-range MIN MAX      pixels, e.g. 500 3000; or factors of the larger image
                             side with an x suffix, e.g. 0.3x 10x (the default)
  --principal-point-range X0 X1 Y0 Y1
                             pixels; default: the central half of the image
  --skew-max S               |K_12| <= S * fx (default 0.01)
--max-nodes and --max-seconds apply to each stage; a stage that stops on a limit
still gives a model, reported with certified: false and the gap it reached.
"""


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "upgrade",
        help=DESCRIPTION,
        description=DESCRIPTION,
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "input", help="COLMAP model folder (bin or txt), a folder of sub-models (sparse/ holding 0/, 1/, ...) "
        "or database.db",
    )
    parser.add_argument(
        "output", help="folder that receives the metric COLMAP model (OUTPUT/0, OUTPUT/1, ... for sub-models; "
        "not the input, nor inside it)",
    )
    parser.add_argument("--report", metavar="FILE.json", help="write the JSON report to this file")
    add_search_arguments(parser)
    parser.add_argument("--bundle-adjust", action="store_true", help="refine the metric model with pycolmap BA (K too)")
    parser.add_argument(
        "--refine-distortion", action="store_true",
        help="with --bundle-adjust: also refine radial and tangential distortion (OPENCV camera)",
    )
    add_camera_arguments(parser)
    parser.add_argument("--text", action="store_true", help="write the model as text files instead of binary")
    add_strict_argument(parser)
    parser.add_argument(
        "--largest", action="store_true", help="a folder of sub-models: upgrade only the one with the most images"
    )
    add_undistort_arguments(parser)
    parser.add_argument("--image-path", metavar="DIR", help="the model's images (for --undistort-to, --group-by exif)")
    parser.set_defaults(func=run_command)


def add_search_arguments(parser: argparse.ArgumentParser) -> None:
    """The search region and limits that :func:`options_from_args` reads (shared by upgrade, run, compare)."""
    parser.add_argument("--focal-range", nargs=2, metavar=("MIN", "MAX"), help="focal length range (see below)")
    parser.add_argument(
        "--principal-point-range", nargs=4, type=float, metavar=("X0", "X1", "Y0", "Y1"),
        help="principal point ranges, pixels",
    )
    parser.add_argument("--skew-max", type=float, default=0.01, metavar="S", help="largest |skew| / fx (default 0.01)")
    parser.add_argument(
        "--camera-model", choices=CAMERA_MODELS, default="auto",
        help="auto (default): square pixels and zero skew, the aspect ratio freed in the bundle adjustment when a "
        "likelihood-ratio test demands it; square: never freed; free: fx, fy, cx, cy and skew (the paper's K)",
    )
    parser.add_argument(
        "--modulus-pairs", choices=MODULUS_PAIRS, default="first",
        help="the affine stage's objective (13) over each view against the first (default, the paper's) or over "
        "every pair of views of one camera (all: more accurate planes on real photos, pairs grow as views^2)",
    )
    parser.add_argument("--max-nodes", type=int, metavar="N", help="node limit of each stage (default 20000)")
    parser.add_argument("--max-seconds", type=float, metavar="S", help="time limit of each stage (default 120)")


def add_camera_arguments(parser: argparse.ArgumentParser) -> None:
    """--single-camera and --group-by: which images are one physical camera (shared by upgrade and run)."""
    parser.add_argument(
        "--single-camera", action="store_true", help="treat the model's several COLMAP cameras as one physical camera"
    )
    parser.add_argument(
        "--group-by", choices=GROUP_BY, default="camera",
        help="what the images of one physical camera share: its COLMAP camera id (default), the image's folder, "
        "its size, or its EXIF make, model and focal length (reads the images); one K per group",
    )


def add_strict_argument(parser: argparse.ArgumentParser) -> None:
    """--strict and --jackknife, what the ranges of the intrinsics decide (shared by upgrade and run)."""
    parser.add_argument(
        "--strict", action="store_true", help=f"tracks that barely fix the intrinsics (focal range wider than "
        f"+-{100 * MAX_FOCAL_UNCERTAINTY:g} %% at {100 * RANGE_LEVEL:g} %%) are an error (exit 2, nothing written) "
        "instead of a warning with the model and the ranges written",
    )
    parser.add_argument(
        "--jackknife", choices=JACKKNIFE_MODES, default="auto",
        help=f"widen the ranges' 1-sigma to the fit's spread with groups of images left out ({MAX_GROUPS} refits): "
        f"auto (default) on models of at most {MAX_AUTO_IMAGES} images, on, off",
    )


def add_undistort_arguments(parser: argparse.ArgumentParser) -> None:
    """--undistort-to (shared by upgrade and run)."""
    parser.add_argument(
        "--undistort-to", metavar="DIR", help="also write undistorted images with PINHOLE cameras of the calibrated "
        "K and their model (COLMAP's undistorter: DIR/images, DIR/sparse, DIR/stereo), for dense MVS or splatting",
    )


def aspect_line(test) -> str:
    """The camera model test of the final bundle adjustment, in one line (upgrade and run summaries)."""
    K = test.K_free
    decision = f"aspect ratio freed (fx/fy {K[0, 0] / K[1, 1]:.5f})" if test.chosen == "free" else "square pixels kept"
    return (f"camera model: F = {test.statistic:.3g} on ({test.dof}, {test.dof_residual}) dof, p = {test.p_value:.2g} "
            f"(level {test.level:g}): {decision}")


def parse_focal_range(values: list[str]) -> dict:
    """IntrinsicsBounds arguments from ``--focal-range``: pixels, or factors with an x suffix."""
    suffixed = [v.strip().lower().endswith("x") for v in values]
    if any(suffixed) and not all(suffixed):
        raise AutocalError(f"--focal-range {' '.join(values)}: give both ends in pixels or both as factors (0.3x 10x)")
    try:
        numbers = tuple(float(v.strip()[:-1] if s else v) for v, s in zip(values, suffixed))
    except ValueError:
        raise AutocalError(f"--focal-range {' '.join(values)}: expected two numbers") from None
    if not all(math.isfinite(x) and x > 0 for x in numbers) or numbers[0] > numbers[1]:
        raise AutocalError(f"--focal-range {' '.join(values)}: expected 0 < MIN <= MAX")
    if all(suffixed):
        return {"focal_factors": numbers}
    return {"fx": numbers, "fy": numbers}


def options_from_args(args: argparse.Namespace) -> UpgradeOptions:
    bounds: dict = {}
    if args.focal_range is not None:
        bounds.update(parse_focal_range(args.focal_range))
    if args.principal_point_range is not None:
        x0, x1, y0, y1 = args.principal_point_range
        bounds.update(cx=(x0, x1), cy=(y0, y1))
    if not (math.isfinite(args.skew_max) and args.skew_max >= 0):
        raise AutocalError(f"--skew-max {args.skew_max}: expected a non-negative number")
    bounds["skew"] = (-args.skew_max, args.skew_max)
    limits: dict = {}
    if args.max_nodes is not None:
        limits.update(affine_max_nodes=args.max_nodes, metric_max_nodes=args.max_nodes)
    if args.max_seconds is not None:
        limits.update(affine_max_seconds=args.max_seconds, metric_max_seconds=args.max_seconds)
    return UpgradeOptions(
        bounds=IntrinsicsBounds(**bounds),
        bundle_adjust=args.bundle_adjust,
        refine_distortion=args.refine_distortion,
        single_camera=args.single_camera,
        group_by=getattr(args, "group_by", "camera"),  # compare has no --group-by
        image_path=Path(args.image_path) if getattr(args, "image_path", None) else None,
        text=args.text,
        camera_model=args.camera_model,
        modulus_pairs=args.modulus_pairs,
        strict=getattr(args, "strict", False),  # compare has no --strict: it reports, it writes no model
        jackknife=getattr(args, "jackknife", "auto"),
        **limits,
    )


def check_report_path(report: str, input_path: str, output_path: str) -> None:
    """The report goes neither over nor into the input nor the output model folder, and can be written."""
    check_outputs_apart({"report": report}, {"input": input_path, "output model folder": output_path})
    check_writable(report, "report")
    check_replaceable_json(report, "report", REPORT_MARKERS)


def _stage_line(name: str, stage, epsilon: float) -> str:
    gap = stage.upper_bound - stage.lower_bound
    status = "certified" if stage.certified else f"NOT certified ({stage.stop_reason})"
    return (
        f"  {name:<7} {status}: objective {stage.upper_bound:.6g}, gap {gap:.2e} (tolerance {epsilon:.0e}), "
        f"{stage.nodes} nodes, {stage.seconds:.2f} s"
    )


def _group_note(group) -> str:
    """', folder left' for a group formed by --group-by other than camera; '' otherwise."""
    return f", {group.key}" if group.group_by not in ("camera", "single") else ""


def std_lines(result: UpgradeResult) -> list[str]:
    """The 1-sigma of every camera's bundle-adjusted fx, fy, cx, cy (none without bundle adjustment)."""
    bundle = result.bundle_adjustment
    if bundle is None:
        return []
    lines = []
    for camera in bundle.cameras:
        label = f"camera {camera.camera_id} " if len(bundle.cameras) > 1 else ""
        fx, fy, cx, cy = camera.K_std
        lines.append(
            f"  1-sigma {label}(bundle adjustment covariance, noise {bundle.sigma_pixels:.3g} px): fx {fx:.3f}  "
            f"fy {fy:.3f}  cx {cx:.3f}  cy {cy:.3f}"
        )
    return lines


def summary(result: UpgradeResult) -> str:
    K = result.K
    lines = [
        f"metric model: {result.num_images} images, {result.num_points} points -> {result.output_path}",
        f"  K (pixels): fx {K[0, 0]:.3f}  fy {K[1, 1]:.3f}  cx {K[0, 2]:.3f}  cy {K[1, 2]:.3f}  "
        f"(skew {result.skew:.3g} px dropped: COLMAP cameras have none)",
    ]
    if len(result.cameras) > 1:
        lines[1] = f"  {len(result.cameras)} cameras, K of each (pixels; skew dropped: COLMAP cameras have none):"
        for calibration, K in zip(result.cameras, result.K_written):
            status = "certified" if calibration.certified else calibration.message or "NOT certified"
            group = calibration.group
            lines.append(
                f"    camera {group.camera_id} ({len(group.views)} images{_group_note(group)}): fx {K[0, 0]:.3f}  "
                f"fy {K[1, 1]:.3f}  cx {K[0, 2]:.3f}  cy {K[1, 2]:.3f}  [{status}]"
            )
    lines += std_lines(result)
    bundle = result.bundle_adjustment
    if bundle is not None:
        Kc = result.K_certified
        lines.append(
            f"  K of the metric stage, before bundle adjustment: fx {Kc[0, 0]:.3f}  fy {Kc[1, 1]:.3f}  cx {Kc[0, 2]:.3f}  "
            f"cy {Kc[1, 2]:.3f}"
        )
        if bundle.aspect_test is not None:
            lines.append(f"  {aspect_line(bundle.aspect_test)}")
    frame = "input" if result.projective.has_input_frame else "projective: a database has no model frame"
    lines.append(f"  plane at infinity ({frame}): " + np.array2string(result.plane_at_infinity, precision=6))
    lines.append(_stage_line("affine", result.affine, result.options.affine_epsilon))
    lines.append(_stage_line("metric", result.metric, result.options.metric_epsilon))
    rms = f"  reprojection RMS (px): input {result.rms_input:.3f}, projective {result.rms_projective:.3f}, metric {result.rms_metric:.3f}"
    if bundle is not None:
        rms += f", after bundle adjustment {bundle.rms_after:.3f} ({bundle.camera_model})"
    lines.append(rms)
    lines.extend(ranges_lines(result))
    for message in result.warnings:
        lines.append(f"  warning: {message}")
    stages = ", ".join(f"{k} {v:.2f}" for k, v in result.stage_seconds.items())
    lines.append(f"  time: {result.seconds:.2f} s ({stages})")
    return "\n".join(lines)


def ranges_lines(result: UpgradeResult) -> list[str]:
    """The ranges of the intrinsics the tracks allow, one line per camera (stratified/ranges.py)."""
    ranges = result.ranges
    if ranges is None:
        return []
    several = len(ranges.cameras) > 1
    lines = [f"  {100 * ranges.level:.0f} % ranges the tracks allow{f' (camera {c.camera_id})' if several else ''} "
             f"(pixels): {c.text()}{'  [WEAK]' if c.weak else ''}" for c in ranges.cameras]
    jackknife = ranges.jackknife
    if jackknife is not None and jackknife.num_groups:
        lines.extend(f"    1-sigma{f' (camera {c.camera_id})' if several else ''}: covariance {_sigmas(c.std_covariance)}"
                     f"; jackknife over {jackknife.num_groups} groups of images {_sigmas(c.std_jackknife)}"
                     for c in ranges.cameras)
    elif jackknife is not None:
        lines.append(f"    jackknife over images: {jackknife.reason}")
    return lines


def _sigmas(std) -> str:
    """'fx 0.2  fy 0.2  cx 0.1  cy 0.1' of a (4,) 1-sigma."""
    return "  ".join(f"{name} {value:.3g}" for name, value in zip(NAMES, std))


def failed_checks(command: str, flags: tuple[Flag, ...]) -> int:
    """Each flag as one stderr line; EXIT_CHECK_FAILED when there is one, else 0."""
    for flag in flags:
        print(f"colmap-autocal {command}: check failed: {flag.message}", file=sys.stderr)
    return EXIT_CHECK_FAILED if flags else 0


def run_command(args: argparse.Namespace) -> int:
    with native_stderr_silenced(not args.verbose):  # pycolmap's bundle adjustment log lines only with -v
        return _upgrade(args)


def _upgrade(args: argparse.Namespace) -> int:
    options = options_from_args(args)
    if options.group_by == "exif" and options.image_path is None:
        raise AutocalError("--group-by exif needs the model's images: --image-path DIR")
    check_output_path(args.input, args.output)
    if args.report is not None:
        check_report_path(args.report, args.input, args.output)
    if args.undistort_to is not None:
        if args.image_path is None:
            raise AutocalError("--undistort-to needs the model's images: --image-path DIR")
        check_undistort_output(
            args.undistort_to, {"input": args.input, "output model": args.output, "images": args.image_path}
        )
        check_image_folder(args.image_path)
    submodels = submodel_folders(args.input)
    for output in [Path(args.output) / sub.name for sub in submodels] or [args.output]:
        check_model_output(output, args.input)  # an output folder of foreign files is refused before the work
    if submodels:
        return _run_submodels(args, options)
    with GapProgress({"affine": options.affine_epsilon, "metric": options.metric_epsilon}) as progress:
        with naming(args.input):
            result = upgrade_model(args.input, args.output, options, progress=progress)
    flags = upgrade_checks(result)
    if args.report is not None:
        write_json_atomic(args.report, {**upgrade_report(result), "checks": flags_report(flags)})
    print(summary(result))
    if args.undistort_to is not None:
        print(undistorted_line(undistort_model(args.output, args.image_path, args.undistort_to, text=options.text)))
    if args.report is not None:
        print(f"  report: {args.report}")
    return failed_checks("upgrade", flags)


def undistorted_line(undistorted: Undistorted) -> str:
    cameras = ", ".join(f"camera {c[0]} {c[1]} {c[2]}x{c[3]}" for c in undistorted.cameras)
    return f"  undistorted: {undistorted.num_images} images -> {undistorted.path} ({cameras})"


def _run_submodels(args: argparse.Namespace, options: UpgradeOptions) -> int:
    """A folder of sub-models: each (or the largest) into OUTPUT/<name>, one report listing them."""
    with GapProgress({"affine": options.affine_epsilon, "metric": options.metric_epsilon}) as progress:
        with naming(args.input):
            submodels = upgrade_submodels(args.input, args.output, options, largest=args.largest, progress=progress)
    entries, flags = [], ()
    for sub in submodels:
        entry = {"name": sub.name, "input": str(sub.input_path), "registered_images": sub.num_images}
        if sub.result is None:
            print(f"sub-model {sub.name} ({sub.num_images} images): not upgraded: {sub.error}")
            entries.append({**entry, "certified": False, "error": sub.error})
            continue
        sub_flags = upgrade_checks(sub.result)
        flags += sub_flags
        entries.append({**entry, **upgrade_report(sub.result), "checks": flags_report(sub_flags)})
        print(f"sub-model {sub.name} ({sub.num_images} images):")
        print(summary(sub.result))
        if args.undistort_to is not None:
            undistorted = undistort_model(
                sub.result.output_path, args.image_path, Path(args.undistort_to) / sub.name, text=options.text
            )
            print(undistorted_line(undistorted))
    if args.report is not None:
        write_json_atomic(args.report, {"input": args.input, "largest_only": args.largest, "submodels": entries})
        print(f"  report: {args.report}")
    return failed_checks("upgrade", flags)
