"""Errors that reach the user as one clear line, never a traceback."""

from __future__ import annotations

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
