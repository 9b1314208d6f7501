"""Zenoh output: the session, the daemon's keys and the outlet that publishes on them.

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
``image/<band>``   publisher   a band frame, downsampled, JPEG (only with ``publish_images``)
=================  ==========  ==================================================

With ``ZenohSettings.ros2`` (``[ros2] enabled``) the outlet also publishes for
ROS 2 over rmw_zenoh on the same session: the fused points as
``sensor_msgs/msg/PointCloud2`` and the daemon's health as
``diagnostic_msgs/msg/DiagnosticArray`` (:meth:`Outlet.put_diagnostics`), on the
keys and with the liveliness tokens and attachments of :mod:`prismdepth.runtime.ros2`.

Points are put with congestion control DROP and ``express`` (no batching):
a slow or vanished subscriber costs a dropped message, never a stalled
capture thread. Each points sample carries a 17-byte attachment (seq, t_ns,
band; ``prismdepth.formats.wire.encode_attachment``). ``Outlet.wants_points`` follows
the publishers' matching status so the pipeline can skip the work when nobody
listens.

The session is built like zenoh-python's ``examples/common/common.py``: a
standard Zenoh JSON5 file (or Zenoh's defaults), then our overrides.
The subscribers' side, ``prismdepth echo`` and ``prismdepth snapshot``, is in
:mod:`prismdepth.cli.echo` and :mod:`prismdepth.cli.snapshot`.
"""

from __future__ import annotations

import json
import re
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import zenoh

from ..errors import ZenohError
from ..formats._json import plain as _plain
from ..formats.bands import BANDS
from ..formats.ros2 import (DIAGNOSTIC_ARRAY_DDS, DIAGNOSTIC_ARRAY_RIHS01, POINTCLOUD2_DDS, POINTCLOUD2_RIHS01,
                            encode_diagnostic_array, pointcloud2_of)
from ..formats.wire import FORMAT, PointsMessage, encode_attachment, encode_points
from . import ros2 as _ros2

__all__ = ["ZenohSettings", "Keys", "open_session", "zenoh_config", "Outlet", "to_json", "ENDPOINT"]

_MODES = ("peer", "client", "router")


#: The last chunk of each key ``Keys`` builds (``points/<band>`` has ``points`` before the band).
_SUFFIXES = ("points", "status", "info", "alive", "nearest")


#: The nearest key's entry among the matching states, which are otherwise keyed by band (None: fused).
_NEAREST = "nearest"


_IMAGE_ENCODING = zenoh.Encoding.IMAGE_JPEG


#: The ROS 2 points key's entry among the matching states.
_ROS2_POINTS = "ros2:points"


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
    ros2: _ros2.Ros2Settings | None = None  #: publish for ROS 2 over rmw_zenoh too (None: not)
    publish_images: bool = False  #: declare image/<band> ([pipeline] image_interval_s > 0)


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
        return f"{self.base}/points" if band is None else self._band_key("points", band, " or None (fused)")

    def _band_key(self, kind: str, band: str, also: str = "") -> str:
        if band not in BANDS:
            raise ValueError(f"band: expected one of {', '.join(BANDS)}{also}, found {band!r}")
        return f"{self.base}/{kind}/{band}"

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

    def image(self, band: str) -> str:
        """``.../image/<band>``: that band's frames, downsampled, as JPEG."""
        return self._band_key("image", band)

    @property
    def all_images(self) -> str:
        return f"{self.base}/image/*"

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
        tail = 2 if len(chunks) >= 2 and chunks[-2] in ("points", "image") and chunks[-1] in BANDS else 1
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


