"""The daemon end to end: sim camera, MockFactory pins, real Zenoh on loopback, real sd_notify socket.

Runs ``prismdepth run`` both in-process (:class:`prismdepth.runtime.daemon.Daemon`)
and as a subprocess, at half size against the small test calibration. The
sim camera's frames of the default scene share their geometry with the
``small_scene`` renders, whose ground truth scores the points received.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from gpiozero.pins.mock import MockFactory

from helpers import HALF, SMALL, BreakablePin, wait_for, z_errors
from prismdepth.formats.wire import decode_points
from prismdepth.runtime.config import load_config
from prismdepth.runtime import daemon as daemon_module
from prismdepth.runtime.outlet import ZenohSettings, open_session
from prismdepth.runtime.wiring import CAMERA_BACKENDS
from prismdepth.sim.camera import open_sim_camera

#: The camera backends `prismdepth run` hands the daemon: its own and the simulator's (runtime never imports sim).
SIM_BACKENDS = {**CAMERA_BACKENDS, "sim": open_sim_camera}


class Daemon(daemon_module.Daemon):
    """The daemon as the command line builds it: with the simulated camera wired in."""

    def __init__(self, cfg, **kw):
        kw.setdefault("camera_backends", SIM_BACKENDS)
        super().__init__(cfg, **kw)

#: As in test_pipeline: the default scene at half size gives a fused median of ~1.2 %.
SCENE_MEDIAN_BOUND = 0.02


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def write_config(path: Path, *, tables: Path, sim_cache: Path, port: int, device: str = "testbot",
                 extra: str = "") -> Path:
    # readout_us: the old 18 ms, not the IMX219 1232p mode's 23.3 ms (the default). With 8 ms exposure at
    # 30 fps that leaves the LEDs 7.3 ms to switch in instead of 2 ms, which this loaded 2-core machine,
    # without SCHED_FIFO, misses often enough to mix ~10 % of the frames. These tests are about the daemon
    # end to end; switching in a tight gap is test_bandsync's subject.
    path.write_text(f"""
