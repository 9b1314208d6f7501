"""Zenoh output: the session, the daemon's keys, ``prismdepth echo`` and ``prismdepth snapshot``.

Keys, all under ``<prefix>/<device>/`` (``Keys`` builds them; nothing else
spells them out):

=================  ==========  ==================================================
key                kind        what
=================  ==========  ==================================================
``points``         publisher   fused points of each R/G/B cycle, ``prismdepth.points/1``
``points/<band>``  publisher   one band frame's points (only with ``publish_bands``)
``status``         publisher   periodic JSON (counters, rates, latency, temperature)
``info``           queryable   JSON: tables metadata, effective config, version, keys
``alive``          liveliness  present while the daemon runs
=================  ==========  ==================================================

Points are put with congestion control DROP and ``express`` (no batching):
a slow or vanished subscriber costs a dropped message, never a stalled
capture thread. Each points sample carries a 17-byte attachment (seq, t_ns,
band; ``prismdepth.wire.encode_attachment``). ``Outlet.wants_points`` follows
the publishers' matching status so the pipeline can skip the work when nobody
listens.

The session is built like zenoh-python's ``examples/common/common.py``: a
standard Zenoh JSON5 file (or Zenoh's defaults), then our overrides.
"""

from __future__ import annotations

import json
import math
import queue
import re
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, TextIO

import numpy as np
import zenoh

from ._json import plain as _plain
from .errors import WireError, ZenohError
from .wire import FORMAT, PointsMessage, decode_attachment, decode_points, encode_attachment, encode_points

__all__ = ["ZenohSettings", "Keys", "open_session", "zenoh_config", "Outlet", "echo", "snapshot", "draw_points",
           "BANDS"]

BANDS = ("red", "green", "blue")
_MODES = ("peer", "client", "router")
#: The last chunk of each key ``Keys`` builds (``points/<band>`` has ``points`` before the band).
_SUFFIXES = ("points", "status", "info", "alive", "nearest")
#: The nearest key's entry among the matching states, which are otherwise keyed by band (None: fused).
_NEAREST = "nearest"
#: A Zenoh endpoint, ``<protocol>/<address>`` (``[zenoh] connect``/``listen`` in the config are checked with it too).
ENDPOINT = re.compile(r"[a-z0-9+-]+/\S+")
_POINTS_ENCODING = zenoh.Encoding.APPLICATION_OCTET_STREAM.with_schema(FORMAT)
_JSON_ENCODING = zenoh.Encoding.APPLICATION_JSON


@dataclass(frozen=True, kw_only=True)
class ZenohSettings:
    """How to reach the Zenoh network, and what the outlet declares.

    ``connect`` and ``listen``, when not empty, replace the endpoints of
    ``config_file``; ``mode`` and ``multicast_scouting``, when not None,
    replace its values, and None leaves them to the file. With no file (or a
    file that does not set them), Zenoh's defaults apply (peer mode,
    multicast scouting on).
    """

    config_file: Path | None = None
    mode: str | None = None
    connect: list[str] = field(default_factory=list)
    listen: list[str] = field(default_factory=list)
    prefix: str = "prismdepth"
    device: str = "prismdepth"
    publish_bands: bool = False
    skip_without_subscribers: bool = True
    multicast_scouting: bool | None = None
    publish_nearest: bool = False


def _check_chunks(what: str, text: str, *, wildcard: bool = False) -> None:
    # Our keys are built by string joining, so reject what would change their meaning.
    bad = set("*$?#") - ({"*"} if wildcard else set())
    if not text or text.startswith("/") or text.endswith("/") or "//" in text or bad & set(text):
        raise ZenohError(f"{what} {text!r}: expected one or more non-empty key chunks separated by '/', without "
                         f"{', '.join(sorted(bad))}{'' if wildcard else ' or *'}, e.g. 'prismdepth' or 'robot1/cam'")
    if wildcard and any("*" in c and c not in ("*", "**") for c in text.split("/")):
        raise ZenohError(f"{what} {text!r}: a wildcard must be a whole chunk ('*' or '**'), e.g. 'bench-*' is not "
                         "allowed; use '*'")


