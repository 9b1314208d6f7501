"""prismdepth.runtime.sdnotify against real AF_UNIX datagram sockets (nobodd's tests/test_systemd.py does the same)."""

from __future__ import annotations

import logging
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
import uuid

import pytest

from prismdepth.errors import NotifyError
from prismdepth.runtime.sdnotify import Notifier

# sockaddr_un holds 108 bytes; pytest's tmp_path (it carries the test's name)
# can be longer than that, so the sockets live in a short temp dir instead.


@pytest.fixture()
def path_socket():
    """A bound datagram socket in a fresh directory: (its path, the socket)."""
    with tempfile.TemporaryDirectory(prefix="sdn") as tmp:
        address = os.path.join(tmp, "notify")
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
        sock.bind(address)
        sock.settimeout(5.0)  # a missing message fails the test instead of hanging it
        yield address, sock
        sock.close()


@pytest.fixture()
def abstract_socket():
    """A bound abstract-namespace datagram socket: ('@name', the socket)."""
    name = f"prismdepth-test-{os.getpid()}-{uuid.uuid4().hex}"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
    sock.bind("\0" + name)
    sock.settimeout(5.0)
    yield "@" + name, sock
    sock.close()


@pytest.fixture(params=["path", "abstract"])
def any_socket(request, path_socket, abstract_socket):
    return path_socket if request.param == "path" else abstract_socket


def recv(sock: socket.socket) -> bytes:
    return sock.recv(4096)


def test_each_message_arrives_with_the_exact_bytes(any_socket):
    address, sock = any_socket
    notifier = Notifier.from_environment({"NOTIFY_SOCKET": address})
    assert notifier.enabled
    assert notifier.status("mapping tables") is True
    assert recv(sock) == b"STATUS=mapping tables"
    assert notifier.ready() is True
    assert recv(sock) == b"READY=1"
    notifier.ready("streaming 1640x1232")
    assert recv(sock) == b"READY=1\nSTATUS=streaming 1640x1232"
    notifier.watchdog()
    assert recv(sock) == b"WATCHDOG=1"
    notifier.stopping()
    assert recv(sock) == b"STOPPING=1"
    notifier.stopping("SIGTERM")
    assert recv(sock) == b"STOPPING=1\nSTATUS=SIGTERM"
    notifier.extend_timeout(2.5)
    assert recv(sock) == b"EXTEND_TIMEOUT_USEC=2500000"
    notifier.notify("MAINPID=1234\nSTATUS=raw")
    assert recv(sock) == b"MAINPID=1234\nSTATUS=raw"
    notifier.close()


def test_reloading_carries_the_monotonic_clock_in_microseconds(path_socket):
    address, sock = path_socket
    notifier = Notifier(address)
    before_usec = time.clock_gettime_ns(time.CLOCK_MONOTONIC) // 1000
    notifier.reloading("reloading /etc/prismdepth/prismdepth.toml")
    after_usec = time.clock_gettime_ns(time.CLOCK_MONOTONIC) // 1000
    lines = recv(sock).split(b"\n")
    assert lines[0] == b"RELOADING=1"
    key, _, value = lines[1].partition(b"=")
    assert key == b"MONOTONIC_USEC"
    assert value.isdigit() and before_usec <= int(value) <= after_usec
    assert lines[2:] == [b"STATUS=reloading /etc/prismdepth/prismdepth.toml"]
    notifier.reloading()
    assert recv(sock).split(b"\n")[0] == b"RELOADING=1"


def test_status_is_one_line_of_utf8(path_socket):
    # An exception text with a newline must not become a second assignment
    # ("READY=1" smuggled in through a status message).
    address, sock = path_socket
    notifier = Notifier(address)
    notifier.status("tables: bad hash\nREADY=1")
    assert recv(sock) == b"STATUS=tables: bad hash READY=1"
    notifier.ready("z \u2248 900 mm")
    assert recv(sock) == "READY=1\nSTATUS=z \u2248 900 mm".encode()


