"""``prismdepth echo``: subscribe to a daemon's points and status and print (or draw) what arrives."""


from __future__ import annotations

import json
import queue
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import Any, TextIO

import numpy as np
import zenoh

from ..errors import WireError, ZenohError
from ..formats.wire import PointsMessage, decode_attachment, decode_points
from ..runtime.outlet import Keys, ZenohSettings, open_session, to_json

__all__ = ["echo", "draw_points"]

#: How far out of order a message may arrive and still fill its gap, in sequence numbers. Band messages
#: of one device come from ``workers`` threads over ``queue_frames`` frames (2 and 3 by default), so a
#: later frame's message can overtake an earlier one by a few; 16 leaves room.
REORDER_WINDOW = 16


#: How many of the latest sequence numbers echo remembers (with their t_ns) to recognise a duplicate.
_SEEN_WINDOW = 4 * REORDER_WINDOW


@dataclass
class _Stream:
    """The counters of one stream of sequence numbers in echo.

    A stream is one device's fused key, whose ``seq`` counts fused messages, or
    all of one device's band keys together (``.../points/*``): their ``seq`` is the
    camera's frame number, one counter for every band, so each band key on its own
    skips the frames of the other bands. A sequence number is a gap once it has not
    come while ``REORDER_WINDOW`` higher ones have (or by the end), so that a message
    that arrives a little out of order fills its gap instead of counting one. A number
    at or below the highest that fills no gap (a repeat, or one more than
    ``REORDER_WINDOW`` late) means the numbering started again: a restart.
    Except a duplicate: a number seen lately with the same ``t_ns``, the same
    message delivered twice (Zenoh does so in some topologies, e.g. a peer
    network with two routers, zenoh#409), which is counted as such and changes
    nothing else. A restarted publisher's messages have other ``t_ns``.
    """

    highest: int | None = None
    pending: set[int] = field(default_factory=set)  #: missing numbers that may still come
    gaps: int = 0  #: sequence numbers skipped (lost, dropped, or frames the daemon did not publish)
    late: int = 0  #: messages that came out of order and filled a pending gap
    restarts: int = 0  #: times seq went back to a number already seen (the publisher restarted)
    duplicates: int = 0  #: messages that came again (same seq and t_ns as one seen lately)
    window_messages: int = 0
    window_points: int = 0
    window_gaps: int = 0
    seen: dict[int, int] = field(default_factory=dict)  #: t_ns of the latest numbers (at most 2 * _SEEN_WINDOW)

    def add(self, seq: int, t_ns: int | None = None) -> None:
        """Count message ``seq``: a gap for each number it skips, a late arrival, a duplicate or a restart.

        ``t_ns`` (the message's) tells a duplicate from a restart; without it, a repeat is a restart.
        """
        if self.highest is not None and seq in self.pending:
            self.pending.discard(seq)
            self.late += 1
            self._remember(seq, t_ns)
            return
        if self.highest is not None and seq <= self.highest:
            if t_ns is not None and self.seen.get(seq) == t_ns:
                self.duplicates += 1  # the same message again, not a new numbering
                return
            self.restarts += 1  # a number seen before: the numbering started again
            self._settle(len(self.pending))
            self.pending.clear()
            self.seen.clear()
            self.highest = None
        if self.highest is not None and seq > self.highest + 1:
            first = max(self.highest + 1, seq - REORDER_WINDOW + 1)
            self._settle(first - self.highest - 1)  # too far back to come any more
            self.pending.update(range(first, seq))
        self.highest = seq
        self._remember(seq, t_ns)
        gone = [n for n in self.pending if n <= seq - REORDER_WINDOW]
        self.pending.difference_update(gone)
        self._settle(len(gone))

    def _remember(self, seq: int, t_ns: int | None) -> None:
        if t_ns is None:
            return
        self.seen[seq] = t_ns
        if len(self.seen) > 2 * _SEEN_WINDOW:  # pruned now and then, so that adding stays O(1) on average
            self.seen = {n: t for n, t in self.seen.items() if n > self.highest - _SEEN_WINDOW}

    def flush(self) -> None:
        """At the end: whatever is still missing is a gap."""
        self._settle(len(self.pending))
        self.pending.clear()

    def _settle(self, n: int) -> None:
        self.gaps += n
        self.window_gaps += n


