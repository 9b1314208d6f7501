"""numba's cache is keyed by the state of the package's sources (prismdepth._numbacache)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import prismdepth
from prismdepth import _numbacache

PACKAGE_DIR = Path(prismdepth.__file__).resolve().parent


def test_the_key_changes_with_any_source_file(tmp_path):
    copy = tmp_path / "prismdepth"
    shutil.copytree(PACKAGE_DIR, copy, ignore=shutil.ignore_patterns("__pycache__", "data"))
    key = _numbacache.sources_key(copy)
    assert len(key) == _numbacache.KEY_LENGTH and int(key, 16) >= 0
    assert _numbacache.sources_key(copy) == key  # stable
    assert key == _numbacache.sources_key(PACKAGE_DIR)  # only the .py files count, not caches or data
    # A file whose own kernels did not change, but whose functions others compile in (depth/corr.py's
    # intrinsics in depth/match.py's kernels), in a subpackage: numba's own stamps would not notice; the key does.
    corr_py = copy / "depth" / "corr.py"
    corr_py.write_text(corr_py.read_text() + "\n# changed\n")
    changed = _numbacache.sources_key(copy)
    assert changed != key
    (copy / "depth" / "new_module.py").write_text("")
    added = _numbacache.sources_key(copy)
    assert added not in (key, changed)
    # The path counts, not only the name: the same file in another subpackage is another state.
    (copy / "depth" / "new_module.py").rename(copy / "runtime" / "new_module.py")
    assert _numbacache.sources_key(copy) not in (key, changed, added)


def test_the_directory_is_under_the_given_root_or_the_user_cache(tmp_path):
    assert _numbacache.keyed_cache_dir("ab12", {"NUMBA_CACHE_DIR": str(tmp_path)}) == tmp_path / "ab12"
    # Already keyed (a parent process set it): kept, not nested
    assert _numbacache.keyed_cache_dir("ab12", {"NUMBA_CACHE_DIR": str(tmp_path / "ab12")}) == tmp_path / "ab12"
    assert (_numbacache.keyed_cache_dir("ab12", {"XDG_CACHE_HOME": str(tmp_path)})
            == tmp_path / "prismdepth" / "numba" / "ab12")


def test_stale_caches_of_other_states_are_pruned(tmp_path):
    now = time.time()
    keep, old, fresh, foreign = "0" * 16, "a" * 16, "b" * 16, "e" * 16
    for name in (keep, old, fresh, foreign, "not-a-key", "c" * 15):
        (tmp_path / name).mkdir()
        (tmp_path / name / "kernel.nbi").write_text("x")
        if name != foreign:  # another program's directory that happens to look like a key: no marker
            (tmp_path / name / _numbacache.MARKER).touch()
    for name in (keep, old, foreign, "not-a-key", "c" * 15):
        for path in (tmp_path / name / _numbacache.MARKER, tmp_path / name):
            if path.exists():
                os.utime(path, (now - 7200, now - 7200))
    (tmp_path / ("d" * 16)).write_text("a file, not a cache")
    os.utime(tmp_path / ("d" * 16), (now - 7200, now - 7200))
    removed = _numbacache.prune(tmp_path, keep, older_than_s=3600, now=now)
    assert removed == [tmp_path / old]
    left = sorted(p.name for p in tmp_path.iterdir())
    assert left == sorted([keep, fresh, foreign, "not-a-key", "c" * 15, "d" * 16])
    assert _numbacache.prune(tmp_path / "missing", keep) == []  # no root: nothing to do, no error


_KERNEL = """
import numba


@numba.njit(cache=True)
def twice(x):
    return 2 * x
"""


def _import_in_subprocess(env: dict, module_dir: Path) -> str:
    """Import prismdepth, then compile a cached kernel of another module; numba's cache directory."""
    code = ("import prismdepth, numba, os, kernel_mod; kernel_mod.twice(2); "
            "print(numba.config.CACHE_DIR); print(os.environ['NUMBA_CACHE_DIR'])")
    env = {**env, "PYTHONPATH": os.pathsep.join([str(PACKAGE_DIR.parent), str(module_dir)])}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True,
                         timeout=120).stdout.split()
    assert out[0] == out[1]  # numba's setting and the environment children inherit agree
    assert list(Path(out[0]).rglob("*twice*.nbi")), f"no cached kernel under {out[0]}"  # numba really used it
    return out[0]


def test_importing_the_package_points_numba_at_the_keyed_directory(tmp_path):
    key = _numbacache.sources_key()
    env = {k: v for k, v in os.environ.items() if k not in ("NUMBA_CACHE_DIR", "XDG_CACHE_HOME")}
    (tmp_path / "kernel_mod.py").write_text(_KERNEL)
    stale = tmp_path / "root" / ("e" * 16)
    stale.mkdir(parents=True)
    (stale / _numbacache.MARKER).touch()
    os.utime(stale / _numbacache.MARKER, (time.time() - 7200, time.time() - 7200))
    assert (_import_in_subprocess({**env, "NUMBA_CACHE_DIR": str(tmp_path / "root")}, tmp_path)
            == str(tmp_path / "root" / key))
    assert (tmp_path / "root" / key / _numbacache.MARKER).is_file()  # made and marked in use ...
    assert not stale.exists()  # ... and the stale state pruned
    # A child of that process inherits the keyed directory and keeps it
    assert (_import_in_subprocess({**env, "NUMBA_CACHE_DIR": str(tmp_path / "root" / key)}, tmp_path)
            == str(tmp_path / "root" / key))
    # Unset: under the user's cache directory
    assert (_import_in_subprocess({**env, "XDG_CACHE_HOME": str(tmp_path / "xdg")}, tmp_path)
            == str(tmp_path / "xdg" / "prismdepth" / "numba" / key))
