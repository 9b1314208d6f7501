"""Band sync: light R, G, B in turn between frames, and label each frame with the band that lit it.

The rolling shutter exposes frame ``k`` from ``t_k`` (first row starts) to
``t_k + readout + exposure`` (last row ends); the next frame starts at
``t_{k+1} = t_k + period``. An LED switch is safe only in the gap

    gap_k = [t_k + readout + exposure, t_{k+1})

and anywhere else it lights the rows on either side of it differently: a
mixed frame. :class:`BandScheduler` predicts the gaps from the frames'
sensor timestamps (a least-squares fit of ``t`` against ``seq`` over recent
frames, so Python's delivery jitter never enters) and a thread of its own
sleeps until a quarter of the way into each gap's safe part (the gap less
``guard`` at both ends: the rest is slack for a late wake-up) and switches
there, once per frame. A wake-up too late to switch inside the safe part
skips that gap (the next frame repeats a band; it is not mixed).

Labelling does not trust the schedule: :meth:`BandScheduler.assign` asks the
LEDs' switch log whether one band was certainly lit alone for the frame's
whole exposure window (widened by the guard), and only then does the frame
get that band. Otherwise it is rejected as "mixed" or "dark". :meth:`BandScheduler.check_image` then checks the image
itself: the band's colour channel must dominate the others, in every
horizontal stripe of the frame, as it does under a single LED.
"""

from __future__ import annotations

import math
import os
import sys
import threading
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from ..errors import LedError, SwitchingFailed, SyncError
from ..formats.bands import BANDS, channel_dominance

__all__ = ["SyncError", "SwitchingFailed", "Assignment", "SyncCounters", "SwitchRecord", "BandScheduler",
           "check_image"]


class Assignment(NamedTuple):
    """What lit a frame: ``band`` (None if the frame must not be used) and why.

    ``reason`` is "lit" (the LED log shows ``band`` alone throughout),
    "replay" (the capture set's band), "mixed" (another band, or darkness,
    during part of the exposure), "dark" (no LED at all), "image-check" (the
    log says one band but the image disagrees) or "unknown" (no LEDs, or the
    frame is older than the LED log).
    """

    band: str | None
    reason: str


@dataclass
class SyncCounters:
    """Counts for the status message. ``frames_lost`` counts gaps in ``seq``."""

    frames_seen: int = 0
    assigned: dict[str, int] = field(default_factory=lambda: {b: 0 for b in BANDS})
    rejected_mixed: int = 0
    rejected_dark: int = 0
    rejected_unknown: int = 0
    image_check_failures: int = 0
    frames_lost: int = 0
    switches: int = 0
    #: gaps skipped because the switching thread woke too late to switch safely
    switches_skipped_late: int = 0
    #: switches that completed later than planned (a frame may be mixed; assign rejects it)
    switches_late: int = 0

    def as_dict(self) -> dict[str, Any]:
        return {k: (dict(v) if isinstance(v, dict) else v) for k, v in self.__dict__.items()}


class SwitchRecord(NamedTuple):
    """One switch the scheduler made: planned time, completion time (ns), band, and whether it was late."""

    target_ns: int
    t_ns: int
    band: str
    late: bool


def check_image(image: NDArray, band: str, *, min_dominance: float = 2.0, stripes: int = 4) -> bool:
    """True if ``band``'s channel dominates every stripe of the image as under that LED alone.

    Calibrated on 328x246 renders of the rigs ``default``, ``bench-a`` and
    ``bench-b`` (scenes ``default``, ``plane-900``, ``slanted``; every
    stripe): the band's channel over the largest other is 9.97-10.47 under
    red, 4.09-4.26 under green and 3.47-3.59 under blue (the sensor's channel
    response to each LED); a frame checked against a wrong band gives at
    most 0.29. Two bands half and half give at most 1.35 in their weakest
    stripe (1.90 in the strongest: the LEDs light the scene unevenly). A
    threshold of 2 passes every single-LED frame with margin and fails a
    wrong label, a dark frame and a frame whose rows switched band part-way.
    """
    return min(channel_dominance(image, band, stripes=stripes)) >= min_dominance


