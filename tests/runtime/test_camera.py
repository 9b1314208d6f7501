"""Every camera backend behind the daemon's Camera seam: the sim camera's rolling shutter and pin reading
(prismdepth.sim.camera), replay, the picamera2 contract, and one contract test over all of them."""

from __future__ import annotations

import concurrent.futures
import sys
import threading
import time
from types import SimpleNamespace

import numpy as np
import pytest
from gpiozero.pins.mock import MockFactory, MockPWMPin

from helpers import SMALL
from prismdepth.errors import CameraError, EndOfFrames
from prismdepth.formats.bands import BANDS
from prismdepth.formats.capture import CaptureWriter
from prismdepth.runtime.camera import CameraFrame, Picamera2Camera
from prismdepth.runtime.leds import BandLeds
from prismdepth.runtime.replay import ReplayCamera
from prismdepth.sim import camera as sim_camera_mod
from prismdepth.sim.camera import SimCamera, band_mean_dn
from prismdepth.sim.scene import load_scene

PINS = {"red": 17, "green": 27, "blue": 22}
W, H = SMALL


@pytest.fixture(scope="module")
def sim_cache(tmp_path_factory):
    return tmp_path_factory.mktemp("sim-renders")


@pytest.fixture(scope="module")
def scene():
    return load_scene("default")


@pytest.fixture(scope="module")
def means(rig, scene, sim_cache):
    """Noise-free band renders (8-bit DN, float) at SMALL: rendered once, then cached."""
    return {b: band_mean_dn(rig, scene, b, W, H, sim_cache) for b in BANDS}


@pytest.fixture
def leds():
    factory = MockFactory(pin_class=MockPWMPin)
    with BandLeds(PINS, pin_factory=factory) as leds:
        yield leds
    factory.reset()


def _sim(rig, scene, leds, sim_cache, **kw):
    return SimCamera(rig, scene, leds=leds, width=W, height=H, cache_dir=sim_cache, **kw)


