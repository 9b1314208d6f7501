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

import cv2
import numpy as np
import websockets
from rosbags.typesys import Stores, get_typestore

from helpers import wait_for
from prismdepth.formats.ros2 import POINT_DTYPE, POINTCLOUD2
from prismdepth.formats.wire import PointsMessage
from prismdepth.runtime.outlet import Outlet, ZenohSettings, open_session
from prismdepth.runtime.pipeline import band_image_jpeg


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


async def _client(url: str, topics: list[str]) -> tuple[dict, dict, dict]:
    """serverInfo, then the advertised channels of ``topics``, then one message of each (by topic)."""
    async with websockets.connect(url, subprotocols=["foxglove.sdk.v1"], max_size=None) as ws:
        info = json.loads(await ws.recv())
        assert info["op"] == "serverInfo"
        channels: dict[str, dict] = {}
        while len(channels) < len(topics):
            msg = await asyncio.wait_for(ws.recv(), 30)
            if isinstance(msg, str) and json.loads(msg)["op"] == "advertise":
                channels.update({c["topic"]: c for c in json.loads(msg)["channels"] if c["topic"] in topics})
        by_sub = {i: t for i, t in enumerate(topics, start=7)}
        await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
            {"id": i, "channelId": channels[t]["id"]} for i, t in by_sub.items()]}))
        payloads: dict[str, bytes] = {}
        while len(payloads) < len(topics):
            msg = await asyncio.wait_for(ws.recv(), 30)
            if isinstance(msg, bytes) and msg[0] == 1:
                sub_id, _log_time = struct.unpack_from("<IQ", msg, 1)
                payloads.setdefault(by_sub[sub_id], msg[13:])
        return info, channels, payloads


def test_foxglove_client_handshakes_subscribes_and_decodes_a_cloud(request, tmp_path):
    from prismdepth.cli.view import view

    device = f"v{zlib.crc32(request.node.nodeid.encode())}_{os.getpid()}"
    endpoint, ws_port = f"tcp/127.0.0.1:{_free_port()}", _free_port()
    s = ZenohSettings(mode="peer", listen=[endpoint], device=device, multicast_scouting=False, publish_images=True)
    ready, result = threading.Event(), {}
    with Outlet(open_session(s), s) as outlet:
        server = threading.Thread(target=lambda: result.update(view(
            ZenohSettings(mode="peer", connect=[endpoint], multicast_scouting=False), device=device, port=ws_port,
            duration_s=30.0, ready=ready)))
        server.start()
        assert ready.wait(30) and wait_for(lambda: outlet.wants_points(None), 30)
        rng = np.random.default_rng(3)
        msg = PointsMessage(seq=1, t_ns=time.monotonic_ns(), band=None, u=rng.uniform(0, 400, 25),
                            v=rng.uniform(0, 600, 25), x_mm=rng.normal(0, 30, 25), y_mm=rng.normal(0, 30, 25),
                            z_mm=rng.uniform(600, 1200, 25), n_bands=np.full(25, 3), sigma_mm=np.full(25, 2.0))
        frame = np.zeros((616, 820, 3), np.uint8)
        frame[100:300, 200:400, 1] = 200  # a lit square under the green LED
        jpeg = band_image_jpeg(frame, "green")
        assert wait_for(lambda: outlet.wants_image("green"), 30)
        done = {}
        points_topic, image_topic = f"/prismdepth/{device}/points", f"/prismdepth/{device}/image/green"

        def client():
            done["got"] = asyncio.run(_client(f"ws://127.0.0.1:{ws_port}", [points_topic, image_topic]))

        c = threading.Thread(target=client)
        # Channels are advertised once their first message has come; keep publishing until the client has
        # one message of each: it subscribes at some point after the first.
        outlet.put_points(msg)
        outlet.put_image("green", 5, time.monotonic_ns(), jpeg)
        c.start()
        while c.is_alive():
            outlet.put_points(msg)
            outlet.put_image("green", 5, time.monotonic_ns(), jpeg)
            time.sleep(0.1)
        c.join()
        server.join(60)
    info, channels, payloads = done["got"]
    assert info["name"] == "prismdepth"
    channel = channels[points_topic]
    assert (channel["encoding"], channel["schemaName"], channel["schemaEncoding"]) == ("cdr", POINTCLOUD2, "ros2msg")
    assert channels[image_topic]["schemaName"] == "foxglove.CompressedImage"
    # The image message is protobuf (foxglove.CompressedImage): its data field holds the JPEG bytes whole.
    raw = payloads[image_topic]
    start, end = raw.index(b"\xff\xd8"), raw.rindex(b"\xff\xd9") + 2
    image = cv2.imdecode(np.frombuffer(raw[start:end], np.uint8), cv2.IMREAD_UNCHANGED)
    assert image.shape == (154, 205) and image[50, 75] > 150 and image[120, 30] < 30
    cloud = get_typestore(Stores.ROS2_JAZZY).deserialize_cdr(payloads[points_topic], POINTCLOUD2)
    xyz = np.frombuffer(bytes(cloud.data), POINT_DTYPE)
    assert np.allclose(xyz["z"], msg.z_mm / 1000) and cloud.width == 25
    assert result["points"] >= 2 and result["image"] >= 1
