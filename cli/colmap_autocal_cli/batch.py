"""`colmap-autocal batch`: `run` on many scene folders at once, on a Dask scheduler."""

from __future__ import annotations

import argparse
import logging
import os
import sys
from pathlib import Path

from colmap_autocal.handeye.calibrate import RUN_SEARCH_BUDGET_SECONDS
from colmap_autocal.pipeline.batch import SUMMARY_CSV, SUMMARY_HTML, BatchOptions, SceneRow, run_batch, summary_text
from colmap_autocal.pipeline.scene import SceneOptions
from colmap_autocal_cli.console import native_stderr_silenced
from colmap_autocal_cli.progress import new_bar
from colmap_autocal_cli.run import add_scene_arguments, scene_upgrade_options

DESCRIPTION = "run `run` on many scene folders at once, on a Dask cluster (local by default)"

SOME_FAILED = 1  # the batch ran and wrote its summary, but some scenes failed; 2: the batch did not run

BATCH_EPILOG = f"""\
Every SCENE is a scene folder as for `colmap-autocal run` (its results go to
SCENE/autocal/). Scenes run as Dask tasks, one BLAS thread and one hand-eye process
each: on a distributed.LocalCluster of this machine (--workers processes, one thread
each), or on the Dask scheduler at --scheduler ADDRESS (e.g. tcp://scheduler-host:8786),
whose workers must have colmap-autocal installed and see the scene folders at the
same absolute paths. A failing scene is a failed row of the summary (with its
one-line error); the others go on. The summary table is printed and written
atomically to DIR/{SUMMARY_CSV} and DIR/{SUMMARY_HTML}.

Exit code: 0 when every scene succeeded, {SOME_FAILED} when some failed (the summary
is still written), 2 when the batch could not start (bad arguments, a summary path
on or inside a scene folder, an unreachable scheduler).
"""

STEP_FORMAT = "{desc} |{bar}| {n_fmt}/{total_fmt} scenes{postfix}"


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "batch", help=DESCRIPTION, description=DESCRIPTION, epilog=BATCH_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("scenes", nargs="+", metavar="SCENE", help="scene folders (as for `run`)")
    parser.add_argument("--scheduler", metavar="ADDRESS",
                        help="Dask scheduler address (default: a LocalCluster on this machine)")
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1, metavar="N",
                        help="worker processes of the LocalCluster (default: the number of CPUs)")
    parser.add_argument("--summary", default=".", metavar="DIR",
                        help=f"folder of {SUMMARY_CSV} and {SUMMARY_HTML} (default: the current folder)")
    # The scene options of `run` that apply to every scene alike: each scene's own robot log is
    # SCENE/robot_poses.csv, and every task runs one hand-eye process.
    add_scene_arguments(parser)
    parser.set_defaults(func=batch_command, text=False)


class SceneBar:
    """A tqdm bar over finished scenes (terminals only), the last one and the failures as postfix."""

    def __init__(self, total: int) -> None:
        self.bar = new_bar("batch", total, sys.stderr, STEP_FORMAT) if sys.stderr.isatty() else None
        self.failed = 0

    def __call__(self, row: SceneRow) -> None:
        self.failed += not row.ok
        if self.bar is not None:
            self.bar.set_postfix_str(f"last {Path(row.scene).name} {row.status}, {self.failed} failed", refresh=False)
            self.bar.update(1)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _no_kill_notices(record: logging.LogRecord) -> bool:
    """False for the nanny's notice that it kills a busy worker: after Ctrl-C or SIGTERM that is
    the shutdown asked for (a worker inside a C++ call does not stop by itself), not news."""
    return "still alive after" not in record.getMessage()


def scene_options(args: argparse.Namespace) -> SceneOptions:
    return SceneOptions(upgrade=scene_upgrade_options(args), matcher=args.matcher, seed=args.seed,
                        skip_missing_poses=args.skip_missing, handeye_workers=1,
                        handeye_max_seconds=args.handeye_max_seconds,
                        handeye_budget_if_certified=None if args.handeye_full_search else RUN_SEARCH_BUDGET_SECONDS)


def batch_command(args: argparse.Namespace) -> int:
    options = BatchOptions(scene=scene_options(args), scheduler=args.scheduler, workers=args.workers,
                           summary_dir=Path(args.summary))
    # COLMAP's and Dask's own log lines only with -v: local workers inherit the silenced descriptor,
    # and the bar, made inside, draws on the duplicate of the terminal.  Importing distributed sets
    # its loggers to INFO, and its start and shutdown chatter would reach the root handler.
    if not args.verbose:
        import distributed  # noqa: F401 - deferred: a heavy import only this command needs

        logging.getLogger("distributed").setLevel(logging.WARNING)
        logging.getLogger("distributed.nanny").addFilter(_no_kill_notices)
    with native_stderr_silenced(not args.verbose):
        bar = SceneBar(len(args.scenes))
        try:
            result = run_batch(args.scenes, options, on_row=bar)
        finally:
            bar.close()
    print(summary_text(result.rows))
    print(f"summary: {result.summary_csv}, {result.summary_html} ({result.seconds:.1f} s)")
    if result.failed:
        print(f"colmap-autocal batch: {len(result.failed)} of {len(result.rows)} scene(s) failed", file=sys.stderr)
        return SOME_FAILED
    return 0