def _stream_of(key: str, band: str | None) -> str:
    """The stream a message on ``key`` belongs to: its key if fused, ``<device>/points/*`` for a band's."""
    if band is not None and key.endswith(f"/points/{band}"):
        return key[:-len(band)] + "*"
    return key


def _latency_ms(now_ns: int, t_ns: int) -> float | None:
    # t_ns is the publisher's monotonic clock: comparable only on the same host (both count from its boot).
    # A value below zero or above an hour means another host; show nothing rather than a wrong number.
    ms = (now_ns - t_ns) / 1e6
    return ms if 0.0 <= ms <= 3.6e6 else None


def echo(settings: ZenohSettings, *, device: str = "*", duration_s: float | None = None, count: int | None = None,
         as_json: bool = False, status: bool = True, rate_every_s: float = 2.0, out: TextIO | None = None) -> int:
    """Subscribe to points (and status) and print a line per message; see ``prismdepth echo --help``.

    Returns 0, or 1 if ``count`` messages were asked for and fewer came before
    ``duration_s``. Ctrl-C ends it cleanly (0): called from the main thread, echo
    handles SIGINT itself while it runs (the previous handler is put back after).
    """
    out = out or sys.stdout
    keys = Keys(settings.prefix, device)
    if count is not None and count < 1:
        raise ZenohError(f"--count: expected 1 or more, found {count}")
    if duration_s is not None and not duration_s > 0:  # NaN too: it would never be reached
        raise ZenohError(f"--duration: expected seconds > 0, found {duration_s}")
    inbox: queue.SimpleQueue = queue.SimpleQueue()

    def on_points(sample: zenoh.Sample) -> None:
        att = sample.attachment
        inbox.put(("points", str(sample.key_expr), sample.payload.to_bytes(),
                   att.to_bytes() if att is not None else None, time.monotonic_ns()))

    def on_status(sample: zenoh.Sample) -> None:
        inbox.put(("status", str(sample.key_expr), sample.payload.to_bytes(), None, time.monotonic_ns()))

    def on_alive(sample: zenoh.Sample) -> None:
        inbox.put(("alive", str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT, None, time.monotonic_ns()))

    def emit(text: str, record: dict[str, Any]) -> None:
        print(to_json(record) if as_json else text, file=out, flush=True)

    streams: dict[str, _Stream] = {}
    keys_seen: set[str] = set()
    received = bad = 0
    t_start = time.monotonic()
    deadline = t_start + duration_s if duration_s is not None else None
    next_rate = t_start + rate_every_s
    # Ctrl-C sets a flag (and wakes the loop) instead of raising KeyboardInterrupt: Python drops an
    # exception raised inside a finalizer or a ctypes callback ("Exception ignored in ..."), so a
    # KeyboardInterrupt that landed in one (llvmlite's object-cache callback, a __del__ run by the
    # GC) was lost and echo ran on for ever. A plain flag and SimpleQueue.put take no lock the
    # interrupted code could hold (SimpleQueue is documented as safe to call from a signal handler).
    interrupted = False

    def on_sigint(_signum, _frame) -> None:
        nonlocal interrupted
        interrupted = True
        inbox.put(("stop", "", None, None, 0))

    own_sigint = threading.current_thread() is threading.main_thread()  # signal.signal works only there
    previous = signal.signal(signal.SIGINT, on_sigint) if own_sigint else None
    subs: list = []
    try:
        session = open_session(settings)
        try:
            subs.append(session.declare_subscriber(keys.all_points, on_points))
            if status:
                subs.append(session.declare_subscriber(keys.status, on_status))
            subs.append(session.liveliness().declare_subscriber(keys.alive, on_alive, history=True))
            # The readiness line: everything is declared (a test waits for it before its Ctrl-C).
            print(f"# listening on {keys.all_points}{' and ' + keys.status if status else ''}", file=sys.stderr,
                  flush=True)
            while not interrupted and (count is None or received < count):
                now = time.monotonic()
                if deadline is not None and now >= deadline:
                    break
                if now >= next_rate:
                    window = now - (next_rate - rate_every_s)
                    for name, s in streams.items():
                        if s.window_messages or s.window_gaps:
                            emit(f"rate  {name}  {s.window_messages / window:.1f} msg/s  "
                                 f"{s.window_points / window:.0f} points/s  gaps {s.window_gaps} "
                                 f"(total {s.gaps})",
                                 {"rate": name, "msg_per_s": s.window_messages / window,
                                  "points_per_s": s.window_points / window, "gaps": s.window_gaps,
                                  "gaps_total": s.gaps})
                        s.window_messages = s.window_points = s.window_gaps = 0
                    next_rate = now + rate_every_s
                wait = next_rate - now if deadline is None else min(next_rate, deadline) - now
                try:
                    kind, key, data, att, recv_ns = inbox.get(timeout=max(0.001, min(wait, 0.25)))
                except queue.Empty:
                    continue
                if kind == "stop":
                    break
                if kind == "alive":
                    emit(f"{'alive' if data else 'gone'}  {key}", {"alive": key, "present": data})
                    continue
                if kind == "status":
                    try:
                        st = json.loads(data)
                    except ValueError as exc:
                        bad += 1
                        emit(f"bad status  {key}: {exc}", {"key": key, "error": f"bad status JSON: {exc}"})
                        continue
                    emit(f"status  {key}  {json.dumps(st, separators=(',', ':'))}", {"status": key, "value": st})
                    continue
                try:
                    msg = decode_points(data)
                    if att is not None:
                        a_seq, a_t_ns, a_band = decode_attachment(att)
                        if (a_seq, a_t_ns, a_band) != (msg.seq, msg.t_ns, msg.band):
                            raise WireError(f"attachment (seq {a_seq}, t_ns {a_t_ns}, band {a_band}) does not "
                                            f"match the payload (seq {msg.seq}, t_ns {msg.t_ns}, band {msg.band})")
                except WireError as exc:
                    bad += 1
                    emit(f"bad payload  {key}: {exc}", {"key": key, "error": str(exc)})
                    continue
                received += 1
                keys_seen.add(key)
                s = streams.setdefault(_stream_of(key, msg.band), _Stream())
                s.add(msg.seq, msg.t_ns)
                s.window_messages += 1
                s.window_points += msg.count
                z = msg.z_mm[np.isfinite(msg.z_mm)]
                z_lo, z_hi = (float(z.min()), float(z.max())) if z.size else (None, None)
                lat = _latency_ms(recv_ns, msg.t_ns)
                band = "fused" if msg.band is None else msg.band
                emit(f"points  {key}  {band:<5}  seq {msg.seq}  n {msg.count}  "
                     f"z {'-' if z_lo is None else f'{z_lo:.0f}..{z_hi:.0f} mm'}  "
                     f"latency {'n/a' if lat is None else f'{lat:.1f} ms'}",
                     {"key": key, "band": band, "seq": msg.seq, "t_ns": msg.t_ns, "count": msg.count,
                      "z_min_mm": z_lo, "z_max_mm": z_hi, "latency_ms": lat})
            for sub in subs:
                sub.undeclare()
        finally:
            session.close()
    finally:
        if own_sigint:  # None: the handler before was not set from Python; the default is the best guess
            signal.signal(signal.SIGINT, previous if previous is not None else signal.SIG_DFL)
    elapsed = time.monotonic() - t_start
    for s in streams.values():
        s.flush()
    gaps = sum(s.gaps for s in streams.values())
    late = sum(s.late for s in streams.values())
    restarts = sum(s.restarts for s in streams.values())
    duplicates = sum(s.duplicates for s in streams.values())
    print(f"# received {received} points message(s) in {elapsed:.1f} s on {len(keys_seen)} key(s); "
          f"{gaps} gap(s) in seq; {late} late (out of order); {restarts} restart(s) (seq went back); "
          f"{duplicates} duplicate(s); {bad} bad payload(s)", file=sys.stderr, flush=True)
    if count is not None and received < count:
        print(f"# expected {count} points messages, received {received}: is the daemon running and reachable "
              f"(--connect/--listen, --device {device})?", file=sys.stderr, flush=True)
        return 1
    return 0


