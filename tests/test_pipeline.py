"""The real-time pipeline in-process: replayed and simulated frames in, fused messages out.

The outlet here records what it is given (Zenoh itself is exercised in
test_zenoh.py and, end to end with this pipeline, in test_daemon.py).
"""

from __future__ import annotations

import threading

import numpy as np
import pytest

from conftest import HALF, wait_for, z_errors
from prismdepth.bandsync import BandScheduler
from prismdepth.camera import ReplayCamera, SimCamera
from prismdepth.capture import read_capture_set
from prismdepth.depth import DepthParams, depth_cycle
from prismdepth.leds import BandLeds, make_pin_factory
from prismdepth.pipeline import Pipeline, warm_up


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
        # them > 5 % off. The depth-edge guard (prismdepth.edges) drops the points near the
        # sphere's and the box's rims, where a patch straddles two depths: without it 524 points
        # and 10.7 % > 5 % off. Its 19 px band covers twice as much of a half-size scene.
        rel = z_errors(m.u, m.v, m.z_mm, small_scene.truth_xyz_mm)
        assert len(m.u) > 150 and np.median(rel) < SCENE_MEDIAN_BOUND and np.mean(rel > 0.05) < 0.05
    assert status["sync"]["assigned"]["green"] >= 3 and status["worker_errors"] == 0
    assert status["latency_put_ms"]["n"] == status["fused_out"]
    # Where the latency goes, one sample per frame read, per band frame taken and per fusion.
    assert status["delivery_ms"]["n"] == min(status["frames_in"], 1000)
    assert status["queue_wait_ms"]["n"] >= sum(status["band_frames_done"].values()) == status["band_frame_ms"]["n"]
    assert status["fuse_ms"]["n"] == status["fused_out"]
    for part in ("delivery_ms", "queue_wait_ms", "band_frame_ms", "fuse_ms"):
        assert 0 <= status[part]["p50"] <= status[part]["p99"], (part, status[part])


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
    import prismdepth.pipeline as pipeline_module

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
    from prismdepth.pipeline import _DropOldestQueue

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
