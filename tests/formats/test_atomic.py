"""The one atomic writer (prismdepth.formats.atomic), on real files in tmp_path.

A crash is simulated by making ``os.rename`` fail at a chosen call: the
directory swap is two renames (old aside, new in), and a process that dies
between them must leave the old directory intact under a hidden name.
"""

from __future__ import annotations

import errno
import os
import stat
from pathlib import Path

import numpy as np
import pytest

from prismdepth.formats.atomic import atomic_dir, atomic_write, write_synced


class Killed(BaseException):
    """Stands for the process dying at that point (not an Exception: nothing may catch it)."""


def _names(directory: Path) -> list[str]:
    return sorted(p.name for p in directory.iterdir())


def _tree(directory: Path) -> dict[str, bytes]:
    return {str(p.relative_to(directory)): p.read_bytes() for p in sorted(directory.rglob("*")) if p.is_file()}


def _old_set(tmp_path: Path) -> Path:
    dest = tmp_path / "set"
    (dest / "sub").mkdir(parents=True)
    (dest / "a.txt").write_text("old a")
    (dest / "sub" / "b.txt").write_text("old b")
    return dest


@pytest.fixture
def umask_022():
    old = os.umask(0o022)
    yield
    os.umask(old)


def _fail_rename(monkeypatch, fail_at: dict[int, BaseException]) -> list[tuple[str, str]]:
    """Make call n (1-based) of os.rename raise ``fail_at[n]``; the others rename. Returns the calls made."""
    calls: list[tuple[str, str]] = []
    real = os.rename

    def rename(src, dst):
        calls.append((os.fspath(src), os.fspath(dst)))
        if len(calls) in fail_at:
            raise fail_at[len(calls)]
        return real(src, dst)

    monkeypatch.setattr(os, "rename", rename)
    return calls


# --------------------------------------------------------------------------
# One file


def test_atomic_write_takes_text_bytes_or_a_writer(tmp_path: Path) -> None:
    assert atomic_write(tmp_path / "a" / "b.json", '{"µ": 1}\n') == tmp_path / "a" / "b.json"  # parent created
    assert (tmp_path / "a" / "b.json").read_bytes() == '{"µ": 1}\n'.encode("utf-8")
    atomic_write(tmp_path / "c.bin", b"\x00\x01")
    assert (tmp_path / "c.bin").read_bytes() == b"\x00\x01"
    atomic_write(tmp_path / "c.bin", bytearray(b"again"))  # replaces
    assert (tmp_path / "c.bin").read_bytes() == b"again"
    assert _names(tmp_path) == ["a", "c.bin"]


def test_numpy_writers_get_exactly_the_name_asked_for(tmp_path: Path) -> None:
    # np.save("x") writes x.npy and np.savez("x") x.npz; handed the open file they append nothing.
    array = np.arange(6, dtype=np.float32).reshape(2, 3)
    atomic_write(tmp_path / "cache.npy", lambda f: np.save(f, array))
    atomic_write(tmp_path / "depth", lambda f: np.savez(f, z_mm=array))
    assert _names(tmp_path) == ["cache.npy", "depth"]
    np.testing.assert_array_equal(np.load(tmp_path / "cache.npy"), array)
    with np.load(tmp_path / "depth") as npz:
        np.testing.assert_array_equal(npz["z_mm"], array)


def test_a_failed_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path: Path) -> None:
    path = tmp_path / "model.json"
    path.write_text("old")

    def half_then_fail(stream):
        stream.write(b"half a fi")
        raise OSError(28, "No space left on device")

    with pytest.raises(OSError, match="No space left"):
        atomic_write(path, half_then_fail)
    def write_then_die(stream):
        stream.write(b"x")
        raise Killed

    with pytest.raises(Killed):
        atomic_write(path, write_then_die)
    with pytest.raises(TypeError, match="expected the data as str, bytes or a callable"):
        atomic_write(path, 3)  # type: ignore[arg-type]
    assert path.read_text() == "old"
    assert _names(tmp_path) == ["model.json"]


def test_a_directory_in_the_way_is_not_replaced(tmp_path: Path) -> None:
    (tmp_path / "out.npz").mkdir()
    (tmp_path / "out.npz" / "keep").write_text("keep")
    with pytest.raises(OSError):
        atomic_write(tmp_path / "out.npz", b"data")
    assert (tmp_path / "out.npz" / "keep").read_text() == "keep"
    assert _names(tmp_path) == ["out.npz"]


def test_a_new_file_gets_the_umask_mode_not_0600(tmp_path: Path, umask_022) -> None:
    atomic_write(tmp_path / "f", "x")
    assert stat.S_IMODE((tmp_path / "f").stat().st_mode) == 0o644


def test_the_file_is_synced_before_its_rename_and_the_directory_after(tmp_path: Path, monkeypatch) -> None:
    if not os.path.isdir("/proc/self/fd"):
        pytest.skip("needs /proc/self/fd to name the file behind a descriptor")
    log: list[tuple[str, ...]] = []
    real_fsync, real_replace = os.fsync, os.replace
    monkeypatch.setattr(os, "fsync", lambda fd: (log.append(("fsync", os.readlink(f"/proc/self/fd/{fd}"))),
                                                 real_fsync(fd))[1])
    monkeypatch.setattr(os, "replace", lambda a, b: (log.append(("replace", os.fspath(a), os.fspath(b))),
                                                     real_replace(a, b))[1])
    atomic_write(tmp_path / "starts.json", "{}")
    tmp = log[1][1]
    assert log == [("fsync", tmp), ("replace", tmp, str(tmp_path / "starts.json")), ("fsync", str(tmp_path))]
    assert Path(tmp).name.startswith(".starts.json.tmp-")


