"""`colmap-autocal handeye`: globally optimal hand-eye calibration from a metric model and a robot log."""

from __future__ import annotations

import argparse

from colmap_autocal.errors import AutocalError

DESCRIPTION = "globally optimal hand-eye calibration from a metric model and a robot log"


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("handeye", help=DESCRIPTION, description=DESCRIPTION)
    parser.add_argument("model", help="metric, calibrated COLMAP model folder")
    parser.add_argument("robot_log", help="robot log (CSV image_name,tx,ty,tz,qw,qx,qy,qz)")
    parser.add_argument("--report", help="write the JSON report to this file")
    parser.set_defaults(func=run_command)


def run_command(args: argparse.Namespace) -> int:
    raise AutocalError("not yet available in this version (issue 5)")
