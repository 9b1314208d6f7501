"""ROS 2 messages as CDR bytes: ``sensor_msgs/msg/PointCloud2`` and ``diagnostic_msgs/msg/DiagnosticArray``.

Written by hand, for the Pi: the daemon publishes ROS 2 messages without ROS
and without ``rosbags`` at run time. Only what the daemon sends is here.

CDR as ROS 2 writes it (OMG XCDR1, "plain CDR"): a 4-byte encapsulation header
``00 01 00 00`` (CDR_LE), then every field in the message's order, little-endian,
each primitive aligned to its own size counted from the end of the header; a
string is a uint32 length that counts its terminating NUL, the UTF-8 bytes and
the NUL; a sequence is a uint32 count and its elements. The tests decode these
bytes with ``rosbags`` (an independent implementation) and with the ``mcap-ros2``
decoder.

The type hashes are REP 2011's RIHS01 (the SHA-256 of the type description),
as ``rosidl`` generates them for Jazzy and later; rmw_zenoh puts them in every
key expression, so a wrong one means silence. They are constants here and
``tests/formats/test_ros2_cdr.py`` checks them against ``rosbags``' ``hash_rihs01``
(which also gives ``std_msgs/msg/String`` the hash that rmw_zenoh's design
document shows). The ``*_MSGDEF`` texts are the ``ros2msg`` schemas MCAP files
carry (the same test compares them with ``rosbags``' ``generate_msgdef``).
"""

from __future__ import annotations

import struct
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from .wire import PointsMessage

__all__ = ["CDR_LE_HEADER", "POINTCLOUD2", "POINTCLOUD2_DDS", "POINTCLOUD2_RIHS01", "POINTCLOUD2_MSGDEF",
           "DIAGNOSTIC_ARRAY", "DIAGNOSTIC_ARRAY_DDS", "DIAGNOSTIC_ARRAY_RIHS01", "DIAGNOSTIC_ARRAY_MSGDEF",
           "POINT_FIELDS", "POINT_STEP", "POINT_DTYPE", "OK", "WARN", "ERROR", "STALE", "DiagnosticStatus",
           "dds_type_name", "split_stamp", "encode_pointcloud2", "pointcloud2_of", "encode_diagnostic_array"]

#: The encapsulation header of little-endian plain CDR (representation id CDR_LE, options 0).
CDR_LE_HEADER = b"\x00\x01\x00\x00"

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
POINTCLOUD2_RIHS01 = "RIHS01_9198cabf7da3796ae6fe19c4cb3bdd3525492988c70522628af5daa124bae2b5"
DIAGNOSTIC_ARRAY = "diagnostic_msgs/msg/DiagnosticArray"
DIAGNOSTIC_ARRAY_RIHS01 = "RIHS01_5a8a36efb05fb25070fa0fb3810290c0e6cd4862b54a8fb975a1ee8dc55a333e"


def dds_type_name(ros_type: str) -> str:
    """``pkg/msg/Name`` as DDS and rmw_zenoh spell it: ``pkg::msg::dds_::Name_``."""
    pkg, kind, name = ros_type.split("/")
    return f"{pkg}::{kind}::dds_::{name}_"


POINTCLOUD2_DDS = dds_type_name(POINTCLOUD2)
DIAGNOSTIC_ARRAY_DDS = dds_type_name(DIAGNOSTIC_ARRAY)

_SEPARATOR = "=" * 80 + "\n"
_HEADER_MSGDEF = (_SEPARATOR + "MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n"
                  + _SEPARATOR + "MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n")

#: The ``ros2msg`` schema of PointCloud2: its definition, then each type it uses (MCAP's ros2 profile).
POINTCLOUD2_MSGDEF = (
    "std_msgs/Header header\nuint32 height\nuint32 width\nsensor_msgs/PointField[] fields\nbool is_bigendian\n"
    "uint32 point_step\nuint32 row_step\nuint8[] data\nbool is_dense\n" + _HEADER_MSGDEF + _SEPARATOR
    + "MSG: sensor_msgs/PointField\nuint8 INT8=1\nuint8 UINT8=2\nuint8 INT16=3\nuint8 UINT16=4\nuint8 INT32=5\n"
    "uint8 UINT32=6\nuint8 FLOAT32=7\nuint8 FLOAT64=8\nstring name\nuint32 offset\nuint8 datatype\nuint32 count\n")

#: The ``ros2msg`` schema of DiagnosticArray.
DIAGNOSTIC_ARRAY_MSGDEF = (
    "std_msgs/Header header\ndiagnostic_msgs/DiagnosticStatus[] status\n" + _HEADER_MSGDEF + _SEPARATOR
    + "MSG: diagnostic_msgs/DiagnosticStatus\nbyte OK=0\nbyte WARN=1\nbyte ERROR=2\nbyte STALE=3\nbyte level\n"
    "string name\nstring message\nstring hardware_id\ndiagnostic_msgs/KeyValue[] values\n" + _SEPARATOR
    + "MSG: diagnostic_msgs/KeyValue\nstring key\nstring value\n")

# sensor_msgs/PointField datatypes
_UINT8, _FLOAT32 = 2, 7

#: The fields of each point: (name, byte offset, PointField datatype, count). x, y, z and sigma in metres
#: (REP 103: SI units), n_bands the bands fused into the point. 3 bytes of padding keep every point 4-aligned.
POINT_FIELDS: tuple[tuple[str, int, int, int], ...] = (
    ("x", 0, _FLOAT32, 1), ("y", 4, _FLOAT32, 1), ("z", 8, _FLOAT32, 1), ("sigma", 12, _FLOAT32, 1),
    ("n_bands", 16, _UINT8, 1))