def draw_points(msg: PointsMessage, width: int, height: int, z_range_mm: tuple[float, float] | None = None,
                title: str = "") -> np.ndarray:
    """The points of ``msg`` over a dark canvas of the left half, coloured by depth, with a colour bar.

    Parameters
    ----------
    msg : PointsMessage
        ``u``, ``v`` in full-frame pixels of the left half.
    width, height : int
        The full sensor frame, px (the canvas is ``width // 2`` x ``height``).
    z_range_mm : (float, float), optional
        Depth at the two ends of the colour scale; default: the points' range.

    Returns
    -------
    (height, width // 2 + legend, 3) uint8
        BGR image: near is red, far is blue (OpenCV's TURBO map, reversed).
    """
    import cv2

    half = width // 2
    z = np.asarray(msg.z_mm, np.float64)
    ok = np.isfinite(z) & np.isfinite(msg.u) & np.isfinite(msg.v)
    if z_range_mm is None:
        z_range_mm = (float(z[ok].min()), float(z[ok].max())) if ok.any() else (0.0, 1.0)
    z0, z1 = z_range_mm
    if not z1 > z0:
        z1 = z0 + 1.0
    scale = max(1.0, height / 616)  # text and dots readable at 820x616 and 1640x1232 alike
    legend = int(round(110 * scale))
    img = np.full((height, half + legend, 3), 24, np.uint8)
    img[:, half:] = 40

    def colours(zz: np.ndarray) -> np.ndarray:
        t = np.clip((z1 - zz) / (z1 - z0), 0.0, 1.0)  # near -> 1 -> the red end of TURBO
        # TURBO's own ends are dark purple and dark red, hard to see on a dark canvas: use 0.12 .. 0.88.
        t = 0.12 + 0.76 * t
        return cv2.applyColorMap((t * 255).astype(np.uint8).reshape(-1, 1), cv2.COLORMAP_TURBO).reshape(-1, 3)

    idx = np.flatnonzero(ok)
    idx = idx[np.argsort(-z[idx], kind="stable")]  # far first, so near points are drawn on top
    radius = max(1, int(round(height / 616)))
    for (u, v), c in zip(np.stack([msg.u[idx], msg.v[idx]], 1).round().astype(int), colours(z[idx])):
        cv2.circle(img, (int(u), int(v)), radius, tuple(int(x) for x in c), -1, lineType=cv2.LINE_AA)
    # colour bar: the nearest depth at the top
    top, bottom = int(40 * scale), height - int(20 * scale)
    x0, x1 = half + int(12 * scale), half + int(32 * scale)
    ramp = colours(np.linspace(z0, z1, max(2, bottom - top)))
    img[top:bottom, x0:x1] = ramp[:, None, :]
    font, fs, th = cv2.FONT_HERSHEY_SIMPLEX, 0.4 * scale, max(1, int(scale))
    cv2.putText(img, "z (mm)", (x0, top - int(12 * scale)), font, fs, (230, 230, 230), th, cv2.LINE_AA)
    for zt in np.linspace(z0, z1, 5):
        y = int(round(top + (zt - z0) / (z1 - z0) * (bottom - top - 1)))
        cv2.line(img, (x1, y), (x1 + int(5 * scale), y), (230, 230, 230), th)
        cv2.putText(img, f"{zt:.0f}", (x1 + int(8 * scale), y + int(4 * scale)), font, fs, (230, 230, 230), th,
                    cv2.LINE_AA)
    if title:
        (tw, tht), base = cv2.getTextSize(title, font, fs, th)
        org = (int(8 * scale), int(20 * scale))
        cv2.rectangle(img, (org[0] - 4, org[1] - tht - 4), (org[0] + tw + 4, org[1] + base + 2), (24, 24, 24), -1)
        cv2.putText(img, title, org, font, fs, (230, 230, 230), th, cv2.LINE_AA)
    return img
