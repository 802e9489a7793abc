"""`colmap-autocal upgrade`: upgrade an uncalibrated COLMAP model to metric with certified intrinsics."""

from __future__ import annotations

import argparse

from colmap_autocal.errors import AutocalError

DESCRIPTION = "upgrade an uncalibrated COLMAP model to metric with certified intrinsics"


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("upgrade", help=DESCRIPTION, description=DESCRIPTION)
    parser.add_argument("input", help="COLMAP model folder (bin or txt) or database.db")
    parser.add_argument("output", help="folder that receives the metric COLMAP model")
    parser.add_argument("--report", help="write the JSON report to this file")
    parser.set_defaults(func=run_command)


def run_command(args: argparse.Namespace) -> int:
    raise AutocalError("not yet available in this version (issue 4)")
