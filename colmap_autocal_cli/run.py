"""`colmap-autocal run`: calibrate a scene folder end to end (images, optional model and robot log)."""

from __future__ import annotations

import argparse

from colmap_autocal.errors import AutocalError

DESCRIPTION = "calibrate a scene folder end to end (images, optional model and robot log)"


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("run", help=DESCRIPTION, description=DESCRIPTION)
    parser.add_argument("scene", help="scene folder with images/ (optionally sparse/0, robot_poses.csv)")
    parser.set_defaults(func=run_command)


def run_command(args: argparse.Namespace) -> int:
    raise AutocalError("not yet available in this version (issue 6)")
