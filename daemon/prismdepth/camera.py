"""Camera backends behind one small interface: the Pi camera, the simulated rig, a replayed capture set.

Every backend hands out :class:`CameraFrame` objects from ``read()``:

``picamera2`` (:class:`Picamera2Camera`)
    The Raspberry Pi camera through picamera2, imported only when one is
    made (off a Pi, ``import picamera2`` fails). AE and AWB off, exposure,
    gain, colour gains and frame duration fixed before start; image and
    metadata come from the same request, which is always released; the
    settings asked for are checked against every frame's metadata. **Not run
    on hardware yet**: it is tested against a fake of the picamera2 surface it
    uses (``tests/test_camera.py``).
``sim`` (:class:`SimCamera`)
    A real-time simulated IMX219 behind the prism: its own frame clock, a
    rolling shutter (each row integrates over its own exposure window), and
    the lighting of each row read from the LED pins' own state history
    through gpiozero's MockPin. A switch during a frame's exposure gives a
    mixed frame, as the real sensor would.
``replay`` (:class:`ReplayCamera`)
    Plays the scene frames of a ``prismdepth.capture/1`` set, paced by fps
    or as fast as it is read.

Timestamps
----------
``CameraFrame.t_ns`` is the **start of exposure of the frame's first row**,
on the :func:`time.monotonic_ns` clock. libcamera documents SensorTimestamp
as "the time when the first row of the image sensor active array is exposed"
(``control_ids_core.yaml``), but on the Pi it is the frame-start time of the
readout: picamera2's own timestamp example says "'SensorTimestamp' is when
the first pixel was read out, so it started being exposed 'ExposureTime'
earlier", and its ``capture_request(flush=...)`` compares
``SensorTimestamp - 1000 * ExposureTime`` with ``time.monotonic_ns()``
(the maintainers confirm the clocks agree in picamera2 issues #703/#787).
So ``t_ns = SensorTimestamp - 1000 * ExposureTime``. Row ``r`` of ``H``
then exposes during ``[t_ns + r * readout_ns / (H - 1), ... + exposure]``,
and the whole frame during ``[t_ns, t_ns + readout_ns + exposure]``.
"""

from __future__ import annotations

import concurrent.futures
import hashlib
import json
import math
import os
import threading
import time
from collections import OrderedDict, deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numba as nb
import numpy as np
from numba import types
from numpy.typing import NDArray

from . import __version__
from .capture import BANDS, read_capture_set
from .errors import CaptureError, PrismDepthError

__all__ = [
    "CameraError", "EndOfFrames", "CameraFrame", "Camera", "Picamera2Camera", "SimCamera", "ReplayCamera",
    "CAMERA_KINDS", "open_camera",
]


#: Rolling-shutter readout of the IMX219's 1640x1232 (2x2 binned) mode, first row to last, µs: the
#: kernel driver (drivers/media/i2c/imx219.c) runs every mode at a 182.4 MHz pixel rate with a
#: 3448-pixel line (IMX219_PIXEL_RATE, IMX219_PPL_DEFAULT), so a line takes 18.90 µs and 1231 line
#: times are 23.27 ms, rounded up here (a longer readout only makes the band assignment stricter).
#: The same figures give the 41.85 fps `rpicam-hello --list-cameras` reports for the mode
#: (182.4e6 / (3448 x (1232 + 32 lines of minimum vertical blanking))). Not measured on a Pi: check it.
IMX219_1232P_READOUT_US = 23300


class CameraError(PrismDepthError, RuntimeError):
    """The camera cannot be opened, gave no frame in time, or gave frames that do not match its settings."""


class EndOfFrames(CameraError, EOFError):
    """A replay without ``loop`` has played its last frame."""


@dataclass(frozen=True)
class CameraFrame:
    """One full sensor frame and when and how it was exposed.

    Attributes
    ----------
    image : ndarray, shape (H, W, 3), uint8
        RGB, both prism halves. Read-only (backends may share buffers between frames).
    seq : int
        The sensor's frame number; a gap means frames were lost before Python saw them.
    t_ns : int
        Start of exposure of the first row, :func:`time.monotonic_ns` clock (see the module docstring).
    exposure_us : float
        Exposure of every row, µs (as the sensor reports it, not as asked).
    frame_duration_us : float
        Start of one frame's exposure to the next's, µs.
    readout_ns : int
        First row's exposure start to the last row's (the rolling shutter's skew), ns.
    band_hint : str or None
        Replay only: the band the capture set records for this frame.
    """

    image: NDArray[np.uint8]
    seq: int
    t_ns: int
    exposure_us: float
    frame_duration_us: float
    readout_ns: int
    band_hint: str | None = None

    @property
    def exposure_end_ns(self) -> int:
        """When the last row stops exposing: ``t_ns + readout_ns + exposure``."""
        return self.t_ns + self.readout_ns + int(round(self.exposure_us * 1000.0))


@runtime_checkable
class Camera(Protocol):
    """What the daemon needs of a camera.

    ``start()`` begins streaming; ``read(timeout_s)`` blocks for the next
    frame and raises :class:`CameraError` on timeout or failure; ``stop()``
    stops streaming; ``close()`` releases everything (idempotent; also on
    leaving a ``with`` block).
    """

    width: int
    height: int
    name: str

    def start(self) -> None: ...

    def read(self, timeout_s: float) -> CameraFrame: ...

    def stop(self) -> None: ...

    def close(self) -> None: ...

    def __enter__(self) -> Camera: ...

    def __exit__(self, *exc: object) -> None: ...


def _read_only(a: NDArray) -> NDArray:
    a.flags.writeable = False
    return a


# ======================================================================
# picamera2


