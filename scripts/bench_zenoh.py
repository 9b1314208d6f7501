#!/usr/bin/env python3
"""Cost of the Zenoh output: wire encode/decode, the ROS 2 PointCloud2 encoder, put, loopback latency, close.

Two peer sessions on tcp/127.0.0.1 in one process (multicast scouting off),
as the tests use them. Prints medians (and p99 for latency); ``--json`` for a
record. Times are wall clock on a shared machine: compare ratios, not digits.

    python scripts/bench_zenoh.py [--points 4500] [--runs 400] [--json]
"""

from __future__ import annotations

import argparse
import json
import socket
import statistics
import sys
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "daemon"))
from prismdepth.formats.ros2 import pointcloud2_of  # noqa: E402
from prismdepth.formats.wire import PointsMessage, decode_points, encode_points  # noqa: E402
from prismdepth.runtime.ros2 import encode_attachment as ros2_attachment  # noqa: E402
from prismdepth.runtime.outlet import Outlet, ZenohSettings, open_session  # noqa: E402


def _median_us(fn, runs: int) -> float:
    t = []
    for _ in range(runs):
        t0 = time.perf_counter_ns()
        fn()
        t.append(time.perf_counter_ns() - t0)
    return statistics.median(t) / 1e3


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--points", type=int, default=4500, help="points per message (default 4500: a fused cycle)")
    ap.add_argument("--runs", type=int, default=400)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    n = args.points
    rng = np.random.default_rng(0)
    msg = PointsMessage(seq=1, t_ns=time.monotonic_ns(), band=None, u=rng.uniform(0, 260, n),
                        v=rng.uniform(0, 1232, n), x_mm=rng.normal(0, 50, n), y_mm=rng.normal(0, 50, n),
                        z_mm=rng.uniform(600, 1200, n), n_bands=np.full(n, 3), sigma_mm=np.ones(n))
    payload = encode_points(msg)
    r: dict = {"points": n, "payload_bytes": len(payload)}
    r["encode_us"] = _median_us(lambda: encode_points(msg), args.runs)
    r["decode_us"] = _median_us(lambda: decode_points(payload), args.runs)
    r["decode_and_copy_z_us"] = _median_us(lambda: decode_points(payload).z_mm.copy(), args.runs)
    # The ROS 2 side's extra work per fused message ([ros2] enabled): the PointCloud2 CDR and its attachment.
    r["ros2_pointcloud2_bytes"] = len(pointcloud2_of(msg, time.time_ns(), "prismdepth_optical_frame"))
    r["ros2_encode_us"] = _median_us(lambda: pointcloud2_of(msg, time.time_ns(), "prismdepth_optical_frame"),
                                     args.runs)
    r["ros2_attachment_us"] = _median_us(lambda: ros2_attachment(1, time.time_ns(), bytes(16)), args.runs)
    r["ros2_encode_over_wire_encode"] = round(r["ros2_encode_us"] / r["encode_us"], 2)
    # A band image for aiming the rig ([pipeline] image_interval_s): one 1640x1232 frame, its channel, 4x down, JPEG.
    from prismdepth.runtime.pipeline import band_image_jpeg

    frame = (rng.random((1232, 1640, 3)) * 60 + np.linspace(0, 150, 1640)[None, :, None]).astype(np.uint8)
    r["band_image_bytes"] = len(band_image_jpeg(frame, "green"))
    r["band_image_us"] = _median_us(lambda: band_image_jpeg(frame, "green"), max(20, args.runs // 10))

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        ep = f"tcp/127.0.0.1:{s.getsockname()[1]}"
    daemon = ZenohSettings(mode="peer", listen=[ep], device="bench", multicast_scouting=False)
    outlet = Outlet(open_session(daemon), daemon, info=lambda: {})
    peer = open_session(ZenohSettings(mode="peer", connect=[ep], multicast_scouting=False))
    r["put_no_subscriber_us"] = _median_us(lambda: outlet.put_points(msg), args.runs)
    latencies: list[int] = []
    got = threading.Event()

    def on_sample(sample):
        m = decode_points(sample.payload.to_bytes())
        latencies.append(time.monotonic_ns() - m.t_ns)
        got.set()

    sub = peer.declare_subscriber(outlet.keys.points(), on_sample)
    deadline = time.monotonic() + 10
    while not outlet.wants_points() and time.monotonic() < deadline:
        time.sleep(0.005)
    r["wants_points_us"] = _median_us(outlet.wants_points, args.runs)
    put_t = []
    for i in range(args.runs):
        got.clear()
        m = PointsMessage(seq=i, t_ns=time.monotonic_ns(), band=None, u=msg.u, v=msg.v, x_mm=msg.x_mm,
                          y_mm=msg.y_mm, z_mm=msg.z_mm, n_bands=msg.n_bands, sigma_mm=msg.sigma_mm)
        t0 = time.perf_counter_ns()
        outlet.put_points(m)
        put_t.append(time.perf_counter_ns() - t0)
        got.wait(1.0)  # one at a time: latency, not throughput (10 messages/s is the target rate)
    lat_ms = np.array(latencies) / 1e6
    r["put_with_subscriber_us"] = statistics.median(put_t) / 1e3
    r["received"] = len(latencies)
    r["latency_put_to_callback_ms"] = {"p50": float(np.percentile(lat_ms, 50)), "p99": float(np.percentile(lat_ms, 99))}
    sub.undeclare()
    peer.close()  # the subscriber's host goes away; closing the outlet must not wait for it
    t0 = time.perf_counter()
    outlet.close()
    r["close_after_peer_gone_ms"] = (time.perf_counter() - t0) * 1e3
    if args.json:
        print(json.dumps(r, indent=2))
    else:
        print(f"{n} points, {len(payload)} bytes per message (medians of {args.runs})")
        for k in ("encode_us", "decode_us", "decode_and_copy_z_us", "ros2_encode_us", "ros2_attachment_us",
                  "put_no_subscriber_us", "put_with_subscriber_us", "wants_points_us"):
            print(f"  {k:<26} {r[k]:9.1f} us")
        print(f"  PointCloud2                {r['ros2_pointcloud2_bytes']} bytes, encode "
              f"{r['ros2_encode_over_wire_encode']:.2f}x the wire format's")
        print(f"  band image (1640x1232 in)  {r['band_image_us']:9.1f} us, {r['band_image_bytes']} bytes JPEG")
        lat = r["latency_put_to_callback_ms"]
        print(f"  latency put -> callback    p50 {lat['p50']:.2f} ms, p99 {lat['p99']:.2f} ms "
              f"({r['received']}/{args.runs} received)")
        print(f"  close after peer gone      {r['close_after_peer_gone_ms']:.1f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
