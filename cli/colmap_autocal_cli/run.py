"""`colmap-autocal run`: calibrate a scene folder end to end (images, optional model and robot log)."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import TextIO

import numpy as np

from colmap_autocal.bnb.search import Progress
from colmap_autocal.errors import AutocalError, naming
from colmap_autocal.handeye.calibrate import DEFAULT_MAX_SECONDS, RUN_SEARCH_BUDGET_SECONDS
from colmap_autocal.handeye.rosbag_log import extract_images
from colmap_autocal.handeye.search import SearchProgress
from colmap_autocal.handeye.time_offset import RobotLogOptions
from colmap_autocal.io.undistort import check_undistort_output, undistort_model
from colmap_autocal.pipeline.scene import (
    IMAGES_FOLDER,
    SceneOptions,
    SceneProgress,
    SceneResult,
    run_scene,
    scene_paths,
)
from colmap_autocal.stratified.upgrade import UpgradeOptions
from colmap_autocal_cli.console import native_stderr_silenced
from colmap_autocal_cli.handeye import add_robot_log_arguments, bag_topics, certificate_lines
from colmap_autocal_cli.progress import Bar, GapProgress, SearchLevelProgress, new_bar
from colmap_autocal_cli.upgrade import (
    EPILOG,
    add_camera_arguments,
    add_search_arguments,
    add_strict_argument,
    add_undistort_arguments,
    aspect_line,
    failed_checks,
    options_from_args,
    ranges_lines,
    std_lines,
    undistorted_line,
)

DESCRIPTION = "calibrate a scene folder end to end (images, optional model and robot log)"

RUN_EPILOG = """\
Scene folder: SCENE/images/ (required), optionally SCENE/sparse/0/ (a COLMAP model, used
as it is) or SCENE/database.db (COLMAP matches), optionally SCENE/robot_poses.csv
(hand-eye calibration). Without a model or database COLMAP runs first (SIFT, matching,
incremental mapping; one shared camera, no trusted focal length). Everything is
written to SCENE/autocal/ (metric model in sparse/, report.json, report.html,
points.ply, cameras.ply); nothing else under SCENE/ is touched.

