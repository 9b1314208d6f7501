"""``prismdepth run``: the long-running depth service, from config to Zenoh.

Start-up order matters because systemd's READY=1 is a promise: the tables are
mapped and validated first (a bad set exits non-zero with the loader's
message, before anything touches hardware), the numba kernels are compiled or
loaded from the cache and the per-band caches filled, the LEDs and the camera
are opened, Zenoh is opened, the pipeline starts, and only when the camera
has delivered its first frame is READY=1 sent. The systemd watchdog is fed
from the frame loop (no frames, no WATCHDOG=1), STOPPING=1 precedes shutdown.
systemd keeps the watchdog armed through a reload, when no frames flow (the old
pipeline is closed, kernels warmed and the camera restarted for the new one), so
a thread feeds it then, for at most ``RELOAD_WATCHDOG_LIMIT_S``.

Signals: SIGTERM and SIGINT stop within about 2 s (STOPPING=1, LEDs off,
camera and Zenoh closed, exit 0), also during start-up and during a reload
(which is then abandoned); a second one while the daemon closes changes
nothing, the close goes on in order. The handlers, installed by :func:`run`
(:meth:`Daemon.handling_signals`), only set a flag and wake the main thread
through a self-pipe that is also the ``signal.set_wakeup_fd``, as in nobodd's
``server.py``; the main thread looks at the flags between the steps of a start
or a reload and in its loop. Steps that block for long and cannot look (the
tables' hashing, a numba compile, the sim camera's first render, opening Zenoh)
run on a worker thread that the main thread waits on together with the
self-pipe; on a stop it leaves them to finish on their own, their results
unused (see :class:`.steps.Step`).

SIGHUP re-reads the config file (one received during a reload is answered with
one more reload after it): a new config that does not parse, whose
tables do not load, or that does not fit them or Zenoh (frame size, bands,
the Zenoh config file) is logged and the running one kept; a good one replaces
the running pipeline (RELOADING=1 ... READY=1). One that passes those checks but
fails only once opened (an LED pin gpiozero refuses, a camera or Zenoh endpoint that
does not open) is logged and the previous config opened again (READY=1); only if
that fails too does the run end with an error.

The run ends with exit 0 on SIGTERM/SIGINT, at ``--duration`` and when a
replay without ``loop`` has played its last frame; with exit 1 when the
pipeline cannot go on (the capture thread or a worker died, the LED switching
thread failed), so that systemd's ``Restart=on-failure`` restarts it.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import select
import signal
import socket
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any

from .. import __version__
from ..errors import PrismDepthError
from ..formats.tables import Tables, load_tables
from ..formats.wire import FORMAT as WIRE_FORMAT
from .config import DaemonConfig, apply_overrides, config_to_dict, load_config
from .cpulatency import CpuLatencyRequest
from .host import count_start, pipeline_workers, read_cpu_temperature_c, read_throttled, rss_mb
from .steps import Step, StopRequested
from .wiring import (CameraOpener, check_config_fits, depth_params, open_daemon_camera, sim_tables_dir, tables_info,
                     zenoh_settings)

__all__ = ["Daemon", "run", "warm_kernels"]

log = logging.getLogger("prismdepth")

#: Seconds a first frame may take after the camera starts before start-up fails.
FIRST_FRAME_TIMEOUT_S = 10.0

#: Period of the ROS 2 DiagnosticArray on /diagnostics (with [ros2] enabled), s: 1 Hz, as camera drivers publish it.
DIAGNOSTICS_INTERVAL_S = 1.0

#: Longest a reload keeps systemd's watchdog fed, s. systemd gives a reload (RELOADING=1 ... READY=1)
#: the unit's TimeoutStartSec (180 s in systemd/prismdepth.service), like a start: as long may a cold
#: numba cache take. A reload hung for longer stops feeding it, and the watchdog restarts the daemon.
RELOAD_WATCHDOG_LIMIT_S = 180.0


def warm_kernels(cfg: DaemonConfig, tables: Tables) -> tuple[Any, dict, float]:
    """Import the kernels and run each once (a :class:`.steps.Step`): (depth params, per-band cache, s taken).

    Also ``prismdepth warm``'s work: install-pi.sh runs it so that the service's
    first start finds numba's cache full.

    The import belongs to the step: the kernels' eager signatures make numba
    compile them (or load its cache) when prismdepth.depth's modules are first imported.
    """
    t0 = time.monotonic()
    from . import pipeline

    params, cache = depth_params(cfg), {}
    pipeline.warm_up(tables, params, cache)
    return params, cache, time.monotonic() - t0


def _open_camera(cfg: DaemonConfig, leds, backends: Mapping[str, CameraOpener] | None) -> Any:
    """The camera, opened and prepared (a :class:`.steps.Step`): a sim camera's first renders take a minute, cold.

    ``SimCamera.prepare`` fills only the camera's own render buffers and reads
    the LEDs' brightness setting; it never drives a pin. ``start()`` then finds
    everything ready and only starts the frame clock, on the main thread.
    """
    camera = open_daemon_camera(cfg, leds, backends)
    try:
        prepare = getattr(camera, "prepare", None)
        if prepare is not None:
            prepare()
    except BaseException:
        camera.close()
        raise
    return camera


def _open_session(settings) -> Any:
    """The Zenoh session (a :class:`.steps.Step`: opening it can wait on the network)."""
    from .outlet import open_session

    return open_session(settings)


def _read_config(path: str, overrides: dict) -> tuple[DaemonConfig, Tables]:
    """A reload's new config and tables, checked against each other (a :class:`.steps.Step`).

    Raises whatever :func:`load_config`, :func:`load_tables` and
    :func:`check_config_fits` raise.
    """
    cfg = apply_overrides(load_config(path), **overrides)
    tables = load_tables(cfg.tables.dir)
    # Everything that could fail only once the hardware is opened, checked while the running
    # pipeline still runs: a config that cannot work must not take a working sensor down.
    check_config_fits(cfg, tables)
    return cfg, tables


@dataclass
class _Parts:
    """Everything one configuration opened, closed in reverse order."""

    cfg: DaemonConfig
    tables: Tables
    leds: Any = None
    camera: Any = None
    scheduler: Any = None
    outlet: Any = None
    pipeline: Any = None
    cpu_latency: Any = None  #: the prismdepth.runtime.cpulatency.CpuLatencyRequest held while this configuration runs
    closers: list[Callable[[], None]] = field(default_factory=list)

    def close(self) -> None:
        # The LEDs go dark first: stopping the pipeline may take up to its 1.5 s join, and whatever
        # else is slow or fails afterwards, the light is already off. The scheduler's stop ends its
        # switching thread before the LEDs go off, so nothing lights them again; frames the capture
        # thread still labels meanwhile are dark, hence rejected. Its closer runs again below (a no-op).
        if self.scheduler is not None and self.closers:
            try:
                self.scheduler.stop()
            except Exception:  # noqa: BLE001
                log.exception("while turning the LEDs off")
        for close in reversed(self.closers):
            try:
                close()
            except Exception:  # noqa: BLE001  (shutdown goes on; each part reports its own failure)
                log.exception("while shutting down")
        self.closers.clear()


class Daemon:
    """The service: see the module docstring. ``run()`` returns the exit status."""

    #: Frames waiting and no band frame finished for this long, s: the watchdog goes unfed.
    stall_after_s = 10.0

    def __init__(self, cfg: DaemonConfig, *, config_path: str | None = None, overrides: dict | None = None,
                 duration_s: float | None = None, notifier=None,
                 camera_backends: Mapping[str, CameraOpener] | None = None):
        from .sdnotify import Notifier

        self.cfg = cfg
        self.config_path = config_path
        self.overrides = overrides or {}
        self.duration_s = duration_s
        self.camera_backends = camera_backends
        self.notifier = notifier or Notifier.from_environment()
        # The flags the signal handlers set. Plain attributes, not threading.Events: a handler runs in
        # the main thread between two bytecodes, maybe while that thread holds an Event's lock, and
        # Event.set() would then wait for it for ever.
        self._stop_requests = 0
        self._stop_signal: int | None = None
        self._reload_requested = False
        self._stopping_sent = False
        # The self-pipe: whatever sets a flag writes a byte here, and the main thread's waits return.
        # Also the signal wake-up fd, which the C-level handler writes to from whichever thread the
        # kernel picked, even while the main thread sits in poll(). Never closed while this object
        # lives: a byte written to a closed, reused descriptor would land in somebody else's file.
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self._poll = select.poll()
        self._poll.register(self._wake_r, select.POLLIN)
        self._parts: _Parts | None = None
        self._t_start = time.monotonic()
        self.restarts = 0
        self.reloads = 0
        self.first_points_s: float | None = None
        self._last_watchdog = 0.0
        self._ready = False
        self.status_errors = 0  # status messages that could not be built or sent
        self._status_error_logged = -math.inf
        self._stall_logged = False
        self._cpu0 = (time.monotonic(), os.times())
        self._rate0: tuple[Any, float, int, int] | None = None  # (pipeline, time, frames_in, fused_out)

    def __del__(self):
        # Safe to close here: whatever writes to the self-pipe (installed handlers, a running step)
        # holds a reference to this object, so once it is collected nothing is left to write.
        for sock in (getattr(self, "_wake_r", None), getattr(self, "_wake_w", None)):
            if sock is not None:
                sock.close()

    # -- signals: flags and a wake-up -------------------------------------------------

    def request_stop(self, signum: int | None = None, _frame=None) -> None:
        """Ask the run to end (what SIGTERM and SIGINT do); returns at once.

        Safe from any thread and from a signal handler: it sets a flag and
        wakes the main thread, which stops at its next look at the flag.
        """
        if signum is not None and self._stop_signal is None:
            self._stop_signal = signum
        self._stop_requests += 1  # two threads at once may count one: still > 0, which is what stops
        self._wake()

    def request_reload(self, _signum: int | None = None, _frame=None) -> None:
        """Ask for the config file to be read again (what SIGHUP does); returns at once, as request_stop."""
        self._reload_requested = True
        self._wake()

    @property
    def _stop_requested(self) -> bool:
        return self._stop_requests > 0

    def _wake(self) -> None:
        try:
            self._wake_w.send(b"\0")
        except OSError:  # full (BlockingIOError): a wake-up is pending anyway
            pass

    @contextlib.contextmanager
    def handling_signals(self) -> Iterator[None]:
        """SIGTERM and SIGINT call :meth:`request_stop`, SIGHUP :meth:`request_reload`, while the block runs.

        Call from the main thread (Python's rule for ``signal.signal``); the
        previous handlers and wake-up fd are back afterwards. The handlers do
        nothing else than set a flag, so whatever the main thread is doing
        when one arrives, a close above all, goes on undisturbed.
        """
        previous_fd = signal.set_wakeup_fd(self._wake_w.fileno(), warn_on_full_buffer=False)
        previous = {}
        try:
            previous[signal.SIGTERM] = signal.signal(signal.SIGTERM, self.request_stop)
            previous[signal.SIGINT] = signal.signal(signal.SIGINT, self.request_stop)
            previous[signal.SIGHUP] = signal.signal(signal.SIGHUP, self.request_reload)
            yield
        finally:
            for signum, handler in previous.items():
                signal.signal(signum, signal.SIG_DFL if handler is None else handler)  # None: set from C
            signal.set_wakeup_fd(previous_fd)

    def _sleep(self, timeout_s: float) -> None:
        """Wait up to ``timeout_s``, less when woken (a signal, request_stop/_reload, a step that ended)."""
        if self._poll.poll(math.ceil(max(0.0, timeout_s) * 1000)):
            try:
                while self._wake_r.recv(4096):
                    pass
            except BlockingIOError:  # drained
                pass

    def _check_stop(self, during: str) -> None:
        """Between the steps of a start or a reload: a stop requested meanwhile ends it here."""
        if self._stop_requested:
            self._send_stopping()
            raise StopRequested(during)

    def _send_stopping(self) -> None:
        # Once, as soon as the stop is seen: before anything is closed, however the run ends.
        if not self._stopping_sent:
            self._stopping_sent = True
            self.notifier.stopping()

    def _step(self, what: str, fn: Callable[..., Any], *args: Any,
              dispose: Callable[[Any], None] | None = None) -> Any:
        """``fn(*args)`` on a worker thread (:class:`.steps.Step`) while this thread waits for it or a stop.

        Returns what ``fn`` returns, raises what it raises, or
        :class:`StopRequested` at once on a stop (the step is then abandoned).
        """
        self._check_stop(what)
        step = Step(what, fn, args, dispose=dispose, wake=self._wake)
        while not step.finished:
            self._sleep(1.0)  # woken at once by the step's end or a stop; the timeout is only a fallback
            if self._stop_requested:
                step.abandon()
                self._check_stop(what)
        return step.result()

    # -- building and tearing down one configuration ---------------------------------

    def _open(self, cfg: DaemonConfig, tables: Tables, first_seq: int = 0) -> _Parts:
        """Open everything ``cfg`` needs, up to the camera's first frame; what was opened is closed on failure.

        Raises :class:`StopRequested` on a stop, or whatever opening a part raises.
        """
        from .bandsync import BandScheduler
        from .leds import BandLeds, make_pin_factory

        parts = _Parts(cfg, tables)
        try:
            cam = cfg.camera
            # A step: it reads a replay's capture set.
            self._step("checking the config", check_config_fits, cfg, tables)
            # First: the warm-up's kernels run at the same wake-up latency as the frames will.
            parts.cpu_latency = CpuLatencyRequest(cfg.pipeline.cpu_wakeup_latency_us)
            parts.cpu_latency.open()
            parts.closers.append(parts.cpu_latency.close)
            self.notifier.status("compiling kernels and filling caches")
            params, cache, took_s = self._step("warm-up", warm_kernels, cfg, tables)
            log.info("warm-up (numba JIT or its cache) took %.2f s", took_s)
            bands = tuple(cfg.sync.order)
            if cam.backend != "replay":
                factory = make_pin_factory(cfg.leds.pin_factory, pwm=cfg.leds.pwm)
                # A factory made here (lgpio opens a gpiochip handle) is ours to close, with the LEDs;
                # "default" (None) is gpiozero's shared one, which must stay open.
                parts.leds = BandLeds(cfg.leds.pins, brightness=cfg.leds.brightness, pwm=cfg.leds.pwm,
                                      active_high=cfg.leds.active_high, pin_factory=factory,
                                      close_pin_factory=factory is not None)
                parts.closers.append(parts.leds.close)
            self.notifier.status(f"opening the {cam.backend} camera")
            parts.camera = self._step("opening the camera", _open_camera, cfg, parts.leds, self.camera_backends,
                                      dispose=_close)
            parts.closers.append(parts.camera.close)
            # Every backend knows its real frame size; a replay set's is its own, not [camera]'s.
            tables.check_frame_size(parts.camera.width, parts.camera.height, f"the {cam.backend} camera's frame")
            parts.scheduler = BandScheduler(parts.leds, order=bands, guard_us=cfg.sync.guard_us,
                                            image_check=cfg.sync.image_check)
            parts.closers.append(parts.scheduler.close)
            settings = zenoh_settings(cfg)
            session = self._step("opening Zenoh", _open_session, settings, dispose=_close)
            from .outlet import Outlet
            from .pipeline import Pipeline

            # The outlet owns the session (its close() closes it; so does a failed init).
            parts.outlet = Outlet(session, settings, info=self.info)
            parts.closers.append(parts.outlet.close)
            parts.pipeline = Pipeline(camera=parts.camera, scheduler=parts.scheduler, tables=tables,
                                      outlet=parts.outlet, params=params, bands=bands,
                                      workers=pipeline_workers(cfg.pipeline.workers),
                                      queue_frames=cfg.pipeline.queue_frames,
                                      queue_take=cfg.pipeline.queue_take,
                                      max_cycle_ns=int(cfg.pipeline.max_cycle_ms * 1e6),
                                      publish_bands=cfg.pipeline.publish_bands,
                                      paced=cam.backend == "replay" and not cfg.replay.fps,
                                      frame_threads=cfg.pipeline.frame_threads,
                                      fuse_threads=cfg.pipeline.fuse_threads,
                                      nearest_band_mm=cfg.pipeline.nearest_band_mm if cfg.pipeline.publish_nearest
                                      else None,
                                      heartbeat=self._heartbeat, cache=cache, first_seq=first_seq,
                                      image_interval_ns=int(cfg.pipeline.image_interval_s * 1e9)
                                      if cfg.pipeline.image_interval_s > 0 else None)
            self._check_stop("starting the pipeline")
            if parts.leds is not None:
                parts.scheduler.start()  # lights the first band; switches once frames show the timing
            # On this thread: a started camera is the main thread's to stop. Prepared above, a sim camera
            # only starts its clock here; picamera2 configures and starts within about a second.
            parts.pipeline.start()
            parts.closers.append(parts.pipeline.stop)
            self._wait_first_frame(parts.pipeline, cam.backend)
        except BaseException:
            parts.close()
            raise
        return parts

    def _wait_first_frame(self, pipeline, backend: str) -> None:
        deadline = time.monotonic() + FIRST_FRAME_TIMEOUT_S
        while not pipeline.wait_first_frame(0.0):
            self._check_stop("waiting for the first frame")
            if pipeline.ended is not None or pipeline.fatal is not None:
                raise PrismDepthError(f"the {backend} camera delivered no frame: {pipeline.ended or pipeline.fatal}")
            if time.monotonic() >= deadline:
                raise PrismDepthError(f"the {backend} camera started but delivered no frame within "
                                      f"{FIRST_FRAME_TIMEOUT_S:.0f} s; check the camera cable and "
                                      "`rpicam-hello --list-cameras`")
            self._sleep(0.02)

    def _heartbeat(self) -> None:
        """Called by the capture thread once per frame: feeds systemd's watchdog (rate-limited).

        Frames arriving is not enough: while the workers look hung (frames waiting,
        none finished for 10 s) the watchdog goes unfed, so systemd restarts us.
        """
        now = time.monotonic()
        if now - self._last_watchdog < 0.5:
            return
        self._last_watchdog = now
        parts = self._parts
        stall = parts.pipeline.stalled(self.stall_after_s) if parts is not None and parts.pipeline is not None else None
        if stall is None:
            self.notifier.watchdog()
            if self._stall_logged:
                self._stall_logged = False  # so that a later stall is logged again
                log.info("the workers finish band frames again: feeding the watchdog")
        elif not self._stall_logged:
            self._stall_logged = True
            log.error("not feeding the watchdog: %s", stall)

    # -- what the outside sees -------------------------------------------------------

    def info(self) -> dict[str, Any]:
        parts = self._parts
        return {"version": __version__, "device": self.cfg.device.name, "wire_format": WIRE_FORMAT,
                "tables": tables_info(parts.tables) if parts else None,
                "config": config_to_dict(self.cfg), "config_file": self.config_path}

    def status(self) -> dict[str, Any]:
        parts = self._parts
        now = time.monotonic()
        t0, times0 = self._cpu0
        times1 = os.times()
        cpu = 100.0 * ((times1.user - times0.user) + (times1.system - times0.system)) / max(1e-9, now - t0)
        self._cpu0 = (now, times1)
        pipeline = parts.pipeline if parts else None
        pipe = pipeline.status() if pipeline else {}
        frames, fused = pipe.get("frames_in", 0), pipe.get("fused_out", 0)
        rates = {"frames_per_s": None, "fused_per_s": None}
        # Only against the same pipeline: a reload's new one counts from 0 again (no rate for that interval).
        if self._rate0 is not None and self._rate0[0] is pipeline and pipeline is not None and now > self._rate0[1]:
            dt = now - self._rate0[1]
            rates = {"frames_per_s": round((frames - self._rate0[2]) / dt, 2),
                     "fused_per_s": round((fused - self._rate0[3]) / dt, 2)}
        self._rate0 = (pipeline, now, frames, fused)
        return {
            "version": __version__, "device": self.cfg.device.name, "uptime_s": round(now - self._t_start, 3),
            "restarts": self.restarts, "reloads": self.reloads, "status_errors": self.status_errors, **rates, **pipe,
            "cpu_percent": round(cpu, 1), "rss_mb": round(rss_mb(), 1),
            "cpu_temperature_c": read_cpu_temperature_c(), "throttled": read_throttled(),
            "cpu_latency": parts.cpu_latency.as_dict() if parts and parts.cpu_latency else None,
            "tables": {"id": parts.tables.table_id, "tables_json_sha256": parts.tables.meta.get("_sha256")}
            if parts else None,
            "first_points_s": self.first_points_s,
            # The outlet's counters (puts refused by Zenoh, messages sent per key, who subscribes) and the
            # camera backend's own (picamera2: rejected_settings, timeouts; sim: lost_late, dropped_full).
            "zenoh": parts.outlet.stats() if parts and parts.outlet else None,
            "camera": dict(getattr(parts.camera, "stats", {}) or {}) if parts and parts.camera else None,
        }

    # -- the service -----------------------------------------------------------------

    def _publish_status(self, now: float) -> None:
        """Put the status message; a failure to build or send it is logged (once a minute), never fatal.

        The status is for people and monitors: a bug in one of its fields, or a value JSON cannot
        hold, must not stop the points (the run would exit, systemd restart it, and it would fail the
        same way again).
        """
        self._never_fatal(now, "the status message", lambda: self._parts.outlet.put_status(self.status()))

    def _publish_diagnostics(self, now: float) -> None:
        """ROS 2's /diagnostics: the pipeline's counters (and the CPU temperature); never fatal, like the status."""
        self._never_fatal(now, "the ROS 2 diagnostics", lambda: self._parts.outlet.put_diagnostics(
            {**self._parts.pipeline.status(), "cpu_temperature_c": read_cpu_temperature_c()}))

    def _never_fatal(self, now: float, what: str, publish: Callable[[], Any]) -> None:
        try:
            publish()
        except Exception as exc:  # noqa: BLE001
            self.status_errors += 1
            if now - self._status_error_logged >= 60.0:
                self._status_error_logged = now
                log.exception("%s could not be built or sent (%d status error(s) so far); the points go on: %s",
                              what, self.status_errors, exc)

    def run(self) -> int:
        """Run until stopped; the exit status (0: stopped or done, 1: the pipeline failed).

        Raises what a start-up fails with (TablesError, CameraError, ...: the
        command exits 2 before READY=1), or PrismDepthError when a reload's
        config and the previous one both fail to open.
        """
        self.restarts = count_start()
        rc = 0
        try:
            tables = self._step("loading the tables", load_tables, self.cfg.tables.dir)
            self._parts = self._open(self.cfg, tables)
            self._check_stop("waiting for the first frame")  # it came, but so did the stop
            self._ready = True
            self.notifier.ready(status=f"publishing on {self.cfg.zenoh.prefix}/{self.cfg.device.name}/points")
            log.info("ready after %.2f s: tables %s, camera %s", time.monotonic() - self._t_start,
                     tables.table_id, self.cfg.camera.backend)
            rc = self._serve()
        except StopRequested as stop:
            # _open closed what it had opened; a reload had closed the old parts before opening the new.
            if self._ready:
                log.info("SIGHUP: the reload was abandoned: a stop was requested (%s, during %s)",
                         self._stop_reason(), stop.during)
            else:
                log.info("stopped during start-up (%s, during %s); nothing was left running",
                         self._stop_reason(), stop.during)
        finally:
            self._send_stopping()
            if self._parts is not None:
                t0 = time.monotonic()
                self._parts.close()
                log.info("stopped in %.2f s", time.monotonic() - t0)
        return rc

    def _stop_reason(self) -> str:
        return signal.Signals(self._stop_signal).name if self._stop_signal is not None else "stop requested"

    def _serve(self) -> int:
        """The main loop, from READY=1 on: the exit status (StopRequested from a reload a stop ended)."""
        deadline = None if self.duration_s is None else time.monotonic() + self.duration_s
        next_status = next_diagnostics = time.monotonic()
        while not self._stop_requested:
            now = time.monotonic()
            if deadline is not None and now >= deadline:
                return 0
            pipeline = self._parts.pipeline
            if pipeline.fatal is not None:
                log.error("stopping: %s (exit 1, so that systemd restarts the daemon)", pipeline.fatal)
                return 1
            if pipeline.ended is not None and pipeline.idle:
                log.info("stopping: %s", pipeline.ended)
                return 0
            if self.first_points_s is None and pipeline.published:
                self.first_points_s = round(now - self._t_start, 3)
                log.info("first points published %.2f s after start", self.first_points_s)
            if now >= next_status:
                self._publish_status(now)
                next_status = now + self.cfg.status.interval_s
            if self.cfg.ros2.enabled and now >= next_diagnostics:
                self._publish_diagnostics(now)
                next_diagnostics = now + DIAGNOSTICS_INTERVAL_S
            if self._reload_requested:
                # Cleared first: a SIGHUP during this reload asks for another, once it is done (the file
                # may have changed again since this one read it).
                self._reload_requested = False
                self._reload()
                continue
            wake = min(next_status, next_diagnostics if self.cfg.ros2.enabled else next_status,
                       deadline if deadline is not None else next_status)
            self._sleep(min(0.1, wake - time.monotonic()))  # pipeline.fatal/ended are polled
        self._send_stopping()
        log.info("stopping: %s", self._stop_reason())
        return 0

    def _reload(self) -> None:
        """SIGHUP: see the module docstring. Raises StopRequested when a stop ends it."""
        if self.config_path is None:
            log.warning("SIGHUP: no config file to reload (started without --config)")
            return
        try:
            cfg, tables = self._step("reading the new config", _read_config, self.config_path, self.overrides)
        except Exception as exc:  # noqa: BLE001  (whatever is wrong with the new file, the running config works)
            why = str(exc) if isinstance(exc, PrismDepthError) else f"{type(exc).__name__}: {exc}"
            log.error("SIGHUP: keeping the running config; the new one is refused: %s", why)
            return
        self._check_stop("reading the new config")  # it was read, but a stop came meanwhile
        self.notifier.reloading()
        log.info("SIGHUP: reloading %s", self.config_path)
        # From here until the new pipeline runs, no frame feeds the watchdog, which systemd keeps armed
        # through a reload; the warm-up alone can outlast WatchdogSec= with a cold numba cache.
        with _watchdog_fed(self.notifier, RELOAD_WATCHDOG_LIMIT_S, "reload"):
            old = self._parts
            old.close()  # first: the new parts need the camera and the LED pins
            self._parts = None
            # Read once the old pipeline has stopped: its last message is counted.
            seq = old.pipeline.seq if old.pipeline is not None else 0
            self.cfg = cfg
            try:
                self._parts = self._open(cfg, tables, first_seq=seq)
            except Exception as exc:  # noqa: BLE001  (whatever failed, the old config worked until now)
                self._reopen(old, seq, refused=f"{type(exc).__name__}: {exc}")
                return
        self.reloads += 1
        self.notifier.ready(status="reloaded")

    def _reopen(self, old: _Parts, seq: int, refused: str) -> None:
        """A reload's config failed to open: open the running one again (READY=1), or raise PrismDepthError.

        What only opening the hardware shows (an LED pin gpiozero refuses, a camera or a Zenoh endpoint
        that does not open): going down would leave systemd restarting us with the same file until
        StartLimitBurst gives up. The running config worked a moment ago.
        """
        self.cfg = old.cfg
        log.error("SIGHUP: the new config failed to start (%s); reopening the running config", refused)
        try:
            self._parts = self._open(old.cfg, old.tables, first_seq=seq)
        except Exception as again:
            raise PrismDepthError(f"SIGHUP: the new config failed to start ({refused}) and the running "
                                  f"one could not be reopened: {type(again).__name__}: {again}; fix "
                                  f"{self.config_path}: systemd restarts the daemon") from again
        log.info("SIGHUP: running the previous config again; fix %s and send SIGHUP again", self.config_path)
        self.notifier.ready(status=f"reload refused, running the previous config: {refused}")


def _close(part) -> None:
    """What an abandoned :class:`.steps.Step` opened (a camera, a Zenoh session) is closed by the step's thread."""
    part.close()


@contextlib.contextmanager
def _watchdog_fed(notifier, limit_s: float, what: str) -> Iterator[None]:
    """Feed systemd's watchdog from a thread while the block runs, for at most ``limit_s`` seconds.

    Pings at once, then every quarter of ``WatchdogSec=`` (half of
    ``notifier.watchdog_interval_s``); does nothing when the watchdog is off.
    """
    interval_s = notifier.watchdog_interval_s
    if interval_s is None:
        yield
        return
    done = threading.Event()

    def feed() -> None:
        deadline = time.monotonic() + limit_s
        while time.monotonic() < deadline:
            notifier.watchdog()
            if done.wait(interval_s / 2):
                return
        log.error("the %s has run for %g s: no longer feeding the watchdog, so systemd restarts the daemon",
                  what, limit_s)

    feeder = threading.Thread(target=feed, name=f"prismdepth-{what}-watchdog", daemon=True)
    feeder.start()
    try:
        yield
    finally:
        done.set()
        feeder.join(timeout=1.0)  # it wakes at once on done


def run(config_path: str | None, *, overrides: dict | None = None, duration_s: float | None = None,
        sim: bool = False, camera_backends: Mapping[str, CameraOpener] | None = None) -> int:
    """Load the config, install signal handlers and run the daemon; returns the exit status.

    ``camera_backends`` as :func:`open_daemon_camera`'s (the command line adds the simulated camera).
    """
    from .config import sim_overrides

    overrides = dict(overrides or {})
    if sim:
        tables = sim_tables_dir()
        if not (tables / "tables.json").exists():
            raise PrismDepthError(f"--sim needs the shipped sim tables, expected at {tables}; run from a checkout "
                                  "of prismdepth, set PRISMDEPTH_SIM_TABLES to a copy of calib_tables/sim-default, "
                                  "or rebuild them with scripts/make-sim-tables")
        overrides = {**sim_overrides(str(tables)), **{k: v for k, v in overrides.items() if v is not None}}
    cfg = apply_overrides(load_config(config_path), **overrides)
    daemon = Daemon(cfg, config_path=config_path, overrides=overrides, duration_s=duration_s,
                    camera_backends=camera_backends)
    # Here, not at import: only the process that runs the daemon changes its signal dispositions.
    with daemon.handling_signals():
        return daemon.run()
