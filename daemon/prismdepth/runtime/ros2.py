"""ROS 2 over rmw_zenoh without ROS: the key expressions, liveliness tokens and attachments rmw_zenoh expects.

rmw_zenoh (ROS 2's Zenoh middleware: Jazzy, Kilted, Rolling) maps every topic
to a plain Zenoh key, so the daemon publishes ``sensor_msgs/msg/PointCloud2`` on
the session it already holds (:class:`~prismdepth.runtime.outlet.Outlet` declares
what this module names). From rmw_zenoh's ``docs/design.md`` and its sources
(``liveliness_utils.cpp``, ``attachment_helpers.cpp``, ``qos.cpp``):

* Data key: ``<domain>/<topic without its leading slash>/<DDS type name>/<RIHS01 hash>``,
  e.g. ``0/prismdepth/prismdepth/points/sensor_msgs::msg::dds_::PointCloud2_/RIHS01_9198...``.
  Subscribers declare exactly that key, no wildcard: any difference is silence.
* Attachment, required (a sample without one is dropped): 33 bytes in Zenoh's
  serialization format -- int64 sequence number (from 1), int64 source timestamp
  (ns since the UNIX epoch), the GID as a sequence: its length 16 as one LEB128
  byte, then 16 bytes. This is the layout since Jazzy 0.2.4 (zenoh 1.x); older
  Jazzy builds used a key-value attachment, which is not supported here.
* Graph: liveliness tokens
  ``@ros2_lv/<domain>/<zid>/<node id>/<entity id>/<kind>/<enclave>/<namespace>/<node>[/<topic>/<type>/<hash>/<qos>]``
  for the node (``NN``) and each publisher (``MP``), each name with ``/`` mangled to
  ``%`` (an empty enclave is ``%``). The QoS chunk is
  ``reliability:durability:history,depth:deadline s,ns:lifespan s,ns:liveliness,lease s,ns``,
  each number an rmw enum value, empty where rmw_zenoh's default applies.

The data, on the other hand, is written as an rmw_zenoh publisher with RELIABLE,
VOLATILE, KEEP_LAST QoS would put it (congestion control DROP, no cache), and that
is what the token advertises, values spelt out.
"""

from __future__ import annotations

import hashlib
import os
import re
import struct
import threading
import time
from dataclasses import dataclass
from typing import Any

from ..errors import ConfigError
from ..formats.ros2 import (DIAGNOSTIC_ARRAY_DDS, DIAGNOSTIC_ARRAY_RIHS01, ERROR, OK, POINTCLOUD2_DDS,
                            POINTCLOUD2_RIHS01, WARN, DiagnosticStatus)

__all__ = ["Ros2Settings", "domain_id", "ros_name_problem", "mangle", "demangle", "data_key", "qos_chunk",
           "node_token", "publisher_token", "publisher_gid", "encode_attachment",
           "decode_attachment", "ATTACHMENT_LEN", "ClockMap", "Diagnostics", "ADMIN_SPACE", "DOMAIN_ID_MAX"]

#: The hermetic prefix of rmw_zenoh's liveliness tokens (``*`` and ``**`` never match it).
ADMIN_SPACE = "@ros2_lv"
#: The largest ROS_DOMAIN_ID ROS 2 documents ("The ROS_DOMAIN_ID", ROS 2 concepts): 0..232.
DOMAIN_ID_MAX = 232

_ATTACHMENT = struct.Struct("<qqB16s")
#: rmw_zenoh's attachment: seq int64, source timestamp int64, the GID's length (16, one LEB128 byte), the GID.
ATTACHMENT_LEN = _ATTACHMENT.size  # 33
_GID_LEN = 16

# rmw QoS enum values (rmw/types.h): reliability RELIABLE 1, durability VOLATILE 2, history KEEP_LAST 1.
_RELIABLE, _VOLATILE, _KEEP_LAST = 1, 2, 1
#: The history depth advertised: the daemon keeps no cache, so only the newest message matters.
_DEPTH = 1

# A ROS 2 name token (design article "Topic and Service name mapping"): letters, digits and
# underscores, not starting with a digit, no double underscore.
_ROS_TOKEN = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")


def ros_name_problem(what: str, name: str) -> str | None:
    """Why ``name`` cannot be one token of a ROS 2 name (None if it can)."""
    if not _ROS_TOKEN.fullmatch(name) or "__" in name:
        return (f"{what} {name!r} is not a valid ROS 2 name token (letters, digits and underscores, not starting "
                f"with a digit, no '__'), and the ROS 2 topic is /prismdepth/<device name>/points")
    return None