def _read_until(cam, predicate, timeout_s=5.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        frame = cam.read(1.0)
        if predicate(frame):
            return frame
    raise AssertionError("no matching frame")


# ----------------------------------------------------------------------
# The sim camera


def test_a_frame_lit_by_one_band_is_that_bands_render(rig, scene, leds, sim_cache, means):
    leds.light("red")
    with _sim(rig, scene, leds, sim_cache, noise=False) as cam:
        cam.start()
        frame = cam.read(2.0)
        assert isinstance(frame, CameraFrame) and frame.image.shape == (H, W, 3) and frame.image.dtype == np.uint8
        assert not frame.image.flags.writeable
        np.testing.assert_array_equal(frame.image, np.clip(np.rint(means["red"]), 0, 255).astype(np.uint8))
        assert frame.exposure_us == 8000.0 and frame.readout_ns == 23_300_000  # IMX219_1232P_READOUT_US
        assert frame.frame_duration_us == pytest.approx(1e6 / 30, abs=1e-3)
        nxt = cam.read(2.0)
        assert nxt.t_ns - frame.t_ns == (nxt.seq - frame.seq) * cam.frame_ns
        # Delivered only once its last row has finished exposing.
        assert time.monotonic_ns() >= nxt.exposure_end_ns


def test_no_led_gives_a_noise_only_dark_frame(rig, scene, leds, sim_cache, means):
    with _sim(rig, scene, leds, sim_cache, noise=True) as cam:
        cam.start()
        frame = cam.read(2.0)
        # Read noise of 2.5 e- is 0.14 DN at 8 bits: almost every pixel rounds to 0.
        assert frame.image.max() <= 2 and frame.image.mean() < 0.05


def test_pwm_brightness_scales_the_light(rig, scene, sim_cache, means):
    factory = MockFactory(pin_class=MockPWMPin)
    with BandLeds(PINS, pwm=True, brightness={"green": 0.5}, pin_factory=factory) as pwm_leds:
        pwm_leds.light("green")
        with _sim(rig, scene, pwm_leds, sim_cache, noise=False) as cam:
            cam.start()
            frame = cam.read(2.0)
    factory.reset()
    np.testing.assert_array_equal(frame.image, np.clip(np.rint(means["green"] * 0.5), 0, 255).astype(np.uint8))


def test_a_switch_mid_frame_mixes_the_rows_by_the_timing_model(rig, scene, leds, sim_cache, means):
    """Rows that finished before the switch are red, rows that started after are green, rows whose
    window straddles it get the time-weighted mix, from the switch time the LED log recorded."""
    leds.light("red")
    with _sim(rig, scene, leds, sim_cache, noise=False) as cam:
        cam.start()
        for _attempt in range(5):
            leds.light("red")
            prev = cam.read(2.0)
            # Switch halfway through the next frame's readout (the OS may make us late; we use
            # the switch time actually logged and retry if it missed the frame altogether).
            t_k = prev.t_ns + cam.frame_ns
            target = t_k + cam.readout_ns // 2
            while time.monotonic_ns() < target:
                time.sleep(max(0.0, (target - time.monotonic_ns()) / 1e9 - 0.0005))
            leds.light("green")
            sw = leds.switch_log[-1]
            frame = _read_until(cam, lambda f: f.seq >= prev.seq + 1)
            frame = frame if frame.seq == prev.seq + 1 else None
            if frame is not None and t_k < sw.begin_ns and sw.t_ns < frame.exposure_end_ns:
                break
        else:
            pytest.fail("could not switch inside a frame in 5 tries")
    line_ns = cam.readout_ns / (H - 1)
    starts = frame.t_ns + np.arange(H) * line_ns
    ends = starts + cam.exposure_ns
    red_rows = np.flatnonzero(ends < sw.begin_ns)
    green_rows = np.flatnonzero(starts > sw.t_ns)
    straddling = np.flatnonzero((starts < sw.begin_ns) & (ends > sw.t_ns))
    assert red_rows.size > 10 and green_rows.size > 10 and straddling.size > 10
    red = np.clip(np.rint(means["red"]), 0, 255).astype(np.uint8)
    green = np.clip(np.rint(means["green"]), 0, 255).astype(np.uint8)
    np.testing.assert_array_equal(frame.image[red_rows], red[red_rows])
    np.testing.assert_array_equal(frame.image[green_rows], green[green_rows])
    # The red share of a straddling row is bounded by the switch's begin and end times.
    w_hi = (sw.t_ns - starts[straddling]) / cam.exposure_ns
    w_lo = (sw.begin_ns - starts[straddling]) / cam.exposure_ns
    img = frame.image[straddling].astype(np.float64)
    m_r, m_g = means["red"][straddling].astype(np.float64), means["green"][straddling].astype(np.float64)
    lo = np.minimum(w_lo[:, None, None] * m_r + (1 - w_lo[:, None, None]) * m_g,
                    w_hi[:, None, None] * m_r + (1 - w_hi[:, None, None]) * m_g)
    hi = np.maximum(w_lo[:, None, None] * m_r + (1 - w_lo[:, None, None]) * m_g,
                    w_hi[:, None, None] * m_r + (1 - w_hi[:, None, None]) * m_g)
    assert np.all(img >= np.floor(lo) - 0.5) and np.all(img <= np.ceil(hi) + 0.5)
    # Fitted per row, the red share of the blend is the timing model's, falling from ~1 to ~0.
    d = (m_r - m_g).reshape(straddling.size, -1)
    w_fit = ((img - m_g).reshape(straddling.size, -1) * d).sum(axis=1) / (d * d).sum(axis=1)
    assert np.all(w_fit >= w_lo - 0.02) and np.all(w_fit <= w_hi + 0.02)
    assert w_fit[0] > 0.9 and w_fit[-1] < 0.1


def test_noise_varies_between_frames_at_the_modelled_level(rig, scene, leds, sim_cache, means):
    leds.light("green")
    with _sim(rig, scene, leds, sim_cache, noise=True, seed=3) as cam:
        cam.start()
        frames = [cam.read(2.0) for _ in range(6)]
    images = np.stack([f.image for f in frames]).astype(np.float64)
    assert any(not np.array_equal(images[0], im) for im in images[1:])
    bright = means["green"][..., 1] > 40
    resid = (images[..., 1] - means["green"][..., 1])[:, bright]
    dn_per_e = rig.sensor.analogue_gain * 255.0 / rig.sensor.full_well_e
    sigma = np.sqrt(means["green"][..., 1][bright] * dn_per_e + (rig.sensor.read_noise_e * dn_per_e) ** 2)
    ratio = resid.std() / np.sqrt((sigma ** 2).mean() + 1 / 12)  # + rounding
    assert 0.8 < ratio < 1.2
    assert abs(resid.mean()) < 0.1


def test_frames_the_reader_does_not_take_are_lost_as_on_a_sensor(rig, scene, leds, sim_cache, means):
    leds.light("blue")
    with _sim(rig, scene, leds, sim_cache, noise=False, buffer_count=2) as cam:
        cam.start()
        first = cam.read(2.0)
        time.sleep(0.3)  # ~9 frame periods; the queue keeps 2
        a, b = cam.read(1.0), cam.read(1.0)
    assert cam.stats["dropped_full"] > 0
    assert a.seq > first.seq + 1 and b.seq == a.seq + 1


def test_renders_come_from_the_disk_cache_the_second_time(rig, scene, leds, sim_cache, means, monkeypatch):
    assert len(list(sim_cache.glob("sim-*-red.npy"))) == 1
    sim_camera_mod._RENDER_MEMORY.clear()

    def no_render(*a, **k):
        raise AssertionError("rendered although the disk cache holds this band")

    monkeypatch.setattr("prismdepth.sim.render.render_band", no_render)
    again = band_mean_dn(rig, scene, "red", W, H, sim_cache)
    np.testing.assert_array_equal(again, means["red"])


def test_sim_camera_refuses_pins_it_cannot_read(rig, scene, sim_cache, means):
    not_mock = SimpleNamespace(devices={b: SimpleNamespace(pin=object()) for b in BANDS}, lock=threading.RLock(),
                               active_high=True, brightness={b: 1.0 for b in BANDS})
    cam = SimCamera(rig, scene, leds=not_mock, width=W, height=H, cache_dir=sim_cache)
    with pytest.raises(CameraError, match='not a gpiozero MockPin.*use pin factory "mock"'):
        cam.start()
    with pytest.raises(CameraError, match="shorter than the frame period"):
        SimCamera(rig, scene, leds=not_mock, width=W, height=H, exposure_us=40_000)


# ----------------------------------------------------------------------
# Replay


@pytest.fixture(scope="module")
def replay_set(tmp_path_factory, means):
    """A tiny scene set, written out of order: cycle 1 before 0, blue before red."""
    root = tmp_path_factory.mktemp("replay") / "scene"
    images = {}
    with CaptureWriter(root, width=W, height=H) as writer:
        for seq in (1, 0):
            for band in ("blue", "green", "red"):
                img = np.clip(np.rint(means[band]) + seq, 0, 255).astype(np.uint8)
                writer.add(img, band, seq=seq)
                images[(seq, band)] = img
    return root, images


def test_replay_plays_cycles_in_seq_then_band_order(replay_set):
    root, images = replay_set
    with ReplayCamera(root, fps=None, loop=True) as cam:
        cam.start()
        frames = [cam.read(1.0) for _ in range(8)]
    order = [(0, "red"), (0, "green"), (0, "blue"), (1, "red"), (1, "green"), (1, "blue")]
    for frame, key in zip(frames, order + order[:2]):
        assert frame.band_hint == key[1]
        np.testing.assert_array_equal(frame.image, images[key])
    assert [f.seq for f in frames] == list(range(8))
    assert all(b.t_ns >= a.t_ns for a, b in zip(frames, frames[1:]))


def test_replay_paces_by_fps_and_ends_without_loop(replay_set):
    root, _ = replay_set
    cam = ReplayCamera(root, fps=50.0, loop=False)
    cam.start()
    frames, emitted = [], []
    for _ in range(6):
        frames.append(cam.read(1.0))
        emitted.append(time.monotonic_ns())
    # Stamped on a regular 20 ms clock (a late reader only stretches it), never emitted early.
    gaps = [b.t_ns - a.t_ns for a, b in zip(frames, frames[1:])]
    assert all(g >= 20_000_000 for g in gaps) and (cam.stats["late"] > 0 or set(gaps) == {20_000_000})
    assert all(e >= f.t_ns for e, f in zip(emitted, frames))
    with pytest.raises(EndOfFrames, match="finished after 6 frames"):
        cam.read(1.0)
    cam.close()
    cam.close()


def test_replay_errors(tmp_path, replay_set, means):
    with pytest.raises(CameraError, match="cannot replay .*capture.json"):
        ReplayCamera(tmp_path / "nothing-here")
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "capture.json").write_text('{"format": "prismdepth.capture/1", "width": 8}')
    with pytest.raises(CameraError, match="cannot replay"):
        ReplayCamera(bad)
    from prismdepth.formats.capture import Target
    calib = tmp_path / "calib"
    target = Target(rows=3, cols=3, pitch_mm=20.0, dot_diameter_mm=10.0, ref_row=1, ref_col=1,
                    inner_diameter_mm=5.0)
    with CaptureWriter(calib, width=W, height=H, target=target) as writer:
        writer.add(np.zeros((H, W, 3), np.uint8), "red", z_mm=600.0)
    with pytest.raises(CameraError, match="no scene frames"):
        ReplayCamera(calib)
    with pytest.raises(CameraError, match="fps: expected"):
        ReplayCamera(replay_set[0], fps=-1)


