#!/usr/bin/env python3
"""The daemon end to end: replayed 1640x1232 band frames in, fused points out over Zenoh.

Starts ``prismdepth run`` as a real subprocess with the replay camera (a
scene capture set of scripts/bench_accuracy.py, looped) and its tables, and a
Zenoh subscriber in this process connected to the daemon's loopback
endpoint. Runs, per mode:

* ``30fps``: replay paced at 30 band frames/s (the camera's rate);
* ``max``: replay as fast as the pipeline takes frames (drops counted);

each with 2 workers x auto threads (two for a frame that runs alone, the
default), 2 x 1 and 1 x 2, with the default queue (one slot
per band, newest first); at 30 fps also with first in, first out and with a
single slot (``queue_take``, ``queue_frames`` in each row). And, for
start-up, a cold numba cache (an empty NUMBA_CACHE_DIR) and a warm one.
Reports sustained band frames/s and fused messages/s (from the daemon's
status), latency p50/p99 from sensor timestamp to ``put`` (the
daemon's own measurement) and to receipt here (same host, same monotonic
clock) and where the put latency goes (delivery, queue wait, band frame,
fusion: the daemon's split), CPU % and RSS of the daemon, drops, and the time
from process start to the first points received.

``--rows ros2`` runs the 30 fps row with ``[ros2]`` off and on, side by side
(on: the subscriber here also takes the PointCloud2 on its rmw_zenoh key, so the
daemon encodes and sends it; its receipt latency is from the cloud's UNIX stamp).

``--json`` prints one object per mode plus ``startup``. ``--rows default``
runs only the 30 fps and flat-out rows of one layout (``--layout``, default
2x0, the packaged config's; threads 0 is two threads for a frame that runs
alone) after a warm-up; ``--lr-check on|off`` sets the daemon's
``[depth] lr_check`` (default: the packaged config's), and ``--depth KEY=VALUE``
(repeatable; VALUE as TOML writes it) any other ``[depth]`` key, e.g.
``--depth refine_radius_px=6 --depth illumination_block_px=0`` for the rows
matcher without its larger refinement patch and flattening; ``--pipeline
KEY=VALUE`` likewise for ``[pipeline]`` (not workers, frame_threads,
queue_frames, queue_take: the rows set those), e.g. ``--pipeline
cpu_wakeup_latency_us=-1`` without the CPU wake-up latency request.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import bench_accuracy  # noqa: E402  (its renders and tables)
from prismdepth.formats.ros2 import POINTCLOUD2_DDS, POINTCLOUD2_RIHS01  # noqa: E402
from prismdepth.formats.wire import decode_points  # noqa: E402
from prismdepth.runtime.outlet import ZenohSettings, open_session  # noqa: E402


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


#: The subscriber's Zenoh config: its connection to the starting daemon is retried every 50 ms. With
#: Zenoh's default retry (1 s, then doubling up to 4 s) a daemon that began listening just after a try
#: waited for the next one: first points at 3.1 s or at 7.2 s after start, by which side of a try the
#: daemon's listen fell, not by the daemon (a daemon skips its work until someone subscribes).
_RECEIVER_ZENOH = "{connect: {retry: {period_init_ms: 50, period_max_ms: 50, period_increase_factor: 1.0}}}\n"


class _Receiver:
    """Subscribes to the daemon's points and status; records receipt latency and the first arrival."""

    def __init__(self, endpoint: str, device: str, zenoh_config: Path | None = None, ros2: bool = False):
        self.session = open_session(ZenohSettings(config_file=zenoh_config, mode="peer", connect=[endpoint],
                                                  listen=[], prefix="prismdepth", device=device,
                                                  publish_bands=False, multicast_scouting=False))
        self.lock = threading.Lock()
        self.latency_ms: list[float] = []
        self.points: list[int] = []
        self.seqs: list[int] = []
        self.first_t: float | None = None
        self.status: dict | None = None
        self.ros2_latency_ms: list[float] = []
        self.ros2_bytes: list[int] = []
        self._subs = [*([self.session.declare_subscriber(
            f"0/prismdepth/{device}/points/{POINTCLOUD2_DDS}/{POINTCLOUD2_RIHS01}", self._on_ros2)] if ros2 else []),
            self.session.declare_subscriber(f"prismdepth/{device}/points", self._on_points),
            self.session.declare_subscriber(f"prismdepth/{device}/status", self._on_status),
        ]

    def _on_points(self, sample) -> None:
        now = time.monotonic_ns()
        msg = decode_points(sample.payload.to_bytes())
        with self.lock:
            if self.first_t is None:
                self.first_t = time.monotonic()
            self.latency_ms.append((now - msg.t_ns) / 1e6)
            self.points.append(len(msg.u))
            self.seqs.append(msg.seq)

    def _on_ros2(self, sample) -> None:
        now = time.time_ns()
        raw = sample.payload.to_bytes()
        sec, nanosec = int.from_bytes(raw[4:8], "little", signed=True), int.from_bytes(raw[8:12], "little")
        with self.lock:
            self.ros2_latency_ms.append((now - (sec * 10**9 + nanosec)) / 1e6)
            self.ros2_bytes.append(len(raw))

    def _on_status(self, sample) -> None:
        self.status = json.loads(sample.payload.to_bytes())

    def reset(self) -> None:
        with self.lock:
            self.latency_ms.clear()
            self.points.clear()
            self.seqs.clear()
            self.ros2_latency_ms.clear()
            self.ros2_bytes.clear()

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
        self.session.close()


