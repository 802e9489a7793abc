"""`colmap-autocal compare`: compare with COLMAP's own self-calibration on a scene folder."""

from __future__ import annotations

import argparse

from colmap_autocal.errors import naming
from colmap_autocal.pipeline.compare import compare_scene, format_table
from colmap_autocal.pipeline.scene import scene_paths
from colmap_autocal_cli.console import native_stderr_silenced
from colmap_autocal_cli.progress import GapProgress
from colmap_autocal_cli.run import ConsoleProgress
from colmap_autocal_cli.upgrade import EPILOG, add_search_arguments, options_from_args

DESCRIPTION = "compare with COLMAP's own self-calibration on a scene folder"

COMPARE_EPILOG = """\
On the same matches (SCENE/database.db, or the features and matches of a previous
`colmap-autocal run`, or new SIFT + matching), runs COLMAP's incremental mapper
(focal refined from its default prior 1.2 x the larger image side, principal point
fixed at the centre), COLMAP's view-graph calibration + global mapping, and
colmap-autocal (stratified upgrade of the incremental model, certified K, then
bundle adjustment). Prints the table and writes it to SCENE/autocal/compare.json;
work files go to SCENE/autocal/compare/.

""" + EPILOG


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "compare", help=DESCRIPTION, description=DESCRIPTION, epilog=COMPARE_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("scene", help="scene folder with images/ (optionally database.db)")
    add_search_arguments(parser)
    parser.add_argument("--truth", metavar="TRUTH.json",
                        help="ground truth: JSON with K (3x3) or params [fx, fy, cx, cy] (e.g. a sample scene's truth.json)")
    parser.add_argument("--matcher", choices=("exhaustive", "sequential"), default="exhaustive",
                        help="COLMAP matcher when features are matched anew (default exhaustive)")
    parser.add_argument("--seed", type=int, default=0, help="random seed of the mappers (default 0)")
    parser.set_defaults(func=run_command, text=False, bundle_adjust=True, refine_distortion=False, single_camera=False)


def run_command(args: argparse.Namespace) -> int:
    options = options_from_args(args)
    with native_stderr_silenced(not args.verbose):  # COLMAP's own log lines only with -v
        with GapProgress({"affine": options.affine_epsilon, "metric": options.metric_epsilon}) as gap:
            with naming(args.scene):
                comparison = compare_scene(args.scene, truth_path=args.truth, options=options, matcher=args.matcher,
                                           seed=args.seed, progress=ConsoleProgress(gap))
    print(format_table([comparison]))
    print(f"table: {scene_paths(args.scene)['compare_json']}")
    return 0
