#!/usr/bin/env python3
"""Soak test: the daemon for N minutes; RSS growth, drops and rates from its status.

``scripts/soak.py --minutes 10`` starts ``prismdepth run`` as a subprocess
with the replay camera at 30 band frames/s (the bench renders and tables of
scripts/bench_accuracy.py; ``--sim`` uses the sim camera and the shipped sim
tables instead), subscribes to its points and status over loopback Zenoh,
and samples the status every ``--every`` seconds. It prints one line per
sample and a summary: RSS at the first sample after warm-up and at the end,
growth in MB per minute (a least-squares slope over the samples), frames,
fused messages and drops, mean rates, and gaps in the received seq.
``--json`` prints the summary as JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_accuracy import DEFAULT_WORK  # noqa: E402
from bench_daemon import _config, _connect, _free_port, _shutdown, _spawn  # noqa: E402


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--minutes", type=float, default=10.0)
    parser.add_argument("--every", type=float, default=10.0, help="seconds between samples")
    parser.add_argument("--warmup", type=float, default=20.0, help="seconds before the first counted sample")
    parser.add_argument("--rig", default="bench-a")
    parser.add_argument("--work", default=str(DEFAULT_WORK),
                        help="bench_accuracy's cache (default: the checkout's out/bench)")
    parser.add_argument("--scene", default="sphere-box-wall")
    parser.add_argument("--sim", action="store_true", help="sim camera and calib_tables/sim-default instead of replay")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    port = _free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    device = f"soak{port}"
    duration_s = args.minutes * 60 + args.warmup
    with tempfile.TemporaryDirectory() as tmp:
        env = {**os.environ, "XDG_STATE_HOME": tmp}
        if args.sim:
            cmd = ["run", "--sim", "--listen", endpoint, "--device", device]
        else:
            root = Path(args.work) / args.rig
            cfg = Path(tmp) / "daemon.toml"
            _config(cfg, captures=(root / "scenes" / args.scene).resolve(), tables=(root / "tables").resolve(),
                    fps=30.0, endpoint=endpoint, device=device)
            cmd = ["run", "--config", str(cfg)]
        log_path = Path(tmp) / "daemon.log"
        proc = _spawn([*cmd, "--duration", str(duration_s + 60), "--log-level", "WARNING"], env, log_path)
        rx = None
        samples = []
        try:
            rx = _connect(proc, endpoint, device, 300, log_path)
            time.sleep(args.warmup)
            rx.reset()
            t0 = time.monotonic()
            while time.monotonic() - t0 < args.minutes * 60:
                time.sleep(args.every)
                st = rx.status
                if proc.poll() is not None:
                    raise SystemExit(f"the daemon exited with {proc.returncode} during the soak")
                row = {"t_s": round(time.monotonic() - t0, 1), "rss_mb": st["rss_mb"], "frames_in": st["frames_in"],
                       "fused_out": st["fused_out"], "dropped_queue": st["dropped_queue"],
                       "frames_lost": (st.get("sync") or {}).get("frames_lost"),
                       "latency_put_ms": st["latency_put_ms"], "cpu_percent": st["cpu_percent"]}
                samples.append(row)
                if not args.json:
                    print(json.dumps(row), flush=True)
            with rx.lock:
                seqs = np.array(rx.seqs)
        finally:
            _shutdown(proc, rx)
    t = np.array([s["t_s"] for s in samples])
    rss = np.array([s["rss_mb"] for s in samples])
    slope = float(np.polyfit(t / 60.0, rss, 1)[0]) if len(samples) >= 2 else float("nan")
    first, last = samples[0], samples[-1]
    span_s = max(1e-9, last["t_s"] - first["t_s"])
    summary = {
        "minutes": args.minutes, "samples": len(samples),
        "rss_first_mb": first["rss_mb"], "rss_last_mb": last["rss_mb"], "rss_max_mb": float(rss.max()),
        "rss_growth_mb_per_min": round(slope, 3),
        "frames_in_per_s": round((last["frames_in"] - first["frames_in"]) / span_s, 2),
        "fused_per_s": round((last["fused_out"] - first["fused_out"]) / span_s, 2),
        "dropped_queue": last["dropped_queue"] - first["dropped_queue"],
        "frames_lost": (last["frames_lost"] or 0) - (first["frames_lost"] or 0),
        "seq_gaps_received": int(np.sum(np.diff(seqs) - 1)) if seqs.size > 1 else 0,
        "latency_put_ms_last": last["latency_put_ms"],
    }
    print(json.dumps(summary, indent=2 if args.json else None))
    return 0


if __name__ == "__main__":
    sys.exit(main())
