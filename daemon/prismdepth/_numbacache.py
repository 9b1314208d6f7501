"""numba's on-disk cache: one directory per state of this package's sources.

numba decides whether a cached kernel is still good by the stamp of the file
that defines it, and only that file. Several kernels compile in functions
from other modules (depth/match.py's search holds depth/corr.py's correlation
intrinsics and depth/lookup.py's bilinear read): after an upgrade that changed
only corr.py, numba would load match.py's old machine code, and the daemon
would run the old correlation without a word (measured: a row-search test
still passed against an intrinsic broken on purpose, with a warm cache).

So the cache directory is keyed by a hash of every ``*.py`` file of the
package and its subpackages: ``$NUMBA_CACHE_DIR/<key>`` (the systemd unit sets
``NUMBA_CACHE_DIR``; unset, ``$XDG_CACHE_HOME/prismdepth/numba/<key>``,
``~/.cache`` without XDG). Any change to any source file starts a new
directory, whatever numba's stamps say. :func:`use_keyed_cache` runs when the
package is imported, before any kernel module (numba reads the directory when
a function is decorated). Directories of other states unused for
:data:`PRUNE_AFTER_S` are removed, so that upgrades do not pile up caches:
only those holding :data:`MARKER` (written on each use, its mtime the time of
last use), so a ``NUMBA_CACHE_DIR`` that points at a shared directory never
loses anything of another program's.
"""

from __future__ import annotations

import hashlib
import os
import re
import shutil
import sys
import time
from pathlib import Path

#: Hex digits of the sources' SHA-256 in the directory's name.
KEY_LENGTH = 16
#: Caches of other source states not used for this long are removed (s).
PRUNE_AFTER_S = 3600.0
#: The file in each keyed directory that says it is one of ours, touched on each use.
MARKER = ".prismdepth-numba-cache"

_KEY_NAME = re.compile(rf"^[0-9a-f]{{{KEY_LENGTH}}}$")


def sources_key(package_dir: str | os.PathLike | None = None) -> str:
    """The first :data:`KEY_LENGTH` hex digits of the SHA-256 of the package's ``*.py`` files, subpackages included
    (their paths relative to the package, and their bytes)."""
    root = Path(package_dir) if package_dir is not None else Path(__file__).resolve().parent
    digest = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        digest.update(path.relative_to(root).as_posix().encode() + b"\0")
        digest.update(path.read_bytes())
        digest.update(b"\0")
    return digest.hexdigest()[:KEY_LENGTH]


def default_cache_root(environ: dict | None = None) -> Path:
    """Where the keyed directories go when ``NUMBA_CACHE_DIR`` is unset: ``$XDG_CACHE_HOME/prismdepth/numba``."""
    env = os.environ if environ is None else environ
    base = env.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "prismdepth" / "numba"


def keyed_cache_dir(key: str, environ: dict | None = None) -> Path:
    """The cache directory for sources ``key``: ``$NUMBA_CACHE_DIR/<key>``, or under :func:`default_cache_root`.

    A ``NUMBA_CACHE_DIR`` that already ends in ``key`` (set by this function in a parent process) is kept.
    """
    env = os.environ if environ is None else environ
    given = env.get("NUMBA_CACHE_DIR")
    if given:
        root = Path(given)
        return root if root.name == key else root / key
    return default_cache_root(env) / key


def prune(root: Path, keep: str, older_than_s: float = PRUNE_AFTER_S, now: float | None = None) -> list[Path]:
    """Remove the keyed directories in ``root`` other than ``keep`` last used more than ``older_than_s`` ago.

    Only directories named like a key and holding :data:`MARKER` are touched (its mtime is the last use);
    anything that cannot be removed is left. Returns what was removed.
    """
    now = time.time() if now is None else now
    removed = []
    try:
        entries = list(root.iterdir())
    except OSError:
        return removed
    for entry in entries:
        try:
            if entry.name == keep or not _KEY_NAME.match(entry.name) or not entry.is_dir():
                continue
            marker = entry / MARKER
            if not marker.is_file() or now - marker.stat().st_mtime < older_than_s:
                continue
            shutil.rmtree(entry)
            removed.append(entry)
        except OSError:
            continue
    return removed


def use_keyed_cache() -> Path | None:
    """Point numba's cache at this source state's directory (see the module docstring); return it.

    Sets ``NUMBA_CACHE_DIR`` (numba reads it when first imported; child processes inherit it) and, if numba
    is imported already, its ``config.CACHE_DIR``. Marks the directory used (its mtime) and prunes the other
    states' stale ones. Never raises for the file system: without a usable directory numba falls back to its
    own locations. Returns None where the sources cannot be read (then numba's own setting stands).
    """
    try:
        key = sources_key()
    except OSError:
        return None
    cache_dir = keyed_cache_dir(key)
    os.environ["NUMBA_CACHE_DIR"] = str(cache_dir)
    numba_config = sys.modules.get("numba.core.config")
    if numba_config is not None:
        numba_config.CACHE_DIR = str(cache_dir)
    try:
        cache_dir.mkdir(parents=True, exist_ok=True)
        # In use: a run with a warm cache writes nothing else, and would look stale to prune
        (cache_dir / MARKER).touch()
    except OSError:
        return cache_dir
    prune(cache_dir.parent, key)
    return cache_dir
