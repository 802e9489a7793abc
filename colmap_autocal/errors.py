"""Errors that reach the user as one clear line, never a traceback."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path


class AutocalError(Exception):
    """A problem with the user's input or with the data it holds.

    The CLI prints ``str(error)`` and exits non-zero; the message names the file
    (when there is one) and the problem.
    """

    def __init__(self, problem: str, path: str | Path | None = None) -> None:
        self.problem = problem
        self.path = None if path is None else Path(path)
        super().__init__(f"{self.path}: {problem}" if self.path is not None else problem)


@contextlib.contextmanager
def naming(path: str | Path) -> Iterator[None]:
    """Give an AutocalError raised inside without a path the path ``path`` (the input its data came from).

    Deep in the numerics a problem of the data (too few views of a camera, a degenerate
    motion) is found where the file is no longer known; the user still needs to know which.
    """
    try:
        yield
    except AutocalError as error:
        if error.path is not None:
            raise
        raise AutocalError(error.problem, path) from error