POINT_STEP = 20
#: One point in ``data``, as numpy lays it out (little-endian, padded to POINT_STEP).
POINT_DTYPE = np.dtype({"names": ["x", "y", "z", "sigma", "n_bands"],
                        "formats": ["<f4", "<f4", "<f4", "<f4", "u1"],
                        "offsets": [0, 4, 8, 12, 16], "itemsize": POINT_STEP})

# diagnostic_msgs/DiagnosticStatus levels
OK, WARN, ERROR, STALE = 0, 1, 2, 3

#: One diagnostic_msgs/DiagnosticStatus: (level, name, message, hardware_id, [(key, value), ...]).
DiagnosticStatus = tuple[int, str, str, str, Sequence[tuple[str, str]]]


class _Cdr:
    """Appends CDR fields to a buffer, aligning each to its size from the end of the encapsulation header."""

    def __init__(self) -> None:
        self.buf = bytearray(CDR_LE_HEADER)

    def _align(self, size: int) -> None:
        self.buf += b"\0" * ((-(len(self.buf) - 4)) % size)

    def u8(self, value: int) -> None:
        self.buf.append(value)

    def u32(self, value: int) -> None:
        self._align(4)
        self.buf += struct.pack("<I", value)

    def time(self, sec: int, nanosec: int) -> None:
        self._align(4)
        self.buf += struct.pack("<iI", sec, nanosec)

    def string(self, text: str) -> None:
        raw = text.encode("utf-8")
        if b"\0" in raw:
            raise ValueError(f"a CDR string cannot hold a NUL character, found one in {text!r}")
        self.u32(len(raw) + 1)
        self.buf += raw + b"\0"


def split_stamp(stamp_ns: int) -> tuple[int, int]:
    """builtin_interfaces/Time of a UNIX time in ns: (sec int32, nanosec 0..999999999); sec is floored."""
    sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
    if not -(2**31) <= sec < 2**31:
        raise ValueError(f"stamp {stamp_ns} ns: expected seconds that fit builtin_interfaces/Time's int32 "
                         f"(before 2038-01-19), found {sec}")
    return sec, nanosec


def _header(cdr: _Cdr, stamp_ns: int, frame_id: str) -> None:
    cdr.time(*split_stamp(stamp_ns))
    cdr.string(frame_id)


def encode_pointcloud2(stamp_ns: int, frame_id: str, x_m: NDArray, y_m: NDArray, z_m: NDArray,
                       sigma_m: NDArray, n_bands: NDArray) -> bytes:
    """One unordered cloud (height 1) as a PointCloud2 CDR payload with the fields of :data:`POINT_FIELDS`.

    Parameters
    ----------
    stamp_ns : int
        ``header.stamp``, ns since the UNIX epoch.
    frame_id : str
        ``header.frame_id``: the tf frame the points are in.
    x_m, y_m, z_m, sigma_m : (N,) float
        The points and their 1-sigma depth uncertainty, metres (sigma NaN where unknown).
    n_bands : (N,) integer
        Bands fused into each point (0..255).

    ``is_dense`` is true when every x, y and z is finite (a NaN sigma does not make a point invalid).
    """
    points = np.zeros(len(x_m), POINT_DTYPE)
    points["x"], points["y"], points["z"], points["sigma"], points["n_bands"] = x_m, y_m, z_m, sigma_m, n_bands
    dense = bool(np.isfinite(points["x"]).all() and np.isfinite(points["y"]).all() and np.isfinite(points["z"]).all())
    cdr = _Cdr()
    _header(cdr, stamp_ns, frame_id)
    cdr.u32(1)  # height: unordered
    cdr.u32(points.size)  # width
    cdr.u32(len(POINT_FIELDS))
    for name, offset, datatype, count in POINT_FIELDS:
        cdr.string(name)
        cdr.u32(offset)
        cdr.u8(datatype)
        cdr.u32(count)
    cdr.u8(0)  # is_bigendian
    cdr.u32(POINT_STEP)
    cdr.u32(POINT_STEP * points.size)  # row_step
    cdr.u32(POINT_STEP * points.size)  # data: the uint8 sequence's length, then its bytes (no alignment)
    return b"".join((cdr.buf, points.tobytes(), b"\x01" if dense else b"\x00"))


def pointcloud2_of(msg: PointsMessage, stamp_ns: int, frame_id: str) -> bytes:
    """A ``prismdepth.points/1`` message as PointCloud2: its points and sigma in metres, its n_bands."""
    return encode_pointcloud2(stamp_ns, frame_id, msg.x_mm / 1000.0, msg.y_mm / 1000.0, msg.z_mm / 1000.0,
                              msg.sigma_mm / 1000.0, msg.n_bands)


def encode_diagnostic_array(stamp_ns: int, statuses: Sequence[DiagnosticStatus], frame_id: str = "") -> bytes:
    """A DiagnosticArray CDR payload: the header, then each (level, name, message, hardware_id, values)."""
    cdr = _Cdr()
    _header(cdr, stamp_ns, frame_id)
    cdr.u32(len(statuses))
    for level, name, message, hardware_id, values in statuses:
        if level not in (OK, WARN, ERROR, STALE):
            raise ValueError(f"diagnostic level: expected OK 0, WARN 1, ERROR 2 or STALE 3, found {level!r}")
        cdr.u8(level)
        cdr.string(name)
        cdr.string(message)
        cdr.string(hardware_id)
        cdr.u32(len(values))
        for key, value in values:
            cdr.string(key)
            cdr.string(value)
    return bytes(cdr.buf)
