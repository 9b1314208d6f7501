"""``prismdepth record --out FILE.mcap``: a daemon's points and status as an MCAP file with the ros2 profile.

Channels ``/prismdepth/<device>/points`` (``sensor_msgs/msg/PointCloud2``) and
``/diagnostics`` (``diagnostic_msgs/msg/DiagnosticArray``, made from the status
JSON as the daemon's own ``[ros2]`` diagnostics are), message encoding ``cdr``,
schemas ``ros2msg``: what ``ros2 bag play`` and Foxglove read. ``log_time`` is
when a message arrived here; the PointCloud2 ``header.stamp`` is its sensor
time on the UNIX clock when the daemon runs on this host (see
:func:`prismdepth.cli.listen.stamp_ns`), else its arrival too.

Written to a temporary file beside FILE and renamed at the end (at
``--duration`` or Ctrl-C): an interrupted recording never leaves half an MCAP
under FILE's name. Needs the ``mcap`` package (``pip install 'prismdepth[record]'``).
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import BinaryIO

from ..errors import PrismDepthError
from ..formats.atomic import atomic_write
from ..formats.ros2 import (DIAGNOSTIC_ARRAY, DIAGNOSTIC_ARRAY_MSGDEF, POINTCLOUD2, POINTCLOUD2_MSGDEF,
                            encode_diagnostic_array, pointcloud2_of)
from ..runtime.outlet import ZenohSettings
from ..runtime.ros2 import ClockMap, Diagnostics
from .listen import receive, ros_device_name, stamp_ns

__all__ = ["record"]


def record(settings: ZenohSettings, out: str | Path, *, device: str = "*", duration_s: float | None = None,
           frame_id: str = "prismdepth_optical_frame", ready=None) -> dict:
    """Record until ``duration_s`` or Ctrl-C; returns what was written (``points``, ``diagnostics``, ``out``)."""
    try:
        from mcap.writer import CompressionType, Writer
    except ImportError:
        raise PrismDepthError("prismdepth record needs the mcap package: pip install 'prismdepth[record]'") from None
    out = Path(out)
    if out.suffix.lower() != ".mcap" or out.is_dir():
        raise PrismDepthError(f"--out {out}: expected a file name ending in .mcap, such as run1.mcap")
    counts = {"points": 0, "diagnostics": 0}

    def write(f: BinaryIO) -> None:
        w = Writer(f, compression=CompressionType.ZSTD if _has_zstd() else CompressionType.NONE)
        w.start(profile="ros2", library="prismdepth")
        cloud_schema = w.register_schema(POINTCLOUD2, "ros2msg", POINTCLOUD2_MSGDEF.encode())
        diag_schema = w.register_schema(DIAGNOSTIC_ARRAY, "ros2msg", DIAGNOSTIC_ARRAY_MSGDEF.encode())
        diag_channel = w.register_channel("/diagnostics", "cdr", diag_schema)
        channels: dict[str, int] = {}
        diagnostics: dict[str, Diagnostics] = {}
        clock = ClockMap()
        for got in receive(settings, device=device, duration_s=duration_s, ready=ready):
            if got.kind == "points":
                if got.device not in channels:
                    channels[got.device] = w.register_channel(f"/prismdepth/{ros_device_name(got.device)}/points",
                                                              "cdr", cloud_schema)
                data = pointcloud2_of(got.value, stamp_ns(got.value.t_ns, clock, got.unix_ns), frame_id)
                channel, counts["points"] = channels[got.device], counts["points"] + 1
                seq = counts["points"]
            else:
                status = diagnostics.setdefault(got.device, Diagnostics(got.device)).status(got.value)
                data = encode_diagnostic_array(got.unix_ns, [status])
                channel, counts["diagnostics"] = diag_channel, counts["diagnostics"] + 1
                seq = counts["diagnostics"]
            w.add_message(channel, log_time=got.unix_ns, data=data, publish_time=got.unix_ns, sequence=seq)
        w.finish()

    atomic_write(out, write)
    print(f"wrote {out}: {counts['points']} point cloud(s), {counts['diagnostics']} diagnostics message(s)",
          file=sys.stderr)
    return {**counts, "out": str(out)}


def _has_zstd() -> bool:
    try:
        import zstandard  # noqa: F401  (mcap compresses chunks with it when it is there)
    except ImportError:
        return False
    return True
