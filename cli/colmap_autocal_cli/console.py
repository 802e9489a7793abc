"""What the console shows besides the summaries: C++ libraries' log lines kept off the terminal."""

from __future__ import annotations

import contextlib
import logging
import os
import sys
from collections.abc import Iterator


@contextlib.contextmanager
def native_stderr_silenced(enabled: bool = True) -> Iterator[None]:
    """Send what C++ libraries write to file descriptor 2 (COLMAP's log lines) to /dev/null.

    pycolmap's own settings cannot do it (pycolmap 4.2.1, tested in a subprocess with fd 2
    captured): ``pycolmap.logging.minloglevel = 2``, or ``alsologtostderr = False``,
    silences feature extraction, matching and incremental mapping, but every
    ``pycolmap.bundle_adjustment`` call resets minloglevel to 0, alsologtostderr to True
    and log_dir to "" before it logs, so its own lines and everything after it reach fd 2
    again.  ``stderrthreshold = 3``, ``logtostderr = False`` and ``verbose_level = -1``
    leave every INFO line on fd 2; ``logtostdout`` moves them to stdout, the summary's.
    So the descriptor itself is redirected; Python's stderr (progress bars, log records,
    error messages) keeps the original terminal through a duplicate of it.  A Python stderr
    that does not write to fd 2 (pytest's capture, a caller's StringIO) is left as it is.
    """
    if not enabled:
        yield
        return
    sys.stderr.flush()
    saved = os.dup(2)
    devnull = os.open(os.devnull, os.O_WRONLY)
    original = sys.stderr
    if not _writes_to_fd2(original):
        try:
            os.dup2(devnull, 2)
            yield
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            os.close(devnull)
        return
    python_stderr = os.fdopen(os.dup(saved), "w", buffering=1)
    handlers = [h for h in logging.getLogger().handlers if isinstance(h, logging.StreamHandler) and h.stream is original]
    try:
        os.dup2(devnull, 2)
        sys.stderr = python_stderr
        for handler in handlers:
            handler.setStream(python_stderr)
        yield
    finally:
        python_stderr.flush()
        os.dup2(saved, 2)
        sys.stderr = original
        for handler in handlers:
            handler.setStream(original)
        python_stderr.close()
        os.close(saved)
        os.close(devnull)


def _writes_to_fd2(stream) -> bool:
    try:
        return stream.fileno() == 2
    except (AttributeError, OSError, ValueError):  # io.UnsupportedOperation: no descriptor behind it
        return False