def domain_id(configured: int, environ: dict[str, str] | None = None) -> int:
    """The ROS domain: ``configured`` when 0 or more, else $ROS_DOMAIN_ID when set, else 0 (as ROS 2 does)."""
    if configured >= 0:
        return configured
    text = (os.environ if environ is None else environ).get("ROS_DOMAIN_ID", "").strip()
    if not text:
        return 0
    if not text.isdigit() or int(text) > DOMAIN_ID_MAX:
        raise ConfigError(f"ROS_DOMAIN_ID={text!r}: expected a whole number 0..{DOMAIN_ID_MAX}; set it as the ROS "
                          f"host does, unset it (domain 0), or set [ros2] domain_id")
    return int(text)


@dataclass(frozen=True)
class Ros2Settings:
    """What the outlet declares for ROS 2: the domain, the node and the points' frame."""

    domain_id: int
    device: str
    frame_id: str = "prismdepth_optical_frame"

    def __post_init__(self) -> None:
        problem = ros_name_problem("[device] name", self.device)
        if problem:
            raise ConfigError(f"{problem}; rename the device or set [ros2] enabled = false")
        if not 0 <= self.domain_id <= DOMAIN_ID_MAX:
            raise ConfigError(f"ROS 2 domain {self.domain_id}: expected 0..{DOMAIN_ID_MAX}")

    @property
    def namespace(self) -> str:
        return "/prismdepth"

    @property
    def node(self) -> str:
        return self.device

    @property
    def points_topic(self) -> str:
        return f"{self.namespace}/{self.device}/points"

    @property
    def diagnostics_topic(self) -> str:
        return "/diagnostics"

    @property
    def points_key(self) -> str:
        return data_key(self.domain_id, self.points_topic, POINTCLOUD2_DDS, POINTCLOUD2_RIHS01)

    @property
    def diagnostics_key(self) -> str:
        return data_key(self.domain_id, self.diagnostics_topic, DIAGNOSTIC_ARRAY_DDS, DIAGNOSTIC_ARRAY_RIHS01)


def mangle(name: str) -> str:
    """A ROS name as one key chunk: every ``/`` becomes ``%`` (an empty name is ``%``, as rmw_zenoh does)."""
    return name.replace("/", "%") or "%"


def demangle(chunk: str) -> str:
    return chunk.replace("%", "/")


def data_key(domain: int, topic: str, dds_type: str, type_hash: str) -> str:
    """The key rmw_zenoh publishes and subscribes a topic on (TopicInfo in liveliness_utils.cpp)."""
    return f"{domain}/{topic.strip('/')}/{dds_type}/{type_hash}"


def qos_chunk() -> str:
    """The QoS of the daemon's publishers in rmw_zenoh's ``qos_to_keyexpr`` form: RELIABLE, VOLATILE, KEEP_LAST 1.

    Deadline, lifespan and liveliness are left empty: rmw_zenoh's defaults
    (infinite, infinite, AUTOMATIC with an infinite lease), which are also ours.
    """
    return f"{_RELIABLE}:{_VOLATILE}:{_KEEP_LAST},{_DEPTH}:,:,:,,"


def node_token(s: Ros2Settings, zid: str, node_id: int = 0) -> str:
    return f"{ADMIN_SPACE}/{s.domain_id}/{zid}/{node_id}/{node_id}/NN/%/{mangle(s.namespace)}/{s.node}"


def publisher_token(s: Ros2Settings, zid: str, entity_id: int, topic: str, dds_type: str, type_hash: str,
                    node_id: int = 0) -> str:
    return (f"{ADMIN_SPACE}/{s.domain_id}/{zid}/{node_id}/{entity_id}/MP/%/{mangle(s.namespace)}/{s.node}/"
            f"{mangle(topic)}/{dds_type}/{type_hash}/{qos_chunk()}")


def publisher_gid(token: str) -> bytes:
    """The 16-byte GID of a publisher: the first 16 bytes of the SHA-256 of its liveliness token.

    rmw_zenoh derives its GIDs from the token too (XXH3-128 of it); subscribers only
    need the GID to be stable and unique per publisher, which this is.
    """
    return hashlib.sha256(token.encode()).digest()[:_GID_LEN]


def encode_attachment(seq: int, source_unix_ns: int, gid: bytes) -> bytes:
    """rmw_zenoh's 33-byte attachment (see the module docstring)."""
    if len(gid) != _GID_LEN:
        raise ValueError(f"gid: expected {_GID_LEN} bytes, found {len(gid)}")
    return _ATTACHMENT.pack(seq, source_unix_ns, _GID_LEN, gid)


def decode_attachment(raw: bytes) -> tuple[int, int, bytes]:
    """(seq, source timestamp ns since the UNIX epoch, GID) of an rmw_zenoh attachment; ValueError if it is not one."""
    if len(raw) != ATTACHMENT_LEN or raw[16] != _GID_LEN:
        raise ValueError(f"expected an rmw_zenoh attachment of {ATTACHMENT_LEN} bytes with a GID length byte "
                         f"{_GID_LEN} at offset 16, found {len(raw)} bytes{f' and {raw[16]}' if len(raw) > 16 else ''}")
    seq, t_ns, _, gid = _ATTACHMENT.unpack(raw)
    return seq, t_ns, gid