# --------------------------------------------------------------------------
# A directory


def test_atomic_dir_swaps_in_the_finished_directory(tmp_path: Path, umask_022) -> None:
    dest = tmp_path / "a" / "set"  # the parent is created
    with atomic_dir(dest) as staging:
        assert staging.parent == dest.parent and staging.name.startswith(".set.tmp-") and _names(staging) == []
        assert not dest.exists()
        write_synced(staging / "capture.json", "{}\n")
        (staging / "truth").mkdir()
        write_synced(staging / "truth" / "a.npz", lambda f: np.savez(f, a=np.zeros(2)))
    assert _tree(dest).keys() == {"capture.json", "truth/a.npz"}
    assert _names(dest.parent) == ["set"]
    assert stat.S_IMODE(dest.stat().st_mode) == 0o755  # not mkdtemp's 0700, which would hide it from others


def test_a_failure_in_the_block_keeps_the_old_directory_and_leaves_nothing(tmp_path: Path) -> None:
    dest = _old_set(tmp_path)
    before = _tree(dest)

    class CameraUnplugged(RuntimeError):
        pass

    with pytest.raises(CameraUnplugged):
        with atomic_dir(dest, replace=True) as staging:
            write_synced(staging / "a.txt", "new a")
            raise CameraUnplugged
    assert _tree(dest) == before
    assert _names(tmp_path) == ["set"]


def test_an_existing_destination_is_refused_unless_replacing(tmp_path: Path) -> None:
    dest = _old_set(tmp_path)
    before = _tree(dest)
    with pytest.raises(FileExistsError, match="exists; expected a new path"):
        with atomic_dir(dest):
            pytest.fail("the block ran although the destination exists")
    assert _tree(dest) == before and _names(tmp_path) == ["set"]
    with atomic_dir(dest, replace=True) as staging:
        write_synced(staging / "c.txt", "new c")
    assert _tree(dest) == {"c.txt": b"new c"}  # the old files are gone with the old directory
    assert _names(tmp_path) == ["set"]  # and so is its copy


def test_the_check_decides_what_may_be_replaced_before_and_after_the_block(tmp_path: Path) -> None:
    seen: list[Path] = []

    def only_sets(path: Path) -> None:
        seen.append(path)
        if not (path / "a.txt").is_file():
            raise ValueError(f"{path}: not a set; choose another path")

    fresh = tmp_path / "fresh"
    with atomic_dir(fresh, replace=only_sets) as staging:
        write_synced(staging / "a.txt", "1")
    assert seen == []  # nothing was there: not asked
    with atomic_dir(fresh, replace=only_sets) as staging:
        write_synced(staging / "a.txt", "2")
    assert seen == [fresh, fresh] and (fresh / "a.txt").read_text() == "2"  # asked before and before the swap

    other = tmp_path / "other"
    with pytest.raises(ValueError, match="not a set"):
        with atomic_dir(other, replace=only_sets) as staging:
            write_synced(staging / "a.txt", "3")
            other.mkdir()  # appears while the set is written: refused at the swap, not clobbered
            (other / "thesis.tex").write_text("years of work")
    assert _names(other) == ["thesis.tex"]
    assert _names(tmp_path) == ["fresh", "other"]


def test_a_failed_second_rename_puts_the_old_directory_back(tmp_path: Path, monkeypatch) -> None:
    dest = _old_set(tmp_path)
    before = _tree(dest)
    calls = _fail_rename(monkeypatch, {2: Killed("killed while moving the new set in")})
    with pytest.raises(Killed):
        with atomic_dir(dest, replace=True) as staging:
            write_synced(staging / "a.txt", "new a")
    (aside, old), (new, _), back = calls  # old aside, new in (failed), old back
    assert aside == str(dest) and Path(old).name.startswith(".set.old-") and back == (old, str(dest))
    assert Path(new).name.startswith(".set.tmp-")
    assert _tree(dest) == before
    assert _names(tmp_path) == ["set"]


def test_dying_between_the_renames_leaves_the_old_directory_intact_under_a_hidden_name(tmp_path: Path,
                                                                                       monkeypatch) -> None:
    # The old set is renamed aside, then the process dies: the new one never moves in, the old one cannot be
    # moved back. Nothing is half-written: the old set is whole at .set.old-*, and the error says so.
    dest = _old_set(tmp_path)
    before = _tree(dest)
    _fail_rename(monkeypatch, {2: Killed("killed while moving the new set in"),
                               3: OSError(errno.EIO, "Input/output error")})
    with pytest.raises(OSError, match=r"the old one is intact at .*/\.set\.old-[0-9a-f]{8}: rename it to "):
        with atomic_dir(dest, replace=True) as staging:
            write_synced(staging / "a.txt", "new a")
    monkeypatch.undo()
    assert not dest.exists()
    (old,) = [p for p in tmp_path.iterdir()]
    assert old.name.startswith(".set.old-")
    assert _tree(old) == before
    old.rename(dest)  # the recovery the message asks for
    assert _tree(dest) == before


def test_write_synced_writes_what_atomic_write_takes(tmp_path: Path) -> None:
    write_synced(tmp_path / "t", "text")
    write_synced(tmp_path / "b", b"bytes")
    write_synced(tmp_path / "n.npy", lambda f: np.save(f, np.ones(3)))
    assert (tmp_path / "t").read_text() == "text" and (tmp_path / "b").read_bytes() == b"bytes"
    np.testing.assert_array_equal(np.load(tmp_path / "n.npy"), np.ones(3))
