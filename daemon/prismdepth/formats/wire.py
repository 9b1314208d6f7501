"""The ``prismdepth.points/1`` wire format: one message of 3-D points, as bytes.

Little-endian throughout. A 32-byte header, then the per-point fields of
formats.md's offline depth output as packed arrays, in that order::

    offset  size  type      field
         0     4  bytes     magic  b"PDPT"
         4     2  uint16    version (1)
         6     2  uint16    header_len: bytes before the first array (32 in version 1)
         8     2  uint16    flags: bit 0 = fused (set) / one band (clear); other bits 0
        10     1  uint8     band: 0 = none (fused), 1 = red, 2 = green, 3 = blue
        11     1  uint8     reserved, 0
        12     4  uint32    count: number of points N
        16     8  uint64    seq: fused, the count of fused messages (from 1); one band, the camera frame's
        24     8  int64     t_ns: sensor timestamp, ns, time.monotonic_ns() clock of the publishing host
        32    4N  float32   u      (px, full frame, left half)
            4N  float32   v      (px)
            4N  float32   x_mm
            4N  float32   y_mm
            4N  float32   z_mm
             N  uint8     n_bands
         P = (-N) mod 4 zero bytes of padding, so that sigma_mm starts 4-aligned
            4N  float32   sigma_mm (NaN if unknown)

The total is ``header_len + 25 N + P`` bytes exactly; a decoder rejects any
other length. Every float32 array starts at a multiple of 4 from the start of
the payload, so on a 4-aligned buffer all arrays are aligned views.

Compatibility rules: a change of layout is a new ``version``. Within version 1
a writer may grow the header (``header_len`` > 32, a multiple of 4) and
readers skip what they do not know; unknown flag bits and the reserved byte
are ignored by readers and written as 0.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from ..errors import WireError

__all__ = ["WireError", "FORMAT", "MAGIC", "VERSION", "HEADER_LEN", "BAND_CODES", "PointsMessage", "encode_points",
           "decode_points", "encoded_size", "encode_attachment", "decode_attachment", "ATTACHMENT_LEN"]

FORMAT = "prismdepth.points/1"
MAGIC = b"PDPT"
VERSION = 1
_HEADER = struct.Struct("<4sHHHBBIQq")
HEADER_LEN = _HEADER.size  # 32
FLAG_FUSED = 0x0001
#: Wire code of each band; 0 is "no band" (a fused message).
BAND_CODES: dict[str | None, int] = {None: 0, "red": 1, "green": 2, "blue": 3}
_BAND_NAMES = {code: name for name, code in BAND_CODES.items()}
#: Field order on the wire, with the little-endian dtype of each.
_FIELDS: tuple[tuple[str, str], ...] = (("u", "<f4"), ("v", "<f4"), ("x_mm", "<f4"), ("y_mm", "<f4"),
                                        ("z_mm", "<f4"), ("n_bands", "u1"), ("sigma_mm", "<f4"))
_U32_MAX = 2**32 - 1
#: The Zenoh attachment of a points sample: seq u64, t_ns i64, band code u8 (17 bytes, little-endian).
_ATTACHMENT = struct.Struct("<QqB")
ATTACHMENT_LEN = _ATTACHMENT.size


@dataclass(frozen=True, eq=False)
class PointsMessage:
    """One message of points: a fused R/G/B cycle (``band`` None) or one band frame.

    Attributes
    ----------
    seq : int
        0 .. 2**64-1. Fused: the count of fused messages since the daemon
        started, from 1. One band: the camera frame's sequence number (it
        skips the other bands' frames between messages of one band).
    t_ns : int
        Sensor timestamp, ns, on the ``time.monotonic_ns()`` clock of the host
        that published it; for a fused message, the latest band frame's.
    band : str or None
        ``"red"``, ``"green"``, ``"blue"``, or None for fused points.
    u, v : (N,) float32
        Full-frame pixel coordinates (column, row) in the left half.
    x_mm, y_mm, z_mm : (N,) float32
        The points in the calibration frame of daemon/docs/formats.md, mm:
        X = 0 at the reference dot's column and growing to the right, Y = 0 at
        its row and growing downward (as the scene is seen from the camera,
        without the prism), Z the distance of the calibration board. Not a
        pinhole camera frame: the model-free tables map straight to it.
    n_bands : (N,) uint8
        Bands fused into each point (1..3).
    sigma_mm : (N,) float32
        1-sigma depth uncertainty, mm; NaN if unknown.

    Arrays are converted to their wire dtype on construction (no copy when they
    already have it). Decoded messages hold read-only views into the payload.
    """

    seq: int
    t_ns: int
    band: str | None
    u: NDArray[np.float32]
    v: NDArray[np.float32]
    x_mm: NDArray[np.float32]
    y_mm: NDArray[np.float32]
    z_mm: NDArray[np.float32]
    n_bands: NDArray[np.uint8]
    sigma_mm: NDArray[np.float32]

    def __post_init__(self) -> None:
        if self.band not in BAND_CODES:
            raise WireError(f"PointsMessage.band: expected one of red, green, blue or None (fused), "
                            f"found {self.band!r}", expected=sorted(b for b in BAND_CODES if b), found=self.band)
        if not 0 <= int(self.seq) <= 2**64 - 1:
            raise WireError(f"PointsMessage.seq: expected 0 .. 2**64-1, found {self.seq}", found=self.seq)
        if not -(2**63) <= int(self.t_ns) < 2**63:
            raise WireError(f"PointsMessage.t_ns: expected an int64 of ns, found {self.t_ns}", found=self.t_ns)
        object.__setattr__(self, "seq", int(self.seq))
        object.__setattr__(self, "t_ns", int(self.t_ns))
        n = None
        for name, dtype in _FIELDS:
            a = np.asarray(getattr(self, name))
            if a.ndim != 1:
                raise WireError(f"PointsMessage.{name}: expected a 1-D array, found shape {a.shape}",
                                expected="(N,)", found=a.shape)
            if n is None:
                n = a.size
            elif a.size != n:
                raise WireError(f"PointsMessage.{name}: expected {n} values like u, found {a.size}",
                                expected=n, found=a.size)
            if a.dtype != np.dtype(dtype):
                if name == "n_bands" and a.size and (a.min() < 0 or a.max() > 255):
                    raise WireError(f"PointsMessage.n_bands: expected values 0..255, found {a.min()}..{a.max()}")
                a = a.astype(dtype)
            object.__setattr__(self, name, a)
        if n > _U32_MAX:
            raise WireError(f"PointsMessage: at most {_U32_MAX} points fit a message, found {n}")

    @property
    def fused(self) -> bool:
        """True for fused points (``band`` None)."""
        return self.band is None

    @property
    def count(self) -> int:
        """Number of points."""
        return int(self.u.size)

    def __len__(self) -> int:
        return self.count


def _padding(count: int) -> int:
    return (-count) % 4


def encoded_size(count: int, header_len: int = HEADER_LEN) -> int:
    """Bytes of a message of ``count`` points."""
    return header_len + 25 * count + _padding(count)


def encode_points(msg: PointsMessage) -> bytes:
    """The ``prismdepth.points/1`` bytes of ``msg`` (layout in the module docstring)."""
    n = msg.count
    buf = bytearray(encoded_size(n))
    _HEADER.pack_into(buf, 0, MAGIC, VERSION, HEADER_LEN, 0 if msg.band else FLAG_FUSED, BAND_CODES[msg.band], 0,
                      n, msg.seq, msg.t_ns)
    offset = HEADER_LEN
    for name, dtype in _FIELDS:
        view = np.frombuffer(buf, dtype=dtype, count=n, offset=offset)
        view[:] = getattr(msg, name)
        offset += view.nbytes
        if name == "n_bands":
            offset += _padding(n)  # left zero by bytearray()
    return bytes(buf)


def decode_points(payload: bytes | bytearray | memoryview) -> PointsMessage:
    """Parse a ``prismdepth.points/1`` payload; raises WireError if it is not one.

    The arrays of the result are views into ``payload`` (no copy): read-only
    for ``bytes``; for a ``bytearray`` they change when it does.
    """
    try:
        mv = memoryview(payload)
    except TypeError:
        raise WireError(f"expected a {FORMAT} payload as bytes, found a {type(payload).__name__}",
                        expected="bytes", found=type(payload).__name__) from None
    if mv.ndim != 1 or mv.itemsize != 1 or not mv.c_contiguous:
        mv = mv.cast("B") if mv.c_contiguous else memoryview(mv.tobytes())
    size = mv.nbytes
    head = bytes(mv[:4])
    if head != MAGIC[: len(head)]:
        raise WireError(f"not a {FORMAT} payload: expected magic {MAGIC!r}, found {head!r}; "
                        "is something else publishing on this key?", expected=MAGIC, found=head)
    # The version is checked before the header's size: another version may have another header.
    if size >= 6 and (version := struct.unpack_from("<H", mv, 4)[0]) != VERSION:
        raise WireError(f"prismdepth.points payload of version {version}: this decoder reads version {VERSION}; "
                        "update prismdepth on this side (or the publisher)", expected=VERSION, found=version)
    if size < HEADER_LEN:
        raise WireError(f"truncated {FORMAT} payload: expected at least the {HEADER_LEN}-byte header, "
                        f"found {size} bytes", expected=HEADER_LEN, found=size)
    _magic, _version, header_len, flags, band_code, _reserved, count, seq, t_ns = _HEADER.unpack_from(mv, 0)
    if header_len < HEADER_LEN or header_len % 4:
        raise WireError(f"corrupt {FORMAT} header: expected header_len >= {HEADER_LEN} and a multiple of 4, "
                        f"found {header_len}", expected=HEADER_LEN, found=header_len)
    if band_code not in _BAND_NAMES:
        raise WireError(f"corrupt {FORMAT} header: expected band code 0..3, found {band_code}",
                        expected=sorted(_BAND_NAMES), found=band_code)
    fused = bool(flags & FLAG_FUSED)
    if fused != (band_code == 0):
        raise WireError(f"corrupt {FORMAT} header: the fused flag is {'set' if fused else 'clear'} but the band "
                        f"code is {band_code}; expected band 0 exactly when fused", expected=fused, found=band_code)
    expected = encoded_size(count, header_len)
    if size != expected:
        kind = "truncated" if size < expected else "oversized"
        raise WireError(f"{kind} {FORMAT} payload: expected {expected} bytes for {count} points, found {size}",
                        expected=expected, found=size)
    arrays = {}
    offset = header_len
    for name, dtype in _FIELDS:
        a = np.frombuffer(mv, dtype=dtype, count=count, offset=offset)
        arrays[name] = a
        offset += a.nbytes
        if name == "n_bands":
            offset += _padding(count)
    return PointsMessage(seq=seq, t_ns=t_ns, band=_BAND_NAMES[band_code], **arrays)


def encode_attachment(seq: int, t_ns: int, band: str | None) -> bytes:
    """The 17-byte attachment of a points sample: ``seq`` u64, ``t_ns`` i64, band code u8, little-endian.

    The same three values as the payload's header, so that a router or a
    recorder can filter or index samples without parsing the payload.
    """
    return _ATTACHMENT.pack(seq, t_ns, BAND_CODES[band])


def decode_attachment(data: bytes | bytearray | memoryview) -> tuple[int, int, str | None]:
    """``(seq, t_ns, band)`` from a points sample's attachment; raises WireError if it is not one."""
    mv = memoryview(data).cast("B") if not isinstance(data, (bytes, bytearray)) else data
    if len(mv) != ATTACHMENT_LEN:
        raise WireError(f"{FORMAT} attachment: expected {ATTACHMENT_LEN} bytes (seq u64, t_ns i64, band u8), "
                        f"found {len(mv)}", expected=ATTACHMENT_LEN, found=len(mv))
    seq, t_ns, code = _ATTACHMENT.unpack(mv)
    if code not in _BAND_NAMES:
        raise WireError(f"{FORMAT} attachment: expected band code 0..3, found {code}", expected=sorted(_BAND_NAMES),
                        found=code)
    return seq, t_ns, _BAND_NAMES[code]
