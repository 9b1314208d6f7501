"""ROS 2 over rmw_zenoh: keys, tokens and attachments as rmw_zenoh's design document and sources define them.

No ROS here. The grammar the tokens are checked against is written in this file
from rmw_zenoh's ``docs/design.md`` and ``liveliness_utils.cpp`` (``Entity::make``,
``keyexpr_to_qos``), and is itself checked on the document's own example tokens.
The payloads are decoded with ``rosbags``. Real Zenoh sessions on loopback,
multicast scouting off, as in test_outlet.py.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
import time
import zlib

import cv2
import numpy as np
import pytest
import zenoh
from rosbags.typesys import Stores, get_typestore

from helpers import wait_for
from prismdepth.errors import ConfigError
from prismdepth.formats import ros2 as msgs
from prismdepth.formats.wire import PointsMessage, decode_attachment
from prismdepth.runtime import ros2
from prismdepth.runtime.config import load_config, parse_config
from prismdepth.runtime.outlet import Outlet, ZenohSettings, open_session

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)

#: The example tokens of rmw_zenoh's docs/design.md ("Graph Cache"), which the grammar below must accept.
DESIGN_DOC_TOKENS = [
    "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/0/NN/%/%/listener",
    "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/10/MS/%/%/listener/%chatter/std_msgs::msg::dds_::String_/"
    "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18/::,10:,:,:,,",
    "@ros2_lv/2/8b20917502ee955ac4476e0266340d5c/0/10/MP/%/%/talker/%chatter/std_msgs::msg::dds_::String_/"
    "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18/::,7:,:,:,,",
]

# keyexpr_to_qos: six ':'-separated parts; history "h,depth", deadline and lifespan "s,ns", liveliness "l,s,ns";
# each value empty (rmw_zenoh's default) or a decimal; the enums within their rmw ranges.
_QOS = re.compile(r"(?P<rel>[0-4]?):(?P<dur>[0-4]?):(?P<hist>[0-3]?),(?P<depth>\d*):\d*,\d*:\d*,\d*:(?P<liv>[0-5]?),"
                  r"\d*,\d*")
_TOKEN = re.compile(r"@ros2_lv/(?P<domain>\d+)/(?P<zid>[0-9a-f]+)/(?P<nid>\d+)/(?P<id>\d+)/(?P<kind>NN|MP|MS|SS|SC)/"
                    r"(?P<enclave>[^/]+)/(?P<ns>[^/]+)/(?P<node>[^/]+)"
                    r"(/(?P<topic>[^/]+)/(?P<type>[^/]+)/(?P<hash>RIHS01_[0-9a-f]{64})/(?P<qos>[^/]+))?")


def parse_token(key: str) -> dict:
    m = _TOKEN.fullmatch(key)
    assert m, f"not an rmw_zenoh liveliness token: {key}"
    assert (m["kind"] == "NN") == (m["topic"] is None), key
    parts = {k: (v.replace("%", "/") if k in ("enclave", "ns", "node", "topic") and v else v)
             for k, v in m.groupdict().items()}
    if m["qos"] is not None:
        qos = _QOS.fullmatch(m["qos"])
        assert qos, f"QoS chunk {m['qos']!r} of {key}"
        parts.update(qos.groupdict())
    return parts


def test_the_grammar_accepts_the_design_documents_own_tokens():
    for token in DESIGN_DOC_TOKENS:
        parse_token(token)
    assert parse_token(DESIGN_DOC_TOKENS[2])["topic"] == "/chatter"


def test_data_key_is_the_design_documents():
    # docs/design.md, "Topic and Service name mapping to Zenoh key expressions": the chatter examples.
    h = TYPESTORE.hash_rihs01("std_msgs/msg/String")
    assert ros2.data_key(0, "/chatter", msgs.dds_type_name("std_msgs/msg/String"), h) == \
        "0/chatter/std_msgs::msg::dds_::String_/" \
        "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
    assert ros2.data_key(0, "/robot1/chatter", "std_msgs::msg::dds_::String_", h).startswith("0/robot1/chatter/")


def test_tokens_parse_and_demangle_to_the_node_and_topic():
    s = ros2.Ros2Settings(domain_id=3, device="rig_7")
    zid = "aac3178e146ba6f1fc6e6a4085e77f21"
    node = parse_token(ros2.node_token(s, zid))
    assert (node["domain"], node["kind"], node["ns"], node["node"], node["enclave"]) == ("3", "NN", "/prismdepth",
                                                                                         "rig_7", "/")
    pub = parse_token(ros2.publisher_token(s, zid, 1, s.points_topic, msgs.POINTCLOUD2_DDS, msgs.POINTCLOUD2_RIHS01))
    assert pub["topic"] == "/prismdepth/rig_7/points" and pub["type"] == "sensor_msgs::msg::dds_::PointCloud2_"
    assert pub["hash"] == msgs.POINTCLOUD2_RIHS01 and pub["kind"] == "MP" and pub["id"] == "1"
    # RELIABLE (1), VOLATILE (2) spelt out: nothing is cached for late joiners.
    assert (pub["rel"], pub["dur"], pub["hist"], pub["depth"], pub["liv"]) == ("1", "2", "1", "1", "")
    assert s.points_key == f"3/prismdepth/rig_7/points/{msgs.POINTCLOUD2_DDS}/{msgs.POINTCLOUD2_RIHS01}"
    assert s.diagnostics_key == f"3/diagnostics/{msgs.DIAGNOSTIC_ARRAY_DDS}/{msgs.DIAGNOSTIC_ARRAY_RIHS01}"


def test_attachment_is_33_bytes_in_zenohs_serialization_format():
    gid = bytes(range(16))
    raw = ros2.encode_attachment(1, 1_700_000_000_000_000_123, gid)
    # int64 LE, int64 LE, the GID as a sequence: LEB128 length 16, then its bytes (design.md, "Publishers")
    assert raw == (1).to_bytes(8, "little") + (1_700_000_000_000_000_123).to_bytes(8, "little") + b"\x10" + gid
    assert ros2.decode_attachment(raw) == (1, 1_700_000_000_000_000_123, gid)
    for bad in (raw[:-1], raw + b"\0", raw[:16] + b"\x0f" + raw[17:]):
        with pytest.raises(ValueError, match="expected an rmw_zenoh attachment of 33 bytes"):
            ros2.decode_attachment(bad)


def test_domain_comes_from_the_config_then_ros_domain_id_then_0():
    assert ros2.domain_id(-1, {}) == 0
    assert ros2.domain_id(-1, {"ROS_DOMAIN_ID": "42"}) == 42
    assert ros2.domain_id(5, {"ROS_DOMAIN_ID": "42"}) == 5
    for bad in ("x", "-1", "233"):
        with pytest.raises(ConfigError, match=rf"ROS_DOMAIN_ID='{bad}': expected a whole number 0..232"):
            ros2.domain_id(-1, {"ROS_DOMAIN_ID": bad})


def test_the_config_refuses_a_device_name_ros_cannot_hold_and_a_bad_frame_id():
    base = {"device": {"name": "bench-a"}, "ros2": {"enabled": True, "frame_id": "/cam"}}
    with pytest.raises(ConfigError) as e:
        parse_config(base, "d.toml")
    text = str(e.value)
    assert "[device] name 'bench-a' is not a valid ROS 2 name token" in text and "[ros2] enabled = false" in text
    assert "[ros2] frame_id: expected a tf frame name" in text and "found '/cam'" in text
    assert not load_config(None).ros2.enabled  # off by default
    parse_config({"device": {"name": "bench-a"}}, "d.toml")  # fine while ROS 2 is off


def test_clock_map_puts_monotonic_stamps_on_the_unix_clock():
    clock = ros2.ClockMap()
    mono, wall = time.monotonic_ns(), time.time_ns()
    assert abs(clock.to_unix_ns(mono) - wall) < 50_000_000  # the two reads above are apart by far less
    assert 0 <= clock.uncertainty_ns < 10_000_000


def test_diagnostics_levels_follow_the_counters():
    d = ros2.Diagnostics("rig")
    st = {"frames_in": 10, "fused_out": 3, "dropped_queue": 0, "sync": {"rejected_mixed": 0, "rejected_dark": 0},
          "latency_put_ms": {"p50": 20.0, "p99": 41.5}}
    level, name, message, hw, values = d.status(st, now_s=100.0)
    assert (level, name, hw) == (msgs.OK, "prismdepth: rig", "rig")
    level, _, message, _, values = d.status({**st, "frames_in": 40, "dropped_queue": 2,
                                             "sync": {"rejected_mixed": 1}}, now_s=101.0)
    assert level == msgs.WARN and "2 frame(s) dropped" in message and "mixed 1" in message
    assert dict(values)["frames_per_s"] == "30.00" and dict(values)["latency_p99_ms"] == "41.5"
    level, _, message, _, _ = d.status({**st, "frames_in": 40, "dropped_queue": 2, "sync": {"rejected_mixed": 1}},
                                       now_s=102.0)
    assert level == msgs.ERROR and "no frames in 1.0 s" in message


# -- on real sessions ------------------------------------------------------------------------------


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Inbox:
    def __init__(self):
        self.samples, self.lock = [], threading.Lock()

    def __call__(self, sample):
        with self.lock:
            self.samples.append(sample)

    def __len__(self):
        return len(self.samples)


def _message(seq: int, n: int = 40) -> PointsMessage:
    rng = np.random.default_rng(seq)
    return PointsMessage(seq=seq, t_ns=time.monotonic_ns(), band=None, u=rng.uniform(0, 400, n),
                         v=rng.uniform(0, 600, n), x_mm=rng.normal(0, 30, n), y_mm=rng.normal(0, 30, n),
                         z_mm=rng.uniform(600, 1200, n), n_bands=np.full(n, 3), sigma_mm=np.full(n, 2.5))


@pytest.fixture
def device(request) -> str:
    return f"t{zlib.crc32(request.node.nodeid.encode())}_{os.getpid()}"


def _check_attachments(samples, now_unix_ns: int) -> list[int]:
    seqs = []
    gids = set()
    for s in samples:
        raw = s.attachment.to_bytes()
        assert len(raw) == 33
        seq, t_ns, gid = ros2.decode_attachment(raw)
        assert abs(t_ns - now_unix_ns) < 120 * 10**9  # the UNIX clock, within the test's time
        seqs.append(seq)
        gids.add(gid)
    assert len(gids) == 1  # one publisher
    return seqs


def test_outlet_publishes_pointcloud2_and_diagnostics_with_tokens_that_go_at_close(device):
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    r = ros2.Ros2Settings(domain_id=9, device=device, frame_id="cam_optical")
    s = ZenohSettings(mode="peer", listen=[endpoint], device=device, multicast_scouting=False, ros2=r)
    peer = open_session(ZenohSettings(mode="peer", connect=[endpoint], multicast_scouting=False))
    try:
        tokens = Inbox()
        watch = peer.liveliness().declare_subscriber("@ros2_lv/9/**", tokens, history=True)
        outlet = Outlet(open_session(s), s)
        zid = str(outlet._session.info.zid())
        points, diags = Inbox(), Inbox()
        subs = [peer.declare_subscriber(r.points_key, points), peer.declare_subscriber(r.diagnostics_key, diags)]
        assert wait_for(lambda: outlet.wants_points(None))  # a ROS subscriber alone makes the points worth it
        assert wait_for(lambda: len({str(t.key_expr) for t in tokens.samples}) == 3)
        parsed = [parse_token(str(t.key_expr)) for t in tokens.samples]
        assert {p["kind"] for p in parsed} == {"NN", "MP"} and {p["zid"] for p in parsed} == {zid}
        assert {p["topic"] for p in parsed} == {None, "/prismdepth/" + device + "/points", "/diagnostics"}
        sent = [_message(seq) for seq in range(1, 6)]
        for msg in sent:
            outlet.put_points(msg)
        assert wait_for(lambda: len(points) == 5)
        assert _check_attachments(points.samples, time.time_ns()) == [1, 2, 3, 4, 5]
        for msg, sample in zip(sent, points.samples):
            cloud = TYPESTORE.deserialize_cdr(sample.payload.to_bytes(), msgs.POINTCLOUD2)
            xyz = np.frombuffer(bytes(cloud.data), msgs.POINT_DTYPE)
            assert np.allclose(xyz["z"], msg.z_mm / 1000, rtol=1e-6) and np.allclose(xyz["sigma"], 0.0025)
            assert cloud.header.frame_id == "cam_optical"
            stamp = cloud.header.stamp.sec * 10**9 + cloud.header.stamp.nanosec
            assert stamp == msg.t_ns + outlet.stats()["ros2"]["clock_offset_ns"]
            assert abs(stamp - time.time_ns()) < 60 * 10**9
        pipeline_status = {"frames_in": 30, "fused_out": 10, "sync": {}, "latency_put_ms": {"p50": 1.0, "p99": 2.0}}
        assert wait_for(lambda: outlet.put_diagnostics(pipeline_status) and len(diags) > 0)
        arr = TYPESTORE.deserialize_cdr(diags.samples[0].payload.to_bytes(), msgs.DIAGNOSTIC_ARRAY)
        assert arr.status[0].name == f"prismdepth: {device}" and arr.status[0].hardware_id == device
        assert _check_attachments(diags.samples[:1], time.time_ns()) == [1]
        assert outlet.stats()["ros2"]["sent"]["points"] == 5
        outlet.close()
        gone = lambda: sum(t.kind == zenoh.SampleKind.DELETE for t in tokens.samples) == 3  # noqa: E731
        assert wait_for(gone)
        for sub in (*subs, watch):
            sub.undeclare()
    finally:
        peer.close()


def test_without_ros2_subscribers_no_pointcloud2_is_encoded(device):
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    r = ros2.Ros2Settings(domain_id=0, device=device)
    s = ZenohSettings(mode="peer", listen=[endpoint], device=device, multicast_scouting=False, ros2=r)
    with Outlet(open_session(s), s) as outlet:
        assert not outlet.wants_points(None)
        outlet.put_points(_message(1))
        assert outlet.stats()["ros2"]["sent"]["points"] == 0


def _write_config(path, tables, captures, port, device):
    path.write_text(f"""
