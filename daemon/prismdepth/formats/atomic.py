"""Writing files and directories so that a crash or a power cut never leaves a half-written one.

A new set (capture set, table set) is built in a hidden sibling directory,
every file fsynced, then renamed into place and the parent fsynced
(:func:`swap_into_place`); whoever reads the path sees the old set or the
new one, never a mix.
"""

from __future__ import annotations

import os
import secrets
import shutil
from pathlib import Path

__all__ = ["write_synced", "fsync_dir", "swap_into_place", "sibling", "make_temp_dir"]


def write_synced(path: Path, data: bytes) -> None:
    """Write a file and fsync it, so a rename after it never exposes an empty file."""
    with open(path, "wb") as stream:
        stream.write(data)
        stream.flush()
        os.fsync(stream.fileno())


def fsync_dir(path: Path) -> None:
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


def swap_into_place(tmp: Path, dest: Path) -> None:
    """Rename the finished directory ``tmp`` to ``dest``, replacing what is there.

    There is no portable atomic directory swap (Linux renameat2
    RENAME_EXCHANGE is not in the stdlib), so: old aside, new in, old
    deleted. If we die between the two renames the old directory is intact
    under .NAME.old-*, never half-written. Used by capture sets and table sets.
    """
    parent = dest.parent
    if dest.exists() or dest.is_symlink():
        old = sibling(dest, "old")
        os.rename(dest, old)
        try:
            os.rename(tmp, dest)
        except BaseException:
            os.rename(old, dest)
            raise
        fsync_dir(parent)
        # The new one is in place; failing to delete the old copy wastes disk
        # space but must not turn a successful write into an error.
        if old.is_symlink():
            old.unlink()
        else:
            shutil.rmtree(old, ignore_errors=True)
    else:
        os.rename(tmp, dest)
        fsync_dir(parent)


def sibling(path: Path, tag: str) -> Path:
    """An unused hidden name beside `path`, like ``.NAME.old-1a2b3c4d``."""
    while True:
        candidate = path.with_name(f".{path.name}.{tag}-{secrets.token_hex(4)}")
        if not (candidate.exists() or candidate.is_symlink()):
            return candidate


def make_temp_dir(path: Path) -> Path:
    """Create ``.NAME.tmp-XXXXXXXX`` beside `path`.

    Not tempfile.mkdtemp: that makes the directory mode 0700, and the rename
    would carry that onto the finished set, hiding it from other users (the
    daemon's user writes, a person reads). os.mkdir honours the umask.
    """
    while True:
        candidate = sibling(path, "tmp")
        try:
            os.mkdir(candidate)
        except FileExistsError:
            continue
        return candidate
