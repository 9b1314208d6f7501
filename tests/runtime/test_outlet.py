"""Zenoh output on real sessions: two peers on loopback in one process, multicast scouting off.

One session listens on tcp/127.0.0.1:<free port> (the daemon's side), the
other connects to it (a subscriber's side). Waits poll with a deadline; no
test sleeps for a fixed time, and no timing is asserted.
"""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
import zenoh
from hypothesis import given, settings
from hypothesis import strategies as st

from helpers import wait_for
from prismdepth.cli.echo import REORDER_WINDOW, _Stream
from prismdepth.cli.main import main
from prismdepth.cli.snapshot import snapshot
from prismdepth.errors import ZenohError
from prismdepth.formats.wire import PointsMessage, decode_attachment, decode_points
from prismdepth.runtime.outlet import Keys, Outlet, ZenohSettings, open_session, zenoh_config

REPO = Path(__file__).resolve().parents[2]
# "z_mm" as tables.json stores it and the daemon's info forwards it (a dict, not a list: snapshot read a
# list only, so its colour scale always fell back to the points' own range).
INFO = {"version": "test", "tables": {"image": {"width": 820, "height": 616},
                                      "z_mm": {"min": 600.0, "max": 1200.0, "values": [600.0, 900.0, 1200.0]}},
        "config": {"device": {"name": "t"}}}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def make_message(seq: int, n: int = 50, band: str | None = None, z_mm=None, rng=None) -> PointsMessage:
    rng = rng or np.random.default_rng(seq)
    z = np.full(n, 900.0) if z_mm is None else np.asarray(z_mm, float)
    return PointsMessage(seq=seq, t_ns=time.monotonic_ns(), band=band, u=rng.uniform(0, 400, n),
                         v=rng.uniform(0, 600, n), x_mm=rng.normal(0, 30, n), y_mm=rng.normal(0, 30, n),
                         z_mm=z, n_bands=np.full(n, 1 if band else 3), sigma_mm=np.full(n, 2.5))


@pytest.fixture
def endpoint() -> str:
    return f"tcp/127.0.0.1:{free_port()}"


@pytest.fixture
def device(request) -> str:
    # One device name per test, so that nothing another test (or engineer) publishes can be mistaken for ours.
    return f"t{zlib.crc32(request.node.nodeid.encode())}-{os.getpid()}"


def daemon_settings(endpoint: str, device: str, **kw) -> ZenohSettings:
    return ZenohSettings(mode="peer", listen=[endpoint], device=device, multicast_scouting=False, **kw)


def client_settings(endpoint: str) -> ZenohSettings:
    return ZenohSettings(mode="peer", connect=[endpoint], multicast_scouting=False)


@pytest.fixture
def outlet(endpoint, device):
    s = daemon_settings(endpoint, device, publish_bands=True)
    o = Outlet(open_session(s), s, info=lambda: INFO)
    yield o
    o.close()


@pytest.fixture
def peer(endpoint, outlet):
    """The subscriber side's session, connected to the outlet's."""
    session = open_session(client_settings(endpoint))
    yield session
    session.close()


def query(session: zenoh.Session, key: str, timeout_s: float = 10.0) -> list[zenoh.Reply]:
    """The replies to a get, retried until there is one (a new queryable takes a moment to reach a peer)."""
    replies: list = []
    wait_for(lambda: replies.extend(session.get(key, timeout=1.0)) or replies, timeout_s)
    return replies


class Inbox:
    def __init__(self):
        self.samples: list[zenoh.Sample] = []
        self.lock = threading.Lock()

    def __call__(self, sample):
        with self.lock:
            self.samples.append(sample)

    def __len__(self):
        return len(self.samples)


def publish_until(outlet: Outlet, done, seqs=None, band=None, timeout_s: float = 15.0, **kw) -> list[int]:
    """Put messages every 20 ms until ``done()``; returns the seqs put (publication is lossy: DROP)."""
    put = []
    seqs = iter(seqs if seqs is not None else range(10**6))
    deadline = time.monotonic() + timeout_s
    while not done() and time.monotonic() < deadline:
        seq = next(seqs)
        outlet.put_points(make_message(seq, band=band, **kw), band)
        put.append(seq)
        time.sleep(0.02)
    return put


