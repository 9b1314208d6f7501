"""A small, dependency-free client of systemd's ``sd_notify`` protocol.

The service manager passes the path of a datagram socket in ``NOTIFY_SOCKET``
(a filesystem path, or ``@name`` for Linux's abstract namespace); the service
sends newline-separated ``KEY=VALUE`` assignments to it, one datagram per
message (``sd_notify(3)``). Outside systemd ``NOTIFY_SOCKET`` is absent and
every method of the :class:`Notifier` does nothing, so the daemon runs the same
from a shell, a test or the unit. The shape follows nobodd's ``systemd.py``.

The daemon uses one notifier for its whole life::

    notifier = Notifier.from_environment()
    notifier.status("mapping tables")
    ...                                   # tables mapped, camera streaming, Zenoh open
    notifier.ready("streaming")
    while running:
        ...                               # one frame captured (and published)
        notifier.watchdog()
    notifier.stopping()

``watchdog_interval_s`` is how often the daemon must ping at the least (half of
the unit's ``WatchdogSec=``, as ``sd_watchdog_enabled(3)`` recommends), or
``None`` when the watchdog is off.

No send ever blocks for long. systemd's queue for the socket holds only a few
datagrams (``net.unix.max_dgram_qlen``, 10 by default): libsystemd's
``sd_notify`` waits while it is full, which would hang the daemon's main thread
for as long as PID 1 (or a test's socket nobody reads) does not read. Here a
ping that finds the queue full is dropped (the next one follows within a
second), and any other message is retried for at most ``retry_s`` (0.25 s)
before it is dropped too; the first drop of a ping and the first of another
message are logged, later ones only counted (:attr:`Notifier.dropped`).
"""

from __future__ import annotations

import errno
import logging
import os
import socket
import threading
import time
from collections.abc import Mapping

from ..errors import NotifyError

__all__ = ["Notifier", "NotifyError"]

_log = logging.getLogger(__name__)


def _one_line(text: str) -> str:
    # A newline would start a new assignment: a status message taken from an
    # exception text could otherwise smuggle in e.g. "READY=1".
    return " ".join(str(text).splitlines())