@dataclass(frozen=True)
class Keys:
    """The key expressions of one device (or of every device, with ``device="*"``)."""

    prefix: str
    device: str

    def __post_init__(self) -> None:
        _check_chunks("zenoh prefix", self.prefix)
        _check_chunks("device name", self.device, wildcard=True)
        # Zenoh takes only key expressions in canonical form ('**/*' must be '*/**', '**/**' must be '**'):
        # without this, echo and snapshot stopped with zenoh's traceback when declaring their subscribers.
        try:
            zenoh.KeyExpr(self.all_points)
        except zenoh.ZError as exc:
            raise ZenohError(f"device name {self.device!r}: Zenoh refuses the key expression {self.all_points!r} "
                             f"({_clean(exc)}); expected its canonical form, e.g. '*/**' rather than '**/*', "
                             "'**' rather than '**/**'") from None

    @property
    def base(self) -> str:
        return f"{self.prefix}/{self.device}"

    def points(self, band: str | None = None) -> str:
        """``.../points`` (fused) or ``.../points/<band>``."""
        if band is None:
            return f"{self.base}/points"
        if band not in BANDS:
            raise ValueError(f"band: expected one of {', '.join(BANDS)} or None (fused), found {band!r}")
        return f"{self.base}/points/{band}"

    @property
    def all_points(self) -> str:
        """Fused and per-band points (``**`` matches zero or more chunks)."""
        return f"{self.base}/points/**"

    @property
    def status(self) -> str:
        return f"{self.base}/status"

    @property
    def info(self) -> str:
        return f"{self.base}/info"

    @property
    def alive(self) -> str:
        return f"{self.base}/alive"

    @property
    def nearest(self) -> str:
        return f"{self.base}/nearest"

    def device_of(self, key: str) -> str:
        """The device chunk(s) of a concrete key under this prefix: what lies between the prefix and the suffix.

        The suffix is matched as whole chunks at the end of the key, so a device
        name of several chunks, or one containing a suffix's text (``lab/points-rig``,
        ``cam/statusboard``), comes back whole.

        Raises
        ------
        ValueError
            ``key`` is not ``<prefix>/<device>/<suffix>`` with one of this
            class's suffixes (``points``, ``points/<band>``, ``status``, ...).
        """
        key = str(key)
        chunks = key.split("/")
        prefix = self.prefix.split("/")
        tail = 2 if len(chunks) >= 2 and chunks[-2] == "points" and chunks[-1] in BANDS else 1
        if (chunks[:len(prefix)] != prefix or len(chunks) < len(prefix) + 1 + tail
                or (tail == 1 and chunks[-1] not in _SUFFIXES)):
            raise ValueError(f"key {key!r}: expected {self.prefix}/<device>/<suffix> with a suffix of "
                             f"{', '.join(_SUFFIXES)} or points/<band>")
        return "/".join(chunks[len(prefix):-tail])


def _clean(exc: BaseException) -> str:
    """Zenoh's message on one line, without the Rust source location (noise to a user)."""
    text = re.sub(r"\s+at /\S+\.rs:\d+\.?", "", str(exc)).strip()
    # The JSON5 parser draws a multi-line caret diagram: keep its position and its message.
    where, what = re.search(r"-->\s*(\d+):(\d+)", text), re.search(r"^\s*=\s*(.+)$", text, re.M)
    if where and what:
        return f"line {where[1]}, column {where[2]}: {what[1].strip()}"
    return " ".join(text.split())