def test_the_daemon_opens_the_backend_its_config_names(replay_set, leds, sim_cache):
    from prismdepth.runtime.config import apply_overrides, load_config
    from prismdepth.runtime.wiring import CAMERA_BACKENDS, open_daemon_camera
    from prismdepth.sim.camera import open_sim_camera

    cfg = apply_overrides(load_config(None), camera__backend="replay", replay__captures=str(replay_set[0]))
    cam = open_daemon_camera(cfg, leds)
    assert isinstance(cam, ReplayCamera) and (cam.width, cam.height) == (W, H)
    cam.close()
    # The daemon's own backends know nothing of the simulator: the command line hands its camera in.
    sim_cfg = apply_overrides(load_config(None), camera__backend="sim", camera__width=W, camera__height=H,
                              sim__cache_dir=str(sim_cache))
    with pytest.raises(CameraError, match=r"backend = 'sim': expected one of picamera2, replay; .*prismdepth run"):
        open_daemon_camera(sim_cfg, leds)
    cam = open_daemon_camera(sim_cfg, leds, {**CAMERA_BACKENDS, "sim": open_sim_camera})
    assert isinstance(cam, SimCamera) and (cam.width, cam.height) == (W, H)
    cam.close()


# ----------------------------------------------------------------------
# picamera2: a contract test against a fake of the documented surface used


