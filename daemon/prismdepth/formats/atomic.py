"""Writing files and directories so that a crash or a power cut never leaves a half-written one.

Two ways to write, one for each shape of output; every writer in prismdepth
uses one of them:

* :func:`atomic_dir` -- a set of files (a capture set, a table set with its
  report). A context manager: it yields an empty staging directory beside
  the destination; the caller fills it, and on a normal exit it is synced
  and renamed into place. On an exception it is removed and the destination
  is untouched::

      with atomic_dir(dest, replace=check) as staging:
          write_synced(staging / "capture.json", text)

* :func:`atomic_write` -- one file (a depth file, a JSON model, a cache
  entry, a counter): written to a temporary file in the same directory,
  fsynced, then :func:`os.replace`\\ d over the destination::

      atomic_write(path, json.dumps(doc))
      atomic_write(path, lambda f: np.savez(f, **arrays))

Whoever reads the path sees the old version or the new one, never a mix.
Data is given as ``str`` (written as UTF-8), ``bytes``, or a callable that
writes to the open binary file it is handed (``np.save``/``np.savez`` given a
file object append no ``.npy``/``.npz`` to any name, so the file is exactly
the path asked for). Files inside a staging directory are written with
:func:`write_synced`, which takes the same data.

What a crash can leave behind is a hidden sibling, never the destination
half-written: ``.NAME.tmp-XXXXXXXX`` (an unfinished write; delete it) or, if
the process died between the two renames of a directory swap,
``.NAME.old-XXXXXXXX`` (the previous set, intact: rename it back to NAME if
NAME is missing). New files and directories get the permissions the umask
gives, as a plain ``open``/``mkdir`` would (not the 0600/0700 of
:mod:`tempfile`), because the rename carries them onto the finished output.
"""

from __future__ import annotations

import contextlib
import errno
import os
import secrets
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO, Callable, Union

__all__ = ["atomic_dir", "atomic_write", "write_synced", "fsync_dir", "Data", "Replace"]

#: What a file is written from: text (UTF-8), bytes, or a callable writing to the open binary file.
Data = Union[str, bytes, Callable[[BinaryIO], object]]
#: Whether :func:`atomic_dir` may replace what exists at its destination: never (False), always
#: (True), or ask a check, called with the destination, that raises to refuse and returns to allow.
Replace = Union[bool, Callable[[Path], object]]


# --------------------------------------------------------------------------
# The two writers.


def atomic_write(path: str | os.PathLike[str], data: Data) -> Path:
    """Write one file atomically: a temporary file beside it, fsync, rename over it, fsync the directory.

    Parameters
    ----------
    path : str or os.PathLike
        The file to write; an existing file there is replaced. Missing
        parent directories are created.
    data : str, bytes or callable
        The content: text is written as UTF-8; a callable is handed the open
        binary file and writes to it (e.g. ``lambda f: np.save(f, array)``).

    Returns
    -------
    Path
        `path`, exactly as given (no suffix appended).

    Raises
    ------
    OSError
        If the file cannot be written or renamed (e.g. `path` is a
        directory); whatever was at `path` is then untouched and the
        temporary file removed. An exception raised by `data` propagates the
        same way.
    """
    dest = Path(path)
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp, fd = _create_temp_file(dest)
    try:
        with os.fdopen(fd, "wb") as stream:
            _write_and_sync(stream, data)
        os.replace(tmp, dest)
    except BaseException:
        with contextlib.suppress(OSError):  # the first error is the one to report
            tmp.unlink()
        raise
    fsync_dir(dest.parent)
    return dest


@contextlib.contextmanager
def atomic_dir(path: str | os.PathLike[str], *, replace: Replace = False) -> Iterator[Path]:
    """Build a directory in a staging directory and swap it into place when the block ends without error.

    The staging directory is ``.NAME.tmp-XXXXXXXX`` beside `path` (same
    parent, so the rename stays on one file system). On a normal exit every
    directory in it is fsynced, `replace` is consulted again (something may
    have appeared at `path` meanwhile), and it is renamed to `path`, the
    parent fsynced. An existing destination is first renamed aside to
    ``.NAME.old-XXXXXXXX`` and deleted once the new one is in. On an
    exception, in the block or in the swap, the staging directory is removed
    and `path` holds what it held before.

    Files written into the staging directory must be fsynced by whoever
    writes them (:func:`write_synced`): otherwise a power cut soon after the
    rename can leave the new names pointing at empty files (ext4 and others
    write data later than metadata).

    Parameters
    ----------
    path : str or os.PathLike
        The directory to create or replace. Missing parents are created.
    replace : bool or callable, default False
        What to do when something exists at `path` (checked before the
        staging directory is made and again just before the swap): False
        refuses (:class:`FileExistsError`), True replaces it whatever it is,
        and a callable is called with the absolute path and raises (its own
        error, in the caller's words) to refuse or returns to allow. It is
        not called when nothing is there.

    Yields
    ------
    Path
        The staging directory, absolute and empty.

    Raises
    ------
    FileExistsError
        `path` exists and `replace` is False.
    OSError
        If the swap fails; if it fails half-way and the old directory cannot
        be moved back, the message says where it is (intact).
    """
    dest = Path(os.path.abspath(path))
    _check_replace(dest, replace)
    dest.parent.mkdir(parents=True, exist_ok=True)
    staging = _make_temp_dir(dest)
    try:
        yield staging
        for root, _dirs, _files in os.walk(staging, topdown=False):  # subdirectories before their parents
            fsync_dir(Path(root))
        _check_replace(dest, replace)
        _swap_into_place(staging, dest)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise


