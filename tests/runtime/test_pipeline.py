"""The real-time pipeline in-process: replayed and simulated frames in, fused messages out.

The outlet here records what it is given (Zenoh itself is exercised in
test_zenoh.py and, end to end with this pipeline, in test_daemon.py).
"""

from __future__ import annotations

import threading

import numpy as np
import pytest
from gpiozero.pins.mock import MockFactory

from helpers import HALF, BreakablePin, wait_for, z_errors
from prismdepth.depth.cycle import depth_cycle
from prismdepth.depth.params import DepthParams
from prismdepth.formats.capture import read_capture_set
from prismdepth.runtime.bandsync import BandScheduler
from prismdepth.runtime.leds import BandLeds, make_pin_factory
from prismdepth.runtime.pipeline import Pipeline, warm_up
from prismdepth.runtime.replay import ReplayCamera
from prismdepth.sim.camera import SimCamera

#: Fused median |dZ|/Z on the default scene at half size (measured 1.2 %; planes give 0.6-0.9 %).
SCENE_MEDIAN_BOUND = 0.02


class RecordingOutlet:
    def __init__(self, subscribed: bool = True):
        self.subscribed = subscribed
        self.messages = []
        self.lock = threading.Lock()

    def wants_points(self, band=None):
        return self.subscribed

    def put_points(self, message, band=None):
        with self.lock:
            self.messages.append((band, message))


@pytest.fixture(scope="module")
def warm_cache(small_calibration):
    cache: dict = {}
    warm_up(small_calibration.tables, DepthParams(), cache)
    return cache


def test_replayed_cycles_give_fused_points_that_match_the_truth(small_calibration, small_scene, warm_cache):
    outlet = RecordingOutlet()
    camera = ReplayCamera(small_scene.captures, fps=None, loop=True)
    pipe = Pipeline(camera=camera, scheduler=BandScheduler(None), tables=small_calibration.tables, outlet=outlet,
                    workers=2, queue_frames=3, cache=warm_cache)
    pipe.start()
    try:
        assert wait_for(lambda: len(outlet.messages) >= 3, 60), pipe.status()
    finally:
        pipe.stop()
    status = pipe.status()
    fused = [m for b, m in outlet.messages if b is None]
    assert [m.seq for m in fused] == list(range(1, len(fused) + 1))
    # The same points as the offline path (prismdepth depth) on the same frames ...
    cs = read_capture_set(small_scene.captures)
    images = {b: cs.load_image(e[0]) for b, e in next(iter(cs.scene_cycles().values())).items()}
    offline, _ = depth_cycle(small_calibration.tables, images, DepthParams(), warm_cache)
    for m in fused[:3]:
        assert m.band is None and np.all(m.n_bands >= 2)
        np.testing.assert_array_equal(m.u, offline.u_px.astype(np.float32))
        np.testing.assert_array_equal(m.z_mm, offline.xyz_mm[:, 2].astype(np.float32))
        # ... and right for the scene. Measured at this size: 240 points, median 0.97 %, 0.8 % of
        # them > 5 % off. The depth-edge guard (prismdepth.depth.edges) drops the points near the
        # sphere's and the box's rims, where a patch straddles two depths: without it 524 points
        # and 10.7 % > 5 % off. Its 19 px band covers twice as much of a half-size scene.
        rel = z_errors(m.u, m.v, m.z_mm, small_scene.truth_xyz_mm)
        assert len(m.u) > 150 and np.median(rel) < SCENE_MEDIAN_BOUND and np.mean(rel > 0.05) < 0.05
    assert status["sync"]["assigned"]["green"] >= 3 and status["worker_errors"] == 0
    assert status["workers"] == 2
    assert status["latency_put_ms"]["n"] == status["fused_out"]
    # Where the latency goes, one sample per frame read, per band frame taken and per fusion.
    assert status["delivery_ms"]["n"] == min(status["frames_in"], 1000)
    assert status["queue_wait_ms"]["n"] >= sum(status["band_frames_done"].values()) == status["band_frame_ms"]["n"]
    assert status["fuse_ms"]["n"] == status["fused_out"]
    for part in ("delivery_ms", "queue_wait_ms", "band_frame_ms", "fuse_ms"):
        assert 0 <= status[part]["p50"] <= status[part]["p99"], (part, status[part])


