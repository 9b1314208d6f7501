"""The prismdepth.points/1 encoder and decoder (layout in prismdepth.formats.wire and the README)."""

from __future__ import annotations

import struct

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from prismdepth.formats.wire import (
    HEADER_LEN,
    MAGIC,
    PointsMessage,
    WireError,
    decode_points,
    encode_points,
    encoded_size,
)

FIELDS = ("u", "v", "x_mm", "y_mm", "z_mm", "n_bands", "sigma_mm")


def make_message(n: int, rng, band: str | None = None, seq: int = 7, t_ns: int = 123_456_789) -> PointsMessage:
    sigma = rng.uniform(0.1, 5.0, n).astype(np.float32)
    sigma[::3] = np.nan  # unknown uncertainty travels as NaN
    return PointsMessage(seq=seq, t_ns=t_ns, band=band, u=rng.uniform(0, 820, n), v=rng.uniform(0, 1232, n),
                         x_mm=rng.normal(0, 50, n), y_mm=rng.normal(0, 50, n), z_mm=rng.uniform(600, 1200, n),
                         n_bands=rng.integers(1, 4, n), sigma_mm=sigma)


def assert_same(a: PointsMessage, b: PointsMessage) -> None:
    assert (a.seq, a.t_ns, a.band) == (b.seq, b.t_ns, b.band)
    for name in FIELDS:
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype, name
        # bytewise, so that NaN (and its payload bits) must survive too
        assert x.tobytes() == y.tobytes(), name


def test_layout_byte_by_byte(rng):
    # The README documents these offsets; this pins them down.
    m = make_message(5, rng, band="green", seq=0x0102030405060708, t_ns=-2)
    b = encode_points(m)
    assert len(b) == 32 + 25 * 5 + 3 == encoded_size(5)
    assert b[0:4] == b"PDPT"
    assert struct.unpack_from("<HHHBBIQq", b, 4) == (1, 32, 0, 2, 0, 5, 0x0102030405060708, -2)
    n = 5
    assert np.frombuffer(b, "<f4", n, 32).tobytes() == m.u.tobytes()
    assert np.frombuffer(b, "<f4", n, 32 + 16 * n).tobytes() == m.z_mm.tobytes()
    assert b[32 + 20 * n: 32 + 21 * n] == m.n_bands.tobytes()
    assert b[32 + 21 * n: 32 + 21 * n + 3] == b"\0\0\0"  # padding: sigma_mm starts 4-aligned
    assert np.frombuffer(b, "<f4", n, 32 + 21 * n + 3).tobytes() == m.sigma_mm.tobytes()
    fused = encode_points(make_message(4, rng, band=None))
    assert struct.unpack_from("<HB", fused, 8) == (1, 0)  # fused flag set, band code 0
    assert len(fused) == 32 + 25 * 4  # no padding for a multiple of 4


@pytest.mark.parametrize("band", [None, "red", "green", "blue"])
@pytest.mark.parametrize("n", [0, 1, 2, 3, 4, 7, 1000])
def test_round_trip_sizes(rng, band, n):
    m = make_message(n, rng, band=band)
    d = decode_points(encode_points(m))
    assert_same(m, d)
    assert d.fused == (band is None) and d.count == len(d) == n


def test_decoded_arrays_are_views_of_the_payload(rng):
    b = bytearray(encode_points(make_message(8, rng)))
    d = decode_points(b)
    # zero copy: the arrays share the payload's memory (read-only views for bytes)
    np.frombuffer(b, "<f4", 1, HEADER_LEN)[0] = 42.0
    assert d.u[0] == 42.0
    assert not decode_points(bytes(b)).u.flags.writeable
    assert_same(decode_points(memoryview(bytes(b))), d)


def test_constructor_converts_and_checks(rng):
    m = make_message(3, rng)
    assert all(getattr(m, f).dtype == (np.uint8 if f == "n_bands" else np.float32) for f in FIELDS)
    kwargs = {f: getattr(m, f) for f in FIELDS}
    with pytest.raises(WireError, match="band: expected one of red, green, blue or None.*found 'infrared'"):
        PointsMessage(seq=0, t_ns=0, band="infrared", **kwargs)
    with pytest.raises(WireError, match="z_mm: expected 3 values like u, found 2"):
        PointsMessage(seq=0, t_ns=0, band=None, **{**kwargs, "z_mm": np.zeros(2)})
    with pytest.raises(WireError, match=r"u: expected a 1-D array, found shape \(3, 1\)"):
        PointsMessage(seq=0, t_ns=0, band=None, **{**kwargs, "u": np.zeros((3, 1))})
    with pytest.raises(WireError, match="seq: expected 0 .. 2\\*\\*64-1, found -1"):
        PointsMessage(seq=-1, t_ns=0, band=None, **kwargs)
    with pytest.raises(WireError, match="n_bands: expected values 0..255, found 1..300"):
        PointsMessage(seq=0, t_ns=0, band=None, **{**kwargs, "n_bands": np.array([1, 2, 300])})


