"""Entry point of the ``colmap-autocal`` command: a thin layer over the library.

Each subcommand lives in its own module exposing ``add_parser(subparsers)``, which
registers the parser and sets ``func`` to a callable ``(args) -> int``.

Whatever stops a command reaches the user as one line on stderr with the exit code of
docs/design.md 3.2: bad input (AutocalError, or an operating-system error on a named
file) 2, Ctrl-C 130, SIGTERM 143 and SIGHUP 129 (raised as :class:`Terminated`, so
that every ``finally`` runs: staging folders go, worker processes are shut down), and
an internal error 4 (its traceback with ``-v``).
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import signal
import sys
import threading
import traceback
from collections.abc import Iterator

from colmap_autocal.errors import AutocalError
from colmap_autocal_cli import batch, compare, handeye, run, upgrade

SUBCOMMANDS = (upgrade, handeye, run, compare, batch)

EXIT_BAD_INPUT = 2
EXIT_INTERNAL_ERROR = 4
EXIT_INTERRUPTED = 128 + signal.SIGINT
# Signals that end a run like Ctrl-C does; each exits with 128 + its number, the shell's convention.
STOP_SIGNALS = (signal.SIGTERM, signal.SIGHUP)


class Terminated(BaseException):
    """SIGTERM or SIGHUP arrived.  A BaseException like KeyboardInterrupt: no ``except Exception`` swallows it."""

    def __init__(self, signum: int) -> None:
        super().__init__(signum)
        self.signum = signum


def _raise_terminated(signum: int, _frame) -> None:
    raise Terminated(signum)


@contextlib.contextmanager
def stop_signals_raise() -> Iterator[None]:
    """SIGTERM and SIGHUP raise :class:`Terminated` in the main thread while the command runs.

    The default action kills the process at once (pycolmap's glog handler first prints a
    C++ stack trace), leaving staging folders and a half-built COLMAP database behind.
    """
    if threading.current_thread() is not threading.main_thread():  # only the main thread may set handlers
        yield
        return
    previous = {signum: signal.signal(signum, _raise_terminated) for signum in STOP_SIGNALS}
    try:
        yield
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)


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


def os_error_line(error: OSError) -> str:
    """An operating-system error as 'FILE: problem' (the files it names, its strerror)."""
    names = [str(name) for name in (error.filename, error.filename2) if name is not None]
    problem = error.strerror or str(error)
    return f"{' -> '.join(names)}: {problem}" if names else problem


def one_line(text: object) -> str:
    """``text`` with its line breaks and runs of blanks made single spaces."""
    return " ".join(str(text).split())


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING,
        format="%(levelname)s %(name)s: %(message)s",
    )
    prefix = f"colmap-autocal {args.command}"
    try:
        with stop_signals_raise():
            return int(args.func(args) or 0)
    except AutocalError as error:
        print(f"{prefix}: error: {one_line(error)}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except OSError as error:  # a file the library met without naming it (permissions, a full disk)
        print(f"{prefix}: error: {one_line(os_error_line(error))}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print(f"{prefix}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except Terminated as stop:
        print(f"{prefix}: stopped by {signal.Signals(stop.signum).name}", file=sys.stderr)
        return 128 + stop.signum
    except Exception as error:  # a bug: one line for the user, the traceback with -v
        if args.verbose:
            traceback.print_exc()
        print(f"{prefix}: internal error ({type(error).__name__}: {one_line(error)}); please report it, with the traceback "
              "that -v prints", file=sys.stderr)
        return EXIT_INTERNAL_ERROR


if __name__ == "__main__":
    sys.exit(main())