def test_a_paced_replay_serves_every_band(small_calibration, small_scene, warm_cache):
    # Regression: newest first starved two bands of a replay "as fast as possible" (paced): the slot a
    # worker took was refilled at once with the next band's frame, again the newest. Paced frames are not
    # real time, so the pipeline takes them first in, first out.
    outlet = RecordingOutlet()
    camera = ReplayCamera(small_scene.captures, fps=None, loop=True)
    pipe = Pipeline(camera=camera, scheduler=BandScheduler(None), tables=small_calibration.tables, outlet=outlet,
                    workers=2, queue_frames=3, queue_take="newest", paced=True, cache=warm_cache)
    assert pipe.queue_take == "oldest"
    pipe.start()
    try:
        assert wait_for(lambda: len(outlet.messages) >= 4, 90), pipe.status()
    finally:
        pipe.stop()
    done = pipe.status()["band_frames_done"]
    assert max(done.values()) - min(done.values()) <= 2, done
    assert pipe.status()["dropped_queue"] == 0  # paced: the camera waits for room


def test_falling_behind_drops_the_oldest_frames_and_never_grows(small_calibration, small_scene, warm_cache):
    outlet = RecordingOutlet()
    camera = ReplayCamera(small_scene.captures, fps=None, loop=True)
    pipe = Pipeline(camera=camera, scheduler=BandScheduler(None), tables=small_calibration.tables, outlet=outlet,
                    workers=1, queue_frames=2, cache=warm_cache)
    pipe.start()
    try:
        assert wait_for(lambda: pipe.dropped > 20 and len(outlet.messages) >= 1, 60), pipe.status()
        queued = [pipe.status()["queued"] for _ in range(20)]
    finally:
        pipe.stop()
    st = pipe.status()
    assert max(queued) <= 2
    assert st["frames_in"] >= st["dropped_queue"] + sum(st["band_frames_done"].values())
    assert st["worker_errors"] == 0


def test_nobody_subscribed_means_no_matching(small_calibration, small_scene, warm_cache):
    outlet = RecordingOutlet(subscribed=False)
    camera = ReplayCamera(small_scene.captures, fps=200.0, loop=True)
    pipe = Pipeline(camera=camera, scheduler=BandScheduler(None), tables=small_calibration.tables, outlet=outlet,
                    cache=warm_cache)
    pipe.start()
    try:
        assert wait_for(lambda: pipe.status()["skipped_no_subscriber"] >= 6, 30)
        outlet.subscribed = True  # a subscriber appears: work resumes
        assert wait_for(lambda: len(outlet.messages) >= 1, 60)
    finally:
        pipe.stop()
    assert pipe.status()["band_frames_done"]["green"] >= 1


@pytest.mark.parametrize("phase_error_us", [0, 20000])
def test_sim_camera_frames_reach_the_matcher_only_when_one_band_lit_them(
        small_calibration, small_scene, warm_cache, sim_cache, phase_error_us):
    """With the switch planned in the gap every frame is used; switched mid-exposure, none is."""
    leds = BandLeds({"red": 17, "green": 27, "blue": 22}, pin_factory=make_pin_factory("mock"))
    camera = SimCamera("default", "default", leds=leds, width=HALF[0], height=HALF[1], frame_duration_us=50000,
                       exposure_us=8000, readout_us=18000, cache_dir=sim_cache)
    scheduler = BandScheduler(leds, phase_error_ns=phase_error_us * 1000, guard_us=1000)
    outlet = RecordingOutlet()
    pipe = Pipeline(camera=camera, scheduler=scheduler, tables=small_calibration.tables, outlet=outlet,
                    cache=warm_cache)
    try:
        scheduler.start()
        pipe.start()
        wait_for(lambda: pipe.stats.frames_in >= 40, 60)
    finally:
        pipe.stop()
        scheduler.close()
        leds.close()
    st = pipe.status()
    sync = st["sync"]
    assert st["frames_in"] >= 40, st
    if phase_error_us == 0:
        # Every frame after the scheduler locked on (a few frames) is one band's; colours agree.
        used = sum(sync["assigned"].values())
        assert used >= st["frames_in"] - 6 and sync["image_check_failures"] == 0, sync
        fused = [m for b, m in outlet.messages if b is None]
        assert fused, st
        rel = z_errors(fused[-1].u, fused[-1].v, fused[-1].z_mm, small_scene.truth_xyz_mm)
        assert np.median(rel) < SCENE_MEDIAN_BOUND
    else:
        # The gap is 26..50 ms into each 50 ms frame (8 ms exposure + 18 ms readout); planned at its
        # centre + 20 ms, every switch lands 8 ms into the next frame's exposure: all mixed.
        # Only the frames before the first switch (the first band alone, rightly used) are assigned.
        assert sum(sync["assigned"].values()) <= 2 and sync["rejected_mixed"] >= st["frames_in"] - 3, sync
        assert sum(st["band_frames_done"].values()) <= 2 and not [m for b, m in outlet.messages if b is None]


