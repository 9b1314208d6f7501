"""Band sync against the real-time sim camera on mock pins: right timing, wrong timing on purpose,
the image check, counters."""

from __future__ import annotations

import time

import numpy as np
import pytest
from gpiozero.pins.mock import MockFactory, MockPWMPin

from helpers import SMALL
from prismdepth.errors import SyncError
from prismdepth.formats.bands import BANDS, channel_dominance
from prismdepth.formats.capture import CaptureWriter
from prismdepth.optics.rig import load_rig
from prismdepth.runtime.bandsync import Assignment, BandScheduler, check_image
from prismdepth.runtime.camera import CameraFrame
from prismdepth.runtime.leds import BandLeds
from prismdepth.runtime.replay import ReplayCamera
from prismdepth.sim.camera import SimCamera, band_mean_dn
from prismdepth.sim.render import render_band
from prismdepth.sim.scene import load_scene

PINS = {"red": 17, "green": 27, "blue": 22}
W, H = SMALL
NEXT = {b: BANDS[(i + 1) % 3] for i, b in enumerate(BANDS)}


@pytest.fixture(scope="module")
def scene():
    return load_scene("default")


@pytest.fixture(scope="module")
def sim_cache(tmp_path_factory):
    return tmp_path_factory.mktemp("sync-renders")


@pytest.fixture
def leds():
    factory = MockFactory(pin_class=MockPWMPin)
    with BandLeds(PINS, pin_factory=factory) as leds:
        yield leds
    factory.reset()


def _run(rig, scene, leds, sim_cache, seconds=1.5, **scheduler_kw):
    """Scheduler + sim camera in real time at 30 fps; returns [(frame, assignment)], scheduler, camera."""
    cam = SimCamera(rig, scene, leds=leds, width=W, height=H, cache_dir=sim_cache, noise=True)
    cam.prepare()  # renders before the clock starts
    sched = BandScheduler(leds, guard_us=500, **scheduler_kw)
    out = []
    with cam, sched:
        sched.start()
        cam.start()
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            frame = cam.read(2.0)
            out.append((frame, sched.process(frame)))
    return out, sched, cam


def _is_pure(cam, frame, band):
    """The frame's image is one of the camera's single-band images (not composed from several)."""
    return any(frame.image is im for im in cam._pure_images((band, 1.0)))


def _window(sched, frame):
    return frame.t_ns - sched.guard_ns, frame.exposure_end_ns + sched.guard_ns


def test_with_correct_timing_every_frame_gets_its_band_in_cycle_order(rig, scene, leds, sim_cache):
    results, sched, cam = _run(rig, scene, leds, sim_cache)
    c = sched.counters
    assert len(results) >= 10 and c.switches > 0
    late = [r for r in sched.switch_history if r.late]
    for frame, a in results:
        if a.band is not None:
            assert a.reason == "lit" and _is_pure(cam, frame, a.band) and check_image(frame.image, a.band)
        else:
            # Only a switch the OS made late (counted) may have mixed a frame, and it was rejected.
            t0, t1 = _window(sched, frame)
            assert a.reason == "mixed" and any(t0 <= r.t_ns and r.target_ns <= t1 for r in late), (frame.seq, a)
    for (f1, a1), (f2, a2) in zip(results, results[1:]):
        if f2.seq == f1.seq + 1 and a1.band and a2.band:
            # A skipped gap repeats a band; otherwise the cycle moves on: R -> G -> B -> R.
            assert a2.band in (a1.band, NEXT[a1.band])
    assert {a.band for _, a in results} >= set(BANDS)
    assert c.image_check_failures == 0 and c.rejected_dark == 0
    assert c.frames_seen == len(results) and sum(c.assigned.values()) + c.rejected_mixed == len(results)
    assert leds.lit is None  # the scheduler turned them off on close