class FakeRequest:
    def __init__(self, cam, metadata):
        self.cam, self.metadata, self.released = cam, metadata, False

    def make_array(self, name):
        assert name == "main" and not self.released
        w, h = self.cam.camera_config["main"]["size"]
        return np.full((h, w, 3), self.metadata["SensorTimestamp"] % 251, np.uint8)

    def get_metadata(self):
        assert not self.released
        return dict(self.metadata)

    def release(self):
        assert not self.released, "released twice"
        self.released = True


class FakePicamera2:
    """create_video_configuration / configure / start / capture_request(wait=False) + wait(job, timeout)."""

    def __init__(self, metadata, *, configured_size=None):
        self._metadata = list(metadata)
        self.configured_size = configured_size
        self.calls = []
        self.requests = []
        self.jobs = []
        self.camera_config = None

    def create_video_configuration(self, main, buffer_count, controls):
        self.calls.append(("create", main, buffer_count, controls))
        return {"main": dict(main), "buffer_count": buffer_count, "controls": dict(controls)}

    def configure(self, config):
        self.calls.append(("configure",))
        self.camera_config = {"main": {**config["main"], "size": self.configured_size or config["main"]["size"]}}

    def start(self):
        self.calls.append(("start",))

    def capture_request(self, wait):
        assert wait is False
        job = SimpleNamespace(n=len(self.jobs))
        self.jobs.append(job)
        return job

    def wait(self, job, timeout):
        # picamera2's Job.get_result is Future.result: concurrent.futures.TimeoutError (builtin only on 3.11+).
        if not self._metadata:
            raise concurrent.futures.TimeoutError()
        md = self._metadata.pop(0)
        if md == "timeout":
            raise concurrent.futures.TimeoutError()
        if md == "fail":
            raise RuntimeError("job failed")
        req = FakeRequest(self, md)
        self.requests.append(req)
        return req

    def cancel_all_and_flush(self):
        self.calls.append(("cancel_all_and_flush",))

    def stop(self):
        self.calls.append(("stop",))

    def close(self):
        self.calls.append(("close",))


