"""A daemon's fused points, status and band images, received in order on the calling thread (``record``, ``view``).

One session, one subscriber per key into a queue, Ctrl-C a flag: as in
``prismdepth echo`` (:mod:`prismdepth.cli.echo` explains why the flag and not
KeyboardInterrupt), but only what recording and viewing need: fused points and
status, each received with the local UNIX time, until ``duration_s`` or Ctrl-C.
"""

from __future__ import annotations

import json
import queue
import re
import signal
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import zenoh

from ..errors import WireError, ZenohError
from ..formats.wire import decode_attachment, decode_points
from ..runtime.outlet import Keys, ZenohSettings, open_session
from ..runtime.ros2 import ClockMap

__all__ = ["Received", "receive", "ros_device_name", "stamp_ns"]


@dataclass(frozen=True)
class Received:
    """One sample from ``device``: ``kind`` "points" (``value`` a PointsMessage), "status" (a dict) or "image"
    (``value`` a dict: ``band``, ``seq``, ``t_ns``, ``jpeg`` bytes)."""

    kind: str
    device: str
    value: Any
    unix_ns: int  #: when it arrived, on this host's UNIX clock


def ros_device_name(device: str) -> str:
    """A device name as one ROS 2 name token (what is neither letter, digit nor underscore becomes ``_``)."""
    name = re.sub(r"[^A-Za-z0-9_]", "_", device)
    return f"_{name}" if not name or name[0].isdigit() else name


def stamp_ns(t_ns: int, clock: ClockMap, received_unix_ns: int) -> int:
    """The UNIX time of a sensor timestamp ``t_ns`` when it comes from this host, else the time it arrived.

    ``t_ns`` is the publishing host's monotonic clock: it maps to the UNIX clock only
    here, on the same host; a value that is not 0..1 h old here comes from another.
    """
    age_ns = time.monotonic_ns() - t_ns
    return clock.to_unix_ns(t_ns) if 0 <= age_ns <= 3600 * 10**9 else received_unix_ns


def receive(settings: ZenohSettings, *, device: str = "*", duration_s: float | None = None,
            ready: threading.Event | None = None, images: bool = False) -> Iterator[Received]:
    """Yield the fused points and the status of ``device`` (``*``: every device) until ``duration_s`` or Ctrl-C.

    Payloads that do not decode are skipped, and band points messages too; band images
    come only with ``images``. ``ready``, if given,
    is set once every subscriber is declared.
    """
    if duration_s is not None and not duration_s > 0:
        raise ZenohError(f"--duration: expected seconds > 0, found {duration_s}")
    keys = Keys(settings.prefix, device)
    inbox: queue.SimpleQueue = queue.SimpleQueue()

    def on_sample(kind: str):
        def put(sample: zenoh.Sample) -> None:
            att = sample.attachment
            inbox.put((kind, str(sample.key_expr), sample.payload.to_bytes(), att.to_bytes() if att else None,
                       time.time_ns()))
        return put

    stop = False

    def on_sigint(_signum, _frame) -> None:
        nonlocal stop
        stop = True
        inbox.put(("stop", "", b"", None, 0))

    own_sigint = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGINT, on_sigint) if own_sigint else None
    try:
        session = open_session(settings)
        try:
            subs = [session.declare_subscriber(keys.points(), on_sample("points")),
                    session.declare_subscriber(keys.status, on_sample("status")),
                    *([session.declare_subscriber(keys.all_images, on_sample("image"))] if images else [])]
            if ready is not None:
                ready.set()
            deadline = None if duration_s is None else time.monotonic() + duration_s
            while not stop:
                wait = 0.25 if deadline is None else min(0.25, deadline - time.monotonic())
                if wait <= 0:
                    break
                try:
                    kind, key, data, att, unix_ns = inbox.get(timeout=wait)
                except queue.Empty:
                    continue
                if kind == "stop":
                    break
                try:
                    if kind == "image":
                        seq, t_ns, band = decode_attachment(att or b"")
                        value = {"band": band, "seq": seq, "t_ns": t_ns, "jpeg": data}
                    else:
                        value = decode_points(data) if kind == "points" else json.loads(data)
                except (WireError, ValueError):
                    continue  # not ours to record or show: a foreign or broken payload
                if kind == "points" and not value.fused:
                    continue
                yield Received(kind, keys.device_of(key), value, unix_ns)
            for sub in subs:
                sub.undeclare()
        finally:
            session.close()
    finally:
        if own_sigint:
            signal.signal(signal.SIGINT, previous if previous is not None else signal.SIG_DFL)
