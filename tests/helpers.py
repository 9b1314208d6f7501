"""Constants and helpers the test modules share (``from helpers import HALF``).

Renders at the full 1640x1232 take seconds each, so tests use reduced sizes
(same field of view) wherever the size does not matter.
"""

from __future__ import annotations

import threading
import time

import numpy as np
from gpiozero.pins.mock import MockPin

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


#: Distances of the small test calibration (820x616 renders of the default rig).
CALIB_Z = (600.0, 750.0, 900.0, 1050.0, 1200.0)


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


#: Measured on this half-size rig (820x616, the default rig): fused median |dZ|/Z
#: on planes between the calibration distances was 0.6-0.9 %; the bound leaves room
#: for other seeds, not for a regression to the 2 % of square patches.
FUSED_MEDIAN_BOUND = 0.015


def cycle_images(cs):
    """The first R/G/B cycle of a simulated scene set: ``({band: image}, {band: truth xyz_mm})``."""
    frames = cs.scene_cycles()[0]
    images = {b: cs.load_image(e[0]) for b, e in frames.items()}
    truth = {b: np.load(cs.root / cs.extra["simulation"]["truth"][e[0].file])["xyz_mm"] for b, e in frames.items()}
    return images, truth