def _default_picamera2(camera_num: int) -> Any:
    """Open camera ``camera_num`` with picamera2, with errors that say what to do."""
    try:
        from picamera2 import Picamera2  # type: ignore[import-not-found]
    except ImportError as exc:
        raise CameraError(
            f"the picamera2 backend needs the picamera2 module, which cannot be imported here ({exc}); on "
            f"Raspberry Pi OS install python3-picamera2 (apt install python3-picamera2) and make the venv with "
            f"--system-site-packages (scripts/install-pi.sh does); off a Pi use camera backend \"sim\" or \"replay\""
        ) from None
    cameras = Picamera2.global_camera_info()
    if not cameras:
        raise CameraError("no camera found: libcamera lists none; check the ribbon cable and that "
                          "`rpicam-hello --list-cameras` sees it (on old OS releases, disable the legacy camera "
                          "in raspi-config)")
    if camera_num >= len(cameras):
        raise CameraError(f"camera_num = {camera_num} but libcamera lists {len(cameras)} camera(s) "
                          f"({', '.join(c.get('Model', '?') for c in cameras)}); use 0..{len(cameras) - 1}")
    try:
        return Picamera2(camera_num)
    except Exception as exc:  # picamera2 raises RuntimeError("Camera __init__ sequence did not complete.")
        raise CameraError(f"picamera2 could not open camera {camera_num}: {exc}; is another program "
                          f"(rpicam-*, another prismdepth) using it?") from None


#: What picamera2's ``wait(job, timeout)`` raises on a timeout: ``concurrent.futures.TimeoutError``, which
#: is the builtin TimeoutError only from Python 3.11 on.
_JOB_TIMEOUTS = (TimeoutError, concurrent.futures.TimeoutError)