class BandScheduler:
    """Cycle the LEDs through ``order``, one band per frame, switching in the gaps between frames.

    Parameters
    ----------
    leds : BandLeds or None
        None for replayed frames (their band comes from the capture set).
    order : sequence of str
        The band cycle (each must have an LED).
    guard_us : float
        Margin kept from both ends of a gap when switching, and added to both
        ends of a frame's exposure window when labelling it.
    image_check : bool
        Also run :func:`check_image` in :meth:`process`.
    min_dominance : float
        Threshold of :func:`check_image`.
    phase_error_ns : int
        Deliberate timing error added to every planned switch (tests switch
        at the wrong moment on purpose with it; 0 in use).
    history : int
        Recent frames the period is fitted over.
    switch_interval_s : float or None
        While running, lower Python's thread switch interval
        (:func:`sys.setswitchinterval`, 5 ms by default) to this, so the
        switching thread gets the GIL soon after it wakes; None leaves it.
        Measured with ``scripts/bench_camera.py`` (daemon/docs/benchmarks.md).
    realtime_priority : int or None
        SCHED_FIFO priority for the switching thread, if the process may
        (root, CAP_SYS_NICE, or systemd's ``LimitRTPRIO=``); otherwise, or
        with None, it runs as a normal thread. It sleeps almost always and
        runs for microseconds per frame.

    Use ``start()`` (lights the first band and starts the switching thread),
    ``process(frame)`` for every frame, ``close()`` at the end (LEDs off).
    """

    def __init__(self, leds: Any = None, *, order: Sequence[str] = BANDS, guard_us: float = 500.0,
                 image_check: bool = True, min_dominance: float = 2.0, phase_error_ns: int = 0,
                 history: int = 32, switch_interval_s: float | None = 0.0005,
                 realtime_priority: int | None = 10) -> None:
        order = tuple(order)
        bad = [b for b in order if b not in BANDS]
        if not order or bad:
            raise SyncError(f"order: expected bands among {', '.join(BANDS)}, found {list(order)}")
        if leds is not None:
            missing = [b for b in order if b not in leds.devices]
            if missing:
                raise SyncError(f"order cycles {', '.join(missing)} but there is no LED for it; add [leds.pins] "
                                f"or remove it from [sync] order")
        if guard_us < 0:
            raise SyncError(f"guard_us: expected >= 0, found {guard_us}")
        self.leds = leds
        self.order = order
        self.guard_ns = int(round(guard_us * 1000.0))
        self.image_check = bool(image_check)
        self.min_dominance = float(min_dominance)
        self.phase_error_ns = int(phase_error_ns)
        self._frames: deque[tuple[int, int]] = deque(maxlen=max(2, int(history)))
        self._exposure_ns = 0
        self._readout_ns = 0
        self._period_hint_ns = 0
        self._last_seq: int | None = None
        self._counters = SyncCounters()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._next = 0
        self._error: BaseException | None = None
        self.switch_interval_s = switch_interval_s
        self.realtime_priority = realtime_priority
        #: whether the switching thread got SCHED_FIFO (set once it runs)
        self.realtime: bool | None = None
        self._saved_switch_interval: float | None = None
        #: recent switches: planned vs actual time
        self.switch_history: deque[SwitchRecord] = deque(maxlen=512)

    # -- timing model ----------------------------------------------------

    def observe(self, frame: Any) -> None:
        """Learn the frame clock from a frame's ``seq`` and ``t_ns``; count lost frames.

        Raises
        ------
        SyncError
            If exposure + readout + two guards leave no gap within the frame period.
        """
        with self._lock:
            c = self._counters
            c.frames_seen += 1
            if self._last_seq is not None and frame.seq > self._last_seq + 1:
                c.frames_lost += frame.seq - self._last_seq - 1
            if self._last_seq is not None and frame.seq <= self._last_seq:
                self._frames.clear()  # the camera restarted its count: the old fit does not apply
            self._last_seq = frame.seq
            if frame.band_hint is not None and self.leds is None:
                return
            self._frames.append((int(frame.seq), int(frame.t_ns)))
            self._exposure_ns = int(round(frame.exposure_us * 1000.0))
            self._readout_ns = int(frame.readout_ns)
            self._period_hint_ns = int(round(frame.frame_duration_us * 1000.0))
            timing = self._timing_locked()
        if timing is not None:
            _, period, exposure, readout = timing
            if period - readout - exposure - 2 * self.guard_ns <= 0:
                raise SyncError(
                    f"the frames leave no gap to switch the LEDs in: exposure {exposure / 1e3:.0f} us + readout "
                    f"{readout / 1e3:.0f} us + 2 x guard {self.guard_ns / 1e3:.0f} us >= frame period "
                    f"{period / 1e3:.0f} us; shorten exposure_us, lengthen frame_duration_us or lower guard_us")

    def _timing_locked(self) -> tuple[int, int, int, int] | None:
        """(anchor t_ns, period ns, exposure ns, readout ns) predicted for the next frames, or None."""
        if not self._frames:
            return None
        seq_last, t_last = self._frames[-1]
        if len(self._frames) >= 2:
            s = np.array([f[0] for f in self._frames], dtype=np.float64)
            t = np.array([f[1] for f in self._frames], dtype=np.float64) - t_last
            s -= s.mean()
            tm = t.mean()
            denom = float((s * s).sum())
            period = float((s * (t - tm)).sum()) / denom if denom > 0 else 0.0
            # The anchor is the fit's prediction for the newest frame (jitter averages out).
            anchor = t_last + tm + period * s[-1]
        else:
            period, anchor = float(self._period_hint_ns), float(t_last)
        if period <= 0:
            return None
        return int(round(anchor)), int(round(period)), self._exposure_ns, self._readout_ns

    def timing(self) -> tuple[int, int, int, int] | None:
        """The current prediction: (t_ns of the newest frame, period, exposure, readout), all ns."""
        with self._lock:
            return self._timing_locked()

    # -- switching -------------------------------------------------------

    def start(self) -> None:
        """Light the first band and start the switching thread (no-op without LEDs)."""
        if self.leds is None or self._thread is not None:
            return
        if self.switch_interval_s is not None and sys.getswitchinterval() > self.switch_interval_s:
            # Process-wide: other threads must hand the GIL over quickly enough for the
            # switching thread to wake within its window (restored by stop()).
            self._saved_switch_interval = sys.getswitchinterval()
            sys.setswitchinterval(self.switch_interval_s)
        self._stop.clear()
        self.leds.light(self.order[0])
        self._next = 1
        self._thread = threading.Thread(target=self._run, name="band-scheduler", daemon=True)
        self._thread.start()

    def _make_realtime(self) -> None:
        """Give this (the switching) thread SCHED_FIFO if allowed: a timer wake-up then preempts
        other work at once instead of waiting up to a few ms for a time slice."""
        self.realtime = False
        if self.realtime_priority is None or not hasattr(os, "sched_setscheduler"):
            return
        try:
            os.sched_setscheduler(threading.get_native_id(), os.SCHED_FIFO,
                                  os.sched_param(int(self.realtime_priority)))
            self.realtime = True
        except (OSError, ValueError):
            pass  # not permitted (needs CAP_SYS_NICE or an RLIMIT_RTPRIO): run as a normal thread

    def _run(self) -> None:
        acted_ns = -(1 << 62)  # the last gap centre acted on (switched or skipped)
        self._make_realtime()
        try:
            while not self._stop.is_set():
                timing = self.timing()
                if timing is None:
                    self._stop.wait(0.005)
                    continue
                t_a, period, exposure, readout = timing
                centre = (readout + exposure + period) // 2 + self.phase_error_ns
                tol = (period - readout - exposure) // 2 - self.guard_ns
                if tol <= 0:
                    self._stop.wait(0.005)  # observe() raises this to the caller
                    continue
                now = time.monotonic_ns()
                lower = max(now - tol, acted_ns + period // 2)
                j = math.ceil((lower - t_a - centre) / period)
                target = t_a + j * period + centre
                # Aim a quarter into the safe window [target - tol, target + tol], not
                # at its centre: a thread waking from a sleep may wait for the GIL for
                # up to sys.getswitchinterval() (5 ms by default), and every ns of
                # slack after the aim is a switch that still lands safely.
                aim = target - tol // 2
                wait_ns = aim - now
                if wait_ns > 0:
                    # Sleep in slices so stop() and new timing are noticed; re-plan after each.
                    if self._stop.wait(min(wait_ns, 50_000_000) / 1e9):
                        break
                    if time.monotonic_ns() < aim - 20_000:
                        continue
                acted_ns = target
                if time.monotonic_ns() > target + tol:
                    with self._lock:
                        self._counters.switches_skipped_late += 1
                    continue
                band = self.order[self._next % len(self.order)]
                t_ns = self.leds.light(band)
                self._next += 1
                late = t_ns > target + tol
                with self._lock:
                    self._counters.switches += 1
                    self._counters.switches_late += int(late)
                    self.switch_history.append(SwitchRecord(target, t_ns, band, late))
        except BaseException as exc:  # a pin error: surfaced by process()
            if not (self.leds.closed and isinstance(exc, LedError)):
                self._error = exc  # (LEDs closed before the scheduler is an orderly shutdown, not a failure)

    # -- labelling -------------------------------------------------------

    def assign(self, frame: Any) -> Assignment:
        """The band that lit every row of ``frame`` for its whole exposure, from the LED log.

        The window is ``[t_ns - guard, t_ns + readout_ns + exposure + guard]``.
        A replayed frame (``band_hint`` set) gets its hint.
        """
        if frame.band_hint is not None:
            return Assignment(frame.band_hint, "replay")
        if self.leds is None:
            return Assignment(None, "unknown")
        t0 = frame.t_ns - self.guard_ns
        t1 = frame.exposure_end_ns + self.guard_ns
        try:
            band = self.leds.band_alone_between(t0, t1)
            if band is not None:
                return Assignment(band, "lit")
            lit = self.leds.bands_lit_between(t0, t1)
        except LedError:
            return Assignment(None, "unknown")
        return Assignment(None, "mixed" if lit else "dark")

    def check_image(self, image: NDArray, band: str) -> bool:
        """:func:`check_image` with this scheduler's threshold."""
        return check_image(image, band, min_dominance=self.min_dominance)

    def process(self, frame: Any) -> Assignment:
        """observe + assign + (optionally) the image check, counted. Use the frame only if ``band`` is set."""
        if self._error is not None:
            raise SwitchingFailed(f"the LED switching thread failed: {type(self._error).__name__}: "
                                  f"{self._error}; check the LED wiring and [leds] pins/pin_factory") from self._error
        self.observe(frame)
        a = self.assign(frame)
        if a.band is not None and self.image_check and not self.check_image(frame.image, a.band):
            a = Assignment(None, "image-check")
        with self._lock:
            c = self._counters
            if a.band is not None:
                c.assigned[a.band] = c.assigned.get(a.band, 0) + 1
            elif a.reason == "mixed":
                c.rejected_mixed += 1
            elif a.reason == "dark":
                c.rejected_dark += 1
            elif a.reason == "image-check":
                c.image_check_failures += 1
            else:
                c.rejected_unknown += 1
        return a

    @property
    def counters(self) -> SyncCounters:
        """A snapshot of the counters."""
        with self._lock:
            c = self._counters
            return SyncCounters(**{**c.__dict__, "assigned": dict(c.assigned)})

    # -- lifetime --------------------------------------------------------

    def stop(self) -> None:
        """Stop the switching thread (within a few ms) and turn the LEDs off."""
        thread, self._thread = self._thread, None
        self._stop.set()
        if thread is not None:
            thread.join(timeout=2.0)
        if self._saved_switch_interval is not None:
            sys.setswitchinterval(self._saved_switch_interval)
            self._saved_switch_interval = None
        if self.leds is not None and not self.leds.closed:
            self.leds.off()

    def close(self) -> None:
        """stop(); safe to call twice. The LEDs stay open (their owner closes them)."""
        self.stop()

    def __enter__(self) -> BandScheduler:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