def test_no_notify_socket_is_a_noop():
    for environ in ({}, {"NOTIFY_SOCKET": ""}, {"WATCHDOG_USEC": "4000000"}):
        notifier = Notifier.from_environment(environ, pid=4242)
        assert not notifier.enabled
        assert notifier.ready("x") is False
        assert notifier.watchdog() is False
        assert notifier.reloading() is False
        assert notifier.stopping() is False
        notifier.close()
    assert Notifier().enabled is False


def test_reads_os_environ_by_default_and_leaves_it_alone(monkeypatch, path_socket):
    address, sock = path_socket
    monkeypatch.setenv("NOTIFY_SOCKET", address)
    monkeypatch.setenv("WATCHDOG_USEC", "10000000")
    monkeypatch.setenv("WATCHDOG_PID", str(os.getpid()))
    notifier = Notifier.from_environment()
    assert notifier.watchdog_interval_s == 5.0
    notifier.ready()
    assert recv(sock) == b"READY=1"
    assert os.environ["NOTIFY_SOCKET"] == address
    assert os.environ["WATCHDOG_USEC"] == "10000000"


def test_watchdog_interval_is_half_of_watchdog_usec():
    assert Notifier.from_environment({"WATCHDOG_USEC": "10000000"}).watchdog_interval_s == 5.0
    env = {"WATCHDOG_USEC": "3000000", "WATCHDOG_PID": "4242"}
    assert Notifier.from_environment(env, pid=4242).watchdog_interval_s == 1.5
    assert Notifier.from_environment({}).watchdog_interval_s is None


def test_watchdog_pid_of_another_process_means_no_watchdog():
    # The variables were inherited from a watched parent: pinging would be
    # pointless (systemd only listens to WATCHDOG_PID) and so is the interval.
    env = {"WATCHDOG_USEC": "10000000", "WATCHDOG_PID": "4242"}
    assert Notifier.from_environment(env, pid=4243).watchdog_interval_s is None
    env_default_pid = {"WATCHDOG_USEC": "10000000", "WATCHDOG_PID": str(os.getpid() + 1)}
    assert Notifier.from_environment(env_default_pid).watchdog_interval_s is None


def test_malformed_environment_is_a_clear_error():
    with pytest.raises(NotifyError, match=r"absolute path or '@name'.*got 'notify\.sock'.*unset NOTIFY_SOCKET"):
        Notifier.from_environment({"NOTIFY_SOCKET": "notify.sock"})
    with pytest.raises(NotifyError, match=r"got '@'") as info:
        Notifier.from_environment({"NOTIFY_SOCKET": "@"})
    assert info.value.address == "@"
    with pytest.raises(NotifyError, match=r"WATCHDOG_USEC must be a positive integer, got '5s'"):
        Notifier.from_environment({"WATCHDOG_USEC": "5s"})
    with pytest.raises(NotifyError, match=r"WATCHDOG_USEC must be a positive integer, got '0'"):
        Notifier.from_environment({"WATCHDOG_USEC": "0"})
    with pytest.raises(NotifyError, match=r"WATCHDOG_PID must be a positive integer, got 'me'"):
        Notifier.from_environment({"WATCHDOG_USEC": "1000000", "WATCHDOG_PID": "me"})
    with pytest.raises(NotifyError, match=r"watchdog_usec must be a positive"):
        Notifier(None, watchdog_usec=-1)
    with pytest.raises(ValueError, match=r"positive number of seconds, got 0"):
        Notifier(None).extend_timeout(0)
    # The error classes refine the builtins, for callers that only know those.
    assert issubclass(NotifyError, OSError)