def test_rejects_foreign_truncated_oversized_and_other_versions(rng):
    b = encode_points(make_message(5, rng, band="red"))
    with pytest.raises(WireError, match=r"expected magic b'PDPT', found b'\{\"fr'"):
        decode_points(b'{"frames_in": 3}')  # a status JSON sent to the points key
    with pytest.raises(WireError, match="truncated .*expected 160 bytes for 5 points, found 159") as e:
        decode_points(b[:-1])
    assert (e.value.expected, e.value.found) == (160, 159)
    with pytest.raises(WireError, match="oversized .*expected 160 bytes for 5 points, found 164"):
        decode_points(b + b"\0" * 4)
    with pytest.raises(WireError, match="truncated .*expected at least the 32-byte header, found 10 bytes"):
        decode_points(b[:10])
    v2 = bytearray(b)
    v2[4:6] = struct.pack("<H", 2)
    with pytest.raises(WireError, match="version 2: this decoder reads version 1"):
        decode_points(bytes(v2[:8]))  # reported as a version mismatch even before the header is complete
    bad_band = bytearray(b)
    bad_band[10] = 9
    with pytest.raises(WireError, match="expected band code 0..3, found 9"):
        decode_points(bytes(bad_band))
    inconsistent = bytearray(b)
    inconsistent[8] = 1  # fused flag on a red message
    with pytest.raises(WireError, match="fused flag is set but the band code is 1"):
        decode_points(bytes(inconsistent))
    with pytest.raises(WireError, match="found a str"):
        decode_points("PDPT")  # type: ignore[arg-type]


def test_longer_header_is_skipped(rng):
    # Version 1 lets a writer grow the header; a reader skips what it does not know.
    m = make_message(3, rng, band="blue")
    b = encode_points(m)
    grown = bytearray(b[:HEADER_LEN]) + b"\xaa" * 8 + b[HEADER_LEN:]
    grown[6:8] = struct.pack("<H", HEADER_LEN + 8)
    assert_same(decode_points(bytes(grown)), m)
    odd = bytearray(grown)
    odd[6:8] = struct.pack("<H", HEADER_LEN + 2)
    with pytest.raises(WireError, match="header_len >= 32 and a multiple of 4, found 34"):
        decode_points(bytes(odd))


finite32 = st.floats(width=32, allow_nan=True, allow_infinity=True)


@st.composite
def messages(draw):
    n = draw(st.integers(0, 40))
    arr = {name: draw(hnp.arrays(np.float32, n, elements=finite32)) for name in FIELDS if name != "n_bands"}
    arr["n_bands"] = draw(hnp.arrays(np.uint8, n))
    return PointsMessage(seq=draw(st.integers(0, 2**64 - 1)), t_ns=draw(st.integers(-(2**63), 2**63 - 1)),
                         band=draw(st.sampled_from([None, "red", "green", "blue"])), **arr)


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(messages())
def test_round_trip_property(m):
    assert_same(decode_points(encode_points(m)), m)


@settings(max_examples=60, deadline=None)
@given(messages())
def test_every_truncation_and_extension_is_rejected(m):
    b = encode_points(m)
    for cut in range(len(b)):
        with pytest.raises(WireError, match="truncated"):
            decode_points(b[:cut])
    for extra in (1, 3, 4, 25):
        with pytest.raises(WireError, match="oversized"):
            decode_points(b + b"\0" * extra)


@settings(max_examples=500, deadline=None)
@given(st.binary(max_size=200) | st.builds(lambda tail: MAGIC + b"\x01\x00" + tail, st.binary(max_size=200)))
def test_random_bytes_never_crash_with_anything_but_wire_error(data):
    # The second strategy starts with a valid magic and version, so the header
    # checks behind the magic get exercised too.
    try:
        m = decode_points(data)
    except WireError:
        return
    assert encoded_size(m.count) <= len(data)