class Picamera2Camera:
    """The Raspberry Pi camera through picamera2. **Not yet run on hardware.**

    The picamera2 calls used, from the picamera2 manual and source
    (``picamera2/picamera2.py``, ``picamera2/request.py``):
    ``create_video_configuration(main=..., buffer_count=..., controls=...)``
    (controls in the configuration are applied before the first frame),
    ``configure``, ``start``, ``capture_request(wait=False)`` then
    ``wait(job, timeout=...)`` (raises TimeoutError), and on the request
    ``make_array("main")`` (a copy: ``make_buffer`` copies out of the mapped
    buffer), ``get_metadata()`` and ``release()``. The main stream is
    "BGR888", which picamera2 documents as "24 bits per pixel, ordered
    [R, G, B]" (its "RGB888" is ordered [B, G, R]).

    Parameters
    ----------
    width, height : int
        Main stream size (the full frame, both prism halves).
    exposure_us : int
        Fixed ExposureTime (AE off).
    analogue_gain : float
        Fixed AnalogueGain.
    colour_gains : (float, float)
        Fixed ColourGains (red, blue), AWB off.
    frame_duration_us : int
        FrameDurationLimits = (this, this): a fixed frame rate.
    readout_us : float
        The sensor mode's rolling-shutter skew (libcamera does not report it),
        copied into every frame's ``readout_ns``.
    camera_num : int
        Which camera (picamera2's ``camera_num``).
    buffer_count : int
        Buffers libcamera cycles.
    exposure_tolerance_us, frame_duration_tolerance_us : float
        How far a frame's reported ExposureTime / FrameDuration may be from
        what was asked (the sensor quantises both to its line time, ~15-20 µs).
    gain_tolerance : float
        Relative tolerance of the reported AnalogueGain (gain codes are discrete).
    max_mismatched_frames : int
        Frames whose metadata disagree with the settings are dropped and
        counted; this many in a row is an error (a few are normal just after
        start, before the controls reach the sensor).
    picamera2_factory : callable, optional
        ``factory(camera_num) -> Picamera2``; tests inject a fake here.
    """

    name = "picamera2"

    def __init__(self, *, width: int = 1640, height: int = 1232, exposure_us: int = 8000,
                 analogue_gain: float = 2.0, colour_gains: Sequence[float] = (1.0, 1.0),
                 frame_duration_us: int = 33333, readout_us: float = IMX219_1232P_READOUT_US, camera_num: int = 0,
                 buffer_count: int = 4, exposure_tolerance_us: float = 100.0,
                 frame_duration_tolerance_us: float = 100.0, gain_tolerance: float = 0.05,
                 max_mismatched_frames: int = 30,
                 picamera2_factory: Callable[[int], Any] | None = None) -> None:
        problems = []
        if width <= 0 or height <= 0 or width % 2 or height % 2:
            problems.append(f"size: expected even positive width and height, found {width}x{height}")
        if not 0 < exposure_us < frame_duration_us:
            problems.append(f"exposure_us: expected 0 < exposure_us < frame_duration_us = {frame_duration_us}, "
                            f"found {exposure_us}")
        if len(tuple(colour_gains)) != 2:
            problems.append(f"colour_gains: expected [red, blue], found {list(colour_gains)}")
        if analogue_gain < 1.0:
            problems.append(f"analogue_gain: libcamera needs >= 1.0, found {analogue_gain}")
        if problems:
            raise CameraError("; ".join(problems))
        self.width, self.height = int(width), int(height)
        self.exposure_us = int(exposure_us)
        self.analogue_gain = float(analogue_gain)
        self.colour_gains = tuple(float(g) for g in colour_gains)
        self.frame_duration_us = int(frame_duration_us)
        self.readout_ns = int(round(readout_us * 1000.0))
        self.camera_num = int(camera_num)
        self.buffer_count = int(buffer_count)
        self.exposure_tolerance_us = float(exposure_tolerance_us)
        self.frame_duration_tolerance_us = float(frame_duration_tolerance_us)
        self.gain_tolerance = float(gain_tolerance)
        self.max_mismatched_frames = int(max_mismatched_frames)
        #: frames delivered, frames dropped for metadata that disagree with the settings, read timeouts
        self.stats = {"frames": 0, "rejected_settings": 0, "timeouts": 0}
        self.last_mismatch: str | None = None
        self._mismatch_run = 0
        self._pending: Any = None
        self._last_seq_t: tuple[int, int] | None = None
        self._started = False
        self._closed = False
        self._cam = (picamera2_factory or _default_picamera2)(self.camera_num)
        self.controls = {
            "AeEnable": False,
            "AwbEnable": False,
            "ExposureTime": self.exposure_us,
            "AnalogueGain": self.analogue_gain,
            "ColourGains": self.colour_gains,
            "FrameDurationLimits": (self.frame_duration_us, self.frame_duration_us),
        }
        try:
            self._config = self._cam.create_video_configuration(
                main={"size": (self.width, self.height), "format": "BGR888"},
                buffer_count=self.buffer_count, controls=dict(self.controls))
        except Exception:
            self._cam.close()
            raise

    def start(self) -> None:
        """Configure (controls included) and start streaming."""
        if self._closed:
            raise CameraError("the camera is closed; make a new one")
        if self._started:
            return
        self._cam.configure(self._config)
        applied = getattr(self._cam, "camera_config", None) or {}
        size = tuple((applied.get("main") or {}).get("size", (self.width, self.height)))
        if size != (self.width, self.height):
            raise CameraError(f"asked the camera for {self.width}x{self.height} but it configured "
                              f"{size[0]}x{size[1]}; set [camera] width/height to a size it supports "
                              f"(and calibrate at that size)")
        self._cam.start()
        self._started = True

    def read(self, timeout_s: float) -> CameraFrame:
        """The next frame whose metadata match the settings (blocks up to ``timeout_s``)."""
        if not self._started:
            raise CameraError("read() before start(); call start() first")
        deadline = time.monotonic() + timeout_s
        rejected = 0  # frames of this read() whose metadata did not match the settings
        while True:
            remaining = deadline - time.monotonic()
            # Keep an unfinished job: a new capture_request would leave the old
            # one to complete later with a request nobody releases.
            try:
                job = self._pending if self._pending is not None else self._cam.capture_request(wait=False)
                # Only a job still running is kept: one that failed would fail every later read() the same way.
                self._pending = None
                try:
                    request = self._cam.wait(job, timeout=max(0.0, remaining))
                except _JOB_TIMEOUTS:
                    self._pending = job
                    self.stats["timeouts"] += 1
                    if rejected:  # frames did come, none as asked for: say that, not "is it streaming?"
                        raise CameraError(f"no frame with the requested settings within {timeout_s:.3f} s: "
                                          f"{rejected} arrived, last mismatch: {self.last_mismatch}") from None
                    raise CameraError(f"no frame from the camera within {timeout_s:.3f} s; is it streaming "
                                      f"(frame_duration_us = {self.frame_duration_us})?") from None
                try:
                    image = request.make_array("main")
                    metadata = dict(request.get_metadata())
                finally:
                    request.release()
            except CameraError:
                raise
            except Exception as exc:  # libcamera/picamera2 errors: one kind of error for the daemon
                raise CameraError(f"picamera2 failed to deliver a frame: {type(exc).__name__}: {exc}") from exc
            frame = self._frame(image, metadata)
            if frame is not None:
                self.stats["frames"] += 1
                return frame
            rejected += 1
            if time.monotonic() >= deadline:
                raise CameraError(f"no frame with the requested settings within {timeout_s:.3f} s: "
                                  f"{rejected} arrived, last mismatch: {self.last_mismatch}")

    def _frame(self, image: NDArray, md: dict[str, Any]) -> CameraFrame | None:
        """The CameraFrame of one request, or None (counted) if its metadata disagree with the settings."""
        missing = [k for k in ("SensorTimestamp", "ExposureTime", "FrameDuration") if k not in md]
        if missing:
            raise CameraError(f"frame metadata lack {', '.join(missing)} (found {', '.join(sorted(md))}); "
                              f"this libcamera/picamera2 is too old or not a Raspberry Pi camera stack")
        image = np.asarray(image)
        if image.shape != (self.height, self.width, 3) or image.dtype != np.uint8:
            raise CameraError(f"expected a {self.width}x{self.height} 3-channel uint8 image, found shape "
                              f"{image.shape} {image.dtype}; the main stream must be BGR888 ([R, G, B])")
        exposure_us = float(md["ExposureTime"])
        duration_us = float(md["FrameDuration"])
        problems = []
        if abs(exposure_us - self.exposure_us) > self.exposure_tolerance_us:
            problems.append(f"ExposureTime {exposure_us:.0f} us (asked {self.exposure_us})")
        if abs(duration_us - self.frame_duration_us) > self.frame_duration_tolerance_us:
            problems.append(f"FrameDuration {duration_us:.0f} us (asked {self.frame_duration_us})")
        gain = md.get("AnalogueGain")
        if gain is not None and abs(float(gain) - self.analogue_gain) > self.gain_tolerance * self.analogue_gain:
            problems.append(f"AnalogueGain {float(gain):.3f} (asked {self.analogue_gain})")
        gains = md.get("ColourGains")
        if gains is not None and any(abs(float(a) - b) > 0.01 * b for a, b in zip(gains, self.colour_gains)):
            problems.append(f"ColourGains {tuple(round(float(g), 3) for g in gains)} (asked {self.colour_gains})")
        if problems:
            self.stats["rejected_settings"] += 1
            self._mismatch_run += 1
            self.last_mismatch = ", ".join(problems)
            if self._mismatch_run >= self.max_mismatched_frames:
                raise CameraError(f"{self._mismatch_run} frames in a row do not have the settings asked for: "
                                  f"{self.last_mismatch}; the sensor mode cannot do this exposure/frame rate, or "
                                  f"something else sets the controls")
            return None
        self._mismatch_run = 0
        sensor_ts = int(md["SensorTimestamp"])
        # SensorTimestamp is the first row's readout start; its exposure began ExposureTime earlier.
        t_ns = sensor_ts - int(round(exposure_us * 1000.0))
        seq = self._sequence(md, t_ns, duration_us)
        return CameraFrame(_read_only(np.ascontiguousarray(image)), seq, t_ns, exposure_us, duration_us,
                           self.readout_ns)

    def _sequence(self, md: dict[str, Any], t_ns: int, duration_us: float) -> int:
        """The frame number: SensorSequence if the stack reports it, else counted from the timestamps.

        Counting frame periods between timestamps still shows frames lost
        before Python as gaps, which is what the sequence is for.
        """
        if "SensorSequence" in md:
            seq = int(md["SensorSequence"])
        elif self._last_seq_t is None:
            seq = 0
        else:
            last_seq, last_t = self._last_seq_t
            seq = last_seq + max(1, int(round((t_ns - last_t) / (duration_us * 1000.0))))
        self._last_seq_t = (seq, t_ns)
        return seq

    def stop(self) -> None:
        """Stop streaming; a job a timed-out read left pending is released or cancelled first."""
        if self._started:
            self._started = False
            try:
                self._drop_pending()
            finally:
                self._cam.stop()

    def _drop_pending(self) -> None:
        """Release the request of the pending job if it has completed, else cancel it.

        Cancelling uses picamera2's ``cancel_all_and_flush`` (added mid-2024; older versions lack it).

        A completed job holds a request, i.e. one of ``buffer_count`` libcamera
        buffers, until someone releases it; a job still queued would be the one
        a restarted camera waits on.
        """
        job, self._pending = self._pending, None
        if job is None:
            return
        try:
            request = self._cam.wait(job, timeout=0)
        except _JOB_TIMEOUTS:
            cancel = getattr(self._cam, "cancel_all_and_flush", None)
            if cancel is not None:
                cancel()
        except Exception:  # noqa: BLE001  (the job failed: nothing to release)
            pass
        else:
            if request is not None:
                request.release()

    def close(self) -> None:
        """Stop and close the camera; safe to call twice."""
        if self._closed:
            return
        self._closed = True
        try:
            self.stop()
        finally:
            self._cam.close()

    def __enter__(self) -> Picamera2Camera:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ======================================================================
