"""``prismdepth view``: a daemon's points and status, live in Foxglove, through a foxglove-sdk WebSocket server.

Runs beside the daemon (on the Pi or any host that reaches it over Zenoh), never
in it: the daemon's process stays free of the SDK. Each fused message is served
as ``sensor_msgs/msg/PointCloud2`` (message encoding ``cdr``, schema ``ros2msg``,
the very bytes of the daemon's ``[ros2]`` output, built by
:func:`prismdepth.formats.ros2.pointcloud2_of`) on ``/prismdepth/<device>/points``,
each status message as JSON on ``/prismdepth/<device>/status``, and the band
images a daemon with ``[pipeline] image_interval_s`` publishes (downsampled JPEG,
for aiming the rig) as ``foxglove.CompressedImage`` on
``/prismdepth/<device>/image/<band>``. In Foxglove's 3D panel, colour the cloud by
``z`` (depth) or ``sigma``; an Image panel shows a band.

Open Foxglove, "Open connection", Foxglove WebSocket, ``ws://<host>:8765``.
Needs ``foxglove-sdk`` (``pip install 'prismdepth[view]'``).
"""

from __future__ import annotations

import sys
import threading
from typing import Any

from ..errors import PrismDepthError
from ..formats.ros2 import POINTCLOUD2, POINTCLOUD2_MSGDEF, pointcloud2_of
from ..runtime.outlet import ZenohSettings
from ..runtime.ros2 import ClockMap
from .listen import receive, ros_device_name, stamp_ns

__all__ = ["view"]


def view(settings: ZenohSettings, *, device: str = "*", port: int = 8765, host: str = "127.0.0.1",
         frame_id: str = "prismdepth_optical_frame", duration_s: float | None = None,
         ready: threading.Event | None = None) -> dict:
    """Serve until ``duration_s`` or Ctrl-C; returns the counts of messages served and the port."""
    try:
        import foxglove
        from foxglove.channels import CompressedImageChannel
        from foxglove.messages import CompressedImage, Timestamp
    except ImportError:
        raise PrismDepthError("prismdepth view needs foxglove-sdk: pip install 'prismdepth[view]'") from None
    if not 0 <= port <= 65535:
        raise PrismDepthError(f"--port {port}: expected 0..65535 (0: any free port), such as 8765")
    try:
        server = foxglove.start_server(name="prismdepth", host=host, port=port)
    except Exception as exc:  # noqa: BLE001  (the SDK raises its own RuntimeError-like errors)
        raise PrismDepthError(f"could not start the Foxglove WebSocket server on {host}:{port}: {exc}; is the port "
                              "in use? choose another with --port") from None
    schema = foxglove.Schema(name=POINTCLOUD2, encoding="ros2msg", data=POINTCLOUD2_MSGDEF.encode())
    clouds: dict[str, foxglove.Channel] = {}
    statuses: dict[str, foxglove.Channel] = {}
    images: dict[tuple[str, str], Any] = {}
    counts = {"points": 0, "status": 0, "image": 0, "port": server.port}
    print(f"# Foxglove: open ws://{host}:{server.port}", file=sys.stderr, flush=True)
    clock = ClockMap()
    try:
        for got in receive(settings, device=device, duration_s=duration_s, ready=ready, images=True):
            name = ros_device_name(got.device)
            if got.kind == "points":
                if name not in clouds:
                    clouds[name] = foxglove.Channel(f"/prismdepth/{name}/points", schema=schema,
                                                    message_encoding="cdr")
                clouds[name].log(pointcloud2_of(got.value, stamp_ns(got.value.t_ns, clock, got.unix_ns), frame_id),
                                 log_time=got.unix_ns)
            elif got.kind == "image":
                band = got.value["band"]
                if (name, band) not in images:
                    images[name, band] = CompressedImageChannel(f"/prismdepth/{name}/image/{band}")
                sec, nsec = divmod(stamp_ns(got.value["t_ns"], clock, got.unix_ns), 10**9)
                images[name, band].log(CompressedImage(timestamp=Timestamp(sec, nsec), frame_id=frame_id,
                                                       data=got.value["jpeg"], format="jpeg"), log_time=got.unix_ns)
            else:
                if name not in statuses:
                    statuses[name] = foxglove.Channel(f"/prismdepth/{name}/status", message_encoding="json")
                statuses[name].log(got.value, log_time=got.unix_ns)
            counts[got.kind] += 1
    finally:
        server.stop()
    return counts
