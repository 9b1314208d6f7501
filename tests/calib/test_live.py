"""One-shot live calibration against the sim rig: board captures, refusals, atomic install."""

from __future__ import annotations

import hashlib
import subprocess
import sys

import pytest

from helpers import HALF, SMALL
from prismdepth.calib.live import LiveCalibration
from prismdepth.errors import CalibrationError
from prismdepth.formats.capture import DEFAULT_TARGET
from prismdepth.formats.tables import load_tables
from prismdepth.runtime.leds import BandLeds, make_pin_factory
from prismdepth.sim.camera import SimCamera
from prismdepth.sim.scene import plane_scene


def test_live_calibration_end_to_end_with_the_sim_rig(tmp_path, sim_cache):
    config = tmp_path / "c.toml"
    config.write_text(f'[camera]\nbackend = "sim"\nwidth = {HALF[0]}\nheight = {HALF[1]}\n'
                      f'[sim]\ncache_dir = "{sim_cache}"\n[leds]\npin_factory = "mock"\n')
    out = tmp_path / "tables"
    run = subprocess.run([sys.executable, "-m", "prismdepth", "calibrate", "--live", "--sim", "--yes",
                          "--config", str(config), "--z", "600:1200:300", "--frames", "1", "--out", str(out),
                          "--captures", str(tmp_path / "captures")], capture_output=True, text=True, timeout=900)
    assert run.returncode == 0, run.stderr
    tables = load_tables(out)
    assert sorted(tables.bands) == ["blue", "green", "red"] and (tables.width, tables.height) == HALF
    # Every distance and band was captured, with the dots of both halves counted as they came in.
    for z in (600, 900, 1200):
        for band in ("red", "green", "blue"):
            assert f"z = {z} mm {band}:" in run.stderr
    assert (tmp_path / "captures" / "capture.json").exists()
    # The leave-one-distance-out report of the interior distance is printed, and small.
    loo = [r for r in tables.meta["quality"]["leave_one_distance_out"] if r.get("points")]
    assert loo and all(r["z_mm"] == 900.0 and r["median_rel"] < 0.01 for r in loo)
    assert "leave-one-distance-out" in run.stderr and "tables installed" in run.stderr


def _sha(path):
    return hashlib.sha256((path / "tables.json").read_bytes()).hexdigest()


def test_a_capture_without_the_reference_dot_is_refused_and_good_tables_are_kept(tmp_path, tables_copy,
                                                                                sim_cache):
    before = _sha(tables_copy)
    leds = BandLeds({"red": 17, "green": 27, "blue": 22}, pin_factory=make_pin_factory("mock"))
    # The "board" is a plain textured wall: no dots, so no reference dot in either half.
    camera = SimCamera("default", plane_scene(900.0), leds=leds, width=SMALL[0], height=SMALL[1],
                       frame_duration_us=50000, cache_dir=sim_cache)
    said = []
    session = LiveCalibration(camera=camera, leds=leds, target=DEFAULT_TARGET, z_mm=[600.0, 900.0, 1200.0],
                              out=tables_copy, captures=tmp_path / "captures", frames=1,
                              place_board=lambda z: camera, max_attempts=2, say=said.append)
    try:
        with pytest.raises(CalibrationError, match="2 captures refused"):
            session.run()
    finally:
        camera.close()
        leds.close()
    assert any("capture refused" in m for m in said)
    assert sum("attempt 1 of 2" in m for m in said) == 1
    # Nothing was installed and nothing half-written was left: the old set loads as before.
    assert _sha(tables_copy) == before
    load_tables(tables_copy)
    assert not (tmp_path / "captures").exists()


def test_live_calibration_refuses_too_few_distances(tmp_path):
    with pytest.raises(Exception, match="3 or more distances"):
        LiveCalibration(camera=None, leds=None, target=DEFAULT_TARGET, z_mm=[600.0, 1200.0], out=tmp_path / "t",
                        captures=tmp_path / "c")


