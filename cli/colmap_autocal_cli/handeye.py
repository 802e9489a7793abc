"""`colmap-autocal handeye`: globally optimal hand-eye calibration from a metric model and a robot log."""

from __future__ import annotations

import argparse
import datetime
import sys

import numpy as np

from colmap_autocal.checks import flags_report, handeye_checks
from colmap_autocal.errors import AutocalError
from colmap_autocal.handeye import calibrate_hand_eye, handeye_data_from_model, read_timestamps, report
from colmap_autocal.handeye.calibrate import DEFAULT_MAX_SECONDS, rotation_distance_deg
from colmap_autocal.handeye.motions import MAX_CORRESPONDENCES
from colmap_autocal.handeye.rosbag_log import BagTopics
from colmap_autocal.handeye.search import SIGMA_MIN
from colmap_autocal.handeye.time_offset import SyncedLog, read_synchronized_log
from colmap_autocal.io.files import check_outputs_apart, check_replaceable_json, check_writable
from colmap_autocal.io.model import read_model
from colmap_autocal.reporting.json_report import REPORT_MARKERS, write_json_atomic
from colmap_autocal_cli.console import native_stderr_silenced
from colmap_autocal_cli.progress import SearchLevelProgress
from colmap_autocal_cli.upgrade import failed_checks

DESCRIPTION = "globally optimal hand-eye calibration from a metric model and a robot log"


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("handeye", help=DESCRIPTION, description=DESCRIPTION)
    parser.add_argument("model", help="metric, calibrated COLMAP model folder")
    parser.add_argument(
        "robot_log",
        help="robot log: CSV image_name,tx,ty,tz,qw,qx,qy,qz (base_from_gripper), TUM trajectory (.tum/.txt), "
        "JSON/YAML 4x4 matrices by image name, easy_handeye or MoveIt samples (.yaml), or a ROS bag",
    )
    parser.add_argument("--report", help="write the JSON report to this file")
    parser.add_argument("--baselines", action="store_true", help="add the OpenCV methods' results to the report")
    parser.add_argument("--workers", type=int, default=None, help="worker processes (default: all CPUs)")
    parser.add_argument("--sigma-min", type=float, default=SIGMA_MIN, help="half-side of the smallest rotation cube (rad)")
    parser.add_argument(
        "--max-seconds", type=float, default=DEFAULT_MAX_SECONDS,
        help=f"stop the search (reported uncertified) after this time (default {DEFAULT_MAX_SECONDS:g})",
    )
    parser.add_argument(
        "--max-correspondences", type=int, default=MAX_CORRESPONDENCES, help="per motion, a random subset beyond"
    )
    parser.add_argument(
        "--refine-intrinsics", action="store_true",
        help="the bundle refinement also frees fx, fy, cx, cy (when the model's K is doubtful)",
    )
    add_robot_log_arguments(parser)
    parser.add_argument("--skip-missing", action="store_true", help="ignore log images that are not in the model")
    parser.set_defaults(func=run_command)


def add_robot_log_arguments(parser: argparse.ArgumentParser) -> None:
    """How to read the robot log: shared by `handeye` and `run`."""
    parser.add_argument("--timestamps", help="CSV image_name,timestamp for matching a trajectory (TUM, bag) by time")
    parser.add_argument("--time-offset", type=float, metavar="S",
                        help="seconds added to an image's time to get the log's (default: estimated for a TUM/bag log)")
    parser.add_argument("--invert", action="store_true", help="the log holds gripper_from_base, not base_from_gripper")
    parser.add_argument("--pose-topic", metavar="TOPIC", help="bag: the geometry_msgs/PoseStamped topic of the gripper")
    parser.add_argument("--tf-frames", nargs=2, metavar=("BASE", "GRIPPER"), help="bag: the /tf frames of base and gripper")


def bag_topics(args: argparse.Namespace) -> BagTopics:
    base, gripper = args.tf_frames or (None, None)
    return BagTopics(args.pose_topic, base, gripper, getattr(args, "image_topic", None))


def sync_lines(synced: SyncedLog) -> list[str]:
    """What was done to the robot log's clock and direction, for the console."""
    lines = []
    if synced.estimate is not None:
        e = synced.estimate
        lines.append(f"robot log time offset {e.offset * 1e3:+.1f} ms (estimated over +-{e.window:g} s on {e.images} images; "
                     f"fast hand-eye residual {e.residual_at_zero:.3g} at 0, {e.residual:.3g} at the estimate; "
                     "--time-offset S fixes it)")
    elif synced.time_offset:
        lines.append(f"robot log time offset {synced.time_offset * 1e3:+.1f} ms (given)")
    if synced.direction is not None and synced.direction.looks_inverted:
        d = synced.direction
        lines.append(f"warning: the robot log looks inverted (residual {d.residual:.3g} as read, {d.residual_inverted:.3g} "
                     "inverted): is it gripper_from_base? then pass --invert")
    return lines


def _matrix(m: np.ndarray) -> str:
    return "\n".join("    " + " ".join(f"{x:12.6f}" for x in row) for row in m)