def test_first_send_to_a_missing_socket_raises(tmp_path):
    address = str(tmp_path / "gone")
    notifier = Notifier(address)
    with pytest.raises(NotifyError, match=r"cannot send to NOTIFY_SOCKET=.*gone.*ENOENT.*Type=notify") as info:
        notifier.ready()
    assert info.value.address == address
    assert isinstance(info.value.__cause__, FileNotFoundError)


def test_vanished_socket_after_a_success_is_logged_once(path_socket, caplog):
    address, sock = path_socket
    notifier = Notifier(address)
    assert notifier.ready() is True
    assert recv(sock) == b"READY=1"
    sock.close()
    os.unlink(address)  # as if systemd's socket went away
    with caplog.at_level(logging.WARNING, logger="prismdepth.runtime.sdnotify"):
        results = [notifier.watchdog() for _ in range(5)]
        results.append(notifier.stopping())
    assert results == [False] * 6
    warnings = [r for r in caplog.records if r.name == "prismdepth.runtime.sdnotify"]
    assert len(warnings) == 1
    assert "cannot send to" in warnings[0].getMessage() and address in warnings[0].getMessage()


def test_socket_replaced_by_a_new_one_is_reached(path_socket):
    # sendto() per message (no connect()): a socket file systemd re-creates at
    # the same path, as after `systemctl daemon-reexec`, is reached again.
    address, sock = path_socket
    notifier = Notifier(address)
    notifier.ready()
    assert recv(sock) == b"READY=1"
    sock.close()
    os.unlink(address)
    again = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
    again.bind(address)
    again.settimeout(5.0)
    try:
        assert notifier.watchdog() is True
        assert recv(again) == b"WATCHDOG=1"
    finally:
        again.close()


def test_close_makes_later_sends_noops(path_socket):
    address, sock = path_socket
    with Notifier(address) as notifier:
        notifier.ready()
    assert recv(sock) == b"READY=1"
    assert not notifier.enabled
    assert notifier.watchdog() is False
    notifier.close()  # twice is fine


def test_threads_sending_at_once_deliver_every_message_whole(path_socket):
    address, sock = path_socket
    # 800 messages against a queue of ~10: on a loaded machine the reader may fall behind for longer
    # than the default 0.25 s of retrying, and this test is about whole datagrams, not about drops.
    notifier = Notifier(address, retry_s=60.0)
    n_threads, n_each = 4, 200
    received: list[bytes] = []

    def drain():
        for _ in range(n_threads * n_each):
            received.append(sock.recv(4096))

    reader = threading.Thread(target=drain)
    reader.start()

    def send(k: int):
        for i in range(n_each):
            assert notifier.status(f"thread {k} message {i}") is True

    senders = [threading.Thread(target=send, args=(k,)) for k in range(n_threads)]
    for t in senders:
        t.start()
    for t in senders:
        t.join()
    reader.join(timeout=30)
    assert not reader.is_alive()
    expected = {f"STATUS=thread {k} message {i}".encode() for k in range(n_threads) for i in range(n_each)}
    assert len(received) == n_threads * n_each
    assert set(received) == expected


def test_a_child_process_notifies_through_its_environment(path_socket):
    # The daemon's own path: a fresh interpreter reads os.environ and its own pid.
    address, sock = path_socket
    code = (
        "import os\n"
        "from prismdepth.runtime.sdnotify import Notifier\n"
        "n = Notifier.from_environment()\n"
        "n.ready(f'pid {os.getpid()}')\n"
        "print(n.watchdog_interval_s)\n"
    )
    env = dict(os.environ, NOTIFY_SOCKET=address, WATCHDOG_USEC="8000000")
    env.pop("WATCHDOG_PID", None)
    proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "4.0"
    message = recv(sock)
    assert message.startswith(b"READY=1\nSTATUS=pid ")
    assert int(message.rsplit(b" ", 1)[1]) > 0