def test_switching_during_exposure_on_purpose_never_lets_a_mixed_frame_through(rig, scene, leds, sim_cache):
    # Half a frame period off: every planned switch lands mid-exposure.
    period_ns = round(1e9 / 30)
    results, sched, cam = _run(rig, scene, leds, sim_cache, phase_error_ns=period_ns // 2)
    c = sched.counters
    assert c.rejected_mixed > 0 and c.switches > 0
    switched = [(r.t_ns, r.target_ns) for r in sched.switch_history]
    for frame, a in results:
        t0, t1 = _window(sched, frame)
        touched = any(t0 <= t and target <= t1 for t, target in switched)
        if a.band is not None:
            assert not touched and _is_pure(cam, frame, a.band), (frame.seq, a)
        if touched:
            assert a == Assignment(None, "mixed")
    # The composed (mixed) frames really were mixed images: no single band's channel dominates throughout.
    mixed = [f for f, a in results if a.reason == "mixed"]
    assert any(not any(check_image(f.image, b) for b in BANDS) for f in mixed)


@pytest.fixture(scope="module")
def rig_renders(scene):
    """One noisy render per band of each benchmark rig (the image check's calibration set).

    At a tenth of the sensor size: the colour ratios do not depend on it, the render time does.
    """
    out = {}
    for name in ("default", "bench-a", "bench-b"):
        r = load_rig(name)
        out[name] = {b: render_band(r, scene, b, width=164, height=123, seed=5).image for b in BANDS}
    return out


def test_image_check_passes_each_band_and_rejects_wrong_labels_dark_and_mixed(rig_renders):
    for name, imgs in rig_renders.items():
        for band, img in imgs.items():
            assert check_image(img, band), (name, band, channel_dominance(img, band))
            for other in BANDS:
                if other != band:
                    assert not check_image(img, other), (name, band, other)
        dark = np.zeros_like(imgs["red"])
        assert not any(check_image(dark, b) for b in BANDS)
        for a, b in (("red", "green"), ("green", "blue"), ("red", "blue")):
            blend = ((imgs[a].astype(np.uint16) + imgs[b]) // 2).astype(np.uint8)
            assert not check_image(blend, a) and not check_image(blend, b), (name, a, b)
            # Rows switched part-way: top from one band, bottom from the other.
            split = imgs[a].copy()
            split[split.shape[0] // 2:] = imgs[b][split.shape[0] // 2:]
            assert not check_image(split, a) and not check_image(split, b), (name, a, b)


def test_a_frame_the_log_calls_red_but_that_looks_green_fails_the_image_check(rig, scene, leds, sim_cache):
    sched = BandScheduler(leds)
    period = 33_333_333
    leds.light("red")
    t0 = time.monotonic_ns()
    time.sleep(0.07)  # at least: frames 0 and 1 (exposure and readout end by t0 + 61 ms) lie wholly inside
    leds.off()
    # The last frame starts after the switch-off as logged, however late a loaded machine woke from the sleep:
    # frame 3, or a later one on the same frame clock (the frames between are lost).
    last = max(3, -(-(time.monotonic_ns() - t0) // period) + 1)
    green = np.clip(np.rint(band_mean_dn(rig, scene, "green", W, H, sim_cache)), 0, 255).astype(np.uint8)
    red = np.clip(np.rint(band_mean_dn(rig, scene, "red", W, H, sim_cache)), 0, 255).astype(np.uint8)

    def frame(image, seq):
        return CameraFrame(image, seq, t0 + 1_000_000 + seq * period, 8000.0, 33333.0, 18_000_000)

    assert sched.assign(frame(green, 0)) == Assignment("red", "lit")
    assert sched.process(frame(green, 0)) == Assignment(None, "image-check")
    assert sched.process(frame(red, 1)) == Assignment("red", "lit")
    assert sched.process(frame(red, last)) == Assignment(None, "dark")  # after the LEDs went off
    c = sched.counters
    assert (c.image_check_failures, c.assigned["red"], c.rejected_dark, c.frames_seen, c.frames_lost) == \
        (1, 1, 1, 3, last - 2)


def test_replayed_frames_take_the_capture_sets_band(tmp_path, rig, scene, sim_cache):
    root = tmp_path / "set"
    with CaptureWriter(root, width=W, height=H) as writer:
        for band in BANDS:
            img = np.clip(np.rint(band_mean_dn(rig, scene, band, W, H, sim_cache)), 0, 255).astype(np.uint8)
            writer.add(img, band, seq=0)
    sched = BandScheduler(None)
    with ReplayCamera(root, fps=None) as cam, sched:
        sched.start()  # nothing to switch
        cam.start()
        got = [sched.process(cam.read(1.0)) for _ in range(6)]
    assert got == [Assignment(b, "replay") for b in BANDS * 2]
    assert sched.counters.assigned == {b: 2 for b in BANDS}


def test_the_frame_clock_is_learned_from_timestamps_not_arrival(leds):
    sched = BandScheduler(leds)
    rng = np.random.default_rng(1)
    period, t0 = 33_333_333, 10**12
    for k in range(40):
        if k == 20:
            continue  # a lost frame
        t = t0 + k * period + int(rng.normal(0, 20_000))  # 20 us of timestamp jitter
        sched.observe(CameraFrame(np.zeros((2, 2, 3), np.uint8), k, t, 8000.0, 33333.0, 18_000_000))
    anchor, p, exposure, readout = sched.timing()
    assert abs(p - period) < 5_000 and abs(anchor - (t0 + 39 * period)) < 30_000
    assert (exposure, readout) == (8_000_000, 18_000_000)
    assert sched.counters.frames_lost == 1


def test_frames_without_a_gap_for_the_switch_are_refused(leds):
    sched = BandScheduler(leds, guard_us=1000)
    frame = CameraFrame(np.zeros((2, 2, 3), np.uint8), 0, 10**12, 14_000.0, 33_333.0, 18_000_000)
    with pytest.raises(SyncError, match="no gap to switch the LEDs in.*shorten exposure_us"):
        sched.observe(frame)


def test_bad_orders_and_stopping(leds):
    with pytest.raises(SyncError, match="order: expected bands"):
        BandScheduler(leds, order=("red", "uv"))
    only_two = BandLeds({"red": 5, "green": 6}, bands=("red", "green"), pin_factory=MockFactory())
    with pytest.raises(SyncError, match="order cycles blue but there is no LED for it"):
        BandScheduler(only_two)
    only_two.close()
    sched = BandScheduler(leds, order=("green", "red"))
    sched.start()
    assert leds.lit == "green" and sched._thread.is_alive()
    thread = sched._thread
    sched.stop()
    assert not thread.is_alive() and leds.lit is None
    sched.close()  # twice is fine


def test_leds_closed_before_the_scheduler_is_an_orderly_shutdown(leds):
    sched = BandScheduler(leds)
    sched.start()
    now = time.monotonic_ns()
    frame = CameraFrame(np.zeros((8, 8, 3), np.uint8), 0, now, 8000.0, 33333.0, 18_000_000)
    sched.observe(frame)
    leds.close()
    time.sleep(0.1)  # the thread's next switch finds the LEDs closed and ends
    assert sched.process(CameraFrame(frame.image, 1, now + 33_333_333, 8000.0, 33333.0, 18_000_000)).band is None
    sched.close()