[device]
name = "{device}"
[camera]
backend = "sim"
width = {HALF[0]}
height = {HALF[1]}
readout_us = 18000
[sim]
cache_dir = "{sim_cache}"
[leds]
pin_factory = "mock"
[tables]
dir = "{tables}"
[zenoh]
listen = ["tcp/127.0.0.1:{port}"]
multicast_scouting = false
[status]
interval_s = 0.3
{extra}
""")
    return path


class Subscriber:
    """A second Zenoh peer that connects to the daemon and records what arrives."""

    def __init__(self, port: int, device: str = "testbot"):
        self.session = open_session(ZenohSettings(mode="peer", connect=[f"tcp/127.0.0.1:{port}"],
                                                  multicast_scouting=False))
        self.points, self.status, self.received_ns = [], [], []
        self.device = device
        self.subs = [self.session.declare_subscriber(f"prismdepth/{device}/points", self._on_points),
                     self.session.declare_subscriber(f"prismdepth/{device}/status", self._on_status)]

    def _on_points(self, sample):
        self.received_ns.append(time.monotonic_ns())
        self.points.append((decode_points(sample.payload.to_bytes()),
                            sample.attachment.to_bytes() if sample.attachment is not None else None))

    def _on_status(self, sample):
        self.status.append(json.loads(sample.payload.to_bytes()))

    def info(self) -> dict:
        replies = list(self.session.get(f"prismdepth/{self.device}/info", timeout=5.0))
        return json.loads(replies[0].ok.payload.to_bytes())

    def alive(self) -> list[str]:
        return [str(r.ok.key_expr) for r in self.session.liveliness().get(f"prismdepth/{self.device}/alive",
                                                                        timeout=2.0)]

    def close(self):
        for s in self.subs:
            s.undeclare()
        self.session.close()


_MARKER = "TEST_MARKER="


class NotifySocket:
    """A real AF_UNIX datagram socket standing in for systemd's notify socket, read all the time.

    A reader thread empties it as systemd does: a queue nobody reads holds only
    ~10 datagrams (net.unix.max_dgram_qlen), after which the daemon's messages
    are dropped; before the Notifier's sends were non-blocking, one such queue
    hung a test's daemon (and the suite, until pytest's timeout) in STOPPING=1.
    ``messages`` is every message so far, ``arrivals`` the same with the
    monotonic time each came in.
    """

    def __init__(self, path: Path):
        self.path = str(path)
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(self.path)
        self.sock.settimeout(0.1)  # how soon close() ends the reader
        self.messages: list[str] = []
        self.arrivals: list[tuple[float, str]] = []
        self._markers: set[str] = set()
        self._closing = threading.Event()
        self._reader = threading.Thread(target=self._read, name="test-notify-reader", daemon=True)
        self._reader.start()

    def _read(self):
        while not self._closing.is_set():
            try:
                message = self.sock.recv(4096).decode()
            except socket.timeout:
                continue
            except OSError:  # closed
                return
            if message.startswith(_MARKER):
                self._markers.add(message)
                continue
            self.arrivals.append((time.monotonic(), message))
            self.messages.append(message)

    def drain(self) -> list[str]:
        """Every message sent before this call, read: a marker sent now is queued, and read, after them."""
        marker = f"{_MARKER}{len(self._markers)}-{time.monotonic_ns()}"
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as client:
            client.settimeout(10.0)
            client.sendto(marker.encode(), self.path)
        assert wait_for(lambda: marker in self._markers, 10), "the notify socket's reader is stuck"
        return list(self.messages)

    def wait_for(self, needle: str, timeout_s: float) -> bool:
        return wait_for(lambda: any(needle in m for m in list(self.messages)), timeout_s)

    def close(self):
        self._closing.set()
        self._reader.join(5)
        self.sock.close()


def _start(config: Path, tmp_path: Path, notify: NotifySocket | None = None, *args: str,
           env: dict | None = None) -> subprocess.Popen:
    env = {**os.environ, "XDG_STATE_HOME": str(tmp_path / "state"), **(env or {})}
    if notify is not None:
        env["NOTIFY_SOCKET"] = notify.path
        env["WATCHDOG_USEC"] = "2000000"
        env.pop("WATCHDOG_PID", None)
    # Logs to a file, not a pipe: a pipe nobody reads would block the daemon once full.
    log = open(tmp_path / "daemon.log", "w")
    proc = subprocess.Popen([sys.executable, "-m", "prismdepth", "run", "--config", str(config), *args],
                            env=env, stdout=log, stderr=subprocess.STDOUT, text=True)
    log.close()
    proc.log_path = tmp_path / "daemon.log"
    return proc


def _log(proc) -> str:
    return proc.log_path.read_text()



class Hold:
    """Makes the ``nth`` and later calls of ``owner.name`` wait until ``release`` is set, then call through.

    ``held`` is set once a call waits; ``calls`` holds every call's arguments (a method's self first).
    """

    def __init__(self, monkeypatch, owner, name: str, nth: int = 1, timeout_s: float = 120.0):
        real = getattr(owner, name)
        self.held, self.release, self.calls = threading.Event(), threading.Event(), []

        def held(*args, **kwargs):
            self.calls.append(args)
            if len(self.calls) >= nth:
                self.held.set()
                self.release.wait(timeout_s)
            return real(*args, **kwargs)

        monkeypatch.setattr(owner, name, held)


def _hold_the_reloads_warm_up(monkeypatch, timeout_s: float) -> tuple[threading.Event, threading.Event]:
    """Make the second warm-up (a reload's, not the start's) wait: returns (held, release) events."""
    from prismdepth.runtime import pipeline

    hold = Hold(monkeypatch, pipeline, "warm_up", nth=2, timeout_s=timeout_s)
    return hold.held, hold.release


def test_subprocess_publishes_right_points_and_stops_cleanly_on_sigterm(small_calibration, small_scene, sim_cache,
                                                                        tmp_path):
    port = _free_port()
    config = write_config(tmp_path / "d.toml", tables=small_calibration.tables_dir, sim_cache=sim_cache, port=port)
    notify = NotifySocket(tmp_path / "notify.sock")
    proc = _start(config, tmp_path, notify)
    sub = None
    try:
        assert notify.wait_for("READY=1", 240), (proc.poll(), notify.messages)
        sub = Subscriber(port)
        assert wait_for(lambda: len(sub.points) >= 3, 60), (sub.status[-1:] if sub.status else None)
        assert notify.wait_for("WATCHDOG=1", 5)
        info = sub.info()
        assert info["tables"]["id"] == small_calibration.tables.table_id
        assert info["config"]["camera"]["backend"] == "sim" and info["wire_format"] == "prismdepth.points/1"
        assert sub.alive() == ["prismdepth/testbot/alive"]
        assert wait_for(lambda: len(sub.status) >= 2, 5)
        st = sub.status[-1]
        # A switch the OS delays past its gap mixes a frame (rejected, counted); with the planned
        # switches that is rare even on a loaded machine. No frame may fail the colour check.
        assert st["sync"]["rejected_mixed"] <= max(2, 0.05 * st["sync"]["frames_seen"]), st["sync"]
        assert st["sync"]["image_check_failures"] == 0
        assert st["tables"]["id"] == small_calibration.tables.table_id
        # The outlet's and the camera's own counters reach the status too (they never did).
        assert st["zenoh"]["points_sent"]["fused"] >= 1 and st["zenoh"]["subscribed"]["fused"] is True
        assert st["zenoh"]["put_errors"] == 0 and "last_error" in st["zenoh"]
        assert st["camera"]["frames"] >= st["frames_in"] > 0
        assert {"lost_late", "dropped_full"} <= set(st["camera"])
        for (msg, attachment), t_rx in zip(sub.points[-3:], sub.received_ns[-3:]):
            assert msg.band is None and attachment
            assert 0 < (t_rx - msg.t_ns) / 1e6 < 5000  # same host, same monotonic clock
            rel = z_errors(msg.u, msg.v, msg.z_mm, small_scene.truth_xyz_mm)
            # 239 points at this size (the depth-edge guard's 19 px band covers much of a half-size scene)
            assert len(msg.u) > 150 and np.median(rel) < SCENE_MEDIAN_BOUND and np.mean(rel > 0.05) < 0.05
        seqs = [m.seq for m, _ in sub.points]
        assert seqs == sorted(seqs)
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(10)
        stop_s = time.monotonic() - t0
        msgs = notify.drain()  # the process has ended: this is all it sent
    finally:
        if sub is not None:
            sub.close()
        if proc.poll() is None:
            proc.kill()
        notify.close()
    assert rc == 0, _log(proc)
    assert stop_s < 2.0, f"took {stop_s:.2f} s to stop"
    assert any("STOPPING=1" in m for m in msgs)
    assert [i for i, m in enumerate(msgs) if "READY=1" in m][0] < [i for i, m in enumerate(msgs)
                                                                     if "STOPPING=1" in m][0]


def test_in_process_peer_leaves_and_returns_and_leds_end_off(small_calibration, sim_cache, tmp_path):
    port = _free_port()
    cfg = load_config(write_config(tmp_path / "d.toml", tables=small_calibration.tables_dir, sim_cache=sim_cache,
                                   port=port, extra="[pipeline]\npublish_nearest = true\n"))
    daemon = Daemon(cfg, duration_s=None)
    runner = threading.Thread(target=daemon.run, daemon=True)
    runner.start()
    try:
        assert wait_for(lambda: daemon._parts is not None and daemon._parts.pipeline is not None
                     and daemon._parts.pipeline.stats.frames_in > 0, 240)
        leds = daemon._parts.leds
        sub = Subscriber(port)
        nearest = []
        sub.subs.append(sub.session.declare_subscriber("prismdepth/testbot/nearest",
                                                       lambda s: nearest.append(json.loads(s.payload.to_bytes()))))
        assert wait_for(lambda: len(sub.points) >= 2 and nearest, 60)
        sub.close()
        # The default scene's nearest object is the box (X = +20, Y = -110 mm, front face at 650 mm).
        box = nearest[-1]
        assert box["found"] and box["points"] >= 20
        assert abs(box["centroid_mm"][0] - 20) < 30 and abs(box["centroid_mm"][1] + 110) < 30, box
        assert 600 < box["near_mm"] < 700, box
        # The packaged default asks for a 0 us CPU wake-up latency; held where the device is writable.
        lat = daemon.status()["cpu_latency"]
        assert lat["requested_us"] == 0
        assert lat["held"] == os.access("/dev/cpu_dma_latency", os.W_OK), lat
        # Nobody listens: capture goes on, matching pauses.
        frames = daemon._parts.pipeline.stats.frames_in
        skipped = daemon._parts.pipeline.stats.skipped_no_subscriber
        assert wait_for(lambda: daemon._parts.pipeline.stats.skipped_no_subscriber > skipped + 5, 10)
        assert daemon._parts.pipeline.stats.frames_in > frames
        sub2 = Subscriber(port)
        try:
            assert wait_for(lambda: len(sub2.points) >= 2, 60)
        finally:
            sub2.close()
    finally:
        daemon.request_stop()
        runner.join(10)
    assert not runner.is_alive()
    assert leds.closed and leds.switch_log[-1].band is None


def _run_to_exit(config: Path, tmp_path: Path, notify: NotifySocket, timeout_s: float = 120):
    proc = _start(config, tmp_path, notify)
    try:
        proc.wait(timeout=timeout_s)
    finally:
        if proc.poll() is None:
            proc.kill()
    return proc.returncode, _log(proc), notify.drain()


def test_corrupt_tables_exit_nonzero_before_ready(tables_copy, sim_cache, tmp_path):
    (tables_copy / "green_xyz.npy").write_bytes(b"not a numpy file")
    config = write_config(tmp_path / "d.toml", tables=tables_copy, sim_cache=sim_cache, port=_free_port())
    notify = NotifySocket(tmp_path / "n.sock")
    rc, err, msgs = _run_to_exit(config, tmp_path, notify)
    notify.close()
    assert rc == 2 and "green_xyz.npy" in err and "recalibrate" in err, err
    assert not any("READY=1" in m for m in msgs)


def test_no_camera_exits_nonzero_with_what_to_do(small_calibration, tmp_path):
    config = write_config(tmp_path / "d.toml", tables=small_calibration.tables_dir, sim_cache=tmp_path,
                          port=_free_port())
    config.write_text(config.read_text().replace('backend = "sim"', 'backend = "picamera2"'))
    notify = NotifySocket(tmp_path / "n.sock")
    rc, err, msgs = _run_to_exit(config, tmp_path, notify)
    notify.close()
    assert rc == 2 and "picamera2" in err and "system site packages" in err.lower().replace("-", " "), err
    assert not any("READY=1" in m for m in msgs)


def test_config_errors_are_reported_before_anything_starts(tmp_path):
    config = tmp_path / "bad.toml"
    config.write_text('[camera]\nbackend = "usb"\n[zenoh]\nlisten = "tcp/127.0.0.1:1"\n')
    notify = NotifySocket(tmp_path / "n.sock")
    rc, err, msgs = _run_to_exit(config, tmp_path, notify, timeout_s=60)
    notify.close()
    assert rc == 2 and "[camera] backend" in err and "[zenoh] listen" in err and "2 problem(s)" in err, err
    assert not msgs


def test_sighup_reloads_a_good_config_and_keeps_running_on_a_bad_one(small_calibration, sim_cache, tmp_path):
    port = _free_port()
    config = write_config(tmp_path / "d.toml", tables=small_calibration.tables_dir, sim_cache=sim_cache, port=port)
    notify = NotifySocket(tmp_path / "notify.sock")
    proc = _start(config, tmp_path, notify)
    try:
        assert notify.wait_for("READY=1", 240), proc.poll()
        before = Subscriber(port)
        try:
            assert wait_for(lambda: len(before.points) >= 1, 120)
        finally:
            before.close()
        good = config.read_text()
        config.write_text(good + "\n[nonsense]\n")
        proc.send_signal(signal.SIGHUP)
        time.sleep(1.0)
        assert proc.poll() is None and not any("RELOADING=1" in m for m in notify.drain())
        # Not UTF-8: UnicodeDecodeError, no PrismDepthError, escaped the reload and killed the daemon.
        config.write_bytes(good.encode() + b"# caf\xe9\n")
        proc.send_signal(signal.SIGHUP)
        time.sleep(1.0)
        assert proc.poll() is None and not any("RELOADING=1" in m for m in notify.drain())
        config.write_text(good.replace('name = "testbot"', 'name = "renamed"'))
        proc.send_signal(signal.SIGHUP)
        assert notify.wait_for("RELOADING=1", 10)
        sub = Subscriber(port, device="renamed")
        try:
            assert wait_for(lambda: len(sub.points) >= 1, 120)
        finally:
            sub.close()
        # seq counts fused messages since the daemon started (wire format): not from 1 again after a reload.
        assert sub.points[0][0].seq > before.points[0][0].seq
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(10) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
        notify.close()
    log_text = _log(proc)
    assert "keeping the running config" in log_text and "not UTF-8 text" in log_text


def test_the_watchdog_is_fed_while_a_reload_outlasts_it(small_calibration, sim_cache, tmp_path, monkeypatch):
    # Regression: systemd keeps the watchdog armed through a reload, but only the frame loop fed it,
    # and a reload closes that loop until the new pipeline runs: a warm-up longer than WatchdogSec=
    # (a cold numba cache on a Pi) got the daemon killed mid-reload. The reload's warm-up is held here
    # until the notify socket has seen WATCHDOG=1 over more than a whole WatchdogSec (1 s).
    from prismdepth.runtime.sdnotify import Notifier

    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path / "state"))
    reload_held, release = _hold_the_reloads_warm_up(monkeypatch, 60)
    port = _free_port()
    config = write_config(tmp_path / "d.toml", tables=small_calibration.tables_dir, sim_cache=sim_cache, port=port)
    notify = NotifySocket(tmp_path / "notify.sock")
    watchdog_s = 1.0
    daemon = Daemon(load_config(config), config_path=str(config),
                    notifier=Notifier(notify.path, watchdog_usec=int(watchdog_s * 1e6)))
    runner = threading.Thread(target=daemon.run, daemon=True)
    runner.start()
    try:
        assert notify.wait_for("READY=1", 240), notify.messages
        daemon.request_reload()  # what SIGHUP does
        assert reload_held.wait(60)
        t_held = time.monotonic()
        # The daemon's notifier is the only sender; its frame loop is closed while the warm-up is held.
        # What counts is that pings go on for longer than a WatchdogSec, not how many fit in that time
        # (on a loaded machine the feeder thread may get the CPU late).
        fed = wait_for(lambda: any(m == "WATCHDOG=1" and t > t_held + watchdog_s for t, m in notify.arrivals), 30)
        held_msgs = [m for t, m in notify.arrivals if t > t_held]
        release.set()
        assert fed, f"no watchdog ping a WatchdogSec into the held reload: {held_msgs}"
        assert not any("READY=1" in m for m in held_msgs)
        # The reload finished (the start's READY=1 came before t_held).
        assert wait_for(lambda: any("READY=1" in m for t, m in notify.arrivals if t > t_held), 120)
        assert daemon.reloads == 1
    finally:
        release.set()
        daemon.request_stop()
        runner.join(10)
        notify.close()
    assert not runner.is_alive()


def test_reload_watchdog_feeding_stops_at_its_limit(tmp_path, caplog):
    # A reload that hangs must still get the daemon restarted: the feeding ends after limit_s.
    from prismdepth.runtime.daemon import _watchdog_fed
    from prismdepth.runtime.sdnotify import Notifier

    def feeders() -> list[threading.Thread]:
        return [t for t in threading.enumerate() if t.name == "prismdepth-hung-watchdog"]

    notify = NotifySocket(tmp_path / "notify.sock")
    try:
        # WatchdogSec=0.2 s: a ping at once, then every 50 ms until the limit.
        with Notifier(notify.path, watchdog_usec=200_000) as notifier, \
                caplog.at_level("ERROR", logger="prismdepth"), _watchdog_fed(notifier, 0.3, "hung"):
            assert wait_for(lambda: "the hung has run for 0.3 s: no longer feeding the watchdog" in caplog.text, 30)
            assert wait_for(lambda: not feeders(), 10)
            assert "WATCHDOG=1" in notify.drain()  # at least the first ping (how many more: the scheduler's say)
        with Notifier(notify.path) as off, _watchdog_fed(off, 0.3, "hung"):  # no WatchdogSec: nothing to feed
            assert not feeders()
    finally:
        notify.close()


# -- the review's findings: each test fails on the code before its fix ---------------------------------


def test_on_stop_the_leds_go_dark_before_the_pipeline_is_stopped(small_calibration, sim_cache, tmp_path,
                                                                  monkeypatch):
    # The pipeline's stop may take up to its 1.5 s join: the light must not stay on for that (or for
    # whatever else fails on the way down).
    from prismdepth.runtime import pipeline

    real_stop = pipeline.Pipeline.stop
    lit_at_stop = []

    def stop(self, *args, **kwargs):
        parts = daemon._parts
        lit_at_stop.append((parts.leds.lit, [d.value for d in parts.leds.devices.values()]))
        return real_stop(self, *args, **kwargs)

    monkeypatch.setattr(pipeline.Pipeline, "stop", stop)
    cfg = load_config(write_config(tmp_path / "d.toml", tables=small_calibration.tables_dir, sim_cache=sim_cache,
                                   port=_free_port()))
    daemon = Daemon(cfg, duration_s=None)
    runner, result = _run_in_thread(daemon)
    try:
        assert wait_for(lambda: _running(daemon) and daemon._parts.leds.lit is not None, 240)
    finally:
        daemon.request_stop()
        runner.join(10)
    assert not runner.is_alive() and result.get("rc") == 0
    assert lit_at_stop, "the pipeline was never stopped"
    band, values = lit_at_stop[0]
    assert band is None and not any(values), lit_at_stop


def test_a_status_that_cannot_be_built_is_logged_and_the_points_go_on(small_calibration, sim_cache, tmp_path,
                                                                       monkeypatch, caplog):
    # The status is for people and monitors: a bug in one of its fields must not stop the sensor
    # (the run would exit 1, systemd restart it, and it would fail the same way again).
    real_status = Daemon.status
    calls = []

    def status(self):
        calls.append(1)
        if len(calls) <= 3:
            raise RuntimeError("a field that cannot be read")
        return real_status(self)

    monkeypatch.setattr(Daemon, "status", status)
    port = _free_port()
    cfg = load_config(write_config(tmp_path / "d.toml", tables=small_calibration.tables_dir, sim_cache=sim_cache,
                                   port=port))  # a status every 0.3 s
    daemon = Daemon(cfg, duration_s=None)
    with caplog.at_level("ERROR", logger="prismdepth"):
        runner, result = _run_in_thread(daemon)
        sub = None
        try:
            assert wait_for(lambda: _running(daemon), 240)
            sub = Subscriber(port)
            assert wait_for(lambda: len(sub.points) >= 2 and len(calls) > 3, 60), (len(calls), result)
            assert runner.is_alive() and daemon.status_errors == 3
        finally:
            if sub is not None:
                sub.close()
            daemon.request_stop()
            runner.join(10)
    assert result.get("rc") == 0
    logged = [r for r in caplog.records if "the status message could not be built or sent" in r.getMessage()]
    assert len(logged) == 1 and "a field that cannot be read" in logged[0].getMessage()  # once a minute, not per try


class RecordingFactory(MockFactory):
    """A real MockFactory that remembers being closed (an lgpio factory holds a gpiochip handle)."""

    made: list = []

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.closed = False
        RecordingFactory.made.append(self)

    def close(self):
        self.closed = True
        super().close()


@pytest.fixture
def recorded_factories(monkeypatch):
    """Every pin factory the daemon makes is a RecordingFactory of BreakablePin pins."""
    from prismdepth.runtime import leds

    real = leds.make_pin_factory
    RecordingFactory.made = []
    BreakablePin.broken.clear()

    def make_pin_factory(name, *, pwm=False):
        return RecordingFactory(pin_class=BreakablePin) if name == "mock" else real(name, pwm=pwm)

    monkeypatch.setattr(leds, "make_pin_factory", make_pin_factory)
    yield RecordingFactory.made
    BreakablePin.broken.clear()


def _run_in_thread(daemon: Daemon):
    result: dict = {}
    runner = threading.Thread(target=lambda: result.update(rc=daemon.run()), daemon=True)
    runner.start()
    return runner, result


def _running(daemon: Daemon) -> bool:
    parts = daemon._parts
    return parts is not None and parts.pipeline is not None and parts.pipeline.stats.frames_in > 0


def test_a_failed_led_thread_stops_the_daemon_with_exit_1(small_calibration, sim_cache, tmp_path, monkeypatch,
                                                          recorded_factories, caplog):
    # Regression: the capture thread died of the LED thread's SyncError, while status went on with frozen
    # counters and the alive token stayed up; nothing but a systemd watchdog (not under --sim) noticed.
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path / "state"))
    cfg = load_config(write_config(tmp_path / "d.toml", tables=small_calibration.tables_dir, sim_cache=sim_cache,
                                   port=_free_port()))
    daemon = Daemon(cfg)
    with caplog.at_level("INFO", logger="prismdepth"):
        runner, result = _run_in_thread(daemon)
        try:
            assert wait_for(lambda: _running(daemon), 240)
            BreakablePin.broken.set()
            runner.join(60)
        finally:
            daemon.request_stop()
            runner.join(10)
    assert result.get("rc") == 1, caplog.text
    assert "stopping: the LED switching thread failed: OSError" in caplog.text and "systemd restarts" in caplog.text
    # The factory the daemon made for its LEDs is closed with them (finding 12).
    assert len(recorded_factories) == 1 and recorded_factories[0].closed


def test_the_shared_default_pin_factory_is_left_open(small_calibration, sim_cache, tmp_path, monkeypatch):
    # [leds] pin_factory = "default" is gpiozero's global factory: the daemon did not make it, so it must
    # not close it (other devices of the process use it).
    from gpiozero import Device

    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path / "state"))
    shared = RecordingFactory()
    monkeypatch.setattr(Device, "pin_factory", shared)
    config = write_config(tmp_path / "d.toml", tables=small_calibration.tables_dir, sim_cache=sim_cache,
                          port=_free_port())
    config.write_text(config.read_text().replace('pin_factory = "mock"', 'pin_factory = "default"'))
    daemon = Daemon(load_config(config), duration_s=0.5)
    assert daemon.run() == 0
    assert not shared.closed
    shared.reset()


def test_sighup_refuses_what_cannot_work_before_tearing_the_pipeline_down(small_calibration, tables_copy,
                                                                          sim_cache, tmp_path, monkeypatch,
                                                                          recorded_factories, caplog):
    # Regression: a reload closed the running pipeline first and only then found a frame size the tables
    # do not fit, a [sync] band the tables lack or a bad Zenoh config file: the sensor went down.
    import json as json_

    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path / "state"))
    meta = json_.loads((tables_copy / "tables.json").read_text())
    meta["bands"] = ["red", "green"]  # a set without blue
    (tables_copy / "tables.json").write_text(json_.dumps(meta))
    port = _free_port()
    config = write_config(tmp_path / "d.toml", tables=small_calibration.tables_dir, sim_cache=sim_cache, port=port)
    good = config.read_text()
    bad = {
        "the [camera] width x height is 328x246": good.replace(f"width = {HALF[0]}\nheight = {HALF[1]}",
                                                                f"width = {SMALL[0]}\nheight = {SMALL[1]}"),
        "[sync] order cycles blue but the tables": good.replace(str(small_calibration.tables_dir), str(tables_copy)),
        "missing.json5: no such Zenoh config file": good.replace("[zenoh]\n", f'[zenoh]\nconfig_file = '
                                                                 f'"{tmp_path / "missing.json5"}"\n'),
    }
    daemon = Daemon(load_config(config), config_path=str(config))
    with caplog.at_level("INFO", logger="prismdepth"):
        runner, result = _run_in_thread(daemon)
        try:
            assert wait_for(lambda: _running(daemon), 240)
            parts = daemon._parts
            for i, (needle, text) in enumerate(bad.items(), start=1):
                config.write_text(text)
                daemon.request_reload()
                assert wait_for(lambda: caplog.text.count("keeping the running config") == i, 60), caplog.text
                assert needle in caplog.text.split("keeping the running config")[-1], (needle, caplog.text)
                assert daemon._parts is parts and runner.is_alive()
                frames = parts.pipeline.stats.frames_in
                assert wait_for(lambda: parts.pipeline.stats.frames_in > frames, 10)  # still capturing
            assert daemon.reloads == 0 and len(recorded_factories) == 1
            # Every status the main loop publishes, from here on.
            statuses, status = [], daemon.status
            daemon.status = lambda: statuses.append(status()) or statuses[-1]
            assert wait_for(lambda: parts.pipeline.stats.frames_in > 30, 30)
            # A good config still reloads: the old LEDs' factory is closed, not leaked (finding 12).
            config.write_text(good.replace('name = "testbot"', 'name = "renamed"'))
            daemon.request_reload()
            assert wait_for(lambda: daemon.reloads == 1, 120), caplog.text
            # The new pipeline counts from 0: its first interval's rates were the new count less the old
            # pipeline's (frames_per_s -100 and the like, published as the sensor's rate).
            assert wait_for(lambda: len(statuses) >= 3 and statuses[-1]["frames_in"] > 0, 30)
            rates = [(s["frames_per_s"], s["fused_per_s"]) for s in statuses]
            assert all(r is None or r >= 0 for pair in rates for r in pair), rates
            assert len(recorded_factories) == 2 and recorded_factories[0].closed
            assert not recorded_factories[1].closed
        finally:
            daemon.request_stop()
            runner.join(10)
    assert result.get("rc") == 0 and recorded_factories[1].closed


def test_sighup_with_a_config_that_fails_to_open_goes_back_to_the_running_one(small_calibration, sim_cache,
                                                                             tmp_path, monkeypatch,
                                                                             recorded_factories, caplog):
    # Regression: a new config that passed the reload's checks but failed only once opened (here an LED pin
    # gpiozero refuses) ended the run with exit 1. systemd then restarted the daemon with that same file, which
    # failed again until StartLimitBurst left the unit failed: one typo and SIGHUP took a working sensor down.
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path / "state"))
    config = write_config(tmp_path / "d.toml", tables=small_calibration.tables_dir, sim_cache=sim_cache,
                          port=_free_port())
    good = config.read_text()
    daemon = Daemon(load_config(config), config_path=str(config))
    with caplog.at_level("INFO", logger="prismdepth"):
        runner, result = _run_in_thread(daemon)
        try:
            assert wait_for(lambda: _running(daemon), 240)
            old = daemon._parts
            config.write_text(good + "[leds.pins]\nred = 99\n")
            daemon.request_reload()
            assert wait_for(lambda: "SIGHUP: running the previous config again" in caplog.text
                            or not runner.is_alive(), 120), caplog.text
            assert runner.is_alive(), caplog.text
            assert "the new config failed to start (LedError: cannot drive the red LED on pin 99" in caplog.text
            assert wait_for(lambda: _running(daemon) and daemon._parts is not old, 60), caplog.text
            assert daemon.reloads == 0 and daemon.cfg.leds.pins["red"] == 17
            # The old LEDs' factory and the failed attempt's are closed; the reopened LEDs' is in use.
            assert [f.closed for f in recorded_factories] == [True, True, False]
        finally:
            daemon.request_stop()
            runner.join(10)
    assert result.get("rc") == 0, caplog.text
    assert recorded_factories[-1].closed


def _notified_daemon(tmp_path: Path, tables_dir: Path, sim_cache: Path) -> tuple[NotifySocket, Daemon]:
    """A Daemon on a test config whose sd_notify messages go to a real AF_UNIX socket."""
    from prismdepth.runtime.sdnotify import Notifier

    config = write_config(tmp_path / "d.toml", tables=tables_dir, sim_cache=sim_cache, port=_free_port())
    notify = NotifySocket(tmp_path / "notify.sock")
    return notify, Daemon(load_config(config), config_path=str(config), notifier=Notifier(notify.path))


def _signal(signum: int) -> float:
    """Send ``signum`` to this process, as systemd or a shell would; the monotonic time it was sent."""
    t = time.monotonic()
    os.kill(os.getpid(), signum)
    return t


def _taken(daemon: Daemon, signum: int) -> bool:
    """Whether the process has taken ``signum`` since the daemon's main thread last emptied its wake-up socket.

    The kernel hands a signal sent to the process to any of its threads, and Python runs the handler
    in the main thread only once that is back in Python code: a main thread held in a test's wait may
    run it only after. The C-level handler writes the signal's number to the wake-up fd at once,
    whichever thread took it, and so shows that the signal has arrived.
    """
    try:
        return bytes([signum]) in daemon._wake_r.recv(4096, socket.MSG_PEEK)
    except BlockingIOError:  # empty
        return False


def _run_with_its_signal_handlers(daemon: Daemon, drive, release: threading.Event, caplog) -> tuple[int, float]:
    """``daemon.run()`` in this (the main) thread with the handlers run() installs, ``drive()`` in another.

    The real handlers then run wherever the main thread is, as in the service. Returns the exit
    status and the monotonic time run() returned. ``release`` is set at the end, so that nothing a
    test holds outlives it.
    """
    driver = threading.Thread(target=drive, daemon=True)
    try:
        with caplog.at_level("INFO", logger="prismdepth"), daemon.handling_signals():
            driver.start()
            rc = daemon.run()
            return rc, time.monotonic()
    finally:
        release.set()
        driver.join(10)


def _daemon_with_a_held_reload(monkeypatch, tmp_path, small_calibration, sim_cache):
    """A daemon (not started) whose reload will hold in its warm-up, and a reader on its notify socket:
    ``(notify, daemon, reload_held, release)`` (see :func:`_hold_the_reloads_warm_up`)."""
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path / "state"))
    reload_held, release = _hold_the_reloads_warm_up(monkeypatch, 120)
    notify, daemon = _notified_daemon(tmp_path, small_calibration.tables_dir, sim_cache)
    return notify, daemon, reload_held, release


def _reload_reaches_its_warm_up(notify, reload_held: threading.Event) -> bool:
    """Once the daemon is ready, SIGHUP it; whether its reload then reached the held warm-up."""
    if not notify.wait_for("READY=1", 240):
        return False
    _signal(signal.SIGHUP)
    return reload_held.wait(60)


def _run_driven(daemon: Daemon, notify, drive, release: threading.Event, caplog) -> tuple[int, float, list[str]]:
    """:func:`_run_with_its_signal_handlers`, then the notify messages it sent: ``(rc, ended, msgs)``; the
    notify socket is closed either way."""
    try:
        rc, ended = _run_with_its_signal_handlers(daemon, drive, release, caplog)
        return rc, ended, notify.drain()
    finally:
        notify.close()


def _kinds(msgs: list[str]) -> list[str]:
    """The READY/RELOADING/STOPPING lines of sd_notify messages, in order (pings and status left out)."""
    return [m.split("\n", 1)[0] for m in msgs if m.startswith(("READY=1", "RELOADING=1", "STOPPING=1"))]


@pytest.mark.parametrize("step, during", [("tables", "loading the tables"), ("warm-up", "warm-up"),
                                          ("first render", "opening the camera")])
def test_sigterm_during_start_up_ends_it_within_2_s(step, during, small_calibration, sim_cache, tmp_path,
                                                    monkeypatch, recorded_factories, caplog):
    # Regression: these steps ran on the main thread, where a signal handler runs only between two
    # bytecodes: a numba compile or a first sim render (a minute, cold) held a SIGTERM for as long
    # as it took. They run on a worker thread now, which the main thread waits on together with the
    # wake-up socket and abandons on a stop; what it opens anyway is closed when it ends.
    import prismdepth.runtime.daemon as daemon_module
    from prismdepth.runtime import pipeline
    from prismdepth.sim.camera import SimCamera

    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path / "state"))
    owner, name = {"tables": (daemon_module, "load_tables"), "warm-up": (pipeline, "warm_up"),
                   "first render": (SimCamera, "prepare")}[step]
    hold = Hold(monkeypatch, owner, name)
    notify, daemon = _notified_daemon(tmp_path, small_calibration.tables_dir, sim_cache)
    sent: dict = {}

    def drive():
        if hold.held.wait(240):
            sent["at"] = _signal(signal.SIGTERM)
        else:
            daemon.request_stop()

    rc, ended, msgs = _run_driven(daemon, notify, drive, hold.release, caplog)
    assert "at" in sent, caplog.text
    assert rc == 0 and ended - sent["at"] < 2.0, (ended - sent["at"], caplog.text)
    assert f"stopped during start-up (SIGTERM, during {during}); nothing was left running" in caplog.text
    assert _kinds(msgs) == ["STOPPING=1"], msgs
    assert "while shutting down" not in caplog.text
    if step == "first render":
        # The LEDs were open (the sim camera reads their pins): off and closed, their factory with them.
        assert len(recorded_factories) == 1 and recorded_factories[0].closed
        # The camera the worker made, released now, is closed by the worker; its frame clock never ran.
        camera = hold.calls[0][0]
        assert wait_for(lambda: camera._closed, 60)
        assert camera._thread is None
    else:
        assert recorded_factories == []  # stopped before the LEDs


def test_sigterm_during_a_cold_numba_compile_ends_the_process_within_2_s(small_calibration, sim_cache,
                                                                         tmp_path):
    # The real thing, in a process of its own: an empty numba cache, so the warm-up's import compiles
    # every kernel (minutes on this machine), which no flag can interrupt. The worker thread doing it
    # is a daemon thread: it must not keep the process from exiting.
    config = write_config(tmp_path / "d.toml", tables=small_calibration.tables_dir, sim_cache=sim_cache,
                          port=_free_port())
    notify = NotifySocket(tmp_path / "notify.sock")
    proc = _start(config, tmp_path, notify, env={"NUMBA_CACHE_DIR": str(tmp_path / "cold-numba-cache")})
    try:
        assert notify.wait_for("STATUS=compiling kernels", 120), (proc.poll(), _log(proc))
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(10)
        stop_s = time.monotonic() - t0
        msgs = notify.drain()
    finally:
        if proc.poll() is None:
            proc.kill()
        notify.close()
    assert rc == 0 and stop_s < 2.0, (stop_s, _log(proc))
    assert "stopped during start-up (SIGTERM, during warm-up)" in _log(proc)
    assert _kinds(msgs) == ["STOPPING=1"], msgs


def test_sigterm_during_a_reload_abandons_it_and_stops(small_calibration, sim_cache, tmp_path, monkeypatch,
                                                      caplog):
    # Regression: a SIGTERM during SIGHUP's reload only set a flag, read once the whole reload (tables,
    # warm-up, camera, Zenoh, first frame: many seconds) was done, past the 2 s the spec gives a stop.
    # The daemon runs in the main thread here, with its real signal handlers; the warm-up is held.
    notify, daemon, reload_held, release = _daemon_with_a_held_reload(monkeypatch, tmp_path, small_calibration,
                                                                      sim_cache)
    sent: dict = {}

    def drive():
        if _reload_reaches_its_warm_up(notify, reload_held):
            sent["at"] = _signal(signal.SIGTERM)
            return
        daemon.request_stop()  # start-up or the reload never got that far: end the test's daemon anyway

    rc, ended, msgs = _run_driven(daemon, notify, drive, release, caplog)
    assert reload_held.is_set() and "at" in sent, caplog.text
    assert rc == 0 and daemon.reloads == 0
    assert ended - sent["at"] < 2.0, (ended - sent["at"], caplog.text)
    assert "the reload was abandoned: a stop was requested (SIGTERM, during warm-up)" in caplog.text
    assert _kinds(msgs) == ["READY=1", "RELOADING=1", "STOPPING=1"], msgs
    assert daemon._parts is None or not daemon._parts.closers  # everything closed


def test_sigterm_while_a_reload_closes_the_old_pipeline_still_closes_all_of_it(small_calibration, sim_cache,
                                                                             tmp_path, monkeypatch, caplog):
    # Regression: the SIGTERM handler raised to abandon a reload, and it did so wherever the main thread was,
    # also inside the old parts' closers. The exception was swallowed there as a "while shutting down"
    # traceback and the closer left half done: here Pipeline.stop, whose capture and worker threads then ran
    # on (stop flag never set) until the process exited. Handlers only set a flag now.
    from prismdepth.runtime import pipeline

    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path / "state"))
    real_stop = pipeline.Pipeline.stop
    held, release, stopped = threading.Event(), threading.Event(), []

    def stop(self, *args, **kwargs):
        if not held.is_set():  # the first stop is the reload's, of the running pipeline
            stopped.append(self)
            held.set()
            release.wait(30)
        return real_stop(self, *args, **kwargs)

    monkeypatch.setattr(pipeline.Pipeline, "stop", stop)
    notify, daemon = _notified_daemon(tmp_path, small_calibration.tables_dir, sim_cache)
    sent: dict = {}

    def drive():
        if notify.wait_for("READY=1", 240):
            _signal(signal.SIGHUP)
            if held.wait(60):
                sent["at"] = _signal(signal.SIGTERM)
                # Once it has arrived, let the close go on: its handler runs in the main thread inside the
                # close at the latest (inside release.wait if the kernel gave the signal to that thread).
                wait_for(lambda: _taken(daemon, signal.SIGTERM), 10)
                release.set()
                return
        daemon.request_stop()

    rc, ended, msgs = _run_driven(daemon, notify, drive, release, caplog)
    assert held.is_set() and stopped and "at" in sent, caplog.text
    assert rc == 0 and "the reload was abandoned: a stop was requested" in caplog.text
    assert ended - sent["at"] < 2.0, (ended - sent["at"], caplog.text)
    assert "while shutting down" not in caplog.text, caplog.text
    alive = [t.name for t in stopped[0]._threads if t.is_alive()]
    assert not alive, alive
    assert _kinds(msgs) == ["READY=1", "RELOADING=1", "STOPPING=1"], msgs


def test_sighup_during_a_reload_reloads_once_more_after_it(small_calibration, sim_cache, tmp_path, monkeypatch,
                                                          caplog):
    # The file may have changed again since the running reload read it: a SIGHUP meanwhile is kept, and
    # answered with one more reload once this one is done, not lost and not run inside it.
    notify, daemon, reload_held, release = _daemon_with_a_held_reload(monkeypatch, tmp_path, small_calibration,
                                                                      sim_cache)
    sent: dict = {}

    def drive():
        if _reload_reaches_its_warm_up(notify, reload_held):
            _signal(signal.SIGHUP)
            # Its handler has run (the main thread waits for the held warm-up meanwhile).
            if wait_for(lambda: daemon._reload_requested, 10):
                release.set()
                if wait_for(lambda: daemon.reloads == 2 and _running(daemon), 120):
                    sent["at"] = _signal(signal.SIGTERM)
                    return
        daemon.request_stop()

    rc, ended, msgs = _run_driven(daemon, notify, drive, release, caplog)
    assert "at" in sent, caplog.text
    assert rc == 0 and daemon.reloads == 2
    assert ended - sent["at"] < 2.0, (ended - sent["at"], caplog.text)
    assert _kinds(msgs) == ["READY=1", "RELOADING=1", "READY=1", "RELOADING=1", "READY=1", "STOPPING=1"], msgs


def test_a_second_signal_while_closing_changes_nothing(small_calibration, sim_cache, tmp_path, monkeypatch,
                                                      caplog):
    # A second SIGTERM or a SIGINT (systemd's, an impatient operator's) while the daemon closes must neither
    # cut a closer short nor start another close: the parts close once, in reverse order, within 2 s.
    from prismdepth.runtime import outlet as zenoh_io
    from prismdepth.runtime import pipeline
    from prismdepth.runtime.leds import BandLeds
    from prismdepth.sim.camera import SimCamera

    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path / "state"))
    order: list[str] = []
    for owner, name, what in ((zenoh_io.Outlet, "close", "zenoh"), (SimCamera, "close", "camera"),
                              (BandLeds, "close", "leds")):
        def spy(self, *args, _real=getattr(owner, name), _what=what, **kwargs):
            order.append(_what)
            return _real(self, *args, **kwargs)

        monkeypatch.setattr(owner, name, spy)
    real_stop = pipeline.Pipeline.stop
    held, release, stopped, requests_in_close = threading.Event(), threading.Event(), [], []

    def stop(self, *args, **kwargs):
        order.append("pipeline")
        stopped.append(self)
        held.set()
        release.wait(30)
        real_stop(self, *args, **kwargs)
        requests_in_close.append(daemon._stop_requests)  # the second signal's handler has run by now

    monkeypatch.setattr(pipeline.Pipeline, "stop", stop)
    notify, daemon = _notified_daemon(tmp_path, small_calibration.tables_dir, sim_cache)
    sent: dict = {}

    def drive():
        if notify.wait_for("READY=1", 240):
            sent["at"] = _signal(signal.SIGTERM)
            if held.wait(10):
                _signal(signal.SIGINT)
                wait_for(lambda: _taken(daemon, signal.SIGINT), 10)  # arrived during the close
                release.set()
                return
        daemon.request_stop()

    rc, ended, msgs = _run_driven(daemon, notify, drive, release, caplog)
    assert "at" in sent and requests_in_close == [2], (requests_in_close, caplog.text)
    assert rc == 0 and ended - sent["at"] < 2.0, (ended - sent["at"], caplog.text)
    assert "while shutting down" not in caplog.text, caplog.text
    assert order == ["pipeline", "zenoh", "camera", "leds"], order
    assert not [t.name for t in stopped[0]._threads if t.is_alive()]
    assert _kinds(msgs) == ["READY=1", "STOPPING=1"], msgs


def test_a_replay_without_loop_ends_the_run_with_exit_0(small_calibration, small_scene, tmp_path):
    # Regression: at the end of a replay with loop = false the capture loop retried at once, for ever,
    # logging a camera warning each time; the daemon never exited.
    config = write_config(tmp_path / "d.toml", tables=small_calibration.tables_dir, sim_cache=tmp_path,
                          port=_free_port(), extra=f'[replay]\ncaptures = "{small_scene.captures}"\nfps = 0.0\n'
                                                   "loop = false\n"
                                                   # Nobody subscribes here: with skipping on, a replay as
                                                   # fast as possible waits for a subscriber.
                                                   "[pipeline]\nskip_without_subscribers = false\n")
    config.write_text(config.read_text().replace('backend = "sim"', 'backend = "replay"'))
    notify = NotifySocket(tmp_path / "n.sock")
    rc, err, msgs = _run_to_exit(config, tmp_path, notify, timeout_s=180)
    notify.close()
    assert rc == 0, err
    assert err.count("finished after 3 frames") == 2, err  # the pipeline's line and the daemon's, once each
    assert "WARNING prismdepth.runtime.pipeline: camera" not in err
    assert any("READY=1" in m for m in msgs) and any("STOPPING=1" in m for m in msgs)


@pytest.fixture(scope="module")
def small_replay(tmp_path_factory, rig):
    """One R/G/B cycle of the default scene at 328x246, a size the half-size tables were not built for."""
    from prismdepth.sim.scene import load_scene
    from prismdepth.sim.simulate import simulate_scene

    root = tmp_path_factory.mktemp("small-replay")
    simulate_scene(rig, load_scene("default"), root / "scene", width=SMALL[0], height=SMALL[1], seed=5,
                   truth=False, progress=None)
    return root / "scene"


def test_a_replay_of_another_size_than_the_tables_exits_2_before_ready(small_calibration, small_replay, tmp_path):
    # Regression: the frame-size check used [camera] width/height, never the replay set's own size, so a
    # 328x246 replay against 820x616 tables passed it and the daemon published nonsense.
    config = write_config(tmp_path / "d.toml", tables=small_calibration.tables_dir, sim_cache=tmp_path,
                          port=_free_port(), extra=f'[replay]\ncaptures = "{small_replay}"\n')
    config.write_text(config.read_text().replace('backend = "sim"', 'backend = "replay"'))
    notify = NotifySocket(tmp_path / "n.sock")
    rc, err, msgs = _run_to_exit(config, tmp_path, notify)
    notify.close()
    assert rc == 2, err
    assert f"built for {HALF[0]}x{HALF[1]} frames but the replay set {small_replay} is {SMALL[0]}x{SMALL[1]}" in err
    assert "recalibrate at this size" in err
    assert not any("READY=1" in m for m in msgs)