def zenoh_config(settings: ZenohSettings) -> zenoh.Config:
    """A ``zenoh.Config``: ``settings.config_file`` (or Zenoh's defaults) plus the overrides."""
    path = settings.config_file
    if path is not None:
        path = Path(path)
        if not path.is_file():
            raise ZenohError("no such Zenoh config file; expected a standard Zenoh JSON5 config "
                             "(see DEFAULT_CONFIG.json5 in the zenoh repository) or no --zenoh-config at all",
                             path=str(path))
        try:
            conf = zenoh.Config.from_file(str(path))
        except zenoh.ZError as exc:
            raise ZenohError(f"not a valid Zenoh config: {_clean(exc)}; fix the file or compare it with Zenoh's "
                             "DEFAULT_CONFIG.json5", path=str(path)) from None
    else:
        conf = zenoh.Config()
    if settings.mode is not None and settings.mode not in _MODES:
        raise ZenohError(f"zenoh mode: expected one of {', '.join(_MODES)}, found {settings.mode!r}")
    overrides: list[tuple[str, str, Any]] = []
    if settings.mode is not None:
        overrides.append(("mode", "mode", settings.mode))
    for what in ("connect", "listen"):
        endpoints = list(getattr(settings, what))
        for ep in endpoints:
            if not isinstance(ep, str) or not ENDPOINT.fullmatch(ep):
                raise ZenohError(f"--{what} {ep!r}: expected a Zenoh endpoint <protocol>/<address>, "
                                 "such as tcp/192.168.1.10:7447 or udp/[::1]:7447")
        if endpoints:
            overrides.append((f"{what}/endpoints", f"--{what} {' '.join(endpoints)}", endpoints))
    if settings.multicast_scouting is not None:
        overrides.append(("scouting/multicast/enabled", "multicast scouting", bool(settings.multicast_scouting)))
    for key, what, value in overrides:
        try:
            conf.insert_json5(key, json.dumps(value))
        except zenoh.ZError as exc:
            raise ZenohError(f"{what}: Zenoh refused it ({_clean(exc)}); expected e.g. tcp/192.168.1.10:7447") from None
    return conf


def open_session(settings: ZenohSettings) -> zenoh.Session:
    """Open a Zenoh session; ZenohError with the cause and a hint if it cannot be opened."""
    conf = zenoh_config(settings)
    zenoh.try_init_log_from_env()  # RUST_LOG=debug shows Zenoh's own log; silent otherwise
    try:
        return zenoh.open(conf)
    except zenoh.ZError as exc:
        where = []
        if settings.listen:
            where.append(f"listen {', '.join(settings.listen)}")
        if settings.connect:
            where.append(f"connect {', '.join(settings.connect)}")
        src = f" from {settings.config_file}" if settings.config_file else ""
        raise ZenohError(f"could not open a Zenoh session{src} ({'; '.join(where) or 'default endpoints'}): "
                         f"{_clean(exc)}; check the endpoints (is the port already in use, the address this "
                         "host's, the router running?)") from None


def to_json(obj: Any) -> str:
    """Strict JSON (non-finite floats as null, numpy scalars and arrays as numbers and lists)."""
    return json.dumps(_plain(obj), allow_nan=False)