def test_a_hung_worker_is_reported_so_the_watchdog_goes_unfed(small_calibration, small_scene, warm_cache,
                                                              monkeypatch):
    import prismdepth.runtime.pipeline as pipeline_module

    release = threading.Event()

    def hung_depth_band(*args, **kwargs):
        release.wait(30)  # a kernel that never returns, until the test lets it go
        raise RuntimeError("released")

    monkeypatch.setattr(pipeline_module, "depth_band", hung_depth_band)
    camera = ReplayCamera(small_scene.captures, fps=100.0, loop=True)
    pipe = Pipeline(camera=camera, scheduler=BandScheduler(None), tables=small_calibration.tables,
                    outlet=RecordingOutlet(), workers=1, cache=warm_cache)
    pipe.start()
    try:
        assert pipe.stalled(after_s=60.0) is None
        assert wait_for(lambda: pipe.stalled(after_s=0.5) is not None, 10)
        assert "no worker finished one" in pipe.stalled(after_s=0.5)
    finally:
        release.set()
        pipe.stop()


def test_queue_takes_oldest_or_newest_and_never_starves_a_band():
    from prismdepth.runtime.pipeline import _DropOldestQueue

    now = [0]
    clock = lambda: now[0]  # noqa: E731  (a fake clock the test moves)

    def fill(q):
        for i, band in enumerate(("red", "green", "blue")):
            now[0] = 10 * i
            q.put(band, key=band)

    fifo = _DropOldestQueue(3, clock=clock)
    fill(fifo)
    assert [fifo.get(0) for _ in range(3)] == ["red", "green", "blue"]
    newest = _DropOldestQueue(3, take="newest", max_wait_ns=100, clock=clock)
    fill(newest)
    now[0] = 50  # nobody has waited 100 ns: the newest goes first
    assert newest.get(0) == "blue"
    now[0] = 100  # red has waited 100: it goes before green, which is newer
    assert newest.get(0) == "red" and newest.get(0) == "green" and newest.get(0) is None
    # A newer frame of a band replaces the waiting one (and is counted), under either policy.
    newest.put("red-1", key="red")
    newest.put("red-2", key="red")
    assert len(newest) == 1 and newest.dropped == 1 and newest.get(0) == "red-2"
    with pytest.raises(ValueError, match="needs max_wait_ns"):
        _DropOldestQueue(3, take="newest")
    with pytest.raises(ValueError, match="take must be 'oldest' or 'newest'"):
        _DropOldestQueue(3, take="lifo")


class FailingOutlet(RecordingOutlet):
    """Refuses the first ``failures`` puts, as an outlet whose network call raises would."""

    def __init__(self, failures: int):
        super().__init__()
        self.failures = failures

    def put_points(self, message, band=None):
        with self.lock:
            if self.failures > 0:
                self.failures -= 1
                raise RuntimeError("put refused")
        super().put_points(message, band)


def test_a_worker_error_after_depth_is_counted_and_the_workers_go_on(small_calibration, small_scene, warm_cache):
    # Regression: only depth_band was inside the worker's try; an exception from put_points (or the
    # fusion, or nearest_object) ended the worker thread silently, and the daemon still looked healthy.
    outlet = FailingOutlet(failures=2)
    camera = ReplayCamera(small_scene.captures, fps=None, loop=True)
    pipe = Pipeline(camera=camera, scheduler=BandScheduler(None), tables=small_calibration.tables, outlet=outlet,
                    workers=1, cache=warm_cache)
    pipe.start()
    try:
        assert wait_for(lambda: len(outlet.messages) >= 2, 60), pipe.status()
    finally:
        pipe.stop()
    st = pipe.status()
    assert st["worker_errors"] == 2 and "RuntimeError: put refused" in st["last_error"]
    assert pipe.fatal is None


