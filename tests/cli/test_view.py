"""``prismdepth view``: a WebSocket client speaks Foxglove's protocol to the server and decodes a point cloud.

The client is the ``websockets`` library, written here against the Foxglove
WebSocket protocol (subprotocol foxglove.sdk.v1: serverInfo, advertise, subscribe, binary message data: opcode
1, uint32 subscription id, uint64 log time, payload). The payload is decoded by
rosbags, not by anything of prismdepth.
"""

from __future__ import annotations

import asyncio
import json
import os
import socket
import struct
import threading
import time
import zlib

import numpy as np
import websockets
from rosbags.typesys import Stores, get_typestore

from helpers import wait_for
from prismdepth.formats.ros2 import POINT_DTYPE, POINTCLOUD2
from prismdepth.formats.wire import PointsMessage
from prismdepth.runtime.outlet import Outlet, ZenohSettings, open_session


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


async def _client(url: str, topic: str) -> tuple[dict, dict, bytes]:
    async with websockets.connect(url, subprotocols=["foxglove.sdk.v1"], max_size=None) as ws:
        info = json.loads(await ws.recv())
        assert info["op"] == "serverInfo"
        channel = None
        while channel is None:
            msg = await asyncio.wait_for(ws.recv(), 30)
            if isinstance(msg, str) and json.loads(msg)["op"] == "advertise":
                channel = next((c for c in json.loads(msg)["channels"] if c["topic"] == topic), None)
        await ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 7, "channelId": channel["id"]}]}))
        while True:
            msg = await asyncio.wait_for(ws.recv(), 30)
            if isinstance(msg, bytes) and msg[0] == 1:
                sub_id, _log_time = struct.unpack_from("<IQ", msg, 1)
                assert sub_id == 7
                return info, channel, msg[13:]


def test_foxglove_client_handshakes_subscribes_and_decodes_a_cloud(request, tmp_path):
    from prismdepth.cli.view import view

    device = f"v{zlib.crc32(request.node.nodeid.encode())}_{os.getpid()}"
    endpoint, ws_port = f"tcp/127.0.0.1:{_free_port()}", _free_port()
    s = ZenohSettings(mode="peer", listen=[endpoint], device=device, multicast_scouting=False)
    ready, result = threading.Event(), {}
    with Outlet(open_session(s), s) as outlet:
        server = threading.Thread(target=lambda: result.update(view(
            ZenohSettings(mode="peer", connect=[endpoint], multicast_scouting=False), device=device, port=ws_port,
            duration_s=15.0, ready=ready)))
        server.start()
        assert ready.wait(30) and wait_for(lambda: outlet.wants_points(None), 30)
        rng = np.random.default_rng(3)
        msg = PointsMessage(seq=1, t_ns=time.monotonic_ns(), band=None, u=rng.uniform(0, 400, 25),
                            v=rng.uniform(0, 600, 25), x_mm=rng.normal(0, 30, 25), y_mm=rng.normal(0, 30, 25),
                            z_mm=rng.uniform(600, 1200, 25), n_bands=np.full(25, 3), sigma_mm=np.full(25, 2.0))
        outlet.put_points(msg)  # the channel is advertised once the first cloud has come
        done = {}

        def client():
            done["got"] = asyncio.run(_client(f"ws://127.0.0.1:{ws_port}", f"/prismdepth/{device}/points"))

        c = threading.Thread(target=client)
        c.start()
        # Keep publishing until the client has its message: it subscribes at some point after the first.
        while c.is_alive():
            outlet.put_points(msg)
            time.sleep(0.1)
        c.join()
        server.join(60)
    info, channel, payload = done["got"]
    assert info["name"] == "prismdepth"
    assert (channel["encoding"], channel["schemaName"], channel["schemaEncoding"]) == ("cdr", POINTCLOUD2, "ros2msg")
    cloud = get_typestore(Stores.ROS2_JAZZY).deserialize_cdr(payload, POINTCLOUD2)
    xyz = np.frombuffer(bytes(cloud.data), POINT_DTYPE)
    assert np.allclose(xyz["z"], msg.z_mm / 1000) and cloud.width == 25
    assert result["points"] >= 2