class Outlet:
    """What the daemon declares on one session under ``<prefix>/<device>/`` (see the module docstring).

    Thread-safe: the pipeline's threads put points while the main loop puts
    status and may close. A put after ``close()`` is a no-op returning False;
    a put that Zenoh refuses is counted (``stats()``), not raised, so that the
    pipeline keeps running while the network is away.

    Parameters
    ----------
    session : zenoh.Session
        Open session, owned from here on: ``close()`` closes it, and so does a
        constructor that fails for any reason.
    settings : ZenohSettings
        ``prefix``, ``device``, ``publish_bands``, ``skip_without_subscribers``.
    info : callable returning a dict, optional
        Called for each query on ``info``; its JSON is the reply (``keys`` added if absent).
    """

    def __init__(self, session: zenoh.Session, settings: ZenohSettings,
                 info: Callable[[], dict[str, Any]] | None = None):
        self._session = session
        self._lock = threading.Lock()
        self._closed = False
        self._declared: list[Any] = []
        try:
            self.keys = Keys(settings.prefix, settings.device)
        except BaseException:
            self.close()  # a bad prefix or device name: the session we were handed goes too
            raise
        self.settings = settings
        self._info = info
        self._pubs: dict[str | None, zenoh.Publisher] = {}
        # Keyed by band (None: fused points), and _NEAREST for the nearest key.
        self._matching: dict[str | None, bool] = {}
        self._matching_listeners: dict[str | None, Any] = {}
        self._matching_lock = threading.Lock()
        self._sent: dict[str | None, int] = {}
        self.bytes_sent = 0
        self.status_sent = 0
        self.put_errors = 0
        self.info_queries = 0
        self.last_error: str | None = None
        try:
            for band in (None, *(BANDS if settings.publish_bands else ())):
                self._declare_points(band)
            self._status_pub = session.declare_publisher(self.keys.status, encoding=_JSON_ENCODING,
                                                         congestion_control=zenoh.CongestionControl.DROP)
            self._declared.append(self._status_pub)
            self._nearest_pub = None
            if settings.publish_nearest:
                self._nearest_pub = session.declare_publisher(self.keys.nearest, encoding=_JSON_ENCODING,
                                                              congestion_control=zenoh.CongestionControl.DROP)
                self._declared.append(self._nearest_pub)
                self._watch_matching(_NEAREST, self._nearest_pub)
            self._queryable = session.declare_queryable(self.keys.info, zenoh.handlers.RingChannel(16))
            self._declared.append(self._queryable)
            # Declared last, so that "alive" means every other key is in place.
            self._declared.append(session.liveliness().declare_token(self.keys.alive))
            self._info_thread = threading.Thread(target=self._serve_info, name="prismdepth-info", daemon=True)
            self._info_thread.start()
        except zenoh.ZError as exc:
            self.close()
            raise ZenohError(f"could not declare the keys under {self.keys.base}: {_clean(exc)}") from None
        except BaseException:
            # Any other failure (an unexpected type from zenoh, a thread that cannot start, a signal):
            # the session was handed to us, so it must not outlive the half-built outlet.
            self.close()
            raise

    def _declare_points(self, band: str | None) -> None:
        pub = self._session.declare_publisher(self.keys.points(band), encoding=_POINTS_ENCODING,
                                              congestion_control=zenoh.CongestionControl.DROP, express=True)
        self._declared.append(pub)
        self._pubs[band] = pub
        self._sent[band] = 0
        self._watch_matching(band, pub)

    def _watch_matching(self, key: str | None, pub: zenoh.Publisher) -> None:
        """Follow whether ``pub`` has subscribers, as ``self._matching[key]`` (see ``_refresh_matching``)."""
        # No Python callbacks here (nor for the queryable): zenoh-python runs each callback on a
        # non-daemon thread that keeps the interpreter from exiting until the session is closed, so
        # a daemon that dies without close() would hang instead of exiting. A ring channel keeps the
        # latest changes, drained by wants_points (median 0.4 us; reading matching_status directly: 0.5-0.6 us,
        # both measured in an idle process with one loopback subscriber).
        # The listener is declared before the first status is read, so no change falls between the two.
        listener = pub.declare_matching_listener(zenoh.handlers.RingChannel(4))
        self._declared.append(listener)
        self._matching_listeners[key] = listener
        st = pub.matching_status  # a MatchingStatus in 1.10 (the stub says bool)
        self._matching[key] = bool(getattr(st, "matching", st))

    def _refresh_matching(self, key: str | None) -> bool:
        with self._matching_lock:  # drained by several pipeline threads: keep the order of changes
            listener = self._matching_listeners[key]
            try:
                while (st := listener.try_recv()) is not None:
                    self._matching[key] = bool(st.matching)
            except zenoh.ZError:
                pass  # undeclared by close()
            return self._matching[key]

    def _serve_info(self) -> None:
        # Polls rather than blocks: a daemon thread blocked inside zenoh's recv() aborts the
        # interpreter at exit; one that sleeps in Python does not. 20 ms is nothing to a query.
        while not self._closed:
            try:
                query = self._queryable.try_recv()
            except zenoh.ZError:
                return  # undeclared: the outlet is closing
            if query is None:
                time.sleep(0.02)
                continue
            self._on_info(query)
            del query  # dropping the query finalises the reply at the asker

    def _on_info(self, query: zenoh.Query) -> None:
        self.info_queries += 1
        try:
            info = dict(self._info()) if self._info is not None else {"wire_format": FORMAT}
            info.setdefault("keys", {"points": self.keys.points(), "status": self.keys.status,
                                     "info": self.keys.info, "alive": self.keys.alive,
                                     "bands": [self.keys.points(b) for b in self._pubs if b is not None]})
            payload = to_json(info)
        except Exception as exc:  # the reply tells the asker; the daemon must not die of a query
            error = f"{type(exc).__name__}: {exc}"
            self.last_error = f"info query: {error}"  # and the status tells the daemon's operator
            query.reply_err(to_json({"error": error}), encoding=_JSON_ENCODING)
            return
        query.reply(self.keys.info, payload, encoding=_JSON_ENCODING)

    def wants_points(self, band: str | None = None) -> bool:
        """Whether points for this key are worth computing: someone subscribes, or skipping is off.

        False for a band whose key is not declared (``publish_bands`` off) and after ``close()``.
        """
        if self._closed or band not in self._pubs:
            return False
        return not self.settings.skip_without_subscribers or self._refresh_matching(band)

    def wants_nearest(self) -> bool:
        """Whether the nearest object is worth computing: ``publish_nearest`` on, and a subscriber or no skipping."""
        if self._closed or self._nearest_pub is None:
            return False
        return not self.settings.skip_without_subscribers or self._refresh_matching(_NEAREST)

    def put_points(self, msg: PointsMessage, band: str | None = None) -> bool:
        """Publish ``msg`` on ``points`` (``band`` None) or ``points/<band>``; True if it was handed to Zenoh.

        ``band`` must be ``msg.band``: a fused message on a band key (or the
        reverse) would mislead every subscriber.
        """
        if band != msg.band:
            what = "fused" if msg.band is None else f"of band {msg.band!r}"
            raise ValueError(f"put_points: band {band!r} but the message is {what}; pass band=msg.band")
        pub = self._pubs.get(band)
        if pub is None:
            raise ValueError(f"put_points: no key for band {band!r}: publish_bands is off for {self.keys.base}")
        payload = encode_points(msg)
        attachment = encode_attachment(msg.seq, msg.t_ns, msg.band)
        with self._lock:
            if not self._put_locked(pub, payload, attachment=attachment):
                return False
            self._sent[band] += 1
            self.bytes_sent += len(payload)
        return True

    def _put_locked(self, pub: zenoh.Publisher, payload: bytes | str, **options: Any) -> bool:
        """``pub.put``, unless closed; a refusal is counted, not raised. The caller holds ``_lock``."""
        if self._closed:
            return False
        try:
            pub.put(payload, **options)
        except zenoh.ZError as exc:
            self.put_errors += 1
            self.last_error = _clean(exc)
            return False
        return True

    def put_status(self, status: dict[str, Any]) -> bool:
        """Publish ``status`` as strict JSON on ``status``; True if it was handed to Zenoh."""
        payload = to_json(status)
        with self._lock:
            if not self._put_locked(self._status_pub, payload):
                return False
            self.status_sent += 1
        return True

    def put_nearest(self, nearest: dict[str, Any]) -> bool:
        """Publish the nearest object of a fused message as JSON on ``nearest`` (with ``publish_nearest``)."""
        if self._nearest_pub is None:
            return False
        payload = to_json(nearest)
        with self._lock:
            return self._put_locked(self._nearest_pub, payload)

    def stats(self) -> dict[str, Any]:
        """Counters for the status message."""
        name = {None: "fused"}
        if not self._closed:
            for b in self._pubs:
                self._refresh_matching(b)
        return {"points_sent": {name.get(b, b): n for b, n in self._sent.items()},
                "subscribed": {name.get(b, b): self._matching.get(b, False) for b in self._pubs},
                "bytes_sent": self.bytes_sent, "status_sent": self.status_sent, "put_errors": self.put_errors,
                "info_queries": self.info_queries, "last_error": self.last_error}

    def close(self) -> None:
        """Undeclare everything (the token last goes first) and close the session. Idempotent.

        Undeclaring and closing are local in Zenoh: they do not wait for a peer,
        so this returns quickly even when the network is gone.
        """
        with self._lock:
            if self._closed:
                return
            self._closed = True
        for obj in reversed(self._declared):
            try:
                obj.undeclare()
            except zenoh.ZError:
                pass  # already gone with the session
        self._declared.clear()
        try:
            self._session.close()
        except zenoh.ZError:
            pass
        thread = getattr(self, "_info_thread", None)
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout=1.0)  # it sees the undeclared queryable within one poll

    def __enter__(self) -> Outlet:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# -- prismdepth echo ------------------------------------------------------------------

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