def test_a_failed_led_thread_is_fatal_for_the_pipeline(small_calibration, warm_cache, sim_cache):
    # Regression: the SyncError that process() raises once the LED thread failed killed the capture
    # thread silently: counters froze and nothing told the daemon.
    BreakablePin.broken.clear()
    leds = BandLeds({"red": 17, "green": 27, "blue": 22}, pin_factory=MockFactory(pin_class=BreakablePin))
    camera = SimCamera("default", "default", leds=leds, width=HALF[0], height=HALF[1], frame_duration_us=50000,
                       exposure_us=8000, readout_us=18000, cache_dir=sim_cache)
    scheduler = BandScheduler(leds, guard_us=1000)
    pipe = Pipeline(camera=camera, scheduler=scheduler, tables=small_calibration.tables, outlet=RecordingOutlet(),
                    cache=warm_cache)
    try:
        scheduler.start()
        pipe.start()
        assert wait_for(lambda: pipe.stats.frames_in >= 3, 60)
        BreakablePin.broken.set()
        assert wait_for(lambda: pipe.fatal is not None, 30), pipe.status()
        capture = next(t for t in pipe._threads if t.name == "prismdepth-capture")
        assert wait_for(lambda: not capture.is_alive(), 10)
    finally:
        BreakablePin.broken.clear()
        pipe.stop()
        scheduler.close()
        leds.close()
    assert "the LED switching thread failed: OSError" in pipe.fatal and "[leds]" in pipe.fatal
    assert pipe.status()["last_error"] == pipe.fatal


def test_a_replay_without_loop_ends_the_pipeline_instead_of_retrying(small_calibration, small_scene, warm_cache):
    # Regression: EndOfFrames is a CameraError, so the capture loop counted a camera timeout, logged a
    # warning and read again at once, for ever (a full core, thousands of warnings a second).
    outlet = RecordingOutlet()
    camera = ReplayCamera(small_scene.captures, fps=None, loop=False)
    pipe = Pipeline(camera=camera, scheduler=BandScheduler(None), tables=small_calibration.tables, outlet=outlet,
                    cache=warm_cache)
    pipe.start()
    try:
        assert wait_for(lambda: pipe.ended is not None and pipe.idle, 60), pipe.status()
        capture = next(t for t in pipe._threads if t.name == "prismdepth-capture")
        assert wait_for(lambda: not capture.is_alive(), 10)
    finally:
        pipe.stop()
    st = pipe.status()
    assert "finished after 3 frames" in pipe.ended and pipe.fatal is None
    assert st["camera_timeouts"] == 0 and st["frames_in"] == 3
    assert [m.seq for b, m in outlet.messages if b is None] == [1]  # the one cycle, fused


def test_a_result_older_than_the_fused_one_is_not_fused_with_newer_bands(small_calibration, small_scene,
                                                                       warm_cache):
    # Regression: _fused_t_ns was never used. After a fusion took every band, a slower worker's older
    # red result was accepted and fused with the next green and blue.
    from prismdepth.depth.band import depth_band

    cs = read_capture_set(small_scene.captures)
    images = {b: cs.load_image(e[0]) for b, e in next(iter(cs.scene_cycles().values())).items()}
    results = {b: depth_band(small_calibration.tables, b, images[b], DepthParams(), warm_cache) for b in images}
    outlet = RecordingOutlet()
    pipe = Pipeline(camera=ReplayCamera(small_scene.captures, fps=None), scheduler=BandScheduler(None),
                    tables=small_calibration.tables, outlet=outlet, cache=warm_cache)
    ms = 1_000_000
    for band, t_ns in (("red", 100 * ms), ("green", 110 * ms), ("blue", 120 * ms)):
        pipe._offer(band, t_ns, results[band])
    assert len(outlet.messages) == 1
    pipe._offer("red", 90 * ms, results["red"])  # finished late by a slower worker: older than the fused red
    pipe._offer("green", 140 * ms, results["green"])
    pipe._offer("blue", 150 * ms, results["blue"])
    assert len(outlet.messages) == 1 and pipe.stats.stale_band_results == 1
    pipe._offer("red", 130 * ms, results["red"])  # the next red completes the next cycle
    assert len(outlet.messages) == 2 and outlet.messages[-1][1].t_ns == 150 * ms