def test_the_pin_factory_live_calibration_made_is_closed_even_when_the_camera_fails(tmp_path, monkeypatch):
    # Regression (review): an lgpio factory opens a gpiochip handle when made; live calibration never closed it.
    from gpiozero.pins.mock import MockFactory

    import prismdepth.runtime.leds
    from prismdepth.errors import CameraError, PrismDepthError

    closed = []

    class RecordingFactory(MockFactory):
        def close(self):
            closed.append(True)
            super().close()

    monkeypatch.setattr(prismdepth.runtime.leds, "make_pin_factory", lambda name, pwm=False: RecordingFactory())

    def no_camera(*args, **kwargs):
        raise CameraError("no camera here (test)")

    args = _live_args(tmp_path)
    from prismdepth.calib.live import SimRigHooks, run_live

    with pytest.raises(CameraError, match="no camera here"):
        run_live(args, sim=SimRigHooks(open_camera=no_camera, focal_px=lambda cfg: 1000.0))
    assert closed == [True]
    # The sim rig's camera comes from the command line: calibration never imports the simulator.
    closed.clear()
    with pytest.raises(PrismDepthError, match=r"backend = \"sim\" needs the simulator's camera"):
        run_live(args)


def _live_args(tmp_path, **kw):
    import argparse

    from prismdepth.cli.main import _parser

    argv = ["calibrate", "--live", "--sim", "--yes", "--z", "600,900,1200", "--frames", "1",
            "--out", str(tmp_path / "t"), *kw.pop("extra", [])]
    return argparse.Namespace(**{**vars(_parser().parse_args(argv)), **kw})


def test_live_calibration_takes_the_options_calibrate_takes(tmp_path, monkeypatch):
    # The calibration review of 2026-12-14: run_live ignored --focal-px (the sim rig's focal length was the hint,
    # even with the real camera), --grid-step, --disp-step, --no-plots and --overwrite.
    import prismdepth.calib.live as livecalib

    seen = {}

    class Recording:
        def __init__(self, **kwargs):
            seen.update(kwargs)
            self.camera = kwargs["camera"]

        def run(self):
            return None

    class NoCamera:
        def close(self):
            pass

    monkeypatch.setattr(livecalib, "LiveCalibration", Recording)
    hooks = livecalib.SimRigHooks(open_camera=lambda *a, **k: NoCamera(), focal_px=lambda cfg: 1357.0)
    args = _live_args(tmp_path, extra=["--focal-px", "2500", "--grid-step", "8", "--disp-step", "0.2",
                                       "--no-plots", "--overwrite"])
    assert livecalib.run_live(args, sim=hooks) == 0
    assert (seen["focal_px_hint"], seen["grid_step_px"], seen["disp_step_px"]) == (2500.0, 8.0, 0.2)
    assert seen["plots"] is False and seen["overwrite_captures"] is True
    seen.clear()
    assert livecalib.run_live(_live_args(tmp_path), sim=hooks) == 0
    assert seen["focal_px_hint"] == 1357.0  # the sim rig's own, without --focal-px
    assert seen["plots"] is True and seen["overwrite_captures"] is False and seen["grid_step_px"] == 4.0
    with pytest.raises(CalibrationError, match="grid"):
        livecalib.run_live(_live_args(tmp_path, extra=["--grid-step", "0"]), sim=hooks)


def test_live_calibration_keeps_a_capture_set_already_at_captures(tmp_path, sim_cache):
    # Before, the session's writer replaced it (overwrite=True) without a word once the captures were done.
    import numpy as np

    from prismdepth.errors import CaptureError
    from prismdepth.formats.capture import FrameEntry, write_capture_set

    old = tmp_path / "captures"
    write_capture_set(old, width=8, height=6, frames=[(FrameEntry("a.png", "red", seq=0), np.zeros((6, 8, 3),
                                                                                                  np.uint8))])
    before = (old / "capture.json").read_bytes()
    session = LiveCalibration(camera=_NoFrames(), leds=_NoLeds(), target=DEFAULT_TARGET, z_mm=[600.0, 900.0, 1200.0],
                              out=tmp_path / "t", captures=old, frames=1, say=lambda m: None)
    with pytest.raises(CaptureError, match="already exists and holds a capture set; pass overwrite=True"):
        session.run()
    assert (old / "capture.json").read_bytes() == before


class _NoFrames:
    width, height = 8, 6

    def start(self):
        pass

    def stop(self):
        pass


class _NoLeds:
    def off(self):
        pass