# -- prismdepth snapshot ---------------------------------------------------------------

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


def _query_info(session: zenoh.Session, key: str, timeout_s: float) -> dict[str, Any] | None:
    """The first ``info`` reply that is a JSON object, or None."""
    for reply in session.get(key, timeout=timeout_s):
        if reply.ok is None:
            continue
        try:
            info = json.loads(reply.ok.payload.to_bytes())
        except ValueError:
            continue
        if isinstance(info, dict):
            return info
    return None


def _frame_size(info: dict[str, Any] | None) -> tuple[int, int] | None:
    """``tables.image`` (width, height) of an ``info`` reply, or None."""
    try:
        image = info["tables"]["image"]
        return int(image["width"]), int(image["height"])
    except (KeyError, TypeError, ValueError):
        return None


def _calibrated_z_range(info: dict[str, Any]) -> tuple[float, float] | None:
    """The tables' calibrated distances from an ``info`` reply, or None.

    ``tables.json`` stores ``z_mm`` as ``{"min": ..., "max": ..., "values": [...]}``
    (what ``info`` forwards); a bare list of distances is accepted too.
    """
    z_cal = (info.get("tables") or {}).get("z_mm") if isinstance(info, dict) else None
    try:
        if isinstance(z_cal, dict):
            lo, hi = z_cal.get("min"), z_cal.get("max")
            if lo is None or hi is None:
                values = [float(v) for v in z_cal.get("values") or []]
                lo, hi = (min(values), max(values)) if values else (None, None)
        elif isinstance(z_cal, list) and z_cal:
            lo, hi = min(map(float, z_cal)), max(map(float, z_cal))
        else:
            return None
        lo, hi = float(lo), float(hi)
    except (TypeError, ValueError):
        return None
    return (lo, hi) if math.isfinite(lo) and math.isfinite(hi) and hi > lo else None