# The simulated camera


class _PinTimeline:
    """A MockPin's state history as absolute (monotonic ns, lit fraction) breakpoints.

    gpiozero's MockPin appends ``PinState(seconds since the previous change,
    state)`` to ``pin.states`` at every change (``gpiozero/pins/mock.py``,
    ``_change_state``) and keeps the monotonic time of the last change in
    ``pin._last_change``. We read new states and place them by summing their
    deltas back from ``_last_change``, so rounding never accumulates.
    """

    #: pin.states is trimmed to its last KEEP entries once it is longer than TRIM (bounded memory in long runs).
    TRIM, KEEP = 8192, 1024

    def __init__(self, band: str, pin: Any, active_high: bool) -> None:
        if not hasattr(pin, "states") or not hasattr(pin, "_last_change"):
            raise CameraError(f"the {band} LED's pin is a {type(pin).__name__}, not a gpiozero MockPin: the sim "
                              f"camera reads the LED pins' state history; use pin factory \"mock\"")
        self.band, self.pin, self.active_high = band, pin, active_high
        self.t_ns: list[int] = []
        self.value: list[float] = []
        self._consumed = 0
        self.update()

    def _lit(self, state: float) -> float:
        state = float(state)
        return state if self.active_high else 1.0 - state

    def update(self) -> None:
        """Append the pin's new states (call with the LEDs' lock held)."""
        states = self.pin.states
        n = len(states)
        last_ns = int(round(self.pin._last_change * 1e9))
        if n < self._consumed or not self.t_ns:
            # First look, or someone cleared the history: start from the current state.
            self.t_ns, self.value = [last_ns], [self._lit(states[-1].state)]
        elif n > self._consumed:
            new = states[self._consumed:n]
            times = [last_ns]
            for s in reversed(new[1:]):
                times.append(times[-1] - int(round(s.timestamp * 1e9)))
            for t, s in zip(reversed(times), new):
                self.t_ns.append(t)
                self.value.append(self._lit(s.state))
        self._consumed = n
        if n > self.TRIM:
            del states[: n - self.KEEP]
            self._consumed = self.KEEP

    def prune(self, before_ns: int) -> None:
        """Forget breakpoints no frame will need (keep the last one before ``before_ns``)."""
        i = int(np.searchsorted(np.asarray(self.t_ns), before_ns, side="right")) - 1
        if i > 0:
            del self.t_ns[:i]
            del self.value[:i]

    def integral(self, t0_ns: int, starts_ns: NDArray[np.float64], ends_ns: NDArray[np.float64],
                 ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.int64]]:
        """Per window: the integral of the lit fraction (ns), the value at the start, breakpoints inside.

        ``starts_ns``/``ends_ns`` are relative to ``t0_ns`` (float64 keeps ns exact over a frame).
        """
        t = np.asarray(self.t_ns, dtype=np.int64) - t0_ns
        t = t.astype(np.float64)
        v = np.asarray(self.value, dtype=np.float64)
        cum = np.concatenate([[0.0], np.cumsum(v[:-1] * np.diff(t))])

        def big_f(q: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
            j = np.clip(np.searchsorted(t, q, side="right") - 1, 0, None)
            return cum[j] + v[j] * (q - t[j]), j

        f_end, _ = big_f(ends_ns)
        f_start, j_start = big_f(starts_ns)
        inside = np.searchsorted(t, ends_ns, side="left") - np.searchsorted(t, starts_ns, side="right")
        return f_end - f_start, v[j_start], inside


#: Band renders kept in memory across SimCamera instances (key -> array); small, so a test session renders once.
_RENDER_MEMORY: OrderedDict[tuple[str, str], NDArray[np.float32]] = OrderedDict()
_RENDER_MEMORY_MAX = 6  # two scenes' three bands; 24 MB each at 1640x1232
_RENDER_LOCK = threading.Lock()


def _render_key(rig: Any, scene: Any, width: int, height: int) -> str:
    """Hash of what a noise-free band render depends on: rig, scene, size, renderer version."""
    doc = {"rig": rig.to_dict(), "scene": {"name": scene.name, **scene.source}, "size": [width, height],
           "generator": f"prismdepth {__version__}", "kind": "mean-dn8"}
    return hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()[:24]


def _save_atomic(path: Path, array: NDArray) -> None:
    """np.save to a temporary name, then rename: a reader never sees half a file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp-{os.getpid()}-{threading.get_ident()}.npy")
    np.save(tmp, array)
    os.replace(tmp, path)


def _require_8bit(rig: Any) -> None:
    if rig.sensor.output_bits != 8:
        raise CameraError(f"the sim camera gives 8-bit RGB frames but rig {rig.name!r} has "
                          f"[sensor] output_bits = {rig.sensor.output_bits}; set output_bits = 8")


def _dn_per_e(sensor: Any) -> float:
    """8-bit DN per electron: the renderer's ADC scale (gain * max_dn / full well, then to 8 bits)."""
    return sensor.analogue_gain * 255.0 / sensor.full_well_e


def band_mean_dn(rig: Any, scene: Any, band: str, width: int, height: int,
                 cache_dir: str | os.PathLike | None = None) -> NDArray[np.float32]:
    """The noise-free mean image of ``scene`` under ``band``, float32 (H, W, 3) in 8-bit DN.

    From :func:`prismdepth.render.render_band` with ``noise=False``: the
    electrons before the ADC times DN per electron (the renderer's own ADC
    scale), so mixing bands and adding noise happen before rounding. Cached
    in memory and, with ``cache_dir``, as ``.npy`` files keyed by
    :func:`_render_key` (the noise-free render does not depend on the seed,
    so the seed is not in the key). With a Bayer sensor the demosaiced
    noise-free image is used instead (its noise is then approximate).
    """
    _require_8bit(rig)
    key = (_render_key(rig, scene, width, height), band)
    path = Path(cache_dir) / f"sim-{key[0]}-{band}.npy" if cache_dir else None
    with _RENDER_LOCK:
        mean = _RENDER_MEMORY.get(key)
        if mean is not None:
            _RENDER_MEMORY.move_to_end(key)
    if mean is not None:
        if path is not None and not path.exists():
            _save_atomic(path, mean)  # a new cache directory gets the render too
        return mean
    if path is not None and path.exists():
        try:
            loaded = np.load(path)
            if loaded.shape == (height, width, 3) and loaded.dtype == np.float32:
                mean = loaded
        except (OSError, ValueError):
            mean = None  # a damaged cache file is re-rendered and replaced
    if mean is None:
        from .render import render_band

        frame = render_band(rig, scene, band, width=width, height=height, noise=False)
        sensor = rig.sensor
        if sensor.bayer:
            mean = frame.image.astype(np.float32)
        else:
            mean = np.clip(frame.electrons * _dn_per_e(sensor), 0.0, 255.0).astype(np.float32)
        if path is not None:
            _save_atomic(path, mean)
    _read_only(mean)
    with _RENDER_LOCK:
        _RENDER_MEMORY[key] = mean
        while len(_RENDER_MEMORY) > _RENDER_MEMORY_MAX:
            _RENDER_MEMORY.popitem(last=False)
    return mean


#: Noise fields are stored as int8 in units of 1/Z_SCALE sigma (+-4 sigma): a quarter of float32's memory.
Z_SCALE = 32.0

_ro_f3 = types.Array(types.float32, 3, "C", readonly=True)
_ro_i3 = types.Array(types.int8, 3, "C", readonly=True)


@nb.njit(types.void(types.Array(types.uint8, 3, "C"), types.Array(types.int64, 1, "C"),
                    types.Array(types.float32, 2, "C"), _ro_f3, _ro_f3, _ro_f3, _ro_i3, types.float32,
                    types.float32, types.boolean), cache=True, nogil=True)
def _compose_rows(out, rows, weights, m0, m1, m2, z, dn_per_e, read_dn2, noise):  # pragma: no cover - jitted
    """Rows of a mixed frame: the bands' mean images weighted per row, plus noise, to 8 bits.

    out (H, W, 3) uint8 is written at ``rows`` only; ``weights`` (len(rows), 3)
    are each band's share of each row's exposure; m0..m2 (H, W, 3) the band
    means (DN); z the noise field (int8, 1/Z_SCALE sigma). Twin:
    ``SimCamera._noisy`` on the weighted mean (tests/test_camera.py compares them).
    """
    inv = np.float32(1.0 / Z_SCALE)
    for k in range(rows.shape[0]):
        r = rows[k]
        w0, w1, w2 = weights[k, 0], weights[k, 1], weights[k, 2]
        for x in range(out.shape[1]):
            for c in range(3):
                m = w0 * m0[r, x, c] + w1 * m1[r, x, c] + w2 * m2[r, x, c]
                if noise:
                    m += np.sqrt(max(m, np.float32(0.0)) * dn_per_e + read_dn2) * (np.float32(z[r, x, c]) * inv)
                v = np.rint(m)
                out[r, x, c] = 0 if v < 0 else (255 if v > 255 else np.uint8(v))


class SimCamera:
    """A real-time simulated IMX219 behind the prism, lit by the LED pins as they are.

    The sensor runs on its own frame clock: frame ``k``'s first row starts
    exposing at ``t0 + k * frame_duration``; row ``r`` exposes during
    ``[t_k + r * line, t_k + r * line + exposure]`` with ``line = readout /
    (H - 1)``; the frame is delivered when its last row has finished. The
    light a row collects is the time integral, over its own window, of each
    LED's lit fraction, read from the LED pins' state history through
    gpiozero's MockPin (``pin.states``): the camera sees what the pins did.
    Each row is then the weighted sum of the bands' noise-free renders plus
    shot and read noise; no LED lit gives a noise-only dark row.

    Noise is cheap: a few standard-normal fields drawn at start are cycled.
    Rows lit by one band throughout (the normal case) come from images
    pre-noised at start; only rows whose window saw a switch are computed.
    If the simulation falls more than a frame behind, the frames it missed
    are lost (a gap in ``seq``), as on a real sensor; a full output queue
    drops its oldest frame.

    Parameters
    ----------
    rig, scene : Rig and Scene, or names/paths of packaged ones
    leds : BandLeds
        On mock pins (:func:`prismdepth.leds.make_pin_factory` ``("mock")``).
    width, height : int, optional
        Frame size (default the rig's sensor size); smaller keeps the field of view.
    fps : float
        Frame rate, unless ``frame_duration_us`` is given.
    frame_duration_us : float, optional
        Frame period, µs (takes precedence over ``fps``).
    exposure_us : float
        Exposure of every row, µs.
    readout_us : float
        First row's exposure start to the last row's, µs.
    seed : int
        Seed of the noise fields.
    noise : bool
        False gives the exact noise-free mix (tests check numbers with it).
    cache_dir : path, optional
        Keep the band renders here as ``.npy`` (a 1640x1232 render takes 8-15 s).
    buffer_count : int
        Frames the output queue holds before it drops the oldest.
    noise_fields : int
        Standard-normal fields cycled for the noise.
    """

    name = "sim"

    def __init__(self, rig: Any, scene: Any, *, leds: Any, width: int | None = None, height: int | None = None,
                 fps: float = 30.0, frame_duration_us: float | None = None, exposure_us: float = 8000.0,
                 readout_us: float = IMX219_1232P_READOUT_US, seed: int = 0, noise: bool = True,
                 cache_dir: str | os.PathLike | None = None, buffer_count: int = 4, noise_fields: int = 4) -> None:
        from .rig import load_rig
        from .scene import load_scene

        self.rig = load_rig(rig) if isinstance(rig, (str, os.PathLike)) else rig
        self.scene = load_scene(scene) if isinstance(scene, (str, os.PathLike)) else scene
        self.width = int(width or self.rig.camera.width)
        self.height = int(height or self.rig.camera.height)
        self.rig.pinhole(self.width, self.height)  # raises RigError for a size off the aspect ratio
        if frame_duration_us is None:
            if not fps > 0:
                raise CameraError(f"fps: expected a positive frame rate, found {fps}")
            frame_duration_us = 1e6 / fps
        self.frame_ns = int(round(frame_duration_us * 1000.0))
        self.exposure_ns = int(round(exposure_us * 1000.0))
        self.readout_ns = int(round(readout_us * 1000.0))
        if not 0 < self.exposure_ns < self.frame_ns:
            raise CameraError(f"exposure_us = {exposure_us} must be positive and shorter than the frame period "
                              f"({self.frame_ns / 1000:.0f} us)")
        if not 0 <= self.readout_ns < self.frame_ns:
            raise CameraError(f"readout_us = {readout_us} must be in [0, frame period = "
                              f"{self.frame_ns / 1000:.0f} us)")
        _require_8bit(self.rig)
        missing = [b for b in BANDS if b not in getattr(leds, "devices", {})]
        if missing:
            raise CameraError(f"the sim camera needs an LED for every band; these LEDs have none for "
                              f"{', '.join(missing)}")
        self.leds = leds
        self.seed = int(seed)
        self.noise = bool(noise)
        self.cache_dir = cache_dir
        self.buffer_count = max(1, int(buffer_count))
        self.noise_fields = max(1, int(noise_fields)) if self.noise else 1
        sensor = self.rig.sensor
        self._dn_per_e = _dn_per_e(sensor)
        self._read_dn = sensor.read_noise_e * self._dn_per_e
        self._line_ns = self.readout_ns / (self.height - 1) if self.height > 1 else 0.0
        self._mean: dict[str, NDArray[np.float32]] = {}
        self._z: list[NDArray[np.int8]] = []
        self._pure: OrderedDict[tuple, list[NDArray[np.uint8]]] = OrderedDict()
        self._timelines: dict[str, _PinTimeline] = {}
        self._queue: deque[CameraFrame] = deque()
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None
        self._next_seq = 0
        self._closed = False
        #: frames made, lost because the simulation fell behind, dropped from a full queue;
        #: mixed (composed) frames; seconds spent making frames
        self.stats = {"frames": 0, "lost_late": 0, "dropped_full": 0, "composed": 0, "expose_s": 0.0}
        #: seconds each recent frame took to make (for scripts/bench_camera.py)
        self.expose_times_s: deque[float] = deque(maxlen=1024)

    # -- preparation -----------------------------------------------------

    def prepare(self) -> None:
        """Render (or load) the band images and draw the noise fields; start() calls it."""
        for band in BANDS:
            if band not in self._mean:
                self._mean[band] = band_mean_dn(self.rig, self.scene, band, self.width, self.height, self.cache_dir)
        if not self._z:
            rng = np.random.default_rng([self.seed, 7])
            shape = (self.height, self.width, 3)
            self._z = [_read_only(np.clip(np.rint(rng.standard_normal(shape, dtype=np.float32) * Z_SCALE),
                                          -127, 127).astype(np.int8))
                       for _ in range(self.noise_fields)]
        for band in BANDS:
            self._pure_images((band, round(self.leds.brightness.get(band, 1.0), 6)))
        self._pure_images(())

    def _noisy(self, mean: NDArray[np.float32], i: int) -> NDArray[np.uint8]:
        """Mean DN plus shot and read noise from field ``i``, rounded and clipped to 8 bits."""
        if not self.noise:
            return np.clip(np.rint(mean), 0, 255).astype(np.uint8)
        z = self._z[i].astype(np.float32) * np.float32(1.0 / Z_SCALE)
        sigma = np.sqrt(np.maximum(mean, 0.0) * np.float32(self._dn_per_e) + np.float32(self._read_dn ** 2))
        return np.clip(np.rint(mean + sigma * z), 0, 255).astype(np.uint8)

    def _pure_images(self, key: tuple) -> list[NDArray[np.uint8]]:
        """The pre-noised images of rows lit by one band at one level throughout (key ``()``: dark)."""
        if key in self._pure:
            self._pure.move_to_end(key)
            return self._pure[key]
        if key:
            band, level = key
            mean = self._mean[band] * np.float32(level)
        else:
            mean = np.zeros((self.height, self.width, 3), np.float32)
        images = [_read_only(self._noisy(mean, i)) for i in range(self.noise_fields)]
        self._pure[key] = images
        while len(self._pure) > 8:  # PWM brightness changes could otherwise grow this
            self._pure.popitem(last=False)
        return images

    # -- exposure --------------------------------------------------------

    def row_weights(self, t_ns: int) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_]]:
        """How each band lit each row of the frame whose first row starts exposing at ``t_ns``.

        Returns
        -------
        weights : ndarray (H, 3)
            Mean lit fraction of each band (BANDS order) over each row's window.
        level : ndarray (H, 3)
            Each band's lit fraction at the start of each row's window.
        steady : ndarray (H,), bool
            True where no pin changed inside the row's window.
        """
        rows = np.arange(self.height, dtype=np.float64)
        starts = rows * self._line_ns
        ends = starts + self.exposure_ns
        with self.leds.lock:
            for tl in self._timelines.values():
                tl.update()
        weights = np.zeros((self.height, len(BANDS)))
        level = np.zeros_like(weights)
        steady = np.ones(self.height, dtype=bool)
        for b, band in enumerate(BANDS):
            integral, start_value, inside = self._timelines[band].integral(t_ns, starts, ends)
            weights[:, b] = integral / self.exposure_ns
            level[:, b] = start_value
            steady &= inside == 0
        return weights, level, steady

    def _expose(self, t_ns: int, i: int) -> NDArray[np.uint8]:
        """The image of the frame starting at ``t_ns``, with noise field ``i``."""
        weights, level, steady = self.row_weights(t_ns)
        # Steady rows lit by at most one band come from the pre-noised images, keyed
        # (band, level), () if dark; the rest (a switch inside the window, or two
        # bands on at once) are composed.
        lit = level > 0.0
        n_lit = lit.sum(axis=1)
        which = np.argmax(lit, axis=1)
        pure_rows = steady & (n_lit <= 1)
        if pure_rows.all():
            distinct = set(zip(n_lit.tolist(), which.tolist(), np.round(level.max(axis=1), 6).tolist()))
            if len(distinct) == 1:
                n, b, v = distinct.pop()
                return self._pure_images((BANDS[b], v) if n else ())[i]
        self.stats["composed"] += 1
        out = np.empty((self.height, self.width, 3), np.uint8)
        groups: dict[tuple, list[int]] = {}
        for r in np.flatnonzero(pure_rows).tolist():
            key = (BANDS[which[r]], round(float(level[r, which[r]]), 6)) if n_lit[r] else ()
            groups.setdefault(key, []).append(r)
        for key, rows in groups.items():
            idx = np.asarray(rows)
            out[idx] = self._pure_images(key)[i][idx]
        mixed = np.flatnonzero(~pure_rows).astype(np.int64)
        if mixed.size:
            # The numba kernel: at 1640x1232 a switch mid-frame touches ~550 rows, which
            # numpy temporaries made cost ~170 ms a frame on this machine (README).
            _compose_rows(out, mixed, np.ascontiguousarray(weights[mixed], dtype=np.float32),
                          *(self._mean[b] for b in BANDS), self._z[i], np.float32(self._dn_per_e),
                          np.float32(self._read_dn ** 2), self.noise)
        return _read_only(out)

    # -- streaming -------------------------------------------------------

    def start(self) -> None:
        """Prepare (renders may take a while the first time) and start the frame clock."""
        if self._closed:
            raise CameraError("the camera is closed; make a new one")
        if self._thread is not None:
            return
        self.prepare()
        with self.leds.lock:
            self._timelines = {band: _PinTimeline(band, self.leds.devices[band].pin, self.leds.active_high)
                               for band in BANDS}
        self._stop.clear()
        self._error = None
        # First frame one period from now, so nothing before start counts.
        t0 = time.monotonic_ns() + self.frame_ns
        self._thread = threading.Thread(target=self._run, args=(t0, self._next_seq), name="sim-camera", daemon=True)
        self._thread.start()

    def _run(self, t0: int, seq0: int) -> None:
        rng = np.random.default_rng([self.seed, 11])
        k = 0
        try:
            while not self._stop.is_set():
                t_k = t0 + k * self.frame_ns
                done_ns = t_k + self.readout_ns + self.exposure_ns
                wait_s = (done_ns - time.monotonic_ns()) / 1e9
                if wait_s > 0 and self._stop.wait(wait_s):
                    break
                # The sensor does not wait for us: skip to the newest finished frame if more than one is.
                latest = (time.monotonic_ns() - t0 - self.readout_ns - self.exposure_ns) // self.frame_ns
                if latest > k + 1:
                    self.stats["lost_late"] += int(latest - k)
                    k = int(latest)
                    t_k = t0 + k * self.frame_ns
                start = time.perf_counter()
                image = self._expose(t_k, int(rng.integers(self.noise_fields)))
                took = time.perf_counter() - start
                self.stats["expose_s"] += took
                self.expose_times_s.append(took)
                frame = CameraFrame(image, seq0 + k, t_k, self.exposure_ns / 1000.0, self.frame_ns / 1000.0,
                                    self.readout_ns)
                for tl in self._timelines.values():
                    tl.prune(t_k)
                with self._cond:
                    if len(self._queue) >= self.buffer_count:
                        self._queue.popleft()
                        self.stats["dropped_full"] += 1
                    self._queue.append(frame)
                    self.stats["frames"] += 1
                    self._cond.notify_all()
                self._next_seq = seq0 + k + 1
                k += 1
        except BaseException as exc:  # surfaced by read()
            with self._cond:
                self._error = exc
                self._cond.notify_all()

    def read(self, timeout_s: float) -> CameraFrame:
        """The oldest frame not yet read; blocks up to ``timeout_s``."""
        with self._cond:
            if self._thread is None:
                raise CameraError("read() before start(); call start() first")
            if not self._cond.wait_for(lambda: self._queue or self._error is not None, timeout=timeout_s):
                raise CameraError(f"no frame from the sim camera within {timeout_s:.3f} s "
                                  f"(frame period {self.frame_ns / 1e6:.1f} ms)")
            if self._queue:
                return self._queue.popleft()
            raise CameraError(f"the sim camera failed: {type(self._error).__name__}: {self._error}") from self._error

    def stop(self) -> None:
        """Stop the frame clock (within a frame period)."""
        thread, self._thread = self._thread, None
        if thread is not None:
            self._stop.set()
            thread.join(timeout=5.0)

    def close(self) -> None:
        """Stop; safe to call twice. The LEDs belong to the caller and stay open."""
        if self._closed:
            return
        self.stop()
        self._closed = True
        with self._cond:
            self._queue.clear()

    def __enter__(self) -> SimCamera:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ======================================================================