def test_points_arrive_decoded_with_attachment(outlet, peer):
    inbox = Inbox()
    sub = peer.declare_subscriber(outlet.keys.all_points, inbox)
    assert wait_for(lambda: outlet.wants_points(None) and outlet.wants_points("red"))
    fused, red = make_message(41, n=300), make_message(42, n=7, band="red")
    assert outlet.put_points(fused) and outlet.put_points(red, "red")
    assert wait_for(lambda: len(inbox) == 2)
    by_key = {str(s.key_expr): s for s in inbox.samples}
    assert set(by_key) == {outlet.keys.points(), outlet.keys.points("red")}
    for msg, s in ((fused, by_key[outlet.keys.points()]), (red, by_key[outlet.keys.points("red")])):
        got = decode_points(s.payload.to_bytes())
        assert (got.seq, got.t_ns, got.band, got.count) == (msg.seq, msg.t_ns, msg.band, msg.count)
        assert np.array_equal(got.z_mm, msg.z_mm) and np.array_equal(got.u, msg.u)
        assert decode_attachment(s.attachment.to_bytes()) == (msg.seq, msg.t_ns, msg.band)
        assert str(s.encoding) == "application/octet-stream;prismdepth.points/1"
        assert s.express and s.congestion_control == zenoh.CongestionControl.DROP
    assert outlet.stats()["points_sent"] == {"fused": 1, "red": 1, "green": 0, "blue": 0}
    sub.undeclare()


def test_put_points_refuses_a_band_mismatch(endpoint, device):
    s = daemon_settings(endpoint, device)  # publish_bands off
    with Outlet(open_session(s), s) as o:
        with pytest.raises(ValueError, match="band 'red' but the message is fused; pass band=msg.band"):
            o.put_points(make_message(1), "red")
        with pytest.raises(ValueError, match="no key for band 'green': publish_bands is off"):
            o.put_points(make_message(1, band="green"), "green")
        assert not o.wants_points("green")


def test_status_is_strict_json(outlet, peer):
    inbox = Inbox()
    sub = peer.declare_subscriber(outlet.keys.status, inbox)
    status = {"frames_in": np.int64(31), "latency_ms": {"p50": 12.5, "p99": float("nan")}, "temp_c": np.float32(47)}
    # the status publisher has no matching listener; put until the subscription has propagated
    assert wait_for(lambda: outlet.put_status(status) and len(inbox) > 0)
    s = inbox.samples[0]
    assert str(s.encoding) == "application/json"
    text = s.payload.to_bytes().decode()
    assert "NaN" not in text  # strict JSON: unknown values are null
    assert json.loads(text) == {"frames_in": 31, "latency_ms": {"p50": 12.5, "p99": None}, "temp_c": 47.0}
    sub.undeclare()


def test_info_queryable(outlet, peer, endpoint, device):
    replies = query(peer, outlet.keys.info)
    assert len(replies) == 1 and replies[0].ok is not None
    info = json.loads(replies[0].ok.payload.to_bytes())
    assert info["tables"]["image"] == {"width": 820, "height": 616} and info["version"] == "test"
    assert info["keys"]["points"] == f"prismdepth/{device}/points"
    assert info["keys"]["bands"] == [f"prismdepth/{device}/points/{b}" for b in ("red", "green", "blue")]

    def broken():
        raise KeyError("tables")

    # a failing info callable answers with an error reply; the outlet lives on
    other = Keys("prismdepth", device + "-b")
    s2 = ZenohSettings(mode="peer", connect=[endpoint], device=other.device, multicast_scouting=False)
    with Outlet(open_session(s2), s2, info=broken) as o2:
        replies = query(peer, other.info)
        assert len(replies) == 1 and replies[0].err is not None
        assert "KeyError" in replies[0].err.payload.to_bytes().decode()
        # Regression: only the asker learnt of it; the daemon's status said nothing.
        assert o2.stats()["last_error"] == "info query: KeyError: 'tables'"


def test_liveliness_token_appears_and_disappears(endpoint, device):
    s = daemon_settings(endpoint, device)
    keys = Keys("prismdepth", device)
    watcher = open_session(client_settings(endpoint))
    try:
        events = Inbox()
        sub = watcher.liveliness().declare_subscriber(keys.alive, events, history=True)
        with Outlet(open_session(s), s):
            assert wait_for(lambda: any(e.kind == zenoh.SampleKind.PUT for e in events.samples))
            assert [str(r.ok.key_expr) for r in watcher.liveliness().get(f"prismdepth/{device}/**", timeout=5)] \
                == [keys.alive]
        # leaving the with block closed it
        assert wait_for(lambda: any(e.kind == zenoh.SampleKind.DELETE for e in events.samples))
        assert str(events.samples[-1].key_expr) == keys.alive
        sub.undeclare()
    finally:
        watcher.close()


def test_wants_points_follows_subscribers(outlet, peer, endpoint, device):
    assert not outlet.wants_points(None)  # connected, but nobody subscribes
    sub = peer.declare_subscriber(outlet.keys.points(), lambda s: None)
    assert wait_for(lambda: outlet.wants_points(None))
    assert not outlet.wants_points("blue")  # a subscriber of fused points wants no band frames
    sub.undeclare()
    assert wait_for(lambda: not outlet.wants_points(None))
    wide = peer.declare_subscriber(outlet.keys.all_points, lambda s: None)
    assert wait_for(lambda: all(outlet.wants_points(b) for b in (None, "red", "green", "blue")))
    wide.undeclare()
    assert wait_for(lambda: not any(outlet.wants_points(b) for b in (None, "red", "green", "blue")))
    # skipping off: always wanted
    s = ZenohSettings(mode="peer", connect=[endpoint], device=device + "-all", multicast_scouting=False,
                      skip_without_subscribers=False)
    with Outlet(open_session(s), s) as always:
        assert always.wants_points(None) and not always.wants_points("red")


