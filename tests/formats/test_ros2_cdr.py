"""The hand-written CDR of PointCloud2 and DiagnosticArray against two independent implementations.

``rosbags`` (pure Python, its own CDR and type store) decodes and re-encodes the
bytes; the ``mcap-ros2-support`` decoder, which builds its reader from the
``ros2msg`` schema text, decodes them too. The RIHS01 hashes and schemas are
constants in prismdepth.formats.ros2; here they are recomputed with ``rosbags``.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap_ros2.decoder import DecoderFactory
from rosbags.typesys import Stores, get_typestore

from prismdepth.formats import ros2

STORES = [Stores.ROS2_JAZZY, Stores.ROS2_KILTED]


@pytest.fixture(scope="module")
def typestore():
    return get_typestore(Stores.ROS2_JAZZY)


@pytest.mark.parametrize("store", STORES, ids=lambda s: s.name)
def test_type_hashes_are_the_ones_rosbags_computes_for_jazzy_and_kilted(store):
    ts = get_typestore(store)
    assert ts.hash_rihs01(ros2.POINTCLOUD2) == ros2.POINTCLOUD2_RIHS01
    assert ts.hash_rihs01(ros2.DIAGNOSTIC_ARRAY) == ros2.DIAGNOSTIC_ARRAY_RIHS01
    # The cross-check of the library itself: std_msgs/String's hash as rmw_zenoh's docs/design.md prints it.
    assert ts.hash_rihs01("std_msgs/msg/String") == \
        "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"


def test_schemas_are_the_ros2msg_text_rosbags_generates(typestore):
    assert typestore.generate_msgdef(ros2.POINTCLOUD2, ros_version=2)[0] == ros2.POINTCLOUD2_MSGDEF
    assert typestore.generate_msgdef(ros2.DIAGNOSTIC_ARRAY, ros_version=2)[0] == ros2.DIAGNOSTIC_ARRAY_MSGDEF


def test_dds_type_names():
    assert ros2.POINTCLOUD2_DDS == "sensor_msgs::msg::dds_::PointCloud2_"
    assert ros2.DIAGNOSTIC_ARRAY_DDS == "diagnostic_msgs::msg::dds_::DiagnosticArray_"


def _cloud(rng, n):
    xyz = rng.normal(0, 0.3, (n, 3)).astype(np.float32)
    xyz[:, 2] += 1.0
    sigma = rng.uniform(0.0005, 0.01, n).astype(np.float32)
    if n:
        sigma[0] = np.nan
    return xyz, sigma, rng.integers(1, 4, n).astype(np.uint8)


# Frame ids of every length mod 4 move all that follows them against the 4-byte alignment.
@settings(max_examples=40, deadline=None)
@given(n=st.integers(0, 300), frame_id=st.text("abc_/xyz09", min_size=0, max_size=11),
       stamp_ns=st.integers(0, 2**31 * 10**9 - 1), seed=st.integers(0, 2**32 - 1))
def test_pointcloud2_decodes_with_rosbags_to_the_same_points(n, frame_id, stamp_ns, seed):
    ts = get_typestore(Stores.ROS2_JAZZY)
    xyz, sigma, n_bands = _cloud(np.random.default_rng(seed), n)
    raw = ros2.encode_pointcloud2(stamp_ns, frame_id, xyz[:, 0], xyz[:, 1], xyz[:, 2], sigma, n_bands)
    assert raw[:4] == b"\x00\x01\x00\x00"
    msg = ts.deserialize_cdr(raw, ros2.POINTCLOUD2)
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == divmod(stamp_ns, 10**9)
    assert msg.header.frame_id == frame_id
    assert (msg.height, msg.width, msg.point_step, msg.row_step) == (1, n, 20, 20 * n)
    assert [(f.name, f.offset, f.datatype, f.count) for f in msg.fields] == list(ros2.POINT_FIELDS)
    assert not msg.is_bigendian and msg.is_dense
    points = np.frombuffer(bytes(msg.data), ros2.POINT_DTYPE)
    assert np.array_equal(points["x"], xyz[:, 0]) and np.array_equal(points["z"], xyz[:, 2])
    assert np.array_equal(points["sigma"], sigma, equal_nan=True)
    assert np.array_equal(points["n_bands"], n_bands)
    # and rosbags' own encoder writes the very same bytes
    assert bytes(ts.serialize_cdr(msg, ros2.POINTCLOUD2)) == raw


def test_pointcloud2_decodes_with_the_mcap_ros2_schema_decoder(rng):
    xyz, sigma, n_bands = _cloud(rng, 17)
    raw = ros2.encode_pointcloud2(1_700_000_000_123_456_789, "cam_optical", xyz[:, 0], xyz[:, 1], xyz[:, 2],
                                  sigma, n_bands)
    decode = _mcap_decoder(ros2.POINTCLOUD2, ros2.POINTCLOUD2_MSGDEF)
    msg = decode(raw)
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (1_700_000_000, 123_456_789)
    assert msg.header.frame_id == "cam_optical" and msg.width == 17
    points = np.frombuffer(bytes(msg.data), ros2.POINT_DTYPE)
    assert np.array_equal(points["y"], xyz[:, 1])


def _mcap_decoder(name, text):
    from mcap.records import Schema

    return DecoderFactory().decoder_for("cdr", Schema(id=1, name=name, encoding="ros2msg", data=text.encode()))


def test_a_nan_coordinate_clears_is_dense(typestore):
    x = np.array([0.1, np.nan], np.float32)
    raw = ros2.encode_pointcloud2(0, "f", x, x, x, x, np.array([2, 2]))
    assert not typestore.deserialize_cdr(raw, ros2.POINTCLOUD2).is_dense


def test_diagnostic_array_decodes_with_rosbags_and_mcap(typestore):
    statuses = [(ros2.WARN, "prismdepth: rig1", "2 frame(s) dropped", "rig1", [("frames_in", "812"), ("é", "")]),
                (ros2.OK, "x", "", "", [])]
    raw = ros2.encode_diagnostic_array(1_700_000_001_000_000_005, statuses)
    msg = typestore.deserialize_cdr(raw, ros2.DIAGNOSTIC_ARRAY)
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (1_700_000_001, 5)
    got = [(s.level, s.name, s.message, s.hardware_id, [(kv.key, kv.value) for kv in s.values]) for s in msg.status]
    assert got == statuses
    assert bytes(typestore.serialize_cdr(msg, ros2.DIAGNOSTIC_ARRAY)) == raw
    decoded = _mcap_decoder(ros2.DIAGNOSTIC_ARRAY, ros2.DIAGNOSTIC_ARRAY_MSGDEF)(raw)
    assert decoded.status[0].values[0].value == "812"


def test_bad_values_are_refused_with_what_was_expected():
    with pytest.raises(ValueError, match="expected OK 0, WARN 1, ERROR 2 or STALE 3, found 7"):
        ros2.encode_diagnostic_array(0, [(7, "n", "m", "h", [])])
    with pytest.raises(ValueError, match="cannot hold a NUL"):
        ros2.encode_diagnostic_array(0, [(0, "a\0b", "m", "h", [])])
    with pytest.raises(ValueError, match="fit builtin_interfaces/Time's int32"):
        ros2.split_stamp(2**31 * 10**9)