def _md(ts, exposure=8000, duration=33333, **extra):
    return {"SensorTimestamp": ts, "ExposureTime": exposure, "FrameDuration": duration, "AnalogueGain": 2.0,
            "ColourGains": (1.0, 1.0), **extra}


def _picam(fake, **kw):
    return Picamera2Camera(width=64, height=48, picamera2_factory=lambda num: fake, **kw)


def test_picamera2_sets_fixed_controls_in_the_configuration_before_start():
    fake = FakePicamera2([])
    cam = _picam(fake, exposure_us=6000, analogue_gain=3.0, colour_gains=(1.5, 1.2), frame_duration_us=40000,
                 buffer_count=5)
    create = fake.calls[0]
    assert create[0] == "create" and create[1] == {"size": (64, 48), "format": "BGR888"} and create[2] == 5
    assert create[3] == {"AeEnable": False, "AwbEnable": False, "ExposureTime": 6000, "AnalogueGain": 3.0,
                         "ColourGains": (1.5, 1.2), "FrameDurationLimits": (40000, 40000)}
    cam.start()
    assert [c[0] for c in fake.calls] == ["create", "configure", "start"]
    cam.close()
    cam.close()
    assert [c[0] for c in fake.calls][-2:] == ["stop", "close"]


def test_picamera2_maps_metadata_and_releases_every_request():
    ts0 = 10_000_000_000
    fake = FakePicamera2([
        _md(ts0, SensorSequence=7),
        _md(ts0 + 33_333_000, exposure=9000),  # the sensor did not take the exposure: rejected
        _md(ts0 + 66_666_000, SensorSequence=9),
    ])
    cam = _picam(fake)
    cam.start()
    a = cam.read(1.0)
    b = cam.read(1.0)
    assert (a.seq, b.seq) == (7, 9)
    assert a.t_ns == ts0 - 8_000_000  # SensorTimestamp is the readout start: exposure began earlier
    assert a.exposure_us == 8000 and a.frame_duration_us == 33333 and a.readout_ns == 23_300_000
    assert a.exposure_end_ns == a.t_ns + 23_300_000 + 8_000_000
    assert a.image.shape == (48, 64, 3) and int(a.image[0, 0, 0]) == ts0 % 251 and not a.image.flags.writeable
    assert cam.stats == {"frames": 2, "rejected_settings": 1, "timeouts": 0}
    assert "ExposureTime 9000 us (asked 8000)" in cam.last_mismatch
    assert len(fake.requests) == 3 and all(r.released for r in fake.requests)


def test_picamera2_counts_frames_from_timestamps_without_a_sensor_sequence():
    ts0 = 5_000_000_000
    fake = FakePicamera2([_md(ts0), _md(ts0 + 33_333_000), _md(ts0 + 3 * 33_333_000)])
    cam = _picam(fake)
    cam.start()
    assert [cam.read(1.0).seq for _ in range(3)] == [0, 1, 3]  # one frame lost before Python


def test_picamera2_raises_after_many_mismatched_frames_and_on_timeout():
    fake = FakePicamera2([_md(i * 33_333_000, duration=50000) for i in range(1, 5)] + ["timeout", _md(10**10)])
    cam = _picam(fake, max_mismatched_frames=4)
    cam.start()
    with pytest.raises(CameraError, match="4 frames in a row .*FrameDuration 50000 us \\(asked 33333\\)"):
        cam.read(1.0)
    assert all(r.released for r in fake.requests)
    jobs_before = len(fake.jobs)
    with pytest.raises(CameraError, match="no frame from the camera within 0.010 s"):
        cam.read(0.01)
    # The unfinished job is kept and waited on again, not abandoned with its request.
    assert cam.read(1.0).t_ns == 10**10 - 8_000_000
    assert len(fake.jobs) == jobs_before + 1 and cam.stats["timeouts"] == 1


def test_picamera2_a_timeout_after_mismatched_frames_says_they_came():
    # Frames arrived but none with the settings asked for: "is it streaming?" would send the user to
    # the cable; the message names the mismatch instead.
    fake = FakePicamera2([_md(33_333_000, exposure=12000), "timeout"])
    cam = _picam(fake)
    cam.start()
    with pytest.raises(CameraError, match=r"no frame with the requested settings within 0\.050 s: 1 arrived, "
                                          r"last mismatch: ExposureTime 12000 us \(asked 8000\)"):
        cam.read(0.05)
    assert cam.stats["rejected_settings"] == 1 and cam.stats["timeouts"] == 1