[device]
name = "{device}"
[camera]
backend = "replay"
[replay]
captures = "{captures}"
fps = 30.0
loop = true
[tables]
dir = "{tables}"
[zenoh]
listen = ["tcp/127.0.0.1:{port}"]
multicast_scouting = false
[pipeline]
image_interval_s = 0.5
[ros2]
enabled = true
frame_id = "rig_optical"
""")
    return path


def test_the_daemon_end_to_end_on_the_exact_key_with_tokens_gone_after_sigterm(small_calibration, small_scene,
                                                                               tmp_path, device):
    port = _free_port()
    config = _write_config(tmp_path / "d.toml", small_calibration.tables_dir, small_scene.captures, port, device)
    domain = 17
    key = f"{domain}/prismdepth/{device}/points/{msgs.POINTCLOUD2_DDS}/{msgs.POINTCLOUD2_RIHS01}"
    env = {**os.environ, "ROS_DOMAIN_ID": str(domain), "XDG_STATE_HOME": str(tmp_path / "state")}
    log = open(tmp_path / "daemon.log", "w")
    proc = subprocess.Popen([sys.executable, "-m", "prismdepth", "run", "--config", str(config)], env=env,
                            stdout=log, stderr=subprocess.STDOUT)
    log.close()
    peer = None
    try:
        peer = _connect(port, proc, tmp_path)
        tokens, points, diags, images = Inbox(), Inbox(), Inbox(), Inbox()
        watch = peer.liveliness().declare_subscriber(f"@ros2_lv/{domain}/**", tokens, history=True)
        subs = [peer.declare_subscriber(key, points),
                peer.declare_subscriber(f"{domain}/diagnostics/{msgs.DIAGNOSTIC_ARRAY_DDS}/"
                                        f"{msgs.DIAGNOSTIC_ARRAY_RIHS01}", diags),
                # the band images for aiming the rig ([pipeline] image_interval_s), on the daemon's own keys
                peer.declare_subscriber(f"prismdepth/{device}/image/*", images)]
        bands_seen = lambda: len({str(i.key_expr) for i in images.samples})  # noqa: E731
        assert wait_for(lambda: len(points) >= 6 and len(diags) >= 2 and bands_seen() == 3, 180), \
            (tmp_path / "daemon.log").read_text()
        with points.lock:
            got = list(points.samples)
        assert _check_attachments(got, time.time_ns()) == list(range(1, len(got) + 1))
        cloud = TYPESTORE.deserialize_cdr(got[-1].payload.to_bytes(), msgs.POINTCLOUD2)
        xyz = np.frombuffer(bytes(cloud.data), msgs.POINT_DTYPE)
        assert cloud.width > 100 and cloud.header.frame_id == "rig_optical"
        assert 0.55 < np.median(xyz["z"]) < 1.25  # metres: the scene lies 600..1200 mm away
        assert abs(cloud.header.stamp.sec - time.time()) < 60
        arr = TYPESTORE.deserialize_cdr(diags.samples[-1].payload.to_bytes(), msgs.DIAGNOSTIC_ARRAY)
        assert float(dict((kv.key, kv.value) for kv in arr.status[0].values)["frames_per_s"]) > 0
        for sample in images.samples[:3]:
            image = cv2.imdecode(np.frombuffer(sample.payload.to_bytes(), np.uint8), cv2.IMREAD_UNCHANGED)
            assert image.shape == (616 // 4, 820 // 4) and image.max() > 50  # the band's channel, a quarter a side
            seq, t_ns, band = decode_attachment(sample.attachment.to_bytes())
            assert str(sample.key_expr).endswith(f"/image/{band}") and 0 < time.monotonic_ns() - t_ns < 120 * 10**9
        live = {str(t.key_expr) for t in tokens.samples if t.kind == zenoh.SampleKind.PUT}
        assert {parse_token(k)["kind"] for k in live} == {"NN", "MP"} and len(live) == 3
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(30) == 0
        assert wait_for(lambda: {str(t.key_expr) for t in tokens.samples if t.kind == zenoh.SampleKind.DELETE}
                        == live, 20)
        for sub in (*subs, watch):
            sub.undeclare()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        if peer is not None:
            peer.close()


def _connect(port: int, proc, tmp_path):
    deadline = time.monotonic() + 120
    while True:
        if proc.poll() is not None:
            pytest.fail(f"the daemon exited with {proc.returncode}: {(tmp_path / 'daemon.log').read_text()}")
        try:
            return open_session(ZenohSettings(mode="peer", connect=[f"tcp/127.0.0.1:{port}"],
                                              multicast_scouting=False))
        except Exception:  # noqa: BLE001  (not listening yet)
            if time.monotonic() > deadline:
                raise
            time.sleep(0.1)