""" + EPILOG

STEP_FORMAT = "{desc} |{bar}| {n_fmt}/{total_fmt}{postfix}"  # postfix: the stage's clock


class ConsoleProgress(SceneProgress):
    """Counted steps as tqdm bars; branch and bounds through GapProgress (stderr, terminals only)."""

    def __init__(self, gap: GapProgress, stream: TextIO | None = None, enabled: bool | None = None) -> None:
        self.gap = gap
        self.stream = sys.stderr if stream is None else stream
        self.enabled = self.stream.isatty() if enabled is None else enabled
        self.levels = SearchLevelProgress(self.stream, self.enabled)
        self.stage: str | None = None
        self.bar: Bar | None = None
        # By stage: a step interrupted by a search keeps its clock on its new bar (tqdm's would restart).
        self.started: dict[str, float] = {}

    def step(self, stage: str, done: int, total: int) -> None:
        if not self.enabled:
            return
        if stage != self.stage:
            self._end_line()
            self.gap.break_line()
            self.levels.close()
            self.stage = stage
        now = time.monotonic()
        elapsed = f"{now - self.started.setdefault(stage, now):.1f} s"
        if self.bar is None:
            self.bar = new_bar(f"{stage:>34}", total, self.stream, STEP_FORMAT, done, elapsed)
        else:
            self.bar.set_postfix_str(elapsed, refresh=False)
            self.bar.update(done - self.bar.n)
        if done >= total:
            self._end_line()

    def _end_line(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None
        self.stage = None

    def search(self, stage: str, state: Progress | None) -> None:
        self._end_line()
        self.gap(stage, state)

    def handeye(self, state: SearchProgress) -> None:
        self._end_line()
        self.levels(state)


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "run", help=DESCRIPTION, description=DESCRIPTION, epilog=RUN_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("scene", help="scene folder with images/ (optionally sparse/0 or database.db, robot_poses.csv)")
    add_scene_arguments(parser)
    parser.add_argument("--handeye-workers", type=int, metavar="N", help="processes of the hand-eye search (default: all CPUs)")
    parser.add_argument("--robot-log", metavar="PATH",
                        help="robot log in any format (CSV, TUM, JSON/YAML, samples, ROS bag) instead of SCENE/robot_poses.csv")
    parser.add_argument("--image-topic", metavar="TOPIC",
                        help="bag: write this Image/CompressedImage topic into SCENE/images/ named by stamp (ns) first")
    add_robot_log_arguments(parser)
    add_undistort_arguments(parser)
    parser.add_argument("--largest", action="store_true",
                        help="calibrate only the main model (SCENE/sparse/0 or the mapper's largest), not the other "
                        "sub-models (SCENE/autocal/submodels/<k>)")
    parser.set_defaults(func=run_command, text=False)


def add_scene_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of a scene run that :func:`scene_upgrade_options` and the scene options read (run, batch)."""
    add_search_arguments(parser)
    add_strict_argument(parser)
    parser.add_argument("--no-bundle-adjust", action="store_true",
                        help="keep the certified K of the metric stage (no pycolmap bundle adjustment)")
    parser.add_argument("--matcher", choices=("exhaustive", "sequential"), default="exhaustive",
                        help="COLMAP matcher when COLMAP runs (default exhaustive; sequential for video)")
    parser.add_argument("--refine-distortion", action="store_true",
                        help="bundle adjustment also refines radial and tangential distortion (OPENCV camera)")
    add_camera_arguments(parser)
    parser.add_argument("--skip-missing", action="store_true", help="ignore robot log images that are not in the model")
    parser.add_argument("--handeye-max-seconds", type=float, default=DEFAULT_MAX_SECONDS, metavar="S",
                        help=f"stop the hand-eye search (reported uncertified) after this time (default {DEFAULT_MAX_SECONDS:g})")
    parser.add_argument("--handeye-full-search", action="store_true",
                        help="run the paper's hand-eye search to --handeye-max-seconds even when the motion certificate "
                        f"holds (default: it stops after {RUN_SEARCH_BUDGET_SECONDS:g} s then)")
    parser.add_argument("--seed", type=int, default=0, help="COLMAP mapper's random seed (default 0)")


def scene_upgrade_options(args: argparse.Namespace) -> UpgradeOptions:
    """The upgrade options of a scene run: bundle adjustment on unless --no-bundle-adjust."""
    if args.refine_distortion and args.no_bundle_adjust:
        raise AutocalError("--refine-distortion needs bundle adjustment (drop --no-bundle-adjust)")
    args.bundle_adjust = not args.no_bundle_adjust
    return options_from_args(args)


def scene_options(args: argparse.Namespace) -> SceneOptions:
    if args.handeye_workers is not None and args.handeye_workers < 1:
        raise AutocalError(f"--handeye-workers must be at least 1, got {args.handeye_workers}")
    return SceneOptions(
        upgrade=scene_upgrade_options(args), matcher=args.matcher, seed=args.seed, skip_missing_poses=args.skip_missing,
        handeye_workers=args.handeye_workers, handeye_max_seconds=args.handeye_max_seconds, largest=args.largest,
        handeye_budget_if_certified=None if args.handeye_full_search else RUN_SEARCH_BUDGET_SECONDS,
        robot_log=RobotLogOptions(
            path=Path(args.robot_log) if args.robot_log else None, timestamps=Path(args.timestamps) if args.timestamps else None,
            time_offset=args.time_offset, invert=args.invert, bag=bag_topics(args),
        ),
    )


def _k_line(label: str, K) -> str:
    K = np.asarray(K, float)
    return f"  {label:<34} fx {K[0, 0]:9.3f}  fy {K[1, 1]:9.3f}  cx {K[0, 2]:8.3f}  cy {K[1, 2]:8.3f}"