def test_idle_workers_are_no_stall_when_a_subscriber_appears(small_calibration, small_scene, warm_cache,
                                                             monkeypatch, caplog):
    # Regression: the stall clock only moved when a worker finished. After a long time without
    # subscribers, the first frame queued for a new one read as "no worker finished one for N s": a
    # watchdog ping skipped and _stall_logged set for good, so a real stall later went unlogged.
    import time

    import prismdepth.runtime.pipeline as pipeline_module
    from prismdepth.runtime.config import load_config
    from prismdepth.runtime.daemon import Daemon, _Parts

    real_depth_band = pipeline_module.depth_band
    hold, release = threading.Event(), threading.Event()

    def held_depth_band(*args, **kwargs):
        if hold.is_set():
            release.wait(60)  # a kernel that hangs until the test lets it go
        return real_depth_band(*args, **kwargs)

    monkeypatch.setattr(pipeline_module, "depth_band", held_depth_band)
    outlet = RecordingOutlet(subscribed=False)
    camera = ReplayCamera(small_scene.captures, fps=100.0, loop=True)
    pipe = Pipeline(camera=camera, scheduler=BandScheduler(None), tables=small_calibration.tables, outlet=outlet,
                    workers=1, cache=warm_cache)
    daemon = Daemon(load_config(None))
    daemon.stall_after_s = 2.0
    daemon._parts = _Parts(daemon.cfg, small_calibration.tables, pipeline=pipe)

    def heartbeat():
        daemon._last_watchdog = 0.0  # not rate-limited here
        daemon._heartbeat()

    after_s = daemon.stall_after_s
    t0 = time.monotonic()
    pipe.start()
    try:
        # Nobody subscribes for longer than the stall limit: the workers idle, nothing is queued.
        assert wait_for(lambda: pipe.stats.skipped_no_subscriber >= 6 and time.monotonic() - t0 > after_s + 0.5,
                        30)
        hold.set()
        outlet.subscribed = True
        assert wait_for(lambda: len(pipe._queue) > 0, 10)
        assert pipe.stalled(after_s=after_s) is None  # it has just started waiting
        # A worker that really hangs is still reported, once, and again after it recovered.
        with caplog.at_level("INFO", logger="prismdepth"):
            assert wait_for(lambda: pipe.stalled(after_s=after_s) is not None, 30)
            heartbeat()
            heartbeat()
            assert caplog.text.count("not feeding the watchdog") == 1
            hold.clear()
            release.set()
            assert wait_for(lambda: len(outlet.messages) >= 1, 60)
            assert wait_for(lambda: pipe.stalled(after_s=after_s) is None, 10)
            heartbeat()
            assert "feeding the watchdog" in caplog.text and not daemon._stall_logged
            release.clear()
            hold.set()
            assert wait_for(lambda: pipe.stalled(after_s=after_s) is not None, 30)
            heartbeat()
            assert caplog.text.count("not feeding the watchdog") == 2
    finally:
        hold.clear()
        release.set()
        pipe.stop()


def test_auto_frame_threads_give_a_lone_frame_two_threads(small_calibration, small_scene, warm_cache, monkeypatch):
    # [pipeline] frame_threads = 0: a frame that starts while the other worker is idle takes two
    # threads, one that starts beside another frame takes one (two frames already use both cores).
    import time

    import prismdepth.runtime.pipeline as pipeline_module

    real = pipeline_module.depth_band
    seen = []

    def spy(*args, threads=None, **kw):
        seen.append(threads)
        time.sleep(0.05)  # hold the worker, so the next frame finds it busy
        return real(*args, threads=threads, **kw)

    monkeypatch.setattr(pipeline_module, "depth_band", spy)
    for frame_threads, want in ((0, {1, 2}), (1, {1})):
        seen.clear()
        outlet = RecordingOutlet()
        camera = ReplayCamera(small_scene.captures, fps=None, loop=True)
        pipe = Pipeline(camera=camera, scheduler=BandScheduler(None), tables=small_calibration.tables,
                        outlet=outlet, workers=2, frame_threads=frame_threads, paced=True, cache=warm_cache)
        pipe.start()
        try:
            assert wait_for(lambda: len(outlet.messages) >= 3, 90), pipe.status()
        finally:
            pipe.stop()
        assert set(seen) == want, (frame_threads, seen)