def test_picamera2_a_pending_job_that_failed_is_not_waited_on_again():
    # Regression: after a timeout the pending job was kept also when waiting on it then failed, so every
    # later read() waited on that same failed job and raised its error again: the capture thread counted 30
    # failures in a row and the daemon exited, where a new capture_request would have gone on.
    fake = FakePicamera2(["timeout", "fail", _md(10**10)])
    cam = _picam(fake)
    cam.start()
    with pytest.raises(CameraError, match="no frame from the camera within"):
        cam.read(0.01)
    jobs = len(fake.jobs)
    with pytest.raises(CameraError, match="picamera2 failed to deliver a frame: RuntimeError: job failed"):
        cam.read(1.0)
    assert len(fake.jobs) == jobs  # the pending job was waited on again, as it should be
    assert cam.read(1.0).t_ns == 10**10 - 8_000_000
    assert len(fake.jobs) == jobs + 1  # ... but after it failed, a new one was made


def test_picamera2_stop_releases_or_cancels_the_job_a_timeout_left_pending():
    # Regression: a read that timed out keeps its job, to wait on it again; stop() (a reload, a shutdown)
    # left it there. Had the frame arrived meanwhile, its request - one of the few libcamera buffers - was
    # never released; had it not, a restarted camera waited on the stale job instead of a new one.
    fake = FakePicamera2(["timeout", _md(10**10)])
    cam = _picam(fake)
    cam.start()
    with pytest.raises(CameraError, match="no frame from the camera within"):
        cam.read(0.01)
    cam.stop()  # the frame has arrived by now: the job completes with a request nobody read
    assert len(fake.requests) == 1 and fake.requests[0].released
    assert [c[0] for c in fake.calls][-1] == "stop"

    fake = FakePicamera2(["timeout", "timeout", _md(10**10)])
    cam = _picam(fake)
    cam.start()
    with pytest.raises(CameraError, match="no frame from the camera within"):
        cam.read(0.01)
    cam.stop()  # still no frame: the job is cancelled, not left queued in picamera2
    assert [c[0] for c in fake.calls][-2:] == ["cancel_all_and_flush", "stop"]
    jobs = len(fake.jobs)
    cam.start()
    assert cam.read(1.0).t_ns == 10**10 - 8_000_000
    assert len(fake.jobs) == jobs + 1 and all(r.released for r in fake.requests)


def test_picamera2_failures_become_camera_errors_and_the_request_is_still_released():
    class BrokenRequest(FakeRequest):
        def make_array(self, name):
            raise RuntimeError("dmabuf mapping failed")

    fake = FakePicamera2([_md(10**9)])
    fake.wait = lambda job, timeout: fake.requests.append(BrokenRequest(fake, _md(10**9))) or fake.requests[-1]
    cam = _picam(fake)
    cam.start()
    with pytest.raises(CameraError, match="picamera2 failed to deliver a frame: RuntimeError: dmabuf mapping"):
        cam.read(1.0)
    assert fake.requests[-1].released


def test_picamera2_errors_on_a_size_it_did_not_get_and_on_bad_metadata():
    cam = _picam(FakePicamera2([], configured_size=(64, 46)))
    with pytest.raises(CameraError, match="asked the camera for 64x48 but it configured 64x46"):
        cam.start()
    cam = _picam(FakePicamera2([{"SensorTimestamp": 1}]))
    cam.start()
    with pytest.raises(CameraError, match="frame metadata lack ExposureTime, FrameDuration"):
        cam.read(1.0)
    with pytest.raises(CameraError, match="read\\(\\) before start"):
        _picam(FakePicamera2([])).read(1.0)
    with pytest.raises(CameraError, match="exposure_us: expected 0 < exposure_us < frame_duration_us"):
        _picam(FakePicamera2([]), exposure_us=40000)


def test_no_picamera2_module_says_what_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "picamera2", None)  # import picamera2 -> ImportError, as off a Pi
    with pytest.raises(CameraError, match="python3-picamera2.*--system-site-packages"):
        Picamera2Camera()


