"""Shared fixtures: the packaged rig, small render sizes, seeded generators.

Renders at the full 1640x1232 take seconds each, so tests use reduced sizes
(same field of view) wherever the size does not matter.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from gpiozero.pins.mock import MockPin

from prismdepth.rig import load_rig

#: The three LED tables every rig file needs; the rest of a rig file is optional.
LEDS = """
[leds.red]
centre_nm = 625.0
fwhm_nm = 18.0

[leds.green]
centre_nm = 525.0
fwhm_nm = 32.0

[leds.blue]
centre_nm = 465.0
fwhm_nm = 22.0
"""

#: Half the sensor size: dots of 10 mm at 600-1200 mm are 6-11 px across.
HALF = (820, 616)
#: A fifth of the sensor size, for tests about geometry rather than detail.
SMALL = (328, 246)


@pytest.fixture(scope="session")
def rig():
    return load_rig("default")


@pytest.fixture
def rng(request):
    # One seed per test, derived from its name: reproducible across runs (crc32,
    # not hash(), which Python salts per process), never global.
    import zlib

    return np.random.default_rng(zlib.crc32(request.node.nodeid.encode()))


#: Distances of the small test calibration (820x616 renders of the default rig).
CALIB_Z = (600.0, 750.0, 900.0, 1050.0, 1200.0)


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

    from prismdepth.calibrate import run_calibration
    from prismdepth.simulate import simulate_calibration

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

    from prismdepth.capture import read_capture_set
    from prismdepth.scene import load_scene
    from prismdepth.simulate import simulate_scene

    root = tmp_path_factory.mktemp("small-scene")
    cs = simulate_scene(rig, load_scene("default"), root / "scene", width=HALF[0], height=HALF[1], seed=5,
                        progress=None)
    cs = read_capture_set(root / "scene")
    green = next(iter(cs.scene_cycles().values()))["green"][0]
    truth = np.load(cs.root / cs.extra["simulation"]["truth"][green.file])["xyz_mm"]
    _read_only(root)
    return SimpleNamespace(captures=root / "scene", truth_xyz_mm=truth)


class BreakablePin(MockPin):
    """A MockPin whose writes fail once ``broken`` is set, as an lgpio pin does when its chip goes away.

    ``broken`` is shared by every such pin: a test that sets it clears it again when done.
    """

    broken = threading.Event()

    def _set_state(self, value):
        if BreakablePin.broken.is_set():
            raise OSError(5, "GPIO chip went away")
        super()._set_state(value)


def wait_for(predicate, timeout_s: float = 10.0, poll_s: float = 0.01) -> bool:
    """Poll ``predicate`` until it is true or ``timeout_s`` passes; its last value (be generous: the machine
    is shared)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(poll_s)
    return bool(predicate())


def z_errors(u, v, z_mm, truth_xyz_mm):
    """|dZ|/Z of points against a per-pixel truth (NaN truth skipped)."""
    zt = truth_xyz_mm[np.rint(v).astype(int), np.rint(u).astype(int), 2]
    ok = np.isfinite(zt)
    return np.abs(np.asarray(z_mm)[ok] - zt[ok]) / zt[ok]


@pytest.fixture(scope="session")
def sim_cache(tmp_path_factory):
    """Where sim cameras of every test keep their band renders (rendered once per session)."""
    return tmp_path_factory.mktemp("sim-renders")
