"""The daemon end to end: sim camera, MockFactory pins, real Zenoh on loopback, real sd_notify socket.

Runs ``prismdepth run`` both in-process (:class:`prismdepth.daemon.Daemon`)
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

from conftest import HALF, wait_for, z_errors
from prismdepth.config import load_config
from prismdepth.daemon import Daemon
from prismdepth.wire import decode_points
from prismdepth.zenoh_io import ZenohSettings, open_session

#: As in test_pipeline: the default scene at half size gives a fused median of ~1.2 %.
SCENE_MEDIAN_BOUND = 0.02


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def write_config(path: Path, *, tables: Path, sim_cache: Path, port: int, device: str = "testbot",
                 extra: str = "") -> Path:
    path.write_text(f"""
[device]
name = "{device}"
[camera]
backend = "sim"
width = {HALF[0]}
height = {HALF[1]}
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


class NotifySocket:
    """A real AF_UNIX datagram socket standing in for systemd's notify socket."""

    def __init__(self, path: Path):
        self.path = str(path)
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(self.path)
        self.sock.settimeout(0.2)
        self.messages: list[str] = []

    def drain(self) -> list[str]:
        while True:
            try:
                self.messages.append(self.sock.recv(4096).decode())
            except socket.timeout:
                return self.messages

    def wait_for(self, needle: str, timeout_s: float) -> bool:
        return wait_for(lambda: any(needle in m for m in self.drain()), timeout_s)

    def close(self):
        self.sock.close()


def _start(config: Path, tmp_path: Path, notify: NotifySocket | None = None, *args: str) -> subprocess.Popen:
    env = {**os.environ, "XDG_STATE_HOME": str(tmp_path / "state")}
    if notify is not None:
        env["NOTIFY_SOCKET"] = notify.path
        env["WATCHDOG_USEC"] = "2000000"
        env.pop("WATCHDOG_PID", None)
    # Logs to a file, not a pipe: a pipe nobody reads would block the daemon once full.
    log = open(tmp_path / "daemon.log", "w")
    proc = subprocess.Popen([sys.executable, "-m", "prismdepth.cli", "run", "--config", str(config), *args],
                            env=env, stdout=log, stderr=subprocess.STDOUT, text=True)
    log.close()
    proc.log_path = tmp_path / "daemon.log"
    return proc


def _log(proc) -> str:
    return proc.log_path.read_text()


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
        msgs = notify.drain()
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
        good = config.read_text()
        config.write_text(good + "\n[nonsense]\n")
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
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(10) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
        notify.close()
    assert "keeping the running config" in _log(proc)


def test_the_watchdog_is_fed_while_a_reload_outlasts_it(small_calibration, sim_cache, tmp_path, monkeypatch):
    # Regression: systemd keeps the watchdog armed through a reload, but only the frame loop fed it,
    # and a reload closes that loop until the new pipeline runs: a warm-up longer than WatchdogSec=
    # (a cold numba cache on a Pi) got the daemon killed mid-reload. The reload's warm-up is held here
    # until the notify socket has seen WATCHDOG=1 over more than a whole WatchdogSec (1 s).
    from prismdepth import pipeline
    from prismdepth.sdnotify import Notifier

    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path / "state"))
    real_warm_up = pipeline.warm_up
    warm_ups, reload_held, release = [], threading.Event(), threading.Event()

    def warm_up(*args, **kwargs):
        warm_ups.append(1)
        if len(warm_ups) > 1:  # the reload's, not the start's
            reload_held.set()
            release.wait(60)
        return real_warm_up(*args, **kwargs)

    monkeypatch.setattr(pipeline, "warm_up", warm_up)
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
        notify.messages.clear()
        t0 = time.monotonic()
        # The daemon's notifier is the only sender; its frame loop is closed while the warm-up is held.
        fed = wait_for(lambda: sum(m == "WATCHDOG=1" for m in notify.drain()) >= 3
                    and time.monotonic() - t0 > watchdog_s, 30)
        held_msgs = list(notify.messages)
        release.set()
        assert fed, f"no watchdog ping while the reload ran: {held_msgs}"
        assert not any("READY=1" in m for m in held_msgs)
        assert notify.wait_for("READY=1", 120)  # the reload finished
        assert daemon.reloads == 1
    finally:
        release.set()
        daemon.request_stop()
        runner.join(10)
        notify.close()
    assert not runner.is_alive()


def test_reload_watchdog_feeding_stops_at_its_limit(tmp_path, caplog):
    # A reload that hangs must still get the daemon restarted: the feeding ends after limit_s.
    from prismdepth.daemon import _watchdog_fed
    from prismdepth.sdnotify import Notifier

    def feeders() -> list[threading.Thread]:
        return [t for t in threading.enumerate() if t.name == "prismdepth-hung-watchdog"]

    notify = NotifySocket(tmp_path / "notify.sock")
    try:
        # WatchdogSec=0.2 s: a ping at once, then every 50 ms until the limit.
        with Notifier(notify.path, watchdog_usec=200_000) as notifier, \
                caplog.at_level("ERROR", logger="prismdepth"), _watchdog_fed(notifier, 0.3, "hung"):
            assert wait_for(lambda: "the hung has run for 0.3 s: no longer feeding the watchdog" in caplog.text, 30)
            assert wait_for(lambda: not feeders(), 10)
            assert sum(m == "WATCHDOG=1" for m in notify.drain()) >= 2
        with Notifier(notify.path) as off, _watchdog_fed(off, 0.3, "hung"):  # no WatchdogSec: nothing to feed
            assert not feeders()
    finally:
        notify.close()
