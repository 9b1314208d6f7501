"""``prismdepth record``: an outlet publishes on loopback, the recorder writes MCAP, the mcap library reads it back."""

from __future__ import annotations

import os
import socket
import threading
import time
import zlib

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from helpers import wait_for
from prismdepth.cli.listen import ros_device_name
from prismdepth.cli.main import main
from prismdepth.cli.record import record
from prismdepth.formats.ros2 import POINT_DTYPE
from prismdepth.formats.wire import PointsMessage
from prismdepth.runtime.outlet import Outlet, ZenohSettings, open_session


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _message(seq: int, n: int = 30) -> PointsMessage:
    rng = np.random.default_rng(seq)
    return PointsMessage(seq=seq, t_ns=time.monotonic_ns(), band=None, u=rng.uniform(0, 400, n),
                         v=rng.uniform(0, 600, n), x_mm=rng.normal(0, 30, n), y_mm=rng.normal(0, 30, n),
                         z_mm=rng.uniform(600, 1200, n), n_bands=np.full(n, 2), sigma_mm=np.full(n, 3.0))


def test_record_writes_ros2_mcap_that_reads_back_and_decodes(tmp_path, request):
    device = f"r{zlib.crc32(request.node.nodeid.encode())}-{os.getpid()}"  # a '-': not a ROS name as it is
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    s = ZenohSettings(mode="peer", listen=[endpoint], device=device, multicast_scouting=False)
    out = tmp_path / "run.mcap"
    ready, result = threading.Event(), {}
    with Outlet(open_session(s), s) as outlet:
        rec = threading.Thread(target=lambda: result.update(record(
            ZenohSettings(mode="peer", connect=[endpoint], multicast_scouting=False), out, device=device,
            duration_s=6.0, ready=ready)))
        rec.start()
        assert ready.wait(30) and wait_for(lambda: outlet.wants_points(None), 30)
        sent = []
        for seq in range(1, 9):
            sent.append(_message(seq))
            outlet.put_points(sent[-1])
            outlet.put_status({"frames_in": 30 * seq, "fused_out": seq, "dropped_queue": 0, "sync": {},
                               "latency_put_ms": {"p50": 20.0, "p99": 30.0}})
            time.sleep(0.1)
        rec.join(60)
    assert not rec.is_alive() and result["points"] == 8 and result["diagnostics"] >= 1
    with open(out, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert reader.get_header().profile == "ros2"
        assert {s.encoding for s in summary.schemas.values()} == {"ros2msg"}
        assert {c.message_encoding for c in summary.channels.values()} == {"cdr"}
        topics = {c.topic for c in summary.channels.values()}
        assert topics == {f"/prismdepth/{ros_device_name(device)}/points", "/diagnostics"}
        clouds, diags = [], []
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            (clouds if schema.name == "sensor_msgs/msg/PointCloud2" else diags).append((message, decoded))
    assert len(clouds) == 8
    for msg, (message, cloud) in zip(sent, clouds):
        xyz = np.frombuffer(bytes(cloud.data), POINT_DTYPE)
        assert np.allclose(xyz["z"], msg.z_mm / 1000) and cloud.width == msg.count
        # the daemon is on this host: the stamp is its sensor time on the UNIX clock, before the arrival
        stamp = cloud.header.stamp.sec * 10**9 + cloud.header.stamp.nanosec
        assert 0 <= message.log_time - stamp < 10 * 10**9
    assert diags[0][1].status[0].hardware_id == device


def test_record_refuses_an_out_that_is_not_mcap(tmp_path, capsys):
    assert main(["record", "--out", str(tmp_path / "x.bag"), "--duration", "1", "--no-multicast-scouting"]) == 2
    assert "expected a file name ending in .mcap" in capsys.readouterr().err


@pytest.mark.parametrize("name, ros", [("rig-1", "rig_1"), ("7cam", "_7cam"), ("ok_name", "ok_name")])
def test_device_names_become_ros_name_tokens(name, ros):
    assert ros_device_name(name) == ros
