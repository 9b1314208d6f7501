"""Writing a table set durably (prismdepth.formats.tables.write_tables), and loading it, on real files.

Loading a calibration's own tables is tested in calib/test_calibration.py; here
the shipped set (calib_tables/sim-default) is written again through
``write_tables`` while ``os.fsync`` and ``os.rename`` are watched (both still do
their real work), to check what reaches the disk before the set takes its name,
and damaged copies of it are refused. No test here builds a set, so the file
runs under emulation too (scripts/check-arm64).
"""

from __future__ import annotations

import errno
import json
import os
import re
from pathlib import Path

import numpy as np
import pytest

from prismdepth.errors import TablesError
from prismdepth.formats import tables as tables_mod
from prismdepth.formats.tables import load_tables, write_tables


def _rewrite(src: Path, dest: Path, overwrite: bool = False) -> Path:
    """Write the set at ``src`` again, to ``dest``, as calibration would."""
    t = load_tables(src)
    return write_tables(dest, width=t.width, height=t.height, target=t.target, tables=t.bands, samples=t.samples,
                        source=t.meta["source"], quality=t.meta.get("quality", {}), overwrite=overwrite)


SHIPPED = Path(__file__).resolve().parents[2] / "calib_tables" / "sim-default"


@pytest.fixture
def tables_copy(tmp_path):
    """A writable copy of the shipped sim tables (this module's own: conftest's is the small calibration's)."""
    import shutil

    dest = tmp_path / "tables"
    shutil.copytree(SHIPPED, dest)
    for p in [dest, *dest.iterdir()]:
        p.chmod(0o755 if p.is_dir() else 0o644)
    return dest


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
    dest = tmp_path / "tables"  # the copy itself
    _rewrite(tables_copy, dest, overwrite=True)
    disk_log.clear()
    # Review finding 4: write_tables used to replace a set by default.
    with pytest.raises(TablesError, match="already holds a table set; expected a new directory, or overwrite=True"):
        _rewrite(tables_copy, dest)
    assert not [e for e in disk_log if e[0] == "rename"]
    _rewrite(tables_copy, dest, overwrite=True)  # over the set just written: old aside, new in, old deleted
    i_in = next(i for i, e in enumerate(disk_log) if e[0] == "rename" and e[2] == str(dest))
    assert ("fsync", str(dest.parent)) in disk_log[i_in + 1:]
    assert not [p for p in dest.parent.iterdir() if p.name.startswith(".tables.")]
    load_tables(dest)


def test_a_failed_fsync_fails_the_write_and_keeps_the_old_set(tables_copy, tmp_path, monkeypatch):
    # A disk that cannot make the new tables durable must not get them installed: the write fails
    # (EIO) before the rename, the old set stays whole, and no temporary directory is left.
    dest = tmp_path / "tables"  # the copy itself
    _rewrite(tables_copy, dest, overwrite=True)
    before = (dest / "tables.json").read_bytes()
    real_fsync = os.fsync

    def fsync(fd):
        if _path_of(fd).endswith("/tables.json"):
            raise OSError(errno.EIO, "Input/output error")
        return real_fsync(fd)

    monkeypatch.setattr(tables_mod.os, "fsync", fsync)
    with pytest.raises(OSError, match="Input/output error"):
        _rewrite(tables_copy, dest, overwrite=True)
    assert (dest / "tables.json").read_bytes() == before
    load_tables(dest)
    assert not [p for p in dest.parent.iterdir() if p.name.startswith(".tables.")]


# -- loading: per-band metadata and files that used to load and break every depth -----------------------


def _edit_meta(root: Path, edit) -> None:
    meta = json.loads((root / "tables.json").read_text())
    edit(meta)
    (root / "tables.json").write_text(json.dumps(meta, indent=2))


def _resave(root: Path, name: str, array: np.ndarray) -> None:
    """Replace one file and update tables.json to match it, so that only the loader's own checks can object."""
    np.save(root / name, array)
    spec = {"shape": list(array.shape), "dtype": str(array.dtype), "sha256": tables_mod._sha256(root / name)}
    _edit_meta(root, lambda m: m["files"].__setitem__(name, spec))


def _drop(key):
    return lambda m: m["band_tables"]["green"].pop(key)


def _set(key, value):
    return lambda m: m["band_tables"]["green"].__setitem__(key, value)