# Replay


class ReplayCamera:
    """Plays the scene frames of a ``prismdepth.capture/1`` set.

    Frames go out in ``seq`` order, R, G, B within a cycle (the file order
    within a band), each image decoded once up front so replay is not limited
    by PNG decoding. Each frame's ``t_ns`` is the monotonic time it was due
    (``fps`` set: a regular clock, like a sensor's; it is emitted at or just
    after that time) or emitted (``fps`` None), ``band_hint`` the band
    recorded in the set; exposure and readout are unknown (0).

    Parameters
    ----------
    capture_dir : path
        The capture set (must hold scene frames, i.e. frames with ``seq``).
    fps : float or None
        Emission rate; None or 0 emits as fast as ``read()`` is called. A
        reader that falls behind gets the next frame at once (no burst to catch up).
    loop : bool
        Start again after the last frame; otherwise ``read()`` then raises
        :class:`EndOfFrames`.
    """

    name = "replay"

    def __init__(self, capture_dir: str | os.PathLike, *, fps: float | None = 30.0, loop: bool = True) -> None:
        if fps is not None and (not math.isfinite(fps) or fps < 0):
            raise CameraError(f"fps: expected a frame rate > 0 (or 0/None for as fast as possible), found {fps}")
        try:
            cs = read_capture_set(capture_dir)
        except CaptureError as exc:
            raise CameraError(f"cannot replay {os.fspath(capture_dir)}: {exc}") from None
        entries = cs.scene_frames()
        if not entries:
            raise CameraError(f"{os.fspath(capture_dir)} holds no scene frames (frames with \"seq\"), only "
                              f"calibration frames; replay a set made by `prismdepth simulate scene` or a capture")
        order = {e: i for i, e in enumerate(cs.frames)}
        entries.sort(key=lambda e: (e.seq, BANDS.index(e.band), order[e]))
        self.width, self.height = cs.width, cs.height
        self.capture_set = cs
        self._frames: list[tuple[NDArray[np.uint8], str]] = []
        for e in entries:
            try:
                img = cs.load_image(e)
            except CaptureError as exc:
                raise CameraError(f"cannot replay {os.fspath(capture_dir)}: {exc}") from None
            if img.dtype == np.uint16:
                img = (img >> 8).astype(np.uint8)  # frames are 8-bit like picamera2's; keep the top bits
            self._frames.append((_read_only(np.ascontiguousarray(img)), e.band))
        self.period_ns = int(round(1e9 / fps)) if fps else 0
        self.loop = bool(loop)
        self._i = 0
        self._seq = 0
        self._due_ns: int | None = None
        self._started = False
        self._closed = False
        self.stats = {"frames": 0, "late": 0}

    def __len__(self) -> int:
        return len(self._frames)

    def start(self) -> None:
        if self._closed:
            raise CameraError("the camera is closed; make a new one")
        self._started = True
        self._due_ns = time.monotonic_ns()

    def read(self, timeout_s: float) -> CameraFrame:
        if not self._started:
            raise CameraError("read() before start(); call start() first")
        if self._i >= len(self._frames):
            if not self.loop:
                raise EndOfFrames(f"replay of {self.capture_set.root} finished after {self._seq} frames")
            self._i = 0
        now = time.monotonic_ns()
        if self.period_ns:
            assert self._due_ns is not None
            if now > self._due_ns + self.period_ns:
                self.stats["late"] += 1
                self._due_ns = now
            wait_s = (self._due_ns - now) / 1e9
            if wait_s > timeout_s:
                time.sleep(max(0.0, timeout_s))
                raise CameraError(f"no frame within {timeout_s:.3f} s: the next is due in {wait_s:.3f} s "
                                  f"at {1e9 / self.period_ns:g} fps")
            if wait_s > 0:
                time.sleep(wait_s)
            # Stamped with its due time, as a sensor stamps frames on its own regular clock.
            t_ns = self._due_ns
            self._due_ns += self.period_ns
        else:
            t_ns = time.monotonic_ns()
        image, band = self._frames[self._i]
        frame = CameraFrame(image, self._seq, t_ns, 0.0, self.period_ns / 1000.0, 0, band_hint=band)
        self._i += 1
        self._seq += 1
        self.stats["frames"] += 1
        return frame

    def stop(self) -> None:
        self._started = False

    def close(self) -> None:
        """Safe to call twice; frees the decoded images."""
        self._closed = True
        self._started = False
        self._frames = []

    def __enter__(self) -> ReplayCamera:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ======================================================================

#: Backend names of :func:`open_camera`.
CAMERA_KINDS: tuple[str, ...] = ("picamera2", "sim", "replay")


def open_camera(kind: str, **kwargs: Any) -> Camera:
    """Make the camera backend ``kind`` with its constructor's keyword arguments.

    ``open_camera("picamera2", width=..., exposure_us=...)``,
    ``open_camera("sim", rig=..., scene=..., leds=..., ...)``,
    ``open_camera("replay", capture_dir=..., fps=...)``.
    """
    if kind == "picamera2":
        return Picamera2Camera(**kwargs)
    if kind == "sim":
        try:
            rig, scene = kwargs.pop("rig"), kwargs.pop("scene")
        except KeyError as exc:
            raise CameraError(f"the sim camera needs {exc.args[0]}=; give the rig and the scene") from None
        return SimCamera(rig, scene, **kwargs)
    if kind == "replay":
        try:
            capture_dir = kwargs.pop("capture_dir")
        except KeyError:
            raise CameraError("the replay camera needs capture_dir=, a prismdepth.capture/1 scene set") from None
        return ReplayCamera(capture_dir, **kwargs)
    raise CameraError(f"unknown camera backend {kind!r}; expected one of {', '.join(CAMERA_KINDS)}")