def test_auto_fuse_threads_take_the_idle_core(small_calibration, small_scene, warm_cache, monkeypatch):
    # [pipeline] fuse_threads = 0 (the default): a cycle fused while no other worker is on a band frame
    # takes two threads (one worker: always), one fused beside another frame takes one; a number is used as is.
    import prismdepth.runtime.pipeline as pipeline_module

    real = pipeline_module.fuse_results
    seen = []

    def spy(*args, threads=1, **kw):
        seen.append(threads)
        return real(*args, threads=threads, **kw)

    monkeypatch.setattr(pipeline_module, "fuse_results", spy)
    for workers, fuse_threads, allowed in ((1, 0, {2}), (2, 0, {1, 2}), (2, 1, {1}), (1, 3, {3})):
        seen.clear()
        outlet = RecordingOutlet()
        camera = ReplayCamera(small_scene.captures, fps=None, loop=True)
        pipe = Pipeline(camera=camera, scheduler=BandScheduler(None), tables=small_calibration.tables,
                        outlet=outlet, workers=workers, fuse_threads=fuse_threads, paced=True, cache=warm_cache)
        pipe.start()
        try:
            assert wait_for(lambda: len(outlet.messages) >= 3, 90), pipe.status()
        finally:
            pipe.stop()
        assert seen and set(seen) <= allowed, (workers, fuse_threads, seen)


# --------------------------------------------------------------------------
# A review of the runtime (2026-12-14): failures that kept the daemon looking alive, or spun a core.


class DyingCamera:
    """A replay camera whose reads fail at once after ``frames`` frames, as a camera whose frame thread died."""

    def __init__(self, captures, frames: int):
        from prismdepth.errors import CameraError

        self._inner = ReplayCamera(captures, fps=100.0, loop=True)
        self._left = frames
        self._error = CameraError
        self.reads = 0

    def start(self):
        self._inner.start()

    def stop(self):
        self._inner.stop()

    def read(self, timeout_s):
        self.reads += 1
        if self._left <= 0:
            raise self._error("the frame thread is gone")
        self._left -= 1
        return self._inner.read(timeout_s)


def _run_until_fatal(pipe: Pipeline, timeout_s: float = 10.0) -> Pipeline:
    """Start ``pipe``, wait until it gives up (``fatal`` set), stop it; returns it."""
    pipe.start()
    try:
        assert wait_for(lambda: pipe.fatal is not None, timeout_s), pipe.status()
    finally:
        pipe.stop()
    return pipe


def test_a_camera_that_fails_at_once_backs_off_and_ends_the_run(small_calibration, small_scene, warm_cache,
                                                                monkeypatch):
    # Before: every failed read was "a timeout" and the loop went straight on: 300,000 reads and as many
    # log lines in 3 s, and the run never ended (only systemd's watchdog, with SIGABRT, stopped it).
    monkeypatch.setattr(Pipeline, "MAX_CAMERA_SILENCE_S", 1.0)
    camera = DyingCamera(small_scene.captures, frames=6)
    pipe = _run_until_fatal(Pipeline(camera=camera, scheduler=BandScheduler(None), tables=small_calibration.tables,
                                     outlet=RecordingOutlet(), workers=1, cache=warm_cache))
    assert pipe.fatal.startswith("no frame from the camera for 1 s (") and "the frame thread is gone" in pipe.fatal
    failed = camera.reads - 6
    # One retry per CAMERA_RETRY_S (0.1 s) over the 1 s of silence, not a spin.
    assert 3 <= failed <= 1.0 / Pipeline.CAMERA_RETRY_S + 5, failed