def summary(result: SceneResult) -> str:
    report, upgrade = result.report, result.upgrade
    lines = [f"scene {result.scene_dir}: {report['source_description']}",
             f"  {upgrade.num_images} images, {upgrade.num_points} points, {upgrade.num_observations} observations"]
    if report.get("input_K") is not None:
        lines.append(_k_line("K of the input model (COLMAP):", report["input_K"]))
    if len(upgrade.cameras) > 1:
        for calibration, K in zip(upgrade.cameras, upgrade.K_written):
            group = calibration.group
            status = "certified" if calibration.certified else calibration.message or "NOT certified"
            lines.append(_k_line(f"camera {group.camera_id} ({group.key}, {len(group.views)} images):", K) + f"  [{status}]")
    else:
        lines.append(_k_line("K certified (metric stage):", upgrade.K_certified))
        if upgrade.bundle_adjustment is not None:
            lines.append(_k_line("K after bundle adjustment:", upgrade.K))
    if upgrade.bundle_adjustment is not None and upgrade.bundle_adjustment.aspect_test is not None:
        lines.append(f"  {aspect_line(upgrade.bundle_adjustment.aspect_test)}")
    lines += std_lines(upgrade)
    for stage in ("affine", "metric"):
        s = getattr(upgrade, stage)
        status = "certified" if s.certified else f"NOT certified ({s.stop_reason})"
        lines.append(f"  {stage:<7} {status}: gap {s.upper_bound - s.lower_bound:.2e}, {s.nodes} nodes, {s.seconds:.2f} s")
    errors = report["reprojection_error_pixels"]
    if errors["before"] and errors["after"]:
        lines.append(f"  reprojection error (px, mean over observations): before {errors['before']['mean']:.3f}, "
                     f"after {errors['after']['mean']:.3f}")
    if result.handeye is not None:
        he = result.handeye
        status = "certified" if he.certified else f"NOT certified: {he.stop_reason}"
        t = he.cam_from_gripper[:3, 3]
        lines.append(f"  hand-eye: L-inf residual {np.degrees(he.residual_linf_rad):.4g} deg, {status}; "
                     f"t_cam_from_gripper ({t[0]:.4f}, {t[1]:.4f}, {t[2]:.4f}) robot units")
        refined = he.refined
        if refined is not None:
            t = refined.cam_from_gripper[:3, 3]
            lines.append(f"  hand-eye refined ({refined.residual} least squares, recommended, not certified): "
                         f"t_cam_from_gripper ({t[0]:.4f}, {t[1]:.4f}, {t[2]:.4f}), 1-sigma "
                         f"{refined.rotation_std_deg:.2g} deg / {refined.translation_std:.2g} robot units")
        lines.extend(f"  {line}" for line in certificate_lines(he))
    lines.extend(ranges_lines(upgrade))
    for message in upgrade.warnings:
        lines.append(f"  warning: {message}")
    for sub in report["submodels"][1:]:
        status = sub["error"] or ("certified" if sub["certified"] else "NOT certified")
        f = ", ".join(f"fx {K[0][0]:.3f}" for K in sub["K"] or [])
        lines.append(f"  sub-model {sub['name']} ({sub['registered_images']} images): {status} {f} -> {sub['output']}")
    stages = ", ".join(f"{k} {v:.1f}" for k, v in result.stage_seconds.items() if k != "total")
    lines.append(f"  time: {result.seconds:.1f} s ({stages})")
    lines.append(f"  results in {result.output_dir}: sparse/, report.json, report.html, points.ply, cameras.ply")
    return "\n".join(lines)


def run_command(args: argparse.Namespace) -> int:
    options = scene_options(args)
    if args.image_topic:
        if not args.robot_log:
            raise AutocalError("--image-topic reads the bag given by --robot-log")
        extract_images(Path(args.robot_log), args.image_topic, Path(args.scene) / IMAGES_FOLDER)
    paths = scene_paths(args.scene)
    if args.undistort_to is not None:  # checked before any work; SCENE/autocal/ is replaced by every run
        check_undistort_output(args.undistort_to, {
            "images": paths["images"], "scene model": paths["model"], "database": paths["database"],
            "scene output": paths["output"],
        })
    with native_stderr_silenced(not args.verbose):  # COLMAP's own log lines only with -v
        with GapProgress({"affine": options.upgrade.affine_epsilon, "metric": options.upgrade.metric_epsilon}) as gap:
            with naming(args.scene):
                result = run_scene(args.scene, options, progress=ConsoleProgress(gap))
    print(summary(result))
    if args.undistort_to is not None:
        print(undistorted_line(undistort_model(paths["sparse"], paths["images"], args.undistort_to)))
    return failed_checks("run", result.checks)