@pytest.mark.parametrize(("edit", "match"), [
    # Regression (review finding 2): a missing disp_step_px loaded as 0.1 and a missing disp_sign as +1, so a
    # set built at another step put every point at the wrong depth (red 700-1200 mm: 0 of 1209 points).
    (_drop("disp_step_px"),
     r"band_tables\.green\.disp_step_px: expected .* finite number > 0 px, found None \(missing\)"),
    (_drop("disp_sign"), r"band_tables\.green\.disp_sign: expected \+1 or -1 .* found None \(missing\)"),
    (_set("disp_sign", 0.0), r"band_tables\.green\.disp_sign: expected \+1 or -1 .* found 0\.0"),
    (_set("disp_step_px", -0.5), r"band_tables\.green\.disp_step_px: expected .* found -0\.5"),
    (_set("disp_step_px", float("nan")), r"band_tables\.green\.disp_step_px: expected .* found nan"),
    (_set("disp_step_px", 0.05), r"green_xyz\.npy: holds \d+ disparity steps of disp_step_px = 0\.05 px .* "
                                 r"does not match the table"),
    # The shipped set is calibrated at 600, 700, ..., 1200 mm.
    (_set("z_mm", [600.0, 700.0, 800.0, 900.0, 1000.0, 1100.0, 1300.0]),
     r"band_tables\.green\.z_mm: expected the distances of cz\.npy \[600\.0, 700\.0, 800\.0, .*, 1200\.0\], "
     r"found \[600\.0, 700\.0, 800\.0, 900\.0, 1000\.0, 1100\.0, 1300\.0\]"),
    (lambda m: m["z_mm"].__setitem__("values", [600.0, 750.0, 800.0, 900.0, 1000.0, 1100.0, 1200.0]),
     r"expected the set's z_mm\.values \[600\.0, 750\.0, .*found \[600\.0, 700\.0"),
], ids=["no-disp-step", "no-disp-sign", "sign-0", "step-negative", "step-nan", "step-not-the-tables",
        "band-z-not-cz", "values-not-band-z"])
def test_per_band_metadata_is_required_and_range_checked(tables_copy, edit, match):
    _edit_meta(tables_copy, edit)
    with pytest.raises(TablesError, match=match) as info:
        load_tables(tables_copy)
    assert "recalibrate to rebuild it" in str(info.value) and str(tables_copy) in str(info.value)


def test_samples_shape_and_required_dtypes_are_checked(tables_copy):
    # Regression: *_samples.npy was not shape-checked, and dtypes were compared only with what tables.json
    # claims: a float64 xyz (consistent with its tables.json entry) loaded and was copied on every lookup.
    s = np.load(tables_copy / "green_samples.npy")
    _resave(tables_copy, "green_samples.npy", s[:, :8])
    _resave(tables_copy, "red_xyz.npy", np.load(tables_copy / "red_xyz.npy").astype(np.float64))
    with pytest.raises(TablesError) as info:
        load_tables(tables_copy)
    msg = str(info.value)
    assert re.search(r"green_samples\.npy: expected shape \(M, 9\): row, col, z, x, y, u_l, v_l, u_r, v_r, "
                     r"found \(\d+, 8\)", msg), msg
    assert "red_xyz.npy: expected dtype float32, found float64" in msg
    _resave(tables_copy, "cz.npy", np.load(tables_copy / "cz.npy").astype(np.float32))
    with pytest.raises(TablesError, match="cz.npy: expected dtype float64, found float32"):
        load_tables(tables_copy)


def test_an_empty_file_and_an_npz_under_a_npy_name_are_named(tables_copy):
    # Regression (review finding 3): np.load raised EOFError on a 0-byte .npy, and an .npz saved under the
    # .npy name came back as an NpzFile whose .shape raised AttributeError: tracebacks, not a TablesError.
    (tables_copy / "green_disp0.npy").write_bytes(b"")
    with open(tables_copy / "red_off_max.npy", "wb") as f:
        np.savez(f, off_max=np.zeros((3, 3), np.float32))
    with pytest.raises(TablesError) as info:
        load_tables(tables_copy)
    msg = str(info.value)
    assert "green_disp0.npy: not a readable .npy file (EOFError" in msg
    assert "red_off_max.npy: expected a .npy array, found a NpzFile" in msg
    assert "2 problem(s)" in msg


def test_the_shipped_sim_tables_load_memory_mapped_and_read_only():
    t = load_tables(SHIPPED)
    assert (t.width, t.height) == (1640, 1232) and tuple(t.bands) == ("red", "green", "blue")
    for b in t.bands.values():
        assert b.disp_step == 0.5 and b.disp_sign in (-1.0, 1.0) and b.xyz.dtype == np.float32
        # Mapped from the file, not read into memory: the daemon's RSS holds only the pages it touches.
        assert isinstance(b.xyz.base, np.memmap) or isinstance(b.xyz, np.memmap)
        assert not b.xyz.flags.writeable
        assert np.isfinite(b.xyz).any()