def test_no_camera_attached(monkeypatch):
    class NoCameras:
        @staticmethod
        def global_camera_info():
            return []

    monkeypatch.setitem(sys.modules, "picamera2", SimpleNamespace(Picamera2=NoCameras))
    with pytest.raises(CameraError, match="no camera found.*rpicam-hello --list-cameras"):
        Picamera2Camera()

    class OneCamera(NoCameras):
        @staticmethod
        def global_camera_info():
            return [{"Model": "imx219", "Num": 0}]

    monkeypatch.setitem(sys.modules, "picamera2", SimpleNamespace(Picamera2=OneCamera))
    with pytest.raises(CameraError, match="camera_num = 1 but libcamera lists 1 camera\\(s\\) \\(imx219\\)"):
        Picamera2Camera(camera_num=1)


def test_compose_rows_kernel_matches_its_numpy_twin(rng):
    h, w = 20, 30
    means = [_read_only_f32(rng.uniform(0, 300, (h, w, 3))) for _ in range(3)]
    z = np.clip(np.rint(rng.standard_normal((h, w, 3)) * sim_camera_mod.Z_SCALE), -127, 127).astype(np.int8)
    z.flags.writeable = False
    rows = np.array([0, 3, 4, 11, 19], dtype=np.int64)
    weights = rng.uniform(0, 1, (rows.size, 3)).astype(np.float32)
    weights[1] = (0.0, 0.0, 0.0)  # a dark row
    dn_per_e, read_dn2 = np.float32(0.0567), np.float32(0.02)
    for noise in (False, True):
        out = np.full((h, w, 3), 7, np.uint8)
        sim_camera_mod._compose_rows(out, rows, weights, *means, z, dn_per_e, read_dn2, noise)
        mean = sum(means[b][rows] * weights[:, b][:, None, None] for b in range(3))
        if noise:
            zf = z[rows].astype(np.float32) / np.float32(sim_camera_mod.Z_SCALE)
            mean = mean + np.sqrt(np.maximum(mean, 0) * dn_per_e + read_dn2) * zf
        expected = np.clip(np.rint(mean), 0, 255).astype(np.uint8)
        assert np.abs(out[rows].astype(int) - expected).max() <= 1  # float32 rounding at .5 only
        assert (out[rows] != expected).mean() < 0.01
        untouched = np.setdiff1d(np.arange(h), rows)
        assert np.all(out[untouched] == 7)


def _read_only_f32(a):
    a = np.ascontiguousarray(a, dtype=np.float32)
    a.flags.writeable = False
    return a


# ----------------------------------------------------------------------
# One contract for every backend that can load here (gpiozero's test_real_pins.py shape)


@pytest.fixture(params=["sim", "replay", "picamera2-fake", "picamera2"])
def any_camera(request, rig, scene, leds, sim_cache, means, replay_set):
    kind = request.param
    if kind == "sim":
        leds.light("red")
        cam = SimCamera(rig, scene, leds=leds, width=W, height=H, cache_dir=sim_cache)
    elif kind == "replay":
        cam = ReplayCamera(replay_set[0], fps=60.0)
    elif kind == "picamera2-fake":
        ts = [10**10 + k * 33_333_000 for k in range(8)]
        cam = Picamera2Camera(width=64, height=48, picamera2_factory=lambda n: FakePicamera2([_md(t) for t in ts]))
    else:
        try:
            cam = Picamera2Camera()
        except CameraError as exc:
            pytest.skip(f"no real camera here: {exc}")
    yield cam
    cam.close()


def test_every_backend_keeps_the_camera_contract(any_camera):
    from prismdepth.runtime.camera import Camera

    cam = any_camera
    assert isinstance(cam, Camera) and cam.name in ("sim", "replay", "picamera2") and cam.width > 0
    with pytest.raises(CameraError, match="before start"):
        cam.read(0.1)
    cam.start()
    frames = [cam.read(2.0) for _ in range(3)]
    for f in frames:
        assert f.image.shape == (cam.height, cam.width, 3) and f.image.dtype == np.uint8
        assert not f.image.flags.writeable
        assert isinstance(f.seq, int) and isinstance(f.t_ns, int) and f.readout_ns >= 0
        assert f.exposure_end_ns >= f.t_ns
    assert [f.seq for f in frames] == sorted({f.seq for f in frames})
    assert all(b.t_ns > a.t_ns for a, b in zip(frames, frames[1:]))
    cam.stop()
    cam.close()
    cam.close()