def write_synced(path: str | os.PathLike[str], data: Data) -> None:
    """Write a file and fsync it, not atomically: for files inside an :func:`atomic_dir` staging directory.

    `data` is as for :func:`atomic_write`. The fsync is what lets the
    directory's rename never expose an empty file after a power cut.
    """
    with open(path, "wb") as stream:
        _write_and_sync(stream, data)


def fsync_dir(path: str | os.PathLike[str]) -> None:
    """Make renames in a directory durable (POSIX); a no-op where unsupported."""
    flags = getattr(os, "O_DIRECTORY", None)
    if flags is None:  # Windows cannot open a directory
        return
    try:
        fd = os.open(path, os.O_RDONLY | flags)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


# --------------------------------------------------------------------------
# Their parts.


def _write_and_sync(stream: BinaryIO, data: Data) -> None:
    if isinstance(data, str):
        stream.write(data.encode("utf-8"))
    elif isinstance(data, (bytes, bytearray, memoryview)):
        stream.write(data)
    elif callable(data):
        data(stream)
    else:
        raise TypeError(f"expected the data as str, bytes or a callable writing to a binary file, "
                        f"found {type(data).__name__}")
    stream.flush()
    os.fsync(stream.fileno())


def _check_replace(dest: Path, replace: Replace) -> None:
    if not (dest.exists() or dest.is_symlink()) or replace is True:
        return
    if replace is False:
        raise FileExistsError(errno.EEXIST, "exists; expected a new path (this write does not replace "
                                            "anything); remove it or choose another path", str(dest))
    replace(dest)


def _swap_into_place(tmp: Path, dest: Path) -> None:
    """Rename the finished directory ``tmp`` to ``dest``, replacing what is there.

    There is no portable atomic directory swap (Linux renameat2
    RENAME_EXCHANGE is not in the stdlib), so: old aside, new in, old
    deleted. If we die between the two renames the old directory is intact
    under .NAME.old-*, never half-written.
    """
    parent = dest.parent
    if not (dest.exists() or dest.is_symlink()):
        os.rename(tmp, dest)
        fsync_dir(parent)
        return
    old = _sibling(dest, "old")
    os.rename(dest, old)
    try:
        os.rename(tmp, dest)
    except BaseException as exc:
        try:
            os.rename(old, dest)
        except OSError as undo:
            raise OSError(undo.errno, f"could not move the new version in ({exc}) nor the old one back "
                                      f"({undo.strerror}); the old one is intact at {old}: rename it to "
                                      f"{dest}", str(dest)) from exc
        raise
    fsync_dir(parent)
    # The new one is in place; failing to delete the old copy wastes disk
    # space but must not turn a successful write into an error.
    if old.is_symlink():
        with contextlib.suppress(OSError):
            old.unlink()
    else:
        shutil.rmtree(old, ignore_errors=True)


def _sibling(path: Path, tag: str) -> Path:
    """An unused hidden name beside `path`, like ``.NAME.old-1a2b3c4d``."""
    while True:
        candidate = path.with_name(f".{path.name}.{tag}-{secrets.token_hex(4)}")
        if not (candidate.exists() or candidate.is_symlink()):
            return candidate


def _make_temp_dir(path: Path) -> Path:
    """Create ``.NAME.tmp-XXXXXXXX`` beside `path`.

    Not tempfile.mkdtemp: that makes the directory mode 0700, and the rename
    would carry that onto the finished set, hiding it from other users (the
    daemon's user writes, a person reads). os.mkdir honours the umask.
    """
    while True:
        candidate = _sibling(path, "tmp")
        try:
            os.mkdir(candidate)
        except FileExistsError:
            continue
        return candidate


def _create_temp_file(path: Path) -> tuple[Path, int]:
    """Create and open ``.NAME.tmp-XXXXXXXX`` beside `path`; (its path, a write descriptor).

    Not tempfile.mkstemp, for the reason of :func:`_make_temp_dir`: its 0600
    would end up on the finished file; mode 0666 here is narrowed by the umask.
    """
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0)
    while True:
        candidate = _sibling(path, "tmp")
        try:
            return candidate, os.open(candidate, flags, 0o666)
        except FileExistsError:
            continue
