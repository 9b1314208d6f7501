"""The camera seam: what the daemon needs of a camera, and the Raspberry Pi camera behind it.

Every backend hands out :class:`CameraFrame` objects from ``read()``:

``picamera2`` (:class:`Picamera2Camera`, here)
    The Raspberry Pi camera through picamera2, imported only when one is
    made (off a Pi, ``import picamera2`` fails). AE and AWB off, exposure,
    gain, colour gains and frame duration fixed before start; image and
    metadata come from the same request, which is always released; the
    settings asked for are checked against every frame's metadata. **Not run
    on hardware yet**: it is tested against a fake of the picamera2 surface it
    uses (``tests/runtime/test_camera.py``).
``replay`` (:class:`~prismdepth.runtime.replay.ReplayCamera`)
    Plays the scene frames of a ``prismdepth.capture/1`` set, paced by fps
    or as fast as it is read.
``sim`` (:class:`~prismdepth.sim.camera.SimCamera`)
    A real-time simulated IMX219 behind the prism, lit by the LED pins as
    they are. It lives with the simulator; the command line hands it to the
    daemon (``prismdepth run --sim``), which never imports the simulator.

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
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from ..errors import CameraError

__all__ = ["CameraFrame", "Camera", "Picamera2Camera", "IMX219_1232P_READOUT_US"]


#: Rolling-shutter readout of the IMX219's 1640x1232 (2x2 binned) mode, first row to last, µs: the
#: kernel driver (drivers/media/i2c/imx219.c) runs every mode at a 182.4 MHz pixel rate with a
#: 3448-pixel line (IMX219_PIXEL_RATE, IMX219_PPL_DEFAULT), so a line takes 18.90 µs and 1231 line
#: times are 23.27 ms, rounded up here (a longer readout only makes the band assignment stricter).
#: The same figures give the 41.85 fps `rpicam-hello --list-cameras` reports for the mode
#: (182.4e6 / (3448 x (1232 + 32 lines of minimum vertical blanking))). Not measured on a Pi: check it.
IMX219_1232P_READOUT_US = 23300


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
