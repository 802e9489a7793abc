"""Files the tool writes: path guards against its inputs, atomic writes, locks.

Every output path is checked against every input before any work starts, through
symlinks, so that no result can land on, inside or around what the user gave.
Files and model folders are written atomically (a temporary sibling renamed into
place); what a killed run leaves beside an output is cleaned up, or restored, by the
next write of that output.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import glob
import json
import logging
import os
import shutil
import signal
import tempfile
import threading
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path

from colmap_autocal.errors import AutocalError

logger = logging.getLogger(__name__)

# Open lock descriptors of this process by resolved folder: flock is per open file,
# so a second lock of a folder this process already holds would wait for itself.
_HELD_LOCKS: dict[Path, tuple[int, int]] = {}


def resolved(path: str | Path) -> Path:
    """``path`` made absolute with every symlink followed; AutocalError for a loop."""
    try:
        return Path(path).resolve()
    except (RuntimeError, OSError) as error:  # RuntimeError: a symlink loop (Python < 3.13)
        raise AutocalError("cannot resolve this path (a symlink loop?)", path) from error


def _related(output: Path, source: Path, output_is_folder: bool) -> str | None:
    if output == source:
        return "is"
    if source in output.parents:
        return "lies inside"
    if output_is_folder and output in source.parents:
        return "contains"
    return None


def check_outputs_apart(
    outputs: Mapping[str, str | Path], inputs: Mapping[str, str | Path | None], *, folders: frozenset[str] = frozenset()
) -> None:
    """AutocalError when an output is an input, lies inside one, or (for output folders) contains one.

    ``outputs`` and ``inputs`` map a label (``"--report"``, ``"robot log"``) to a path;
    ``folders`` names the outputs that are folders (replaced whole, so they may not hold
    an input either).  Paths are compared after following symlinks; a database's
    ``-wal`` and ``-shm`` companions count as inputs too.
    """
    sources: dict[str, Path] = {}
    for label, path in inputs.items():
        if path is None:
            continue
        sources[label] = resolved(path)
        if Path(path).suffix == ".db":
            for companion in ("-wal", "-shm", "-journal"):
                sources[f"{label} ({companion[1:]} file)"] = resolved(str(path) + companion)
    for out_label, out_path in outputs.items():
        output = resolved(out_path)
        for in_label, source in sources.items():
            relation = _related(output, source, out_label in folders)
            if relation is not None:
                raise AutocalError(
                    f"refusing to write the {out_label} here: it {relation} the {in_label} {source}; choose another path",
                    out_path,
                )


def check_writable(path: str | Path, what: str = "file", *, folder: bool = False) -> None:
    """AutocalError unless ``path`` (a file, or a folder when ``folder``) can be created, by a probe.

    Called before any work, so that an unwritable output is found in a second, not after
    the search.
    """
    path = Path(path)
    target = resolved(path)
    if target.is_dir() and not folder:
        raise AutocalError(f"the {what} path is a folder; give a file name", path)
    if target.exists() and not target.is_dir() and folder:
        raise AutocalError(f"the {what} exists and is not a folder", path)
    folder = target.parent
    existing = folder
    while not existing.exists():
        existing = existing.parent
    if not existing.is_dir():
        raise AutocalError(f"cannot create the {what}: {existing} is not a folder", path)
    try:
        if existing == folder:
            handle, probe = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".probe", dir=folder)
            os.close(handle)
            os.unlink(probe)
        else:
            os.rmdir(tempfile.mkdtemp(prefix=".colmap-autocal-probe-", dir=existing))
    except OSError as error:
        raise AutocalError(f"cannot write the {what} here ({error.strerror})", path) from error


def check_replaceable(folder: str | Path, expected: frozenset[str], holds: str) -> None:
    """AutocalError when the existing ``folder`` holds entries outside ``expected`` (it would be replaced whole).

    ``holds`` names what the folder may hold, for the message ("a COLMAP model").
    """
    target = resolved(folder)
    if not target.exists():
        return
    if not target.is_dir():
        raise AutocalError("the output exists and is not a folder", folder)
    foreign = sorted(p.name for p in target.iterdir() if p.name not in expected)
    if foreign:
        raise AutocalError(
            f"the output folder holds files that are not {holds} ({', '.join(foreign[:3])}); refusing to replace it",
            folder,
        )


MAX_REPLACED_JSON_BYTES = 256 * 2**20  # larger than any report; a bigger file is not one of ours


def check_replaceable_json(path: str | Path, what: str, markers: frozenset[str]) -> None:
    """AutocalError when ``path`` exists and is not a JSON object holding one of ``markers`` (keys of our reports).

    The file rule of :func:`check_replaceable`: an existing report is replaced, anything
    else a user points ``--report`` at by mistake (notes, a config, a robot log) is kept.
    """
    target = resolved(path)
    if not target.is_file():
        return
    refusal = f"the {what} exists and is not a colmap-autocal JSON report; refusing to replace it (move it, or choose another path)"
    if target.stat().st_size > MAX_REPLACED_JSON_BYTES:
        raise AutocalError(refusal, path)
    try:
        data = json.loads(target.read_bytes())
    except (OSError, ValueError):  # ValueError: not JSON, or not UTF-8
        raise AutocalError(refusal, path) from None
    if not isinstance(data, dict) or not markers & data.keys():
        raise AutocalError(refusal, path)


def _user_permissions(path: Path, folder: bool) -> None:
    # mkstemp and mkdtemp create private entries; results get the user's usual permissions.
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(path, (0o777 if folder else 0o666) & ~umask)


@contextlib.contextmanager
def atomic_file(path: str | Path) -> Iterator[Path]:
    """A temporary path beside ``path``, renamed onto ``path`` when the block succeeds.

    The rename replaces ``path`` itself (a symlink there is replaced, never followed),
    and the temporary file is removed whatever happens.  The write holds a lock on the
    folder, so the temporary files of ``path`` found there belong to killed writers and
    are removed first.
    """
    path = Path(path)
    folder = Path(os.path.abspath(path)).parent
    prefix = f".{path.name}."
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise AutocalError(f"cannot create the file ({error.strerror})", path) from error
    with folder_lock(folder):
        for stale in folder.glob(glob.escape(prefix) + "*.tmp"):
            stale.unlink(missing_ok=True)
        try:
            handle, name = tempfile.mkstemp(prefix=prefix, suffix=".tmp", dir=folder)
            os.close(handle)
        except OSError as error:
            raise AutocalError(f"cannot create the file ({error.strerror})", path) from error
        temporary = Path(name)
        try:
            yield temporary
            with open(temporary, "rb") as stream:
                os.fsync(stream.fileno())
            _user_permissions(temporary, folder=False)
            os.replace(temporary, folder / path.name)
        except OSError as error:
            raise AutocalError(f"cannot write the file ({error.strerror})", path) from error
        finally:
            temporary.unlink(missing_ok=True)


def write_text_atomic(path: str | Path, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    with atomic_file(path) as temporary:
        temporary.write_text(text, encoding="utf-8")


@contextlib.contextmanager
def folder_lock(folder: str | Path, *, wait: bool = True, busy_message: str = "busy") -> Iterator[None]:
    """An exclusive lock on ``folder`` (flock of the folder itself: no lock file is left behind).

    Reentrant within a process.  ``wait=False`` raises AutocalError(``busy_message``)
    when another process holds it.
    """
    key = resolved(folder)
    if key in _HELD_LOCKS:
        fd, count = _HELD_LOCKS[key]
        _HELD_LOCKS[key] = (fd, count + 1)
        try:
            yield
        finally:
            fd, count = _HELD_LOCKS[key]
            _HELD_LOCKS[key] = (fd, count - 1)
        return
    try:
        fd = os.open(key, os.O_RDONLY | os.O_DIRECTORY)
    except OSError as error:
        raise AutocalError(f"cannot open the folder ({error.strerror})", folder) from error
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | (0 if wait else fcntl.LOCK_NB))
    except OSError as error:
        os.close(fd)
        if error.errno in (errno.EWOULDBLOCK, errno.EAGAIN):
            raise AutocalError(busy_message, folder) from None
        raise AutocalError(f"cannot lock the folder ({error.strerror})", folder) from error
    _HELD_LOCKS[key] = (fd, 1)
    try:
        yield
    finally:
        del _HELD_LOCKS[key]
        os.close(fd)  # closing the only descriptor releases the flock


# What a user sends to stop a run: Ctrl-C, kill, a closed terminal.
DEFERRED_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


@contextlib.contextmanager
def signals_deferred() -> Iterator[None]:
    """Hold Ctrl-C, SIGTERM and SIGHUP back until the block ends, then act on the first that came.

    For the few renames that put a set of outputs in place: stopped between two, a scene
    folder would hold a new model beside the previous run's report.  The signal's own
    handler runs when the block ends (KeyboardInterrupt, the CLI's Terminated, or the
    default action).  Python handles signals in the main thread only, so elsewhere (a
    Dask worker's thread) this does nothing.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    pending: list[int] = []
    previous = {signum: signal.signal(signum, lambda signum, _frame: pending.append(signum)) for signum in DEFERRED_SIGNALS}
    try:
        yield
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
        if pending:
            signal.raise_signal(pending[0])


def _staging_prefix(name: str, kind: str) -> str:
    return f".{name}.{kind}-"


def _recover_leftovers(target: Path) -> None:
    """Undo what a killed write of ``target`` left: restore a displaced model, drop staging folders.

    Called with the parent folder locked, so every leftover belongs to a dead process.
    """
    parent = target.parent
    for old in sorted(parent.glob(_staging_prefix(target.name, "old") + "*")):
        displaced = old / "model"
        if not target.exists() and displaced.is_dir():
            os.replace(displaced, target)  # killed between the two renames of the swap
            logger.warning("restored %s, displaced by an interrupted earlier write", target)
        shutil.rmtree(old, ignore_errors=True)
    for staging in parent.glob(_staging_prefix(target.name, "tmp") + "*"):
        shutil.rmtree(staging, ignore_errors=True)


def replace_folder(target: str | Path, fill: Callable[[Path], None]) -> None:
    """Write a folder atomically: ``fill(staging)`` into a temporary sibling, then swap it in.

    An existing ``target`` is replaced (the caller checks that it may be); the swap holds
    a lock on the parent folder, so concurrent writers of one output take turns, and
    leftovers of killed earlier writes are recovered first.
    """
    target = Path(os.path.abspath(target))
    parent = target.parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise AutocalError(f"cannot create the output folder ({error.strerror})", target) from error
    with folder_lock(parent):
        _recover_leftovers(target)
        try:
            staging = Path(tempfile.mkdtemp(prefix=_staging_prefix(target.name, "tmp"), dir=parent))
            _user_permissions(staging, folder=True)
        except OSError as error:
            raise AutocalError(f"cannot create the output folder ({error.strerror})", target) from error
        old: Path | None = None
        try:
            fill(staging)
            if target.exists() or target.is_symlink():
                old = Path(tempfile.mkdtemp(prefix=_staging_prefix(target.name, "old"), dir=parent))
                os.replace(target, old / "model")
            os.replace(staging, target)
        except OSError as error:
            if old is not None and (old / "model").exists() and not target.exists():
                os.replace(old / "model", target)
            raise AutocalError(f"cannot write the folder ({error.strerror})", target) from error
        finally:
            shutil.rmtree(staging, ignore_errors=True)
            if old is not None:
                shutil.rmtree(old, ignore_errors=True)