def test_wants_nearest_follows_its_own_subscribers(endpoint, device):
    # The review of 2026-12-14: a subscriber to nearest alone got nothing, as only the points keys were asked.
    s = daemon_settings(endpoint, device, publish_nearest=True)
    with Outlet(open_session(s), s) as o:
        session = open_session(client_settings(endpoint))
        try:
            assert not o.wants_nearest()
            sub = session.declare_subscriber(o.keys.nearest, lambda sample: None)
            assert wait_for(o.wants_nearest)
            assert not o.wants_points(None)  # nearest's subscriber is not the points'
            sub.undeclare()
            assert wait_for(lambda: not o.wants_nearest())
        finally:
            session.close()
    assert not o.wants_nearest()  # closed
    off = daemon_settings(endpoint, device + "-off")
    with Outlet(open_session(off), off) as o:
        assert not o.wants_nearest()  # publish_nearest off: never


def test_subscriber_leaves_and_returns(outlet, endpoint):
    for round_ in range(2):
        session = open_session(client_settings(endpoint))
        inbox = Inbox()
        session.declare_subscriber(outlet.keys.points(), inbox)
        assert wait_for(lambda: outlet.wants_points(None)), f"round {round_}: subscriber not seen"
        publish_until(outlet, lambda: len(inbox) >= 3)
        assert len(inbox) >= 3
        session.close()  # the whole peer goes away, not just its subscriber
        assert wait_for(lambda: not outlet.wants_points(None)), f"round {round_}: departure not seen"
        # nobody there: puts neither block nor fail
        assert all(outlet.put_points(make_message(1000 + i)) for i in range(20))
    assert outlet.put_errors == 0


def test_close_is_idempotent_and_does_not_wait_for_a_gone_peer(endpoint, device):
    s = daemon_settings(endpoint, device)
    o = Outlet(open_session(s), s)
    peer = open_session(client_settings(endpoint))
    try:
        peer.declare_subscriber(o.keys.points(), lambda s: None)
        assert wait_for(lambda: o.wants_points(None))
    finally:
        peer.close()
    closer = threading.Thread(target=o.close)
    closer.start()
    closer.join(timeout=30)  # a hang fails; how long it takes goes in the report, not in an assert
    assert not closer.is_alive()
    o.close()
    assert not o.put_points(make_message(1)) and not o.put_status({}) and not o.wants_points(None)


def test_a_process_that_never_closes_its_outlet_still_exits(endpoint, device):
    # Regression: with Python callbacks on the matching listener and the info queryable, zenoh-python
    # kept a non-daemon thread per callback, and a daemon that died without close() hung at exit.
    code = ("import sys; from prismdepth.runtime.outlet import Outlet, ZenohSettings, open_session\n"
            f"s = ZenohSettings(mode='peer', listen=[{endpoint!r}], device={device!r}, publish_bands=True,"
            " multicast_scouting=False)\n"
            "o = Outlet(open_session(s), s, info=dict)\n"
            "assert not o.wants_points()\n"
            "sys.exit(3)  # no o.close()\n")
    env = {**os.environ, "PYTHONPATH": str(REPO / "daemon") + os.pathsep + os.environ.get("PYTHONPATH", "")}
    proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 3, proc.stderr