def test_band_frames_failing_in_a_row_are_fatal(small_calibration, small_scene, warm_cache, monkeypatch):
    # Before: a matcher failing on every frame was counted and logged, the queue drained so the stall
    # check never fired, the watchdog stayed fed, and the daemon published nothing for ever.
    import prismdepth.runtime.pipeline as pipeline_module

    def broken(*args, **kwargs):
        raise RuntimeError("kernel failed")

    monkeypatch.setattr(pipeline_module, "depth_band", broken)
    monkeypatch.setattr(Pipeline, "MAX_WORKER_ERRORS_IN_A_ROW", 5)
    camera = ReplayCamera(small_scene.captures, fps=None, loop=True)
    pipe = _run_until_fatal(Pipeline(camera=camera, scheduler=BandScheduler(None), tables=small_calibration.tables,
                                     outlet=RecordingOutlet(), workers=2, paced=True, cache=warm_cache))
    assert pipe.fatal.startswith("5 band frames failed in a row") and "RuntimeError: kernel failed" in pipe.fatal


def test_a_paced_replay_waits_for_a_subscriber_instead_of_using_up_its_frames(small_calibration, small_scene,
                                                                               warm_cache):
    # Before: read and skipped flat out (8,452 frames in 2 s, a whole core); a set without loop was used up
    # before a subscriber could connect, and the run ended having published nothing.
    outlet = RecordingOutlet(subscribed=False)
    camera = ReplayCamera(small_scene.captures, fps=None, loop=False)
    pipe = Pipeline(camera=camera, scheduler=BandScheduler(None), tables=small_calibration.tables, outlet=outlet,
                    workers=1, paced=True, cache=warm_cache)
    pipe.start()
    try:
        threading.Event().wait(0.5)
        # The first frame only (it shows the camera delivers: the daemon's READY waits for one), skipped.
        assert pipe.status()["frames_in"] == 1 and pipe.ended is None
        outlet.subscribed = True
        assert wait_for(lambda: pipe.ended is not None and pipe.idle, 60), pipe.status()
    finally:
        pipe.stop()
    assert pipe.status()["frames_in"] == 3 and pipe.status()["skipped_no_subscriber"] == 1


class NearestOnlyOutlet(RecordingOutlet):
    """Nobody subscribes to points; someone does to nearest."""

    def __init__(self):
        super().__init__(subscribed=False)
        self.nearest = []

    def wants_nearest(self):
        return True

    def put_nearest(self, nearest):
        with self.lock:
            self.nearest.append(nearest)


def test_a_subscriber_to_nearest_alone_gets_it(small_calibration, small_scene, warm_cache):
    # Before: the skip check looked at the points keys only, so a nearest-only subscriber got nothing.
    outlet = NearestOnlyOutlet()
    camera = ReplayCamera(small_scene.captures, fps=None, loop=True)
    pipe = Pipeline(camera=camera, scheduler=BandScheduler(None), tables=small_calibration.tables, outlet=outlet,
                    workers=2, paced=True, nearest_band_mm=150.0, cache=warm_cache)
    pipe.start()
    try:
        assert wait_for(lambda: len(outlet.nearest) >= 2, 60), pipe.status()
    finally:
        pipe.stop()
    assert outlet.messages == []  # no points put where nobody wants them
    assert [n["seq"] for n in outlet.nearest[:2]] == [1, 2] and outlet.nearest[0]["points"] > 0


def test_seq_goes_on_from_first_seq(small_calibration, small_scene, warm_cache):
    # A reload builds a new pipeline: it starts where the old one stopped (the daemon passes its seq).
    outlet = RecordingOutlet()
    camera = ReplayCamera(small_scene.captures, fps=None, loop=True)
    pipe = Pipeline(camera=camera, scheduler=BandScheduler(None), tables=small_calibration.tables, outlet=outlet,
                    workers=1, paced=True, cache=warm_cache, first_seq=41)
    assert pipe.seq == 41
    pipe.start()
    try:
        assert wait_for(lambda: len(outlet.messages) >= 2, 60), pipe.status()
    finally:
        pipe.stop()
    assert [m.seq for b, m in outlet.messages[:2]] == [42, 43] and pipe.seq >= 43


def test_queue_is_not_idle_between_a_get_and_its_task_done():
    # Before: idle read "no items and no busy worker" while a worker had taken the last item but not yet
    # counted itself busy; the daemon could end a replay before its last frame was published.
    from prismdepth.runtime.pipeline import _DropOldestQueue

    q = _DropOldestQueue(3)
    assert q.idle
    q.put("frame", key="red")
    assert not q.idle
    assert q.get(0.1) == "frame"
    assert not q.idle  # taken, not finished
    q.task_done()
    assert q.idle
