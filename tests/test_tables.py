"""Writing a table set durably (prismdepth.tables.write_tables), on real files.

Loading and validation are tested with the calibration in test_calib.py; here
the small calibration's tables are written again through ``write_tables`` while
``os.fsync`` and ``os.rename`` are watched (both still do their real work), to
check what reaches the disk before the set takes its name.
"""

from __future__ import annotations

import errno
import json
import os
from pathlib import Path

import numpy as np
import pytest

from prismdepth import tables as tables_mod
from prismdepth.tables import load_tables, write_tables


def _rewrite(src: Path, dest: Path) -> Path:
    """Write the set at ``src`` again, to ``dest``, as calibration would."""
    t = load_tables(src)
    return write_tables(dest, width=t.width, height=t.height, target=t.target, tables=t.bands, samples=t.samples,
                        source=t.meta["source"], quality=t.meta.get("quality", {}))


def _path_of(fd: int) -> str:
    return os.readlink(f"/proc/self/fd/{fd}")


@pytest.fixture
def disk_log(monkeypatch):
    """Every fsync (by path) and rename, in order; both still happen."""
    if not os.path.isdir("/proc/self/fd"):
        pytest.skip("needs /proc/self/fd to name the file behind a descriptor")
    log: list[tuple] = []
    real_fsync, real_rename = os.fsync, os.rename

    def fsync(fd):
        log.append(("fsync", _path_of(fd)))
        return real_fsync(fd)

    def rename(src, dst):
        log.append(("rename", os.fspath(src), os.fspath(dst)))
        return real_rename(src, dst)

    monkeypatch.setattr(os, "fsync", fsync)
    monkeypatch.setattr(os, "rename", rename)
    return log


def test_every_file_and_both_directories_are_synced_around_the_rename(tables_copy, tmp_path, disk_log):
    # Regression: write_tables fsynced the directories but not the files, so a power cut right after
    # calibration could leave the new names on disk with the data not yet written: empty tables.
    dest = tmp_path / "out" / "tables"
    tables_json = _rewrite(tables_copy, dest)
    assert tables_json == dest / "tables.json"
    renames = [i for i, e in enumerate(disk_log) if e[0] == "rename" and e[2] == str(dest)]
    assert len(renames) == 1, disk_log
    i_rename = renames[0]
    tmp = Path(disk_log[i_rename][1])
    synced_before = {e[1] for e in disk_log[:i_rename] if e[0] == "fsync"}
    names = {p.name for p in dest.iterdir()}
    assert names == {"tables.json", *json.loads(tables_json.read_text())["files"]}
    missing = sorted(n for n in names if str(tmp / n) not in synced_before)
    assert not missing, f"not fsynced before the rename: {missing}"
    assert str(tmp) in synced_before  # the directory's entries
    assert ("fsync", str(dest.parent)) in disk_log[i_rename + 1:]  # the rename itself
    # The set that was written loads, and holds what was read.
    new, old = load_tables(dest), load_tables(tables_copy)
    for band in old.bands:
        assert np.array_equal(new.bands[band].xyz, old.bands[band].xyz, equal_nan=True)


def test_replacing_a_set_syncs_the_swap_too(tables_copy, tmp_path, disk_log):
    dest = tmp_path / "tables"
    _rewrite(tables_copy, dest)
    disk_log.clear()
    _rewrite(tables_copy, dest)  # over the set just written: old aside, new in, old deleted
    i_in = next(i for i, e in enumerate(disk_log) if e[0] == "rename" and e[2] == str(dest))
    assert ("fsync", str(dest.parent)) in disk_log[i_in + 1:]
    assert not [p for p in dest.parent.iterdir() if p.name.startswith(".tables.")]
    load_tables(dest)


def test_a_failed_fsync_fails_the_write_and_keeps_the_old_set(tables_copy, tmp_path, monkeypatch):
    # A disk that cannot make the new tables durable must not get them installed: the write fails
    # (EIO) before the rename, the old set stays whole, and no temporary directory is left.
    dest = tmp_path / "tables"
    _rewrite(tables_copy, dest)
    before = (dest / "tables.json").read_bytes()
    real_fsync = os.fsync

    def fsync(fd):
        if _path_of(fd).endswith("/tables.json"):
            raise OSError(errno.EIO, "Input/output error")
        return real_fsync(fd)

    monkeypatch.setattr(tables_mod.os, "fsync", fsync)
    with pytest.raises(OSError, match="Input/output error"):
        _rewrite(tables_copy, dest)
    assert (dest / "tables.json").read_bytes() == before
    load_tables(dest)
    assert not [p for p in dest.parent.iterdir() if p.name.startswith(".tables.")]
