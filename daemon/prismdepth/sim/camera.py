"""The simulated camera: a real-time IMX219 behind the prism, lit by the LED pins as they are.

The sensor runs on its own frame clock with a rolling shutter (each row
integrates over its own exposure window), and the lighting of each row is
read from the LED pins' own state history through gpiozero's MockPin. A
switch during a frame's exposure gives a mixed frame, as the real sensor
would. The band renders come from :mod:`prismdepth.sim.render`, cached on
disk. It implements :class:`prismdepth.runtime.camera.Camera`; the command
line hands it to the daemon (``prismdepth run --sim``).
"""

from __future__ import annotations

import hashlib
import json
import os
import threading
import time
from collections import OrderedDict, deque
from pathlib import Path
from typing import Any

import numba as nb
import numpy as np
from numba import types
from numpy.typing import NDArray

from .. import __version__
from ..errors import CameraError
from ..formats.atomic import atomic_write
from ..formats.bands import BANDS
from ..runtime.camera import IMX219_1232P_READOUT_US, CameraFrame, _read_only

__all__ = ["SimCamera", "band_mean_dn", "open_sim_camera", "sim_focal_px"]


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
    atomic_write(path, lambda f: np.save(f, array))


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
        from ..optics.rig import load_rig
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
            # numpy temporaries made cost ~170 ms a frame on the 2-core test machine.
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


def open_sim_camera(cfg: Any, leds: Any, scene: Any = None) -> SimCamera:
    """``[camera] backend = "sim"``: the simulated camera set up from the daemon config's ``[camera]`` and ``[sim]``.

    A :data:`prismdepth.runtime.wiring.CameraOpener` (``scene`` overrides ``[sim] scene``: the live
    calibration puts the board at each distance). The command line hands it to the daemon.
    """
    from ..optics.rig import load_rig
    from ..runtime.host import cache_dir
    from .scene import load_scene

    cam, s = cfg.camera, cfg.sim
    return SimCamera(load_rig(s.rig), scene if scene is not None else load_scene(s.scene), leds=leds,
                     width=cam.width, height=cam.height, frame_duration_us=cam.frame_duration_us,
                     exposure_us=cam.exposure_us, readout_us=cam.readout_us, seed=s.seed, noise=s.noise,
                     buffer_count=cam.buffer_count, cache_dir=Path(s.cache_dir) if s.cache_dir else cache_dir() / "sim")


def sim_focal_px(cfg: Any) -> float:
    """The simulated rig's focal length at the daemon config's ``[camera]`` width, px (the dot finder's hint)."""
    from ..optics.rig import load_rig

    rig = load_rig(cfg.sim.rig)
    return rig.camera.focal_length_px * cfg.camera.width / rig.camera.width