class ClockMap:
    """Sensor timestamps (``time.monotonic_ns``) to the UNIX clock, by an offset measured on this host.

    ``measure()`` reads the two clocks in turn several times and keeps the pair
    read closest together: offset = wall - the monotonic reading's midpoint,
    good to within half that gap (``uncertainty_ns``). The daemon measures again
    once a second, so an NTP step or slew of the wall clock reaches the stamps
    within a second.
    """

    def __init__(self, reads: int = 5):
        self.reads = reads
        self.offset_ns = 0
        self.uncertainty_ns = 0
        self.measured_at_ns: int | None = None
        self.measure()

    def measure(self) -> int:
        best = None
        for _ in range(self.reads):
            m0 = time.monotonic_ns()
            wall = time.time_ns()
            m1 = time.monotonic_ns()
            if best is None or m1 - m0 < best[0]:
                best = (m1 - m0, wall - (m0 + m1) // 2)
        # One assignment each: a pipeline thread reading them meanwhile sees the old or the new value.
        self.uncertainty_ns = (best[0] + 1) // 2
        self.offset_ns = best[1]
        self.measured_at_ns = time.monotonic_ns()
        return self.offset_ns

    def to_unix_ns(self, t_monotonic_ns: int) -> int:
        return int(t_monotonic_ns) + self.offset_ns


class Diagnostics:
    """The daemon's health as one diagnostic_msgs/DiagnosticStatus, from the pipeline's counters.

    Each call compares the counters with the previous call's: frames that came
    in, were dropped or rejected since then. ERROR when no frame came in or a
    worker or the capture failed, WARN when frames were dropped or rejected
    (and which reason), else OK.
    """

    def __init__(self, device: str):
        self.device = device
        self._lock = threading.Lock()
        self._previous: tuple[float, dict[str, int]] | None = None

    @staticmethod
    def _counters(st: dict[str, Any]) -> dict[str, int]:
        sync = st.get("sync") or {}
        return {"frames_in": st.get("frames_in", 0), "fused_out": st.get("fused_out", 0),
                "dropped_queue": st.get("dropped_queue", 0), "camera_timeouts": st.get("camera_timeouts", 0),
                "capture_errors": st.get("capture_errors", 0), "worker_errors": st.get("worker_errors", 0),
                "rejected_mixed": sync.get("rejected_mixed", 0), "rejected_dark": sync.get("rejected_dark", 0),
                "rejected_unknown": sync.get("rejected_unknown", 0),
                "image_check_failures": sync.get("image_check_failures", 0), "frames_lost": sync.get("frames_lost", 0)}

    def status(self, st: dict[str, Any], now_s: float | None = None) -> DiagnosticStatus:
        """``st``: the pipeline's status dict (``Pipeline.status()``), plus ``cpu_temperature_c`` if known."""
        now_s = time.monotonic() if now_s is None else now_s
        counters = self._counters(st)
        with self._lock:
            previous, self._previous = self._previous, (now_s, counters)
        dt = now_s - previous[0] if previous else 0.0
        delta = {k: v - previous[1][k] for k, v in counters.items()} if previous else dict.fromkeys(counters, 0)
        rejected = {k: delta[k] for k in ("rejected_mixed", "rejected_dark", "rejected_unknown",
                                          "image_check_failures") if delta[k]}
        failed = delta["worker_errors"] + delta["capture_errors"]
        level, problems = OK, []
        if previous and delta["frames_in"] == 0:
            level = ERROR
            problems.append(f"no frames in {dt:.1f} s")
        if failed:
            level = ERROR
            problems.append(f"{failed} worker or capture error(s): {st.get('last_error')}")
        if delta["dropped_queue"]:
            level = max(level, WARN)
            problems.append(f"{delta['dropped_queue']} frame(s) dropped (workers behind)")
        if rejected:
            level = max(level, WARN)
            problems.append("frames rejected: " + ", ".join(f"{k.removeprefix('rejected_')} {v}"
                                                            for k, v in rejected.items()))
        latency = st.get("latency_put_ms") or {}
        values = [("frames_per_s", f"{delta['frames_in'] / dt:.2f}" if dt > 0 else ""),
                  ("fused_per_s", f"{delta['fused_out'] / dt:.2f}" if dt > 0 else ""),
                  ("latency_p50_ms", _text(latency.get("p50"))), ("latency_p99_ms", _text(latency.get("p99"))),
                  *((k, str(v)) for k, v in counters.items()),
                  ("cpu_temperature_c", _text(st.get("cpu_temperature_c")))]
        return (level, f"prismdepth: {self.device}", "; ".join(problems) or "publishing", self.device, values)


def _text(value: Any) -> str:
    return "" if value is None else str(value)