def _connect(proc: subprocess.Popen, endpoint: str, device: str, timeout_s: float, log_path: Path,
             ros2: bool = False) -> "_Receiver":
    """Connect to a starting daemon and wait for its first points; raises if it exits or times out."""
    def check() -> None:
        if proc.poll() is not None:
            raise RuntimeError(f"the daemon exited with {proc.returncode}: {log_path.read_text()[-2000:]}")
        if time.monotonic() > deadline:
            raise RuntimeError(f"no points from the daemon within {timeout_s:.0f} s: {log_path.read_text()[-2000:]}")

    deadline = time.monotonic() + timeout_s
    zenoh_config = log_path.with_name("receiver-zenoh.json5")
    zenoh_config.write_text(_RECEIVER_ZENOH)
    rx = None
    while rx is None:
        check()
        try:
            rx = _Receiver(endpoint, device, zenoh_config, ros2=ros2)
        except Exception:  # noqa: BLE001  (the daemon is not listening yet)
            time.sleep(0.05)
    try:
        while rx.first_t is None:
            check()
            time.sleep(0.01)
    except BaseException:
        rx.close()
        raise
    return rx


def _shutdown(proc: subprocess.Popen, rx: "_Receiver | None") -> None:
    """Close the subscriber, then SIGTERM the daemon (SIGKILL after 10 s)."""
    if rx is not None:
        rx.close()
    proc.terminate()
    try:
        proc.wait(10)
    except subprocess.TimeoutExpired:
        proc.kill()


#: Run by the child before it becomes ``prismdepth``: asks the kernel for SIGTERM when the process that
#: started it dies (prctl PR_SET_PDEATHSIG, 1; kept across the exec), then execs ``python -m prismdepth``. Why:
#: a benchmark killed outright runs no ``finally``, and its daemon went on for its whole ``--duration``
#: (soak.py: minutes), loading the CPUs the next benchmark measures. Not preexec_fn: the benchmark has
#: Zenoh's threads running when it starts the later rows, and preexec_fn is not safe with threads.
#: Its cost: one more interpreter start, 14-27 ms here, inside the rows' first_points_s.
_DIE_WITH_PARENT = """import ctypes, os, signal, sys
if ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM) != 0:
    sys.exit(f"prctl(PR_SET_PDEATHSIG) failed: {os.strerror(ctypes.get_errno())}")
if os.getppid() != int(sys.argv[1]):
    sys.exit("the benchmark that started this daemon has already exited")
os.execv(sys.executable, [sys.executable, "-m", "prismdepth", *sys.argv[2:]])
"""