def snapshot(settings: ZenohSettings, out: str | Path, *, device: str = "*", size: tuple[int, int] | None = None,
             z_range_mm: tuple[float, float] | None = None, timeout_s: float = 5.0) -> dict[str, Any]:
    """Wait for the next fused points message and draw it to the PNG ``out``; returns what was drawn.

    The frame size comes from ``size`` or else from the device's ``info``
    (``tables.image``); the colour scale from ``z_range_mm``, else the
    tables' calibrated distances, else the points' own range.
    """
    import cv2

    out = Path(out)
    if out.suffix.lower() != ".png":
        raise ZenohError(f"--out {out}: expected a file name ending in .png")
    keys = Keys(settings.prefix, device)
    inbox: queue.SimpleQueue = queue.SimpleQueue()
    session = open_session(settings)
    try:
        sub = session.declare_subscriber(keys.points(), lambda s: inbox.put((str(s.key_expr), s.payload.to_bytes())))
        try:
            key, data = inbox.get(timeout=timeout_s)
        except queue.Empty:
            raise ZenohError(f"no points message on {keys.points()} within {timeout_s:g} s; is the daemon running "
                             "and reachable (--connect/--listen, --device), and is it publishing?") from None
        while True:  # the latest one, if more came meanwhile
            try:
                key, data = inbox.get_nowait()
            except queue.Empty:
                break
        sub.undeclare()
        msg = decode_points(data)
        dev = keys.device_of(key)
        info_key = Keys(settings.prefix, dev).info
        # The info gives the frame size and the colour scale: asked for unless both were given.
        info = _query_info(session, info_key, min(timeout_s, 3.0)) if size is None or z_range_mm is None else None
        frame = size if size is not None else _frame_size(info)
    finally:
        session.close()
    if frame is None:
        raise ZenohError(f"the frame size is not known: no usable reply from {info_key} (expected "
                         "tables.image.width/height); pass --size WIDTHxHEIGHT")
    if z_range_mm is None and info is not None:
        z_range_mm = _calibrated_z_range(info)
    title = f"{dev}  seq {msg.seq}  {msg.count} points  {'fused' if msg.fused else msg.band}"
    img = draw_points(msg, frame[0], frame[1], z_range_mm, title)
    try:
        written = cv2.imwrite(str(out), img)
    except cv2.error:
        written = False
    if not written:
        raise ZenohError(f"{out}: could not write the PNG; does its folder exist and is it writable?")
    return {"out": str(out), "key": key, "device": dev, "seq": msg.seq, "count": msg.count,
            "frame": frame, "z_range_mm": z_range_mm}
