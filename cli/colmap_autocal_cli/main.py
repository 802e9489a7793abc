"""Entry point of the ``colmap-autocal`` command: a thin layer over the library.

Each subcommand lives in its own module exposing ``add_parser(subparsers)``, which
registers the parser and sets ``func`` to a callable ``(args) -> int``.
"""

from __future__ import annotations

import argparse
import logging
import sys

from colmap_autocal.errors import AutocalError
from colmap_autocal_cli import batch, compare, handeye, run, upgrade

SUBCOMMANDS = (upgrade, handeye, run, compare, batch)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="colmap-autocal",
        description="Globally optimal self-calibration and hand-eye calibration for COLMAP models.",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="log progress details")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    subparsers.required = True
    for module in SUBCOMMANDS:
        module.add_parser(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING,
        format="%(levelname)s %(name)s: %(message)s",
    )
    try:
        return int(args.func(args) or 0)
    except AutocalError as error:
        print(f"colmap-autocal {args.command}: error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"colmap-autocal {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