class Notifier:
    """Sends ``sd_notify`` messages to one socket; a no-op when *address* is ``None``.

    Parameters
    ----------
    address : str or None
        ``NOTIFY_SOCKET`` as systemd sets it: an absolute path, or ``@name``
        for an abstract socket. ``None`` makes a notifier that sends nothing.
    watchdog_usec : int or None
        The unit's watchdog timeout in µs (``WATCHDOG_USEC``), or ``None``
        when the watchdog is off.

    retry_s : float
        How long a message other than a watchdog ping is retried while
        systemd's queue is full before it is dropped, in s. Bounded so that a
        stop still ends within its 2 s; raise it only where every message must
        arrive (a test sending thousands at once).

    Notes
    -----
    Thread-safe: one lock serialises the sends (never held while waiting to
    retry), so the frame loop can ping the watchdog while the main thread
    reports status. Every send is non-blocking: see the module docstring for
    what happens when systemd's queue is full. Failures: if the very first
    message cannot be sent, :class:`NotifyError` is raised (the unit is
    misconfigured and systemd would otherwise kill the service at
    ``TimeoutStartSec`` with no hint why). Once one message got through, a
    failed send is logged once and ignored: the socket can vanish while systemd
    re-executes itself, and a depth sensor should not stop over that.
    """

    def __init__(self, address: str | None = None, *, watchdog_usec: int | None = None,
                 retry_s: float = 0.25):
        self._address_text = address
        self._address: str | bytes | None = None
        self._sock: socket.socket | None = None
        self._lock = threading.Lock()
        self._sent_ok = False
        self._warned = False
        self._warned_full: set[bool] = set()  # for a ping (True), for any other message (False): logged once each
        #: messages dropped because systemd's queue stayed full (watchdog pings included)
        self.dropped = 0
        if watchdog_usec is not None and watchdog_usec <= 0:
            raise NotifyError(
                f"watchdog_usec must be a positive number of microseconds, got {watchdog_usec}; "
                "pass None when the watchdog is off"
            )
        if not retry_s >= 0:
            raise ValueError(f"retry_s must be a number of seconds >= 0, got {retry_s}")
        self.retry_s = float(retry_s)
        self._watchdog_usec = watchdog_usec
        if address is None:
            return
        if address.startswith("@") and len(address) > 1:
            # Abstract namespace: the kernel name starts with a NUL byte.
            self._address = "\0" + address[1:]
        elif address.startswith("/"):
            self._address = address
        else:
            raise NotifyError(
                f"NOTIFY_SOCKET must be an absolute path or '@name' (an abstract socket), "
                f"got {address!r}; unset NOTIFY_SOCKET to run outside systemd "
                "(vsock: addresses of systemd >= 254 are not supported)",
                address=address,
            )
        # One unconnected socket, sendto() per message: a connected datagram
        # socket would stay tied to a socket file systemd has since replaced.
        # Non-blocking, so that no send can wait on a full queue (see notify()).
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
        self._sock.setblocking(False)

    @classmethod
    def from_environment(
        cls, environ: Mapping[str, str] | None = None, *, pid: int | None = None
    ) -> Notifier:
        """The notifier that ``NOTIFY_SOCKET``, ``WATCHDOG_USEC`` and ``WATCHDOG_PID`` describe.

        Parameters
        ----------
        environ : mapping, optional
            The environment to read; ``os.environ`` by default. It is not modified.
        pid : int, optional
            This process's id, compared with ``WATCHDOG_PID``; ``os.getpid()``
            by default.

        Returns
        -------
        Notifier
            A no-op notifier when ``NOTIFY_SOCKET`` is absent or empty. The
            watchdog counts as off when ``WATCHDOG_USEC`` is absent, or when
            ``WATCHDOG_PID`` names another process (the variables were
            inherited from a parent that systemd watches, not meant for us).

        Raises
        ------
        NotifyError
            ``NOTIFY_SOCKET`` is neither a path nor ``@name``, or
            ``WATCHDOG_USEC``/``WATCHDOG_PID`` is not a positive integer.
        """
        env = os.environ if environ is None else environ
        address = env.get("NOTIFY_SOCKET") or None
        watchdog_usec = None
        usec_text = env.get("WATCHDOG_USEC")
        if usec_text:
            watchdog_usec = _positive_int("WATCHDOG_USEC", usec_text)
            pid_text = env.get("WATCHDOG_PID")
            if pid_text:
                watchdog_pid = _positive_int("WATCHDOG_PID", pid_text)
                if watchdog_pid != (os.getpid() if pid is None else pid):
                    watchdog_usec = None
        return cls(address, watchdog_usec=watchdog_usec)

    # -- what the daemon calls -------------------------------------------------

    @property
    def enabled(self) -> bool:
        """True when there is a socket to notify (the process runs under systemd)."""
        return self._sock is not None

    @property
    def watchdog_interval_s(self) -> float | None:
        """Ping the watchdog at least this often (half of ``WatchdogSec=``), in s; None when off."""
        if self._watchdog_usec is None:
            return None
        return self._watchdog_usec / 2e6

    def ready(self, status: str | None = None) -> bool:
        """``READY=1``: start-up (or a reload) is complete; optionally a status line with it."""
        return self._send_fields("READY=1", status)

    def status(self, text: str) -> bool:
        """``STATUS=...``: one line that ``systemctl status prismdepth`` shows."""
        return self.notify(f"STATUS={_one_line(text)}")

    def watchdog(self) -> bool:
        """``WATCHDOG=1``: the pipeline is alive. Call from the frame loop, after each frame.

        Never waits: when systemd's queue is full the ping is dropped (False)
        and the next one, a frame later, goes through.
        """
        return self.notify("WATCHDOG=1", retry_s=0.0)

    def stopping(self, status: str | None = None) -> bool:
        """``STOPPING=1``: shutting down (on SIGTERM/SIGINT)."""
        return self._send_fields("STOPPING=1", status)

    def reloading(self, status: str | None = None) -> bool:
        """``RELOADING=1`` with ``MONOTONIC_USEC`` (on SIGHUP); send :meth:`ready` when done.

        systemd >= 253 needs ``MONOTONIC_USEC`` (CLOCK_MONOTONIC, µs) to tie
        the message to one reload under ``Type=notify-reload``; older ones and
        ``Type=notify`` ignore it, so it is always sent.
        """
        now_usec = time.clock_gettime_ns(time.CLOCK_MONOTONIC) // 1000
        return self._send_fields(f"RELOADING=1\nMONOTONIC_USEC={now_usec}", status)

    def extend_timeout(self, seconds: float) -> bool:
        """``EXTEND_TIMEOUT_USEC``: allow *seconds* more for the start (or stop) in progress.

        For a cold numba cache: the daemon may ask for more time before each
        long compile instead of the unit carrying a huge ``TimeoutStartSec``.
        """
        if not seconds > 0:
            raise ValueError(f"extend_timeout needs a positive number of seconds, got {seconds}")
        return self.notify(f"EXTEND_TIMEOUT_USEC={round(seconds * 1e6)}")

    # -- plumbing --------------------------------------------------------------

    def _send_fields(self, head: str, status: str | None) -> bool:
        if status is None:
            return self.notify(head)
        return self.notify(f"{head}\nSTATUS={_one_line(status)}")

    def notify(self, message: str, *, retry_s: float | None = None) -> bool:
        """Send *message* (newline-separated ``KEY=VALUE`` lines) as one datagram, without blocking.

        While systemd's receive queue is full the send is retried, with short
        sleeps, for at most *retry_s* seconds (``None``: :attr:`retry_s`; 0:
        not at all), then the message is dropped: libsystemd would wait for
        as long as the queue stays full, and a daemon whose main thread hangs
        in a status message cannot stop. (Waiting for the socket to become
        writable instead would not work: an unconnected datagram socket
        always polls writable, whatever the peer's queue holds.)

        Returns
        -------
        bool
            True if it was sent; False for a no-op notifier, after :meth:`close`,
            when the queue stayed full (counted in :attr:`dropped`, the first
            drop logged) or when a send failed after an earlier success (logged once).

        Raises
        ------
        NotifyError
            The first message to this socket could not be sent.
        """
        if self._sock is None:
            return False
        data = message.encode("utf-8")
        patience_s = self.retry_s if retry_s is None else retry_s
        deadline = time.monotonic() + patience_s
        pause_s = 0.001
        while True:
            with self._lock:
                if self._sock is None:  # closed by another thread meanwhile
                    return False
                try:
                    self._sock.sendto(data, self._address)
                except BlockingIOError:
                    pass  # the queue is full, the socket is fine: retried below, outside the lock
                except OSError as exc:
                    return self._failed(exc)
                else:
                    self._sent_ok = True
                    return True
            now = time.monotonic()
            if now >= deadline:
                return self._dropped(message, patience_s)
            time.sleep(min(pause_s, deadline - now))
            pause_s = min(2 * pause_s, 0.02)

    def _dropped(self, message: str, patience_s: float) -> bool:
        # Logged once for pings and once for the rest: a lost READY=1 must show in the log even after
        # pings were dropped, and neither may flood it while PID 1 is busy.
        kind = message == "WATCHDOG=1"
        with self._lock:
            self.dropped += 1
            first = kind not in self._warned_full
            self._warned_full.add(kind)
        if first:
            _log.warning(
                "sd_notify: the queue of %s is full; dropped %s after retrying for %.2f s (is "
                "systemd, or whatever else listens there, reading it?); further drops of %s are only "
                "counted (Notifier.dropped)",
                self._address_text,
                message.split("\n", 1)[0],
                patience_s,
                "watchdog pings" if kind else "other messages",
            )
        return False

    def _failed(self, exc: OSError) -> bool:
        """A send failed for another reason than a full queue (called with the lock held)."""
        if not self._sent_ok:
            raise NotifyError(
                f"cannot send to NOTIFY_SOCKET={self._address_text!r}: "
                f"{errno.errorcode.get(exc.errno or 0, exc.errno)} ({exc.strerror}); "
                "the socket systemd passed is not there; check that the unit is Type=notify "
                "and NotifyAccess=main, or unset NOTIFY_SOCKET to run outside systemd",
                address=self._address_text,
            ) from exc
        if not self._warned:
            self._warned = True
            _log.warning(
                "sd_notify: cannot send to %s any more (%s); carrying on without "
                "notifications, further failures are not logged",
                self._address_text,
                exc.strerror,
            )
        return False

    def close(self) -> None:
        """Close the socket; later messages are dropped silently."""
        with self._lock:
            if self._sock is not None:
                self._sock.close()
                self._sock = None

    def __enter__(self) -> Notifier:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return (
            f"Notifier(address={self._address_text!r}, "
            f"watchdog_interval_s={self.watchdog_interval_s!r})"
        )


def _positive_int(name: str, text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value <= 0:
        raise NotifyError(
            f"{name} must be a positive integer, got {text!r}; systemd sets it from the unit "
            f"(WatchdogSec=): unset {name} or fix whatever set it by hand"
        )
    return value