def _echo(endpoint: str, device: str, *args: str) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(REPO / "daemon") + os.pathsep + os.environ.get("PYTHONPATH", "")}
    return subprocess.Popen([sys.executable, "-m", "prismdepth", "echo", "--connect", endpoint,
                             "--no-multicast-scouting", "--device", device, *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)


def test_echo_subprocess_prints_messages_and_gaps(outlet, endpoint, device):
    proc = _echo(endpoint, device, "--count", "4", "--duration", "60", "--json", "--no-status")
    try:
        assert wait_for(lambda: outlet.wants_points(None) or proc.poll() is not None, 30)
        # seq 2 and 5 never sent: echo must count them as gaps
        put = publish_until(outlet, lambda: proc.poll() is not None, seqs=[0, 1, 3, 4, 6, 7, 8, 9, 10, 11, 12] +
                            list(range(13, 10**6)), z_mm=np.linspace(610, 1190, 50), timeout_s=30)
        out, err = proc.communicate(timeout=30)
    finally:
        proc.kill()
    assert proc.returncode == 0, err
    records = [json.loads(line) for line in out.splitlines()]
    points = [r for r in records if "seq" in r]
    assert [r for r in records if "alive" in r] == [{"alive": f"prismdepth/{device}/alive", "present": True}]
    assert len(points) == 4
    seqs = [r["seq"] for r in points]
    assert set(seqs) <= set(put) and seqs == sorted(seqs)
    for r in points:
        assert (r["key"], r["band"], r["count"]) == (f"prismdepth/{device}/points", "fused", 50)
        assert r["z_min_mm"] == pytest.approx(610) and r["z_max_mm"] == pytest.approx(1190)
        assert r["latency_ms"] is not None and r["latency_ms"] >= 0  # same host: same monotonic clock
    gaps = sum(b - a - 1 for a, b in zip(seqs, seqs[1:]))
    assert gaps >= 1 and f"{gaps} gap(s) in seq" in err


def test_echo_text_and_status_and_a_count_not_reached(outlet, endpoint, device):
    proc = _echo(endpoint, device, "--count", "1000", "--duration", "3")
    try:
        assert wait_for(lambda: outlet.wants_points("red") or proc.poll() is not None, 30)
        outlet.put_status({"frames_in": 5})
        publish_until(outlet, lambda: proc.poll() is not None, band="red", timeout_s=30)
        out, err = proc.communicate(timeout=30)
    finally:
        proc.kill()
    assert proc.returncode == 1  # fewer than --count before --duration
    assert "expected 1000 points messages, received" in err and "is the daemon running" in err
    lines = out.splitlines()
    assert any(line.startswith(f"points  prismdepth/{device}/points/red  red  ") and " n 50 " in line and
               "z 900..900 mm" in line and "latency " in line for line in lines), out
    assert any(line.startswith("rate  ") and "msg/s" in line for line in lines), out


class _Lines:
    """Collects a pipe's lines on a thread, so a test can wait for one without blocking on the pipe."""

    def __init__(self, stream):
        self.lines: list[str] = []
        self._thread = threading.Thread(target=lambda: self.lines.extend(stream), daemon=True)
        self._thread.start()

    def wait_for(self, prefix: str, timeout_s: float) -> bool:
        return wait_for(lambda: any(line.startswith(prefix) for line in list(self.lines)), timeout_s)

    def text(self, timeout_s: float = 30) -> str:
        self._thread.join(timeout_s)  # the pipe ends with the process
        return "".join(self.lines)


def test_echo_stops_cleanly_on_ctrl_c(outlet, endpoint, device):
    # Regression (flaky): the test sent SIGINT as soon as the outlet saw echo's subscriber, which can be
    # before echo is done declaring the rest; now it waits for echo's "# listening" line, printed once
    # everything is declared and Ctrl-C is echo's own (see the next test for why that matters).
    proc = _echo(endpoint, device)  # no --count, no --duration: runs until interrupted
    err = _Lines(proc.stderr)
    try:
        assert err.wait_for("# listening on ", 60) or proc.poll() is not None
        proc.send_signal(signal.SIGINT)
        rc = proc.wait(timeout=30)
    finally:
        proc.kill()
    text = err.text()
    assert rc == 0, text
    assert "# received 0 points message(s)" in text and "Traceback" not in text
    proc.stdout.close()


def test_echo_ctrl_c_is_not_lost_in_a_finalizer(outlet, endpoint, device):
    # Regression: echo relied on KeyboardInterrupt, and Python drops an exception raised in a finalizer
    # or a ctypes callback ("Exception ignored in ..."). A Ctrl-C that landed in one (numba's
    # object-cache callback, say) was lost and echo ran on for ever. Here the interrupt is raised
    # inside a __del__ that runs when echo prints its first line (the liveliness token's "alive").
    code = ("import signal, sys\n"
            "from prismdepth.cli.echo import echo\nfrom prismdepth.runtime.outlet import ZenohSettings\n"
            "class Finalizer:\n"
            "    def __del__(self):\n"
            "        signal.raise_signal(signal.SIGINT)\n"
            "class Out:\n"
            "    def write(self, text):\n"
            "        Finalizer()  # dropped at once: its __del__ runs here\n"
            "        return sys.stdout.write(text)\n"
            "    def flush(self):\n"
            "        sys.stdout.flush()\n"
            f"s = ZenohSettings(mode='peer', connect=[{endpoint!r}], multicast_scouting=False)\n"
            f"sys.exit(echo(s, device={device!r}, status=False, out=Out()))\n")
    env = {**os.environ, "PYTHONPATH": str(REPO / "daemon") + os.pathsep + os.environ.get("PYTHONPATH", "")}
    proc = subprocess.Popen([sys.executable, "-c", code], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    try:
        out, err = proc.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
        pytest.fail(f"echo lost the interrupt and ran on until killed; its stderr:\n{err}")
    assert proc.returncode == 0, err
    assert out.startswith(f"alive  prismdepth/{device}/alive") and "# received 0 points message(s)" in err, err


def _counted(seqs) -> _Stream:
    s = _Stream()
    for seq in seqs:
        s.add(seq)
    s.flush()
    return s


def test_seq_counter_gaps_late_messages_and_restarts():
    s = _counted([1, 2, 3, 5, 6, 9])
    assert (s.gaps, s.late, s.restarts) == (3, 0, 0)  # 4, 7 and 8
    # Out of order within the window: the late one fills its gap.
    s = _counted([0, 2, 1, 3, 6, 4, 5, 7])
    assert (s.gaps, s.late, s.restarts) == (0, 3, 0)
    # A gap is final once REORDER_WINDOW higher numbers have come: it counts in that rate window.
    s = _Stream()
    for seq in [0, *range(2, 1 + REORDER_WINDOW)]:  # 1 missing, and REORDER_WINDOW - 1 higher ones came
        s.add(seq)
    assert s.gaps == 0 and s.pending == {1}
    s.add(1 + REORDER_WINDOW)
    assert s.gaps == 1 and s.window_gaps == 1 and not s.pending
    # A jump of a billion costs no memory: only the window's numbers wait.
    s = _Stream()
    s.add(0)
    s.add(10**9)
    assert len(s.pending) == REORDER_WINDOW - 1
    s.flush()
    assert s.gaps == 10**9 - 1
    # The daemon restarted: seq from 1 again. Not a gap, not late.
    s = _counted([5, 6, 7, 1, 2, 3])
    assert (s.gaps, s.late, s.restarts) == (0, 0, 1)


@st.composite
def _stream_with_duplicates(draw):
    """(seqs as sent, seqs as received with duplicates, number of duplicates): what Zenoh may deliver twice."""
    sent = sorted(draw(st.sets(st.integers(0, 300), max_size=60)))
    received = list(sent)
    dups = 0
    for seq in draw(st.lists(st.sampled_from(sent), max_size=10)) if sent else []:
        at = received.index(seq) + 1 + draw(st.integers(0, 3))  # shortly after the original
        received.insert(min(at, len(received)), seq)
        dups += 1
    return sent, received, dups


@settings(max_examples=300, deadline=None)
@given(_stream_with_duplicates())
def test_a_duplicate_is_neither_a_restart_nor_a_gap(case):
    # Regression: a message delivered twice (Zenoh does in some topologies, e.g. zenoh#409) counted as a
    # restart, and the numbering restarted from it, so the messages after it made false gaps.
    sent, received, dups = case
    t_ns = {seq: 10**9 + 7 * seq for seq in sent}
    plain, doubled = _Stream(), _Stream()
    for seq in sent:
        plain.add(seq, t_ns[seq])
    for seq in received:
        doubled.add(seq, t_ns[seq])
    plain.flush()
    doubled.flush()
    assert (doubled.gaps, doubled.late, doubled.restarts, doubled.duplicates) == (plain.gaps, 0, 0, dups)
    # A restarted publisher's messages carry other t_ns: still a restart.
    if sent:
        doubled.add(sent[0], t_ns[sent[0]] + 1)
        assert doubled.restarts == 1


def test_echo_counts_a_message_delivered_twice_as_a_duplicate(outlet, endpoint, device):
    proc = _echo(endpoint, device, "--count", "20", "--duration", "60", "--json", "--no-status")
    try:
        assert wait_for(lambda: outlet.wants_points(None) or proc.poll() is not None, 30)
        seq = 0
        deadline = time.monotonic() + 30
        while proc.poll() is None and time.monotonic() < deadline:
            seq += 1
            msg = make_message(seq, n=5)
            outlet.put_points(msg)
            outlet.put_points(msg)  # the same message again, as a duplicating route would deliver it
            time.sleep(0.02)
        out, err = proc.communicate(timeout=30)
    finally:
        proc.kill()
    assert proc.returncode == 0, err
    seqs = [json.loads(line)["seq"] for line in out.splitlines() if '"seq"' in line]
    dups = len(seqs) - len(set(seqs))
    gaps = max(seqs) - min(seqs) + 1 - len(set(seqs))  # puts are lossy (DROP): count what really is missing
    assert len(seqs) == 20 and dups >= 1
    assert f"{gaps} gap(s) in seq; 0 late (out of order); 0 restart(s) (seq went back); {dups} duplicate(s)" in err, \
        err


def test_echo_counts_band_gaps_over_the_frames_of_all_bands(outlet, endpoint, device):
    # Regression: the per-band keys carry the camera's frame number, one counter for every band
    # (red 0, green 1, blue 2, red 3, ...), and echo counted each band key on its own: two false
    # gaps per band message. Here frame 10 is never published (a mixed frame the daemon rejected)
    # and frames 15 and 16 are put out of order (two workers finishing in the other order).
    frames = [f for f in range(10**5) if f != 10]
    frames[14], frames[15] = frames[15], frames[14]
    order = ("red", "green", "blue")
    proc = _echo(endpoint, device, "--count", "40", "--duration", "60", "--json", "--no-status")
    try:
        assert wait_for(lambda: all(outlet.wants_points(b) for b in order) or proc.poll() is not None, 30)
        i, fused = 0, 0
        deadline = time.monotonic() + 30
        while proc.poll() is None and time.monotonic() < deadline:
            frame = frames[i]
            i += 1
            band = order[frame % 3]
            outlet.put_points(make_message(frame, n=5, band=band), band)
            if band == "blue":  # a cycle done: one fused message, numbered from 1
                fused += 1
                outlet.put_points(make_message(fused, n=5))
            time.sleep(0.01)
        out, err = proc.communicate(timeout=30)
    finally:
        proc.kill()
    assert proc.returncode == 0, err
    points = [json.loads(line) for line in out.splitlines() if '"seq"' in line]
    band_seqs = sorted(r["seq"] for r in points if r["band"] != "fused")
    fused_seqs = [r["seq"] for r in points if r["band"] == "fused"]
    assert len(points) == 40 and 10 < band_seqs[-1] and 16 in band_seqs
    # What echo should count, from what it received: the numbers missing between the first and
    # the last of each stream (normally just frame 10; more only if a put was dropped).
    expected = (band_seqs[-1] - band_seqs[0] + 1 - len(band_seqs)) + (fused_seqs[-1] - fused_seqs[0] + 1
                                                                      - len(fused_seqs))
    assert expected >= 1
    assert f"{expected} gap(s) in seq; 1 late (out of order); 0 restart(s)" in err, err
    assert "on 4 key(s)" in err


def _snapshot_cli(endpoint: str, device: str, out: Path, *args: str) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(REPO / "daemon") + os.pathsep + os.environ.get("PYTHONPATH", "")}
    return subprocess.Popen([sys.executable, "-m", "prismdepth", "snapshot", "--out", str(out), "--connect",
                             endpoint, "--no-multicast-scouting", "--device", device, "--timeout", "30", *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)


def test_snapshot_draws_points_coloured_by_depth(outlet, endpoint, device, tmp_path):
    # near points in a block at the top left, far ones at the bottom right of the left half
    g = np.arange(20, 120, 6, dtype=float)
    uu, vv = np.meshgrid(g, g)
    u = np.concatenate([uu.ravel(), uu.ravel() + 250])
    v = np.concatenate([vv.ravel(), vv.ravel() + 450])
    z = np.concatenate([np.full(uu.size, 620.0), np.full(uu.size, 1180.0)])
    n = u.size
    msg = PointsMessage(seq=77, t_ns=time.monotonic_ns(), band=None, u=u, v=v, x_mm=np.zeros(n), y_mm=np.zeros(n),
                        z_mm=z, n_bands=np.full(n, 3), sigma_mm=np.ones(n))
    out = tmp_path / "depth.png"
    proc = _snapshot_cli(endpoint, device, out)
    try:
        assert wait_for(lambda: outlet.wants_points(None) or proc.poll() is not None, 30)
        deadline = time.monotonic() + 30
        while proc.poll() is None and time.monotonic() < deadline:
            outlet.put_points(msg)
            time.sleep(0.02)
        stdout, err = proc.communicate(timeout=30)
    finally:
        proc.kill()
    assert proc.returncode == 0, err
    assert f"points of seq 77 from prismdepth/{device}/points (frame 820x616, z 600..1200 mm)" in stdout
    img = cv2.imread(str(out))
    assert img.shape[0] == 616 and img.shape[1] > 410  # the left half (410 px) and the legend
    near, far = img[20:114, 20:114].reshape(-1, 3), img[470:564, 270:364].reshape(-1, 3)
    lit = lambda px: px[px.max(axis=1) > 80]  # noqa: E731 (the drawn dots, not the dark canvas)
    assert len(lit(near)) > 200 and len(lit(far)) > 200
    b, _, r = lit(near).mean(axis=0)
    assert r > b + 60  # near is red
    b, _, r = lit(far).mean(axis=0)
    assert b > r + 60  # far is blue
    assert img[300, 200].max() < 40  # no point there: the dark canvas
    legend = img[100:500, 410:].reshape(-1, 3)
    assert len(np.unique(legend, axis=0)) > 50  # a colour bar


def snapshot_while_publishing(outlet, settings, path, device, n_points, **kw):
    """``snapshot(...)``'s result dict (or ``{"error": ZenohError}``), run while ``outlet`` publishes points."""
    result: dict = {}

    def run():
        try:
            result.update(snapshot(settings, path, device=device, timeout_s=30, **kw))
        except ZenohError as exc:
            result["error"] = exc

    t = threading.Thread(target=run)
    t.start()
    assert wait_for(lambda: outlet.wants_points(None), 30)
    while t.is_alive():
        outlet.put_points(make_message(n_points))
        t.join(0.02)
    return result


def test_snapshot_needs_a_frame_size(endpoint, device, tmp_path):
    s = daemon_settings(endpoint, device)
    with Outlet(open_session(s), s, info=lambda: {"version": "test"}) as o:  # info without tables
        result = snapshot_while_publishing(o, client_settings(endpoint), tmp_path / "x.png", device, n_points=3)
    assert "pass --size WIDTHxHEIGHT" in str(result["error"])
    assert f"prismdepth/{device}/info" in str(result["error"])
    assert not (tmp_path / "x.png").exists()


def test_snapshot_finds_the_info_of_a_device_named_like_a_suffix(endpoint, device, tmp_path):
    # The device's keys sit one chunk deeper than the subscriber's prefix, and the chunk holds "points":
    # snapshot must ask robot/<device>/points-rig/info for the frame size, not robot/<device>/info.
    s = ZenohSettings(mode="peer", listen=[endpoint], prefix=f"robot/{device}", device="points-rig",
                      multicast_scouting=False)
    with Outlet(open_session(s), s, info=lambda: INFO) as o:
        mine = ZenohSettings(mode="peer", connect=[endpoint], prefix="robot", multicast_scouting=False)
        result = snapshot_while_publishing(o, mine, tmp_path / "x.png", "**", n_points=5)
    assert result.get("device") == f"{device}/points-rig" and result.get("frame") == (820, 616), result
    assert (tmp_path / "x.png").is_file()


def test_snapshot_with_a_size_still_takes_the_colour_scale_from_the_tables(outlet, endpoint, device, tmp_path):
    # Regression: with --size, snapshot did not ask the info at all, so the colour scale fell back to the
    # points' own range instead of the tables' calibrated distances (README: --z-range, else the tables').
    result = snapshot_while_publishing(outlet, client_settings(endpoint), tmp_path / "x.png", device, n_points=5,
                                       size=(640, 480))
    assert result.get("frame") == (640, 480) and result.get("z_range_mm") == (600.0, 1200.0), result
    # Both given: nothing to ask.
    result = snapshot_while_publishing(outlet, client_settings(endpoint), tmp_path / "y.png", device, n_points=5,
                                       size=(640, 480), z_range_mm=(700.0, 800.0))
    assert result.get("z_range_mm") == (700.0, 800.0) and outlet.info_queries == 1, result


def test_snapshot_times_out_clearly(endpoint, tmp_path):
    with pytest.raises(ZenohError, match=r"no points message on prismdepth/nobody/points within 0.2 s"):
        snapshot(ZenohSettings(mode="peer", listen=[endpoint], multicast_scouting=False), tmp_path / "x.png",
                 device="nobody", timeout_s=0.2)


def test_config_file_and_its_errors(tmp_path, endpoint, device):
    good = tmp_path / "zenoh.json5"
    good.write_text('{ mode: "peer", listen: { endpoints: ["%s"] }, scouting: { multicast: { enabled: false } } }'
                    % endpoint)
    s = ZenohSettings(config_file=good, device=device)
    with Outlet(open_session(s), s) as o:
        peer = open_session(client_settings(endpoint))  # reaches the endpoint the file named
        try:
            peer.declare_subscriber(o.keys.points(), lambda s: None)
            assert wait_for(lambda: o.wants_points(None))
        finally:
            peer.close()

    with pytest.raises(ZenohError, match=r"missing.json5: no such Zenoh config file; expected a standard"):
        open_session(ZenohSettings(config_file=tmp_path / "missing.json5"))
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: 'peer', listen: }")
    with pytest.raises(ZenohError,
                       match=r"bad.json5: not a valid Zenoh config: line 1, column 25: expected array") as e:
        open_session(ZenohSettings(config_file=bad))
    assert ".rs:" not in str(e.value)  # the Rust source location is noise to a user
    bad.write_text("{ mode: 'pear' }")
    with pytest.raises(ZenohError, match=r"not a valid Zenoh config: .*unknown variant `pear`"):
        open_session(ZenohSettings(config_file=bad))


def test_a_zenoh_config_file_sets_mode_and_scouting_unless_the_daemon_config_does(tmp_path):
    # Regression: [zenoh] mode ("peer") and multicast_scouting (true) were always passed as overrides, so
    # a file's mode "client" and scouting.multicast.enabled false came out as peer with multicast on.
    from prismdepth.runtime.config import parse_config
    from prismdepth.runtime.wiring import zenoh_settings

    f = tmp_path / "zenoh.json5"
    f.write_text('{ mode: "client", scouting: { multicast: { enabled: false } } }')

    def effective(**zenoh_keys):
        conf = zenoh_config(zenoh_settings(parse_config({"zenoh": {"config_file": str(f), **zenoh_keys}})))
        return json.loads(conf.get_json("mode")), json.loads(conf.get_json("scouting/multicast/enabled"))

    assert effective() == ("client", False)
    assert effective(mode="peer", multicast_scouting=True) == ("peer", True)  # given keys still override
    assert effective(mode="router") == ("router", False)
    # No file: nothing set, Zenoh's defaults (null = peer mode, multicast on).
    conf = zenoh_config(zenoh_settings(parse_config({})))
    assert (conf.get_json("mode"), conf.get_json("scouting/multicast/enabled")) == ("null", "null")


def test_an_outlet_that_cannot_be_built_closes_the_session_it_was_given(endpoint):
    # Regression: a bad prefix or device name raised before the declarations' try, and the session the
    # outlet owns was left open.
    session = open_session(ZenohSettings(listen=[endpoint], multicast_scouting=False))
    try:
        with pytest.raises(ZenohError, match=r"zenoh prefix 'a//b': expected one or more non-empty key chunks"):
            Outlet(session, ZenohSettings(prefix="a//b", device="cam"))
        assert session.is_closed()
    finally:
        session.close()


def test_bad_endpoints_and_names(endpoint):
    with pytest.raises(ZenohError, match=r"--connect 'nonsense': expected a Zenoh endpoint <protocol>/<address>"):
        open_session(ZenohSettings(connect=["nonsense"], multicast_scouting=False))
    with pytest.raises(ZenohError, match=r"could not open a Zenoh session \(connect foo/bar\): Unicast not "
                                         r"supported for foo protocol; check the endpoints"):
        open_session(ZenohSettings(connect=["foo/bar"], multicast_scouting=False))
    with pytest.raises(ZenohError, match=r"zenoh mode: expected one of peer, client, router, found 'pear'"):
        open_session(ZenohSettings(mode="pear"))
    first = open_session(ZenohSettings(listen=[endpoint], multicast_scouting=False))
    try:
        with pytest.raises(ZenohError, match=rf"\(listen {endpoint}\): Can not create a new TCP listener.*in use"):
            open_session(ZenohSettings(listen=[endpoint], multicast_scouting=False))
    finally:
        first.close()
    with pytest.raises(ZenohError, match=r"device name 'cam\*1': a wildcard must be a whole chunk"):
        Keys("prismdepth", "cam*1")
    with pytest.raises(ZenohError, match=r"zenoh prefix 'a//b': expected one or more non-empty key chunks"):
        Keys("a//b", "cam")
    assert Keys("robot1/prismdepth", "*").all_points == "robot1/prismdepth/*/points/**"


@pytest.mark.parametrize("device,hint", [("**/*", "'*/**' rather than '**/*'"), ("a/**/**", "'**' rather than")])
def test_a_device_pattern_zenoh_would_refuse_is_a_clear_error(device, hint, endpoint, capsys):
    # Regression: Keys accepted wildcards that are not in Zenoh's canonical form, and echo stopped with
    # zenoh's traceback ("zenoh.ZError: Invalid Key Expr ...") when it declared its subscriber.
    with pytest.raises(ZenohError, match=rf"device name '{re.escape(device)}': Zenoh refuses the key expression"):
        Keys("prismdepth", device)
    assert main(["echo", "--listen", endpoint, "--no-multicast-scouting", "--device", device, "--duration", "5"]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"prismdepth echo: error: device name '{device}'") and hint in err, err
    assert "Traceback" not in err and ".rs:" not in err
    for fine in ("*", "**", "*/**", "lab/*"):
        Keys("prismdepth", fine)


def test_device_of_takes_the_suffix_whole_chunks_from_the_end():
    # Regression: device_of cut the key at the first "/status" (etc.) it found, so a device whose
    # name holds a suffix's text came back truncated ("cam/statusboard" -> "cam"), and snapshot then
    # asked the wrong device's info for the frame size.
    keys = Keys("prismdepth", "*")
    for device in ("cam", "points", "lab/robot-1", "cam/statusboard", "lab/points-rig", "x/points"):
        k = Keys("prismdepth", device)
        for key in (k.points(), k.points("green"), k.status, k.info, k.alive, k.nearest):
            assert keys.device_of(key) == device, key
    deep = Keys("robot1/prismdepth", "**")
    assert deep.device_of("robot1/prismdepth/lab/points-rig/points/blue") == "lab/points-rig"
    for foreign in ("other/cam/points", "prismdepth/points", "prismdepth/cam/pointsx", "prismdepth/points/red",
                    "prismdepth/cam/points/violet"):
        with pytest.raises(ValueError, match=r"expected prismdepth/<device>/<suffix>"):
            keys.device_of(foreign)


def test_cli_reports_zenoh_errors_in_one_line(capsys, tmp_path):
    assert main(["echo", "--connect", "nonsense", "--count", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("prismdepth echo: error: --connect 'nonsense': expected a Zenoh endpoint")
    assert "\n" not in err
    assert main(["snapshot", "--out", str(tmp_path / "x.png"), "--z-range", "9:1", "--no-multicast-scouting"]) == 2
    assert "--z-range: expected MIN:MAX in mm with MIN < MAX" in capsys.readouterr().err