def _spawn(cmd: list[str], env: dict, log_path: Path) -> subprocess.Popen:
    """``prismdepth <cmd>`` as a subprocess logging to a file (a pipe nobody reads could block it).

    On Linux it is sent SIGTERM if this process dies first (see _DIE_WITH_PARENT). Call it from the
    main thread: the kernel ties that signal to the thread that started the child.
    """
    if sys.platform.startswith("linux"):
        argv = [sys.executable, "-c", _DIE_WITH_PARENT, str(os.getpid()), *cmd]
    else:
        argv = [sys.executable, "-m", "prismdepth", *cmd]
    with open(log_path, "w") as log:
        return subprocess.Popen(argv, env=env, stdout=log, stderr=subprocess.STDOUT, text=True)


#: [pipeline] keys each row's config sets (--pipeline may not repeat them: TOML refuses a key twice)
ROW_PIPELINE_KEYS = ("workers", "frame_threads", "queue_frames", "queue_take")


def _config(path: Path, *, captures: Path, tables: Path, fps: float, endpoint: str, device: str,
            workers: int = 2, frame_threads: int = 0, queue_frames: int = 3, queue_take: str = "newest",
            lr_check: bool | None = None, depth_keys: tuple[str, ...] = (),
            pipeline_keys: tuple[str, ...] = (), ros2: bool = False) -> None:
    lines = ([] if lr_check is None else [f"lr_check = {'true' if lr_check else 'false'}"]) + list(depth_keys)
    pipeline_extra = "".join(f"{line}\n" for line in pipeline_keys)
    depth = "[depth]\n" + "".join(f"{line}\n" for line in lines) if lines else ""
    path.write_text(depth + f"""
[device]
name = "{device}"
[camera]
backend = "replay"
width = 1640
height = 1232
[replay]
captures = "{captures}"
fps = {fps}
loop = true
[tables]
dir = "{tables}"
[zenoh]
listen = ["{endpoint}"]
multicast_scouting = false
[pipeline]
workers = {workers}
frame_threads = {frame_threads}
queue_frames = {queue_frames}
queue_take = "{queue_take}"
{pipeline_extra}[status]
interval_s = 1.0
[ros2]
enabled = {'true' if ros2 else 'false'}
domain_id = 0
""")


def _run_mode(args, name: str, fps: float, numba_cache: Path, seconds: float, warmup_s: float,
              workers: int = 2, frame_threads: int = 0, queue_frames: int = 3, queue_take: str = "newest",
              ros2: bool = False) -> dict:
    lr_check = {"on": True, "off": False}.get(args.lr_check)
    port = _free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    device = f"bench{port}"
    with tempfile.TemporaryDirectory() as tmp:
        cfg = Path(tmp) / "daemon.toml"
        _config(cfg, captures=args.captures, tables=args.tables, fps=fps, endpoint=endpoint, device=device,
                workers=workers, frame_threads=frame_threads, queue_frames=queue_frames, queue_take=queue_take,
                lr_check=lr_check, depth_keys=tuple(args.depth), pipeline_keys=tuple(args.pipeline), ros2=ros2)
        env = {**os.environ, "NUMBA_CACHE_DIR": str(numba_cache), "XDG_STATE_HOME": tmp}
        t_spawn = time.monotonic()
        log_path = Path(tmp) / "daemon.log"
        proc = _spawn(["run", "--config", str(cfg), "--duration", str(warmup_s + seconds + 30),
                       "--log-level", "WARNING"], env, log_path)
        rx = None
        try:
            rx = _connect(proc, endpoint, device, 120, log_path, ros2=ros2)
            first_points_s = rx.first_t - t_spawn
            time.sleep(warmup_s)
            rx.reset()
            s0 = rx.status
            t0 = time.monotonic()
            time.sleep(seconds)
            s1 = rx.status
            dt = time.monotonic() - t0
            with rx.lock:
                lat = np.array(rx.latency_ms)
                pts = np.array(rx.points)
                seqs = np.array(rx.seqs)
                ros2_lat = np.array(rx.ros2_latency_ms)
                ros2_bytes = np.array(rx.ros2_bytes)
        finally:
            _shutdown(proc, rx)
    done0 = sum(s0["band_frames_done"].values())
    done1 = sum(s1["band_frames_done"].values())
    return {
        "mode": name, "replay_fps": fps or None, "workers": workers, "frame_threads": frame_threads,
        "queue_frames": queue_frames, "queue_take": queue_take, "lr_check": args.lr_check,
        "depth": list(args.depth), "pipeline": list(args.pipeline),
        "seconds": round(dt, 1),
        "band_frames_per_s": round((done1 - done0) / dt, 2),
        "frames_in_per_s": round((s1["frames_in"] - s0["frames_in"]) / dt, 2),
        "fused_per_s": round(lat.size / dt, 2),
        "dropped_queue": s1["dropped_queue"] - s0["dropped_queue"],
        "seq_gaps": int(np.sum(np.diff(seqs) - 1)) if seqs.size > 1 else 0,
        "points_per_message": float(np.median(pts)) if pts.size else 0,
        "latency_put_ms": s1["latency_put_ms"],
        "latency_receipt_ms": {"p50": round(float(np.percentile(lat, 50)), 2),
                               "p99": round(float(np.percentile(lat, 99)), 2)} if lat.size else None,
        "band_frame_ms": s1["band_frame_ms"],
        # where the put latency goes (the pipeline's own split)
        "delivery_ms": s1.get("delivery_ms"), "queue_wait_ms": s1.get("queue_wait_ms"),
        "fuse_ms": s1.get("fuse_ms"),
        "cpu_percent": s1["cpu_percent"], "rss_mb": s1["rss_mb"],
        "first_points_s": round(first_points_s, 2) if first_points_s else None,
        "ros2": ros2,
        "ros2_per_s": round(ros2_lat.size / dt, 2) if ros2 else None,
        "ros2_latency_receipt_ms": {"p50": round(float(np.percentile(ros2_lat, 50)), 2),
                                    "p99": round(float(np.percentile(ros2_lat, 99)), 2)} if ros2_lat.size else None,
        "ros2_message_bytes": float(np.median(ros2_bytes)) if ros2_bytes.size else None,
    }