def certificate_lines(result) -> list[str]:
    """The motions' certificate (another objective than the paper's) and the robot check, for the console."""
    lines = []
    motion = result.motion_certificate
    if motion is not None:
        r = motion.rotation
        lines.append(f"motion certificate (L-inf angle(R_A R_X, R_X R_B) over the model's motions, not the epipolar "
                     f"objective): residual {r.residual_rad:.6g} rad, lower bound {r.lower_bound_rad:.6g} rad, "
                     f"{'certified' if r.certified else 'NOT certified'} in {r.seconds:.2f} s; model scale "
                     f"{motion.model_scale:.6g} robot units per model unit")
    if result.refined is not None:
        rests = " and ".join(f"the {n}" if n != "search" else "the paper's search" for n in result.rests_on) or "no certificate"
        budget = ""
        if result.stopped_by == "time_limit" and result.search_budget_seconds is not None:
            budget = f"; the paper's search stopped on its {result.search_budget_seconds:g} s limit, uncertified"
        lines.append(f"recommended X ({result.refined.residual}) rests on {rests} (the result check judges it){budget}")
        recommended = result.refined.cam_from_gripper
        optima = [("the paper's search", result.cam_from_gripper)]
        if motion is not None:
            optima.append(("the motion certificate", motion.cam_from_gripper))
        lines.append("certified optima from the recommended X (objectives that use the robot's motions as exact "
                     "disagree when its poses have errors): " + ", ".join(
                         f"{name} {rotation_distance_deg(x, recommended):.3g} deg / {np.linalg.norm(x[:3, 3] - recommended[:3, 3]):.3g}"
                         for name, x in optima) + " robot units")
    check = result.robot_check
    if check is not None and not check.consistent:
        lines.append(f"robot check: the tracks fit worse tied to the robot (bearing RMS {check.rms_tied_rad:.3g} rad) "
                     f"than with the model's cameras ({check.rms_free_rad:.3g}; F {check.statistic:.3g}): the robot's "
                     "poses have errors; the refined X corrects them")
    return lines


def announce_search(limit_seconds: float | None, motion) -> None:
    """One line on stderr before the paper's search: how long it may take, and whether an answer already holds."""
    held = ("the motion certificate holds already" if motion is not None and motion.certified
            else "no other certificate holds")
    if limit_seconds is None:
        print(f"hand-eye search (the paper's): no time limit; {held}", file=sys.stderr, flush=True)
        return
    until = datetime.datetime.now() + datetime.timedelta(seconds=limit_seconds)
    print(f"hand-eye search (the paper's): at most {limit_seconds:g} s, until {until:%H:%M:%S} (then reported "
          f"uncertified, the recommended X still written); {held}", file=sys.stderr, flush=True)


def run_command(args: argparse.Namespace) -> int:
    with native_stderr_silenced(not args.verbose):  # pycolmap's bundle adjustment log lines only with -v
        return _handeye(args)


def _handeye(args: argparse.Namespace) -> int:
    if args.workers is not None and args.workers < 1:
        raise AutocalError(f"--workers must be at least 1, got {args.workers}")
    if args.report:
        inputs = {"model": args.model, "robot log": args.robot_log, "timestamps file": args.timestamps}
        check_outputs_apart({"report": args.report}, inputs)
        check_writable(args.report, "report")
        check_replaceable_json(args.report, "report", REPORT_MARKERS)
    observations = read_model(args.model, undistort=True)
    timestamps = read_timestamps(args.timestamps) if args.timestamps else None
    synced = read_synchronized_log(
        args.robot_log, observations.image_names, observations.cam_from_world, image_timestamps=timestamps,
        time_offset=args.time_offset, invert=args.invert, bag=bag_topics(args),
    )
    log = synced.log
    data = handeye_data_from_model(
        observations, log, skip_unknown=args.skip_missing, max_correspondences=args.max_correspondences
    )
    search_progress = SearchLevelProgress()
    try:
        result = calibrate_hand_eye(
            data, baselines=args.baselines, sigma_min=args.sigma_min, workers=args.workers,
            max_seconds=args.max_seconds, refine_intrinsics=args.refine_intrinsics, on_search_start=announce_search,
            on_search_progress=search_progress,
        )
    finally:
        search_progress.close()
    flags = handeye_checks(result)
    if args.report:
        write_json_atomic(args.report, {
            **report(result, data, model=args.model, robot_log=args.robot_log), "checks": flags_report(flags)
        })
    status = "certified" if result.certified else f"NOT certified: {result.stop_reason}"
    for line in sync_lines(synced):
        print(line)
    print(f"hand-eye calibration: {data.num_motions} motions, {data.num_correspondences} correspondences")
    print("cam_from_gripper (translation in robot units):")
    print(_matrix(result.cam_from_gripper))
    print(
        f"L-inf epipolar residual {result.residual_linf_rad:.6g} rad ({np.degrees(result.residual_linf_rad):.4g} deg), "
        f"lower bound {result.lower_bound_rad:.6g} rad; {status}"
    )
    print(f"{result.nodes} cubes, {result.lps} LPs, {result.seconds:.1f} s on {result.workers} worker(s)")
    for line in certificate_lines(result):
        print(line)
    if result.refined is not None:
        r = result.refined
        print(f"refined cam_from_gripper ({r.residual} least squares from the {r.started_from} solution; "
              "recommended, not certified):")
        print(_matrix(r.cam_from_gripper))
        if r.intrinsics is not None:
            for k in r.intrinsics:
                print(f"  refined intrinsics: fx {k[0]:.3f} fy {k[1]:.3f} cx {k[2]:.3f} cy {k[3]:.3f}")
        print(
            f"  RMS residual {r.residual_rms_rad:.3g} rad (noise estimate {r.noise_rad:.3g}), L-inf {r.residual_linf_rad:.6g} rad; "
            f"1-sigma rotation {r.rotation_std_deg:.3g} deg, translation {r.translation_std:.3g} robot units"
        )
    for b in result.baselines:
        print(f"  OpenCV {b.method:<10} residual {b.residual_linf_rad:.6g} rad{'' if b.chirality_ok else ' (violates chirality)'}")
    if args.report:
        print(f"report: {args.report}")
    return failed_checks("handeye", flags)
