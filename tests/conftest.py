"""Shared fixtures: the packaged rig, seeded generators, a small calibration and scene built once.

The constants and helpers the test modules import are in ``helpers.py`` (a
conftest is not imported by name); the numpy twins of the kernels are in
``reference.py``. ``pyproject.toml`` puts this directory on ``sys.path``.
"""

from __future__ import annotations

import numpy as np
import pytest

from helpers import CALIB_Z, HALF
from prismdepth.optics.rig import load_rig


#: The fixtures below that simulate (and calibrate) a set before their first test; see pytest_collection_modifyitems.
SET_FIXTURES = frozenset({"small_calibration", "tables_copy", "small_scene", "sim_cache", "plane_sets"})


def pytest_collection_modifyitems(config, items):
    # Marked by what they take, not by hand, so no new test that needs a set can miss the mark.
    for item in items:
        if SET_FIXTURES.intersection(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.builds_sets)


@pytest.fixture(scope="session")
def rig():
    return load_rig("default")


@pytest.fixture
def rng(request):
    # One seed per test, derived from its name: reproducible across runs (crc32,
    # not hash(), which Python salts per process), never global.
    import zlib

    return np.random.default_rng(zlib.crc32(request.node.nodeid.encode()))


def _read_only(root):
    import os
    for dirpath, dirnames, filenames in os.walk(root):
        for f in filenames:
            os.chmod(os.path.join(dirpath, f), 0o444)
        os.chmod(dirpath, 0o555)


@pytest.fixture(scope="session")
def small_calibration(tmp_path_factory, rig):
    """A calibration capture set and its tables, at half size, built once and made read-only.

    Tests that need to damage or rewrite them take ``tables_copy`` instead.
    """
    from types import SimpleNamespace

    from prismdepth.calib.run import run_calibration
    from prismdepth.sim.simulate import simulate_calibration

    root = tmp_path_factory.mktemp("small-calibration")
    captures = root / "captures"
    simulate_calibration(rig, CALIB_Z, captures, width=HALF[0], height=HALF[1], seed=11, progress=None)
    tables, report = run_calibration(captures, root / "tables", progress=None, plots=False)
    _read_only(root)
    return SimpleNamespace(captures=captures, tables_dir=root / "tables", tables=tables, report=report)


@pytest.fixture
def tables_copy(small_calibration, tmp_path):
    """A writable copy of the small calibration's tables."""
    import shutil

    dest = tmp_path / "tables"
    shutil.copytree(small_calibration.tables_dir, dest)
    for p in [dest, *dest.iterdir()]:
        p.chmod(0o755 if p.is_dir() else 0o644)
    return dest


@pytest.fixture(scope="session")
def small_scene(tmp_path_factory, rig):
    """The default scene at half size, one R/G/B cycle with ground truth, made read-only.

    Its green frame's truth is also the truth of the sim camera's frames of the
    same rig, scene and size (same geometry), so daemon tests score against it.
    """
    from types import SimpleNamespace

    from prismdepth.formats.capture import read_capture_set
    from prismdepth.sim.scene import load_scene
    from prismdepth.sim.simulate import simulate_scene

    root = tmp_path_factory.mktemp("small-scene")
    cs = simulate_scene(rig, load_scene("default"), root / "scene", width=HALF[0], height=HALF[1], seed=5,
                        progress=None)
    cs = read_capture_set(root / "scene")
    green = next(iter(cs.scene_cycles().values()))["green"][0]
    truth = np.load(cs.root / cs.extra["simulation"]["truth"][green.file])["xyz_mm"]
    _read_only(root)
    return SimpleNamespace(captures=root / "scene", truth_xyz_mm=truth)


@pytest.fixture(scope="session")
def sim_cache(tmp_path_factory):
    """Where sim cameras of every test keep their band renders (rendered once per session)."""
    return tmp_path_factory.mktemp("sim-renders")


@pytest.fixture(scope="session")
def plane_sets(rig, tmp_path_factory):
    """Textured planes at 820 and 1130 mm (between the calibration's distances) and 1450 mm (beyond), half size."""
    from prismdepth.sim.scene import plane_scene
    from prismdepth.sim.simulate import simulate_scene

    root = tmp_path_factory.mktemp("planes")
    out = {}
    for z in (820.0, 1130.0, 1450.0):
        out[z] = simulate_scene(rig, plane_scene(z), root / f"plane-{z:g}", width=HALF[0], height=HALF[1],
                                seed=int(z), progress=None)
    return out