def _ros2_summary(rows: list[dict]) -> dict:
    """The ``--rows ros2`` rows as medians with [ros2] off and on, and on / off."""
    def figure(row: dict, name: str) -> float:
        return row["latency_receipt_ms"]["p99"] if name == "latency_receipt_p99_ms" else row[name]

    out: dict = {"mode": "ros2 off/on medians"}
    for name in ("band_frames_per_s", "fused_per_s", "dropped_queue", "latency_receipt_p99_ms"):
        off = float(np.median([figure(r, name) for r in rows if not r["ros2"]]))
        on = float(np.median([figure(r, name) for r in rows if r["ros2"]]))
        out[name] = {"off": round(off, 2), "on": round(on, 2), "on/off": round(on / off, 3) if off else None}
    return out


def _layout(text: str) -> tuple[int, int]:
    """``--layout``: "2x1" -> (2, 1)."""
    try:
        workers, threads = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WORKERSxTHREADS such as 2x1, found {text!r}") from None
    if workers < 1 or threads < 0:
        raise argparse.ArgumentTypeError(f"workers must be >= 1 and threads >= 0 (0: auto), found {text!r}")
    return workers, threads


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rig", default="bench-a")
    parser.add_argument("--work", default=str(bench_accuracy.DEFAULT_WORK),
                        help="bench_accuracy's cache (default: the checkout's out/bench)")
    parser.add_argument("--scene", default="sphere-box-wall")
    parser.add_argument("--seconds", type=float, default=20.0, help="measured seconds per mode")
    parser.add_argument("--warmup", type=float, default=5.0, help="seconds after the first points before measuring")
    parser.add_argument("--lr-check", choices=("default", "on", "off"), default="default",
                        help="[depth] lr_check of the daemon (default: the packaged config's)")
    parser.add_argument("--depth", action="append", default=[], metavar="KEY=VALUE",
                        help="a [depth] key of the daemon's config, VALUE in TOML (repeatable)")
    parser.add_argument("--pipeline", action="append", default=[], metavar="KEY=VALUE",
                        help="another [pipeline] key of the daemon's config, VALUE in TOML (repeatable), e.g. "
                             "cpu_wakeup_latency_us=-1")
    parser.add_argument("--rows", choices=("all", "default", "ros2"), default="all",
                        help="default: only the 30 fps and flat-out rows of the default layout and queue; ros2: "
                             "the 30 fps row with [ros2] off, on, off, on")
    parser.add_argument("--layout", default=(2, 0), type=_layout, metavar="WORKERSxTHREADS",
                        help="[pipeline] workers x frame_threads of the --rows default rows (default 2x0; "
                             "threads 0: two while the other worker is idle)")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    for flag, section, given in (("--depth", "[depth]", args.depth), ("--pipeline", "[pipeline]", args.pipeline)):
        bad = [d for d in given if "=" not in d or not d.split("=", 1)[0].strip()]
        if bad:
            parser.error(f"{flag} expects KEY=VALUE (a {section} key, VALUE as TOML writes it), found {bad}")
    taken = [d for d in args.pipeline if d.split("=", 1)[0].strip() in ROW_PIPELINE_KEYS]
    if taken:
        parser.error(f"--pipeline cannot set {', '.join(taken)}: every row sets {', '.join(ROW_PIPELINE_KEYS)} "
                     f"itself; use --layout WORKERSxTHREADS for the --rows default rows")
    root = Path(args.work) / args.rig
    args.captures = (root / "scenes" / args.scene).resolve()
    args.tables = (root / "tables").resolve()
    if not (args.captures / "capture.json").exists() or not (args.tables / "tables.json").exists():
        print("making renders and tables first (scripts/bench_accuracy.py) ...", file=sys.stderr)
        bench_accuracy.run(args.rig, Path(args.work), None, lambda m: print(m, file=sys.stderr))
    rows = []
    with tempfile.TemporaryDirectory() as cold:
        if args.rows == "ros2":
            _run_mode(args, "warm-up", 30.0, Path(cold), 1.0, 1.0)  # fills the numba cache
            workers, threads = args.layout
            for ros2 in (False, True, False, True):  # interleaved: a slow spell of the host hits both
                rows.append(_run_mode(args, "30fps", 30.0, Path(cold), args.seconds, args.warmup, workers,
                                      threads, ros2=ros2))
            rows.append(_ros2_summary(rows))
            return _report(args, rows)
        if args.rows == "default":
            _run_mode(args, "warm-up", 30.0, Path(cold), 1.0, 1.0)  # fills the numba cache
            workers, threads = args.layout
            rows.append(_run_mode(args, "30fps", 30.0, Path(cold), args.seconds, args.warmup, workers, threads))
            rows.append(_run_mode(args, "max", 0.0, Path(cold), args.seconds, args.warmup, workers, threads))
            return _report(args, rows)
        cold_row = _run_mode(args, "startup-cold-cache", 30.0, Path(cold), 3.0, 1.0)
        warm_row = _run_mode(args, "startup-warm-cache", 30.0, Path(cold), 3.0, 1.0)
        rows.append({"mode": "startup", "first_points_cold_s": cold_row["first_points_s"],
                     "first_points_warm_s": warm_row["first_points_s"]})
        for workers, threads in ((2, 0), (2, 1), (1, 2)):
            rows.append(_run_mode(args, "30fps", 30.0, Path(cold), args.seconds, args.warmup, workers, threads))
            rows.append(_run_mode(args, "max", 0.0, Path(cold), args.seconds, args.warmup, workers, threads))
            # The alternatives to the default (one slot per band, newest first): first in, first out,
            # and a single slot (the newest frame of any band waits).
            rows.append(_run_mode(args, "30fps", 30.0, Path(cold), args.seconds, args.warmup, workers, threads,
                                  queue_take="oldest"))
            rows.append(_run_mode(args, "30fps", 30.0, Path(cold), args.seconds, args.warmup, workers, threads,
                                  queue_frames=1, queue_take="oldest"))
    return _report(args, rows)


def _report(args, rows: list[dict]) -> int:
    machine = {"machine": platform.machine(), "cpus": os.cpu_count(), "python": platform.python_version(),
               "image": "1640x1232", "rig": args.rig, "scene": args.scene}
    if args.json:
        print(json.dumps({"machine": machine, "rows": rows}, indent=2))
    else:
        print(f"prismdepth daemon on {machine}")
        for r in rows:
            print(json.dumps(r))
    return 0


if __name__ == "__main__":
    sys.exit(main())