@dataclass
class _Ros2Publisher:
    """A ROS 2 publisher: its Zenoh publisher, GID and the count of samples put (the attachment's seq)."""

    pub: zenoh.Publisher
    gid: bytes
    seq: int = 0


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
            self._image_pubs: dict[str, zenoh.Publisher] = {}
            for band in BANDS if settings.publish_images else ():
                pub = session.declare_publisher(self.keys.image(band), encoding=_IMAGE_ENCODING,
                                                congestion_control=zenoh.CongestionControl.DROP)
                self._declared.append(pub)
                self._image_pubs[band] = pub
                self._watch_matching(f"image:{band}", pub)
            self.images_sent = 0
            self._ros2_pubs: dict[str, _Ros2Publisher] = {}
            self.ros2_tokens: list[str] = []
            if settings.ros2 is not None:
                self._declare_ros2(settings.ros2)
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

    def _declare_ros2(self, r: _ros2.Ros2Settings) -> None:
        """The ROS 2 publishers, then the node's and their liveliness tokens (the graph ``ros2 topic list`` reads)."""
        zid = str(self._session.info.zid())
        self._ros2_clock = _ros2.ClockMap()
        self._ros2_diagnostics = _ros2.Diagnostics(r.device)
        tokens = [_ros2.node_token(r, zid)]
        # Entity ids count within the node, from 1 (the node is 0), as rmw_zenoh's do.
        entities = (("points", r.points_topic, r.points_key, POINTCLOUD2_DDS, POINTCLOUD2_RIHS01),
                    ("diagnostics", r.diagnostics_topic, r.diagnostics_key, DIAGNOSTIC_ARRAY_DDS,
                     DIAGNOSTIC_ARRAY_RIHS01))
        for entity_id, (name, topic, key, dds_type, type_hash) in enumerate(entities, start=1):
            # As an rmw_zenoh RELIABLE, KEEP_LAST, VOLATILE publisher: reliable transport, DROP, no cache.
            pub = self._session.declare_publisher(key, congestion_control=zenoh.CongestionControl.DROP,
                                                  reliability=zenoh.Reliability.RELIABLE, express=name == "points")
            self._declared.append(pub)
            token = _ros2.publisher_token(r, zid, entity_id, topic, dds_type, type_hash)
            self._ros2_pubs[name] = _Ros2Publisher(pub, _ros2.publisher_gid(token))
            tokens.append(token)
        self._watch_matching(_ROS2_POINTS, self._ros2_pubs["points"].pub)
        for token in tokens:  # after the publishers: a token says its publisher is there
            self._declared.append(self._session.liveliness().declare_token(token))
        self.ros2_tokens = tokens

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
        if band is None and self._wants_ros2_points():
            return True
        return not self.settings.skip_without_subscribers or self._refresh_matching(band)

    def _wants_ros2_points(self) -> bool:
        return bool(self._ros2_pubs) and (not self.settings.skip_without_subscribers
                                          or self._refresh_matching(_ROS2_POINTS))

    def wants_nearest(self) -> bool:
        """Whether the nearest object is worth computing: ``publish_nearest`` on, and a subscriber or no skipping."""
        if self._closed or self._nearest_pub is None:
            return False
        return not self.settings.skip_without_subscribers or self._refresh_matching(_NEAREST)

    def wants_image(self, band: str) -> bool:
        """Whether a band image is worth encoding: ``publish_images`` on, and a subscriber or no skipping."""
        if self._closed or band not in self._image_pubs:
            return False
        return not self.settings.skip_without_subscribers or self._refresh_matching(f"image:{band}")

    def put_image(self, band: str, seq: int, t_ns: int, jpeg: bytes) -> bool:
        """Publish a band frame's JPEG on ``image/<band>``, with the points' 17-byte attachment (seq, t_ns, band)."""
        pub = self._image_pubs.get(band)
        if pub is None:
            raise ValueError(f"put_image: no key for band {band!r}: publish_images is off for {self.keys.base}")
        with self._lock:
            if not self._put_locked(pub, jpeg, attachment=encode_attachment(seq, t_ns, band)):
                return False
            self.images_sent += 1
            self.bytes_sent += len(jpeg)
        return True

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
            sent = self._put_locked(pub, payload, attachment=attachment)
            if sent:
                self._sent[band] += 1
                self.bytes_sent += len(payload)
        # The PointCloud2 only when a ROS subscriber takes it: encoding one costs a copy of the points.
        if band is None and self._ros2_pubs and self._refresh_matching(_ROS2_POINTS):
            self.put_ros2_points(msg)
        return sent

    def put_ros2_points(self, msg: PointsMessage) -> bool:
        """Publish a fused message as PointCloud2 (metres, stamped on the UNIX clock); True if handed to Zenoh."""
        r = self.settings.ros2
        if r is None or msg.band is not None:
            raise ValueError("put_ros2_points: expected a fused message and [ros2] enabled")
        return self._put_ros2("points", pointcloud2_of(msg, self._ros2_clock.to_unix_ns(msg.t_ns), r.frame_id))

    def put_diagnostics(self, pipeline_status: dict[str, Any]) -> bool:
        """Publish the daemon's health on /diagnostics (with ``[ros2]``; else a no-op returning False).

        Called once a second by the daemon; each call also measures the monotonic-to-UNIX
        clock offset again (:class:`~prismdepth.runtime.ros2.ClockMap`).
        """
        if not self._ros2_pubs:
            return False
        self._ros2_clock.measure()
        status = self._ros2_diagnostics.status(pipeline_status)
        return self._put_ros2("diagnostics", encode_diagnostic_array(time.time_ns(), [status]))

    def _put_ros2(self, name: str, payload: bytes) -> bool:
        p = self._ros2_pubs[name]
        with self._lock:  # seq in the order of the puts
            attachment = _ros2.encode_attachment(p.seq + 1, time.time_ns(), p.gid)
            if not self._put_locked(p.pub, payload, attachment=attachment):
                return False
            p.seq += 1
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
                "info_queries": self.info_queries, "last_error": self.last_error, "images_sent": self.images_sent,
                "ros2": self._ros2_stats()}

    def _ros2_stats(self) -> dict[str, Any] | None:
        if not self._ros2_pubs:
            return None
        r = self.settings.ros2
        return {"domain_id": r.domain_id, "points_key": r.points_key,
                "sent": {name: p.seq for name, p in self._ros2_pubs.items()},
                "subscribed": self._matching.get(_ROS2_POINTS, False) if self._closed
                else self._refresh_matching(_ROS2_POINTS),
                "clock_offset_ns": self._ros2_clock.offset_ns, "clock_uncertainty_ns": self._ros2_clock.uncertainty_ns}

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
