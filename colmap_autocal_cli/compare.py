"""`colmap-autocal compare`: compare with COLMAP's own self-calibration on a scene folder."""

from __future__ import annotations

import argparse

from colmap_autocal.errors import AutocalError

DESCRIPTION = "compare with COLMAP's own self-calibration on a scene folder"


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("compare", help=DESCRIPTION, description=DESCRIPTION)
    parser.add_argument("scene", help="scene folder with images/")
    parser.set_defaults(func=run_command)


def run_command(args: argparse.Namespace) -> int:
    raise AutocalError("not yet available in this version (issue 6)")