def test_watchdog_never_blocks_on_a_full_queue(path_socket):
    # systemd not reading (PID 1 busy): a ping from the capture thread is
    # dropped instead of stalling capture; once there is room again it goes through.
    address, sock = path_socket
    notifier = Notifier(address)
    results: list[bool] = []
    pinger = threading.Thread(target=lambda: results.extend(notifier.watchdog() for _ in range(2000)))
    pinger.start()
    pinger.join(timeout=30)
    assert not pinger.is_alive(), "watchdog() blocked on a full queue"
    assert results[0] is True and False in results
    queued = results.count(True)
    sock.setblocking(False)
    drained = 0
    while True:
        try:
            assert sock.recv(4096) == b"WATCHDOG=1"
        except BlockingIOError:
            break
        drained += 1
    assert drained == queued
    sock.setblocking(True)
    assert notifier.watchdog() is True
    assert recv(sock) == b"WATCHDOG=1"


def _fill(notifier: Notifier) -> int:
    """Pings until systemd's (here: the test's) queue is full; how many it took."""
    queued = 0
    while notifier.watchdog():
        queued += 1
        assert queued < 100_000, "the queue never filled"
    return queued


def test_a_full_queue_never_blocks_a_message_and_is_logged_once(path_socket, caplog):
    # Regression: READY=1, STATUS=, STOPPING=1 waited in sendto() for as long as nobody read the socket
    # (libsystemd's behaviour): a test's daemon whose notify socket was not read hung in STOPPING=1 for
    # the whole pytest timeout. Now they are retried briefly (retry_s), then dropped.
    address, sock = path_socket
    notifier = Notifier(address, retry_s=0.05)
    _fill(notifier)
    with caplog.at_level(logging.WARNING, logger="prismdepth.runtime.sdnotify"):
        done: list[bool] = []
        sender = threading.Thread(target=lambda: done.extend([notifier.status("busy"), notifier.ready(),
                                                              notifier.stopping(), notifier.watchdog()]))
        sender.start()
        sender.join(timeout=30)  # a generous bound: each waits 0.05 s
        assert not sender.is_alive(), "a send blocked on a full queue"
    assert done == [False, False, False, False]
    assert notifier.dropped == 1 + 4  # the ping that found the queue full, then these
    # Once for pings, once for the rest (a lost READY=1 must show even after pings were lost).
    warnings = [r.getMessage() for r in caplog.records if r.name == "prismdepth.runtime.sdnotify"]
    assert len(warnings) == 2, warnings
    assert "is full; dropped WATCHDOG=1 after retrying for 0.00 s" in warnings[0]
    assert "is full; dropped STATUS=busy after retrying for 0.05 s" in warnings[1]
    # The socket is fine: once there is room, messages go through again.
    sock.setblocking(False)
    with pytest.raises(BlockingIOError):
        while True:
            sock.recv(4096)
    sock.setblocking(True)
    assert notifier.ready() is True and recv(sock) == b"READY=1"


def test_a_message_waits_for_room_for_at_most_retry_s(path_socket):
    # What READY=1 and STOPPING=1 get that a ping does not: a reader that catches up within retry_s
    # gets them. (No sleeping: whether the sender starts retrying before or after the reader has
    # made room, READY=1 must arrive, after every ping queued before it.)
    address, sock = path_socket
    notifier = Notifier(address, retry_s=60.0)
    queued = _fill(notifier)
    sent: list[bool] = []
    sender = threading.Thread(target=lambda: sent.append(notifier.ready("caught up")))
    sender.start()
    received = [recv(sock) for _ in range(queued + 1)]
    sender.join(timeout=30)
    assert not sender.is_alive() and sent == [True]
    assert received == [b"WATCHDOG=1"] * queued + [b"READY=1\nSTATUS=caught up"]
    assert notifier.dropped == 1  # only the ping that found the queue full


def test_retry_s_must_be_a_duration():
    with pytest.raises(ValueError, match=r"retry_s must be a number of seconds >= 0, got -1"):
        Notifier(None, retry_s=-1)
